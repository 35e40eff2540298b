"""Rate-independent tendon-sheath hysteresis with return-point memory, for the simulated twin.

Why this shape (reference/continuum.md section 3): DESectBot's NiTi tendons run ~1.2 m through
sheaths, so capstan friction turns every reversal of a slider into lost motion (backlash), and the
effective stroke shrinks under a tip load. At the paper's 5 Hz these are quasi-static effects, so a
lumped rate-independent model is enough:

* :func:`play` -- the play (backlash) operator ``y_k = clip(y_{k-1}, x_k - r, x_k + r)``;
* :class:`PrandtlIshlinskii` -- a weighted sum of plays (rounded loop corners, return-point memory,
  wiping-out), vectorised over channels;
* :class:`TendonHysteresis` -- one PI per slider plus a load-dependent stroke gain and a slow,
  bounded drift (tendon settling with use that recovers over minutes).

All state is explicit (:meth:`state` / :meth:`set_state`): the output depends on the motor history,
which is exactly what a recurrent controller has to learn. Nothing here is random; a caller that
wants random parameters draws them (seeded) and passes them in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["play", "PrandtlIshlinskii", "TendonHysteresisParams", "TendonHysteresis"]


def play(x: ArrayLike, y_prev: ArrayLike, r: ArrayLike) -> FloatArray:
    """One step of the play operator of half-width ``r`` (broadcasting; r >= 0).

    The output follows the input with a dead band of 2r: it only moves when the input pushes it
    from one side. Exact for any monotone move between two samples, which is why sampled
    paths give the same outputs at every rate as long as the turning points are sampled.
    """
    x = np.asarray(x, dtype=float)
    r = np.asarray(r, dtype=float)
    return np.minimum(np.maximum(np.asarray(y_prev, dtype=float), x - r), x + r)


class PrandtlIshlinskii:
    """``y = p0 x + sum_j w_j F_{r_j}[x]`` on ``n_channels`` independent inputs.

    ``thresholds`` r_j (n_plays,) or (n_channels, n_plays), ``weights`` w_j likewise, ``p0`` the
    memory-free linear part. The play states are the whole memory. :meth:`reset` puts every play
    at its input ("virgin", centred) state, where the output is ``(p0 + sum w) x0``.
    """

    def __init__(self, thresholds: ArrayLike, weights: ArrayLike, n_channels: int = 1,
                 p0: float = 0.0) -> None:
        r = np.asarray(thresholds, dtype=float)
        w = np.asarray(weights, dtype=float)
        if n_channels < 1:
            raise ValueError("PrandtlIshlinskii: n_channels must be >= 1")
        self.n_channels = int(n_channels)
        self.thresholds = np.broadcast_to(r, (self.n_channels, r.shape[-1])).copy()
        self.weights = np.broadcast_to(w, self.thresholds.shape).copy()
        if np.any(self.thresholds < 0.0) or not np.all(np.isfinite(self.thresholds)):
            raise ValueError("PrandtlIshlinskii: thresholds must be finite and >= 0")
        if np.any(self.weights < 0.0) or not np.all(np.isfinite(self.weights)):
            raise ValueError("PrandtlIshlinskii: weights must be finite and >= 0 "
                             "(negative weights break monotone branches)")
        self.p0 = float(p0)
        self._y = np.zeros(self.thresholds.shape)

    @property
    def n_plays(self) -> int:
        return int(self.thresholds.shape[1])

    def reset(self, x0: ArrayLike = 0.0) -> None:
        """Virgin state at input ``x0`` (scalar or per channel)."""
        x = np.broadcast_to(np.asarray(x0, dtype=float), (self.n_channels,))
        self._y = np.repeat(x[:, None], self.n_plays, axis=1).astype(float)

    def output(self, x: ArrayLike) -> FloatArray:
        """Output for input ``x`` with the current state, without changing it (x: (n_channels,))."""
        x = np.broadcast_to(np.asarray(x, dtype=float), (self.n_channels,))
        return self.p0 * x + np.sum(self.weights * self._y, axis=1)

    def update(self, x: ArrayLike, thresholds: ArrayLike | None = None) -> FloatArray:
        """Advance every play to input ``x`` (n_channels,) and return the output.

        ``thresholds`` overrides the stored widths for this step (e.g. load-dependent friction);
        a state outside a narrower new band is simply pulled in, as friction would.
        """
        x = np.broadcast_to(np.asarray(x, dtype=float), (self.n_channels,))
        r = self.thresholds if thresholds is None else np.broadcast_to(
            np.asarray(thresholds, dtype=float), self._y.shape)
        self._y = play(x[:, None], self._y, r)
        return self.p0 * x + np.sum(self.weights * self._y, axis=1)

    def run(self, xs: ArrayLike) -> FloatArray:
        """Feed a sequence xs (n_steps,) or (n_steps, n_channels); returns outputs of that shape."""
        xs = np.asarray(xs, dtype=float)
        flat = xs.ndim == 1
        seq = xs[:, None] if flat else xs
        out = np.array([self.update(v) for v in seq])
        return out[:, 0] if flat else out

    def state(self) -> FloatArray:
        """Copy of the play states (n_channels, n_plays)."""
        return self._y.copy()

    def set_state(self, y: ArrayLike) -> None:
        y = np.asarray(y, dtype=float)
        if y.shape != self._y.shape:
            raise ValueError(f"state must have shape {self._y.shape}, got {y.shape}")
        self._y = y.copy()


@dataclass(frozen=True)
class TendonHysteresisParams:
    """Parameters of :class:`TendonHysteresis` (units: mm, g, s). See config/twin.toml."""

    threshold_ratios: tuple[float, ...]   # play half-widths as multiples of b(m)
    weights: tuple[float, ...]            # PI weights (sum 1 keeps the slope of the branches)
    play_mm: float                        # b(0): backlash half-width without load
    play_mm_per_g: float                  # b(m) = play_mm + play_mm_per_g * m
    gain: float                           # k(0): stroke reaching the segment per slider stroke
    gain_heavy: float                     # k(m -> inf)
    gain_mass_g: float                    # k(m) = gain_heavy + (gain - gain_heavy) exp(-m / m_k)
    drift_mm: float                       # settled offset without load
    drift_mm_load: float                  # extra settled offset at large load
    drift_mass_g: float                   # D(m) = drift_mm + drift_mm_load (1 - exp(-m / m_d))
    drift_travel_mm: float                # slider travel over which settling approaches D(m) (1/e)
    drift_recovery_s: float               # time constant of the recovery towards 0 (0 = none)

    def __post_init__(self) -> None:
        if len(self.threshold_ratios) != len(self.weights) or not self.weights:
            raise ValueError("threshold_ratios and weights must be non-empty and of equal length")
        if any(v < 0 for v in (*self.threshold_ratios, *self.weights, self.play_mm)):
            raise ValueError("threshold ratios, weights and play must be >= 0")
        if min(self.gain_mass_g, self.drift_mass_g, self.drift_travel_mm) <= 0.0:
            raise ValueError("gain_mass_g, drift_mass_g and drift_travel_mm must be > 0")
        if self.drift_recovery_s < 0.0:
            raise ValueError("drift_recovery_s must be >= 0")

    def play_width(self, load_g: float) -> float:
        """b(m): friction grows with the tendon tension that the load adds (capstan)."""
        return self.play_mm + self.play_mm_per_g * load_g

    def stroke_gain(self, load_g: float) -> float:
        """k(m): tendon stretch and sheath compression under load eat part of the stroke."""
        decay = math.exp(-load_g / self.gain_mass_g)
        return self.gain_heavy + (self.gain - self.gain_heavy) * decay

    def drift_limit(self, load_g: float) -> float:
        """D(m): bound of the settling offset (the table's drift grows and saturates with load)."""
        return self.drift_mm + self.drift_mm_load * (1.0 - math.exp(-load_g / self.drift_mass_g))


class TendonHysteresis:
    """Effective stroke reaching the segment for ``n`` slider inputs (mm)::

        s = k(m) * PI_{b(m)}[x] + z

    * PI with play half-widths ``threshold_ratios * b(m)``: lost motion at every reversal.
    * ``k(m)``: load-dependent stroke loss.
    * ``z``: slow drift. Each slider's tendon pair settles with use: z moves towards
      ``direction * D(m)`` by the fraction ``1 - exp(-travel / drift_travel_mm)`` of the way per
      step (travel = |dx|, so it is driven by motion, not by waiting), and recovers towards 0 with
      ``drift_recovery_s``. Bounded by D(m), so repeated cycling never diverges.
    """

    def __init__(self, params: TendonHysteresisParams, n: int = 4,
                 drift_direction: Sequence[float] | None = None) -> None:
        self.params = params
        self.n = int(n)
        self._pi = PrandtlIshlinskii(params.threshold_ratios, params.weights, self.n)
        self._ratios = np.asarray(params.threshold_ratios, dtype=float)
        d = np.ones(self.n) if drift_direction is None else np.asarray(drift_direction, float)
        if d.shape != (self.n,):
            raise ValueError(f"drift_direction must have {self.n} entries")
        self.drift_direction = d.copy()
        self._z = np.zeros(self.n)
        self._x = np.zeros(self.n)
        self.reset()

    def reset(self, x0: ArrayLike = 0.0) -> None:
        """Virgin plays at input x0, no drift."""
        self._x = np.broadcast_to(np.asarray(x0, dtype=float), (self.n,)).astype(float)
        self._pi.reset(self._x)
        self._z = np.zeros(self.n)

    def output(self, load_g: float = 0.0) -> FloatArray:
        """Current output at the last input, without advancing the state."""
        return self.params.stroke_gain(load_g) * self._pi.output(self._x) + self._z

    def update(self, x: ArrayLike, dt: float, load_g: float = 0.0) -> FloatArray:
        """Advance to slider inputs x (n,) over dt seconds under tip load load_g (grams)."""
        p = self.params
        x = np.broadcast_to(np.asarray(x, dtype=float), (self.n,)).astype(float)
        if dt < 0.0 or load_g < 0.0:
            raise ValueError("dt and load_g must be >= 0")
        travel = np.abs(x - self._x)
        target = self.drift_direction * p.drift_limit(load_g)
        self._z = self._z + (target - self._z) * -np.expm1(-travel / p.drift_travel_mm)
        if p.drift_recovery_s > 0.0 and dt > 0.0:
            self._z = self._z * math.exp(-dt / p.drift_recovery_s)
        self._x = x
        y = self._pi.update(x, self._ratios[None, :] * p.play_width(load_g))
        return p.stroke_gain(load_g) * y + self._z

    def state(self) -> dict[str, FloatArray]:
        """Copies of the whole memory: play states, drift offsets, last input."""
        return {"plays": self._pi.state(), "drift": self._z.copy(), "input": self._x.copy()}

    def set_state(self, state: dict[str, ArrayLike]) -> None:
        self._pi.set_state(state["plays"])
        z = np.asarray(state["drift"], dtype=float)
        x = np.asarray(state["input"], dtype=float)
        if z.shape != (self.n,) or x.shape != (self.n,):
            raise ValueError("drift and input must have one entry per channel")
        self._z, self._x = z.copy(), x.copy()
