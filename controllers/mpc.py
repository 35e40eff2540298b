"""Model predictive control on the nominal constant-curvature model (paper, section "Model
Predictive Control"; /work/shared/reference/continuum.md section 5.1), as a sparse QP for OSQP.

Each step linearises the model at the commanded counts ``u_0`` and plans N increments::

    min  sum_{i=1..N} e_i' Q e_i + du_i' P du_i,   e_i = E_i - J_u S_i,   S_i = du_1 + ... + du_i
    s.t. |du_i| <= max_counts_per_s * period_s                 (per axis, velocity limits)
         min_counts <= u_0 + S_i <= max_counts                 (soft limits)

``E_i = pose_error(X_ref(t + i period), X_0)`` with ``X_0 = fk(u_0)``, and ``J_u = J(q_0) C^-1``
(the paper's ``X(k) = X(k-1) + J du``, J frozen over the horizon and re-linearised every step).
Only ``du_1`` is sent. Starting from the commanded counts, not the measured ones, makes the start
bumpless and keeps the controller a function of the command history: the nominal model is the
only feedback, as in the paper.

Units and conditioning. Counts are ~1e5 per mm, so everything is measured in units of one
period's velocity limit, ``s = max_counts_per_s * period_s``: the increments ``z_i = du_i / s``
have ``|z| <= 1``, and one unit moves the tip by about a millimetre. Q weighs position in mm^2
(``q_pos``) and orientation as ``q_rot * (rot_scale_mm * rad)^2``, so 1 rad counts like
``rot_scale_mm`` mm. P weighs the joint increment with the same length,
``p_du * |diag(l, l, l, l, l, 1) C^-1 du|^2`` (bending and phi in rad * l, d in mm): a
mm-equivalent joint motion costs ``p_du`` times a mm of tip error, whatever the period or the
counts per unit.

QP form. The 6N decision variables are the planned increments accumulated, ``w_i = S_i / s``
(so ``z_i = w_i - w_{i-1}``, a one-to-one change of variables of the du plan): the Hessian
``blockdiag(G) + D'(I (x) P_z)D`` (``G = J_z' Q J_z``, D the block difference) is block
tridiagonal and the constraints ``[I; D]`` are banded, so OSQP's factorisation grows linearly
with N. (Condensing onto z gives a dense Hessian whose refactorisation grows with N^3: ~1.9 ms
at N = 20 and ~11 ms at N = 50 on a 2-core VM, against ~0.7 and ~1.3 ms here.) The sparsity
pattern never changes, so a step only updates values (Px, q, l, u) and warm-starts from the
previous plan shifted by one period.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from controllers.base import (ControlContext, ControlInput, ControllerError, StepTimer,
                              feasible_step, finite_counts)
from controllers.kinematics import FloatArray, counts_to_joints, fk, jacobian, pose_error

__all__ = ["MpcController"]

_ACCEPTED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


class MpcController:
    """The paper's Jacobian MPC with reference preview, solved by one warm-started OSQP object.

    ``q_pos``, ``q_rot``: tracking weights (orientation scaled by ``ctx.rot_scale_mm``).
    ``p_du``: increment weight (module docstring). It is also the damping of the re-linearised
    (Gauss-Newton) iteration: with N = 10 and p_du = 0.05 some unreachable targets made the plan
    chatter at the velocity limit (period-2 cycles); with 0.5 none of 60 random wild cases did,
    and the preview keeps the lag small (5 mm circle in 2 s: ~0.02 mm RMS on the nominal model,
    against ~0.23 mm with N = 1).
    ``max_iter``, ``eps`` (OSQP's absolute and relative tolerance in units of one step: 1e-3 of
    one is ~0.2 um of slider stroke) and ``time_limit_s`` (seconds) bound each solve; a step whose
    solve (warm, then once cold) ends neither "solved" nor "solved inaccurate" raises
    ControllerError instead of sending a guess.
    """

    kind = "mpc"

    def __init__(self, ctx: ControlContext, *, name: str = "mpc", period_s: float = 0.02,
                 horizon: int = 10, q_pos: float = 1.0, q_rot: float = 1.0, p_du: float = 0.5,
                 max_iter: int = 500, eps: float = 1e-3, time_limit_s: float | None = None) -> None:
        _check_params(period_s, horizon, q_pos, q_rot, p_du, max_iter, eps, time_limit_s)
        self.name = name
        self.period_s = float(period_s)
        self.horizon = int(horizon)
        self._ctx = ctx
        self._weights = {"q_pos": float(q_pos), "q_rot": float(q_rot), "p_du": float(p_du),
                         "rot_scale_mm": float(ctx.rot_scale_mm)}
        self._settings = {"max_iter": int(max_iter), "eps": float(eps),
                          "time_limit_s": None if time_limit_s is None else float(time_limit_s)}
        ell = float(ctx.rot_scale_mm)
        self._scale = ctx.max_counts_per_s * self.period_s                 # counts per unit of z
        self._cinv_s = np.linalg.inv(ctx.joints_to_counts_matrix) * self._scale  # C^-1 diag(s)
        self._q_diag = np.array([q_pos] * 3 + [q_rot * ell * ell] * 3, dtype=float)
        joint_mm = np.array([ell] * 5 + [1.0])[:, None] * self._cinv_s
        self._pattern = _HessianPattern(self.horizon, float(p_du) * (joint_mm.T @ joint_mm))
        self._solver = self._setup_solver()
        self._warm: tuple[FloatArray, FloatArray] | None = None
        self._timer = StepTimer()
        self._last: dict[str, Any] = {"status": "not run", "iterations": 0, "solve_time_us": None}

    def reset(self, inp: ControlInput) -> None:
        """Forget the previous plan: the next step cold-starts from ``inp.commanded_counts``."""
        self._warm = None

    def step(self, inp: ControlInput) -> FloatArray:
        """Counts for ``inp.t + period_s``: the first increment of the optimal plan."""
        started = time.perf_counter()
        u0 = np.array(inp.commanded_counts, dtype=float)
        if not finite_counts(u0):
            raise ControllerError("mpc: commanded counts are not 6 finite numbers")
        positions, rotations = self._preview(inp)
        geom = self._ctx.geometry
        q0 = counts_to_joints(u0, geom, self._ctx.counts_per_unit)
        p0, R0 = fk(q0, geom)
        errors = np.array([pose_error(p, R, p0, R0) for p, R in zip(positions, rotations)])
        z1 = self._solve(jacobian(q0, geom) @ self._cinv_s, errors, u0)
        out = feasible_step(self._ctx, u0, u0 + self._scale * z1, self.period_s)
        self._timer.add(time.perf_counter() - started)
        return out

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "period_s": self.period_s,
                "horizon": self.horizon, "model": "nominal constant curvature",
                "weights": dict(self._weights),
                "solver": {"name": "osqp", "version": osqp.__version__, **self._settings,
                           **self._last},
                "timing": self._timer.summary()}

    def _setup_solver(self) -> osqp.OSQP:
        """The one OSQP object, set up at the straight home pose (its Ruiz scaling then fits
        the typical problem); later steps change values only."""
        q_home = np.zeros(6)
        Jz = jacobian(q_home, self._ctx.geometry) @ self._cinv_s
        n = 6 * self.horizon
        D = sp.eye(n) - sp.kron(sp.eye(self.horizon, k=-1), sp.eye(6))
        A = sp.vstack([sp.eye(n), D], format="csc")           # rows: [w_i (limits); z_i]
        lower, upper = self._bounds(self._ctx.clip(np.zeros(6)))
        solver = osqp.OSQP()
        options: dict[str, Any] = dict(
            verbose=False, warm_starting=True, polishing=False,
            max_iter=self._settings["max_iter"], eps_abs=self._settings["eps"],
            eps_rel=self._settings["eps"], check_termination=5,
            adaptive_rho_interval=25)   # fixed: the automatic interval depends on timing
        if self._settings["time_limit_s"] is not None:
            options["time_limit"] = self._settings["time_limit_s"]
        solver.setup(self._pattern.matrix(self._gauss_newton(Jz)), np.zeros(n), A, lower, upper,
                     **options)
        return solver

    def _preview(self, inp: ControlInput) -> tuple[FloatArray, FloatArray]:
        """The reference at t + i·period, i = 1..N, as (N, 3) positions and (N, 3, 3)
        rotations; checked before any solver state changes, so a bad one costs nothing."""
        poses = [inp.reference.pose(inp.t + i * self.period_s) for i in range(1, self.horizon + 1)]
        try:
            positions = np.array([p for p, _ in poses], dtype=float)
            rotations = np.array([R for _, R in poses], dtype=float)
        except (TypeError, ValueError):
            raise ControllerError("mpc: the reference returned a malformed pose") from None
        if positions.shape != (self.horizon, 3) or rotations.shape != (self.horizon, 3, 3):
            raise ControllerError("mpc: the reference returned a malformed pose")
        if not (np.isfinite(positions).all() and np.isfinite(rotations).all()):
            raise ControllerError("mpc: the reference pose over the horizon is not finite")
        return positions, rotations

    def _gauss_newton(self, Jz: FloatArray) -> FloatArray:
        return Jz.T @ (self._q_diag[:, None] * Jz)

    def _solve(self, Jz: FloatArray, errors: FloatArray, u0: FloatArray) -> FloatArray:
        """Update the QP's values at this linearisation and solve; z_1 of the plan."""
        q = -((errors * self._q_diag) @ Jz).ravel()              # stage i: -J_z' Q E_i
        lower, upper = self._bounds(u0)
        self._solver.update(Px=self._pattern.values(self._gauss_newton(Jz)), q=q, l=lower,
                            u=upper)
        x = self._run(self._warm)
        if x is None and self._warm is not None:
            x = self._run(None)     # rarely, a warm start stalls ADMM where a cold one does not
        if x is None:
            self._warm = None
            raise ControllerError(f"mpc: OSQP did not solve the step: {self._last['status']}")
        return x[:6]                                             # z_1 = w_1

    def _run(self, start: tuple[FloatArray, FloatArray] | None) -> FloatArray | None:
        """One OSQP solve from ``start`` (None: cold); the solution, or None if unusable.
        A usable one is kept, shifted by a period, as the next warm start."""
        n = 6 * self.horizon
        x0, y0 = start if start is not None else (np.zeros(n), np.zeros(2 * n))
        self._solver.warm_start(x=x0, y=y0)
        res = self._solver.solve(raise_error=False)
        self._last = {"status": str(res.info.status), "iterations": int(res.info.iter),
                      "solve_time_us": round(float(res.info.run_time) * 1e6, 1)}
        x, y = np.array(res.x), np.array(res.y)
        if res.info.status_val not in _ACCEPTED or not np.all(np.isfinite(x)):
            return None
        self._warm = (_advance_plan(x), np.concatenate((_shift(y[:n]), _shift(y[n:]))))
        return x

    def _bounds(self, u0: FloatArray) -> tuple[FloatArray, FloatArray]:
        """l, u for [w_i; z_i]. A start outside the limits gets the bound it can reach at full
        speed after i steps, so the QP stays feasible and heads back inside."""
        ctx, k = self._ctx, np.arange(1, self.horizon + 1, dtype=float)[:, None]
        lo = np.minimum((ctx.min_counts - u0) / self._scale, k)
        hi = np.maximum((ctx.max_counts - u0) / self._scale, -k)
        ones = np.ones(6 * self.horizon)
        return np.concatenate((lo.ravel(), -ones)), np.concatenate((hi.ravel(), ones))


class _HessianPattern:
    """The Hessian ``blockdiag(G) + D'(I (x) P_z)D`` as the values of a fixed CSC upper triangle:
    the upper half of each diagonal block and each whole block above it. Every slot is stored
    explicitly, even where G is zero at the setup pose, so a later value update never meets a
    dropped one."""

    def __init__(self, horizon: int, Pz: FloatArray) -> None:
        n = 6 * horizon
        idx = np.arange(n)
        block = idx // 6
        upper_diagonal = (block[:, None] == block[None, :]) & (idx[:, None] <= idx[None, :])
        next_stage = block[None, :] == block[:, None] + 1
        r, c = np.nonzero(upper_diagonal | next_stage)
        order = np.lexsort((r, c))                      # CSC: by column, rows ascending
        self._rows, self._cols, self._n = r[order], c[order], n
        self._r6, self._c6 = self._rows % 6, self._cols % 6
        same = block[self._rows] == block[self._cols]
        penalised = np.where(block[self._rows] == horizon - 1, 1.0, 2.0)   # w_i in z_i, z_i+1
        self._diag = same.astype(float)
        self._const = np.where(same, penalised, -1.0) * Pz[self._r6, self._c6]

    def values(self, G: FloatArray) -> FloatArray:
        return self._diag * G[self._r6, self._c6] + self._const

    def matrix(self, G: FloatArray) -> sp.csc_matrix:
        indptr = np.searchsorted(self._cols, np.arange(self._n + 1))
        return sp.csc_matrix((self.values(G), self._rows, indptr), shape=(self._n, self._n))


def _advance_plan(x: FloatArray) -> FloatArray:
    """The accumulated plan seen one period later: w'_i = w_{i+1} - w_1, the last stage
    extended at its final velocity."""
    w = np.vstack((np.zeros(6), x.reshape(-1, 6)))
    return (np.vstack((w[2:], 2.0 * w[-1] - w[-2])) - w[1]).ravel()


def _shift(v: FloatArray) -> FloatArray:
    """A per-stage vector advanced by one period (the last stage repeats)."""
    return np.concatenate((v[6:], v[-6:]))


def _check_params(period_s: float, horizon: int, q_pos: float, q_rot: float, p_du: float,
                  max_iter: int, eps: float, time_limit_s: float | None) -> None:
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ControllerError("mpc: period_s must be > 0")
    if int(horizon) != horizon or horizon < 1:
        raise ControllerError("mpc: horizon must be a positive integer")
    weights = (q_pos, q_rot, p_du)
    if not all(math.isfinite(w) and w >= 0.0 for w in weights) or q_pos + q_rot <= 0.0:
        raise ControllerError("mpc: weights must be finite and >= 0, with q_pos or q_rot > 0")
    if max_iter < 1 or not (math.isfinite(eps) and eps > 0.0):
        raise ControllerError("mpc: max_iter must be >= 1 and eps > 0")
    if time_limit_s is not None and not (math.isfinite(time_limit_s) and time_limit_s > 0.0):
        raise ControllerError("mpc: time_limit_s must be > 0")
