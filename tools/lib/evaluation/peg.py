"""Simulated peg transfer (the paper's section V) through the full teleoperation pipeline.

A scripted surgeon moves a simulated Sigma.7 (hal.haptic.ScriptedMaster) whose samples reach
the daemon over the UDP haptic link (the same path as a master on another machine); the
daemon's teleoperation maps them (scale, clutch, step clamps, boundary force) to a desired
tip pose, the active controller (the GRU in the paper) turns that into motor targets, and
the twin moves. The surgeon sees the tip only through the tracker, as the surgeon sees the
endoscope image: at the tracker's rate, after a visual reaction delay.

Board (paper): 80 × 40 mm, three rows of 2.25 mm pegs 10 mm apart along Z, the X spacing
alternating 7.5 / 10 mm, in the plane y = ``BOARD_Y`` in front of the tip. Only the pegs the
tip can reach inside the training dome (with a margin) are used. A trial is four transfers
between five pegs drawn for it; a transfer starts at a cue and succeeds when the tip (tracker)
stays within ``TOLERANCE_MM`` of the target peg's top for ``HOLD_S``; its time runs from the
cue to the start of that hold. ``TIMEOUT_S`` without success is a failed transfer.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers.kinematics import FloatArray, quaternion_to_matrix, so3_log
from controllers.teleop import DEVICE_TO_TASK
from daemon.client import ApiClient, ApiError
from hal.haptic.base import HapticSample
from hal.haptic.scripted import OperatorInput, ScriptedMaster, min_jerk
from hal.haptic.udp import UdpHapticSender
from safety.workspace import Dome

BOARD_MM = (80.0, 40.0)
BOARD_Y = 12.0                  # the board's plane, mm along the instrument axis (ASSUMED)
PEG_DIAMETER_MM = 2.25
ROW_Z = (-10.0, 0.0, 10.0)
X_SPACING = (7.5, 10.0)
REACH_MARGIN_MM = 4.0
TOLERANCE_MM = 1.5              # over the peg: within its radius plus a ring's play (ASSUMED)
HOLD_S = 0.5
TIMEOUT_S = 25.0
TRANSFERS_PER_TRIAL = 4
SCALE = 0.3

# The scripted surgeon (ASSUMED, from motor-control literature: reaction ~0.25 s, visual
# feedback delay ~0.1 s, minimum-jerk reaches of 0.6-2 s, corrective sub-movements).
REACTION_S = 0.25
VISUAL_DELAY_S = 0.1
REACH_BASE_S = 0.8
REACH_PER_MM_S = 0.08           # a slower reach for a longer way (Fitts-like)
CORRECTION_S = 0.45
SETTLE_LOOK_S = 0.2             # a correction waits until the seen tip moved < SETTLE_MM
SETTLE_MM = 0.25                # over the last SETTLE_LOOK_S
TREMOR_MM = 0.1                 # RMS at the hand, 8-12 Hz
SENDER_HZ = 100.0               # the simulated Sigma.7's samples over UDP (the teleop rate)
WATCH_HZ = 40.0                 # the surgeon looks at the tracker at its rate


def peg_positions() -> FloatArray:
    """Every peg top on the board, (n, 3) mm: rows along X centred on the instrument axis."""
    xs = [0.0]
    while xs[-1] + X_SPACING[len(xs) % 2 - 1] <= BOARD_MM[0] - 10.0:
        xs.append(xs[-1] + X_SPACING[(len(xs) - 1) % 2])
    xs = np.array(xs) - (xs[-1] / 2.0)
    return np.array([[x, BOARD_Y, z] for z in ROW_Z for x in xs])


def reachable_pegs(dome: Dome) -> FloatArray:
    r_max = dome.radius_at(BOARD_Y - dome.base_y_mm) - REACH_MARGIN_MM
    pegs = peg_positions()
    return pegs[np.hypot(pegs[:, 0], pegs[:, 2]) <= r_max]


def trial_sequence(pegs: FloatArray, rng: np.random.Generator) -> list[int]:
    """Five pegs, each a different one from the last and at least one spacing away."""
    seq = [int(rng.integers(len(pegs)))]
    while len(seq) < TRANSFERS_PER_TRIAL + 1:
        k = int(rng.integers(len(pegs)))
        if np.linalg.norm(pegs[k] - pegs[seq[-1]]) >= min(X_SPACING):
            seq.append(k)
    return seq


@dataclass
class _Movement:
    t0: float
    duration: float
    start: FloatArray
    goal: FloatArray

    def at(self, t: float) -> FloatArray:
        return self.start + min_jerk((t - self.t0) / self.duration) * (self.goal - self.start)


class ScriptedSurgeon:
    """The live operator of the ScriptedMaster: watches the tip, plans hand movements."""

    def __init__(self, scale: float = SCALE) -> None:
        self.scale = scale
        self._A = DEVICE_TO_TASK
        self._lock = threading.Lock()
        self._seen: list[tuple[float, FloatArray]] = []     # (time, tracker tip), for the delay
        self._target: FloatArray | None = None
        self._cue_t: float | None = None
        self._move: _Movement | None = None
        self._hand: FloatArray | None = None

    def see(self, t: float, tip: FloatArray | None) -> None:
        """The tracker's tip at monotonic ``t`` (None: not visible)."""
        if tip is None:
            return
        with self._lock:
            self._seen.append((t, tip))
            del self._seen[:-64]

    def cue(self, target: FloatArray) -> None:
        with self._lock:
            self._target, self._cue_t, self._move = np.asarray(target, float), time.monotonic(), None

    def _perceived(self, now: float) -> FloatArray | None:
        """What the eye reports now: the latest tip seen at least VISUAL_DELAY_S ago."""
        for t, tip in reversed(self._seen):
            if t <= now - VISUAL_DELAY_S:
                return tip
        return None

    def __call__(self, t: float, previous: HapticSample) -> OperatorInput | None:
        now = time.monotonic()
        with self._lock:
            if self._hand is None:
                self._hand = np.array(previous.position, float)
            target, tip = self._target, self._perceived(now)
            if target is None or tip is None or self._cue_t is None \
                    or now < self._cue_t + REACTION_S:
                return OperatorInput(position=self._hand)
            if self._move is None or now >= self._move.t0 + self._move.duration:
                self._plan(now, target, tip)
            assert self._move is not None
            self._hand = self._move.at(now)
            return OperatorInput(position=self._hand)

    def _settled(self, now: float) -> bool:
        """The tip has stopped moving (as seen): only then is a correction worth making."""
        then = self._perceived(now - SETTLE_LOOK_S)
        tip = self._perceived(now)
        return then is not None and tip is not None and \
            float(np.linalg.norm(tip - then)) < SETTLE_MM

    def _plan(self, now: float, target: FloatArray, tip: FloatArray) -> None:
        """A reach (first) or, once the tip has settled, a corrective sub-movement towards
        the perceived error (correcting a tip still on its way would wind up)."""
        error = target - tip
        dist = float(np.linalg.norm(error))
        first = self._move is None
        if not first and (dist < 0.4 * TOLERANCE_MM or not self._settled(now)):
            self._move = _Movement(now, 0.1, self._hand, self._hand)    # keep still, look again
            return
        duration = REACH_BASE_S + REACH_PER_MM_S * dist if first else CORRECTION_S
        hand_goal = self._hand + self._A.T @ error / self.scale
        self._move = _Movement(now, duration, self._hand.copy(), hand_goal)


@dataclass
class Transfer:
    trial: int
    index: int
    target: list[float]
    success: bool
    time_s: float | None
    placement_mm: list[float] | None           # tip − peg top (tracker) when the hold began
    orientation_deg: list[float] | None        # tip rotation vector vs the start orientation
    samples: list[list[float]] = field(default_factory=list)   # (t, x, y, z) of the tip


class PegTransfer:
    """Runs trials on a daemon whose robot is ENABLED with the controller to evaluate."""

    def __init__(self, client: ApiClient, watch: ApiClient, dome: Dome, seed: int = 7) -> None:
        self.client = client
        self.watch = watch
        self.pegs = reachable_pegs(dome)
        self.rng = np.random.default_rng(seed)

    def trial(self, index: int, move_to: Any) -> list[Transfer]:
        """One trial: the tip brought to the first peg (``move_to(p, R)``), then teleoperated."""
        seq = trial_sequence(self.pegs, self.rng)
        move_to(self.pegs[seq[0]], np.eye(3))
        surgeon = ScriptedSurgeon()
        master = ScriptedMaster(operator=surgeon, tremor_mm=TREMOR_MM, seed=index)
        started = self.client.call("teleop.start", {
            "master": "udp", "options": {"port": 0, "stale_after_s": 0.1}, "scale": SCALE})
        sender = UdpHapticSender(master, "127.0.0.1", started["master"]["port"],
                                 rate_hz=SENDER_HZ)
        sender.start()
        done: list[Transfer] = []
        try:
            for k, peg in enumerate(seq[1:]):
                done.append(self._transfer(index, k, self.pegs[peg], surgeon))
        finally:
            self.client.call("teleop.stop")
            sender.close()
        return done

    def _transfer(self, trial: int, index: int, target: FloatArray,
                  surgeon: ScriptedSurgeon) -> Transfer:
        surgeon.cue(target)
        cue = time.monotonic()
        inside_since: float | None = None
        samples: list[list[float]] = []
        pace = threading.Event()
        looks = 0
        while time.monotonic() - cue < TIMEOUT_S:
            pace.wait(max(0.0, cue + looks / WATCH_HZ - time.monotonic()))
            looks += 1
            tr = self.watch.call("tracker")
            now = time.monotonic()
            if not tr["valid"]:
                surgeon.see(now, None)
                inside_since = None
                continue
            p = np.array(tr["pose"]["position"])
            surgeon.see(now, p)
            samples.append([round(now - cue, 3), *np.round(p, 3).tolist()])
            if looks % 10 == 0:
                teleop = self.client.call("teleop.status")
                if not teleop["running"]:
                    raise RuntimeError(f"teleop ended during the transfer: {teleop['ended']}")
            if np.linalg.norm(p - target) <= TOLERANCE_MM:
                inside_since = inside_since or now
                if now - inside_since >= HOLD_S:
                    R = quaternion_to_matrix(tr["pose"]["quaternion"])
                    return Transfer(trial, index, target.tolist(), True,
                                    round(inside_since - cue, 3),
                                    np.round(p - target, 4).tolist(),
                                    np.round(np.degrees(so3_log(R)), 4).tolist(), samples)
            else:
                inside_since = None
        return Transfer(trial, index, target.tolist(), False, None, None, None, samples)


def run_trials(runner: Any, client: ApiClient, controller: str, trials: int, dome: Dome,
               seed: int = 7) -> tuple[list[Transfer], list[str]]:
    """``trials`` trials with ``controller`` active (tools/evaluate's Runner moves between
    them and recovers the robot after a fault in sim); a trial that ends early is listed."""
    pt = PegTransfer(client, client, dome, seed)
    client.call("controller.activate", {"name": controller})
    transfers: list[Transfer] = []
    failures: list[str] = []
    for i in range(trials):
        try:
            got = pt.trial(i, runner.move_to)
        except (ApiError, RuntimeError) as exc:
            failures.append(f"trial {i + 1}: {runner.recover_after(str(exc))}")
            continue
        transfers += got
        ok = sum(t.success for t in got)
        print(f"{controller} peg_transfer trial {i + 1}/{trials}: {ok}/{len(got)} transfers, "
              + ", ".join(f"{t.time_s} s" if t.success else "failed" for t in got), flush=True)
    return transfers, failures


PAPER = [("DESectBot GRU (paper)", "11.8", "—", "120/120", "100 %"),
         ("dVRK, novices (paper)", "12.3", "—", "—", "95.9 %"),
         ("IDCM (paper)", "15", "—", "—", "100 %")]


def entry(controller: str, kind: str, transfers: list[Transfer],
          failures: list[str]) -> dict[str, Any]:
    """The CONTRACT results item: success counts and times, the placement error at each
    successful hold as the position/orientation metrics (vs the tracker)."""
    ok = [t for t in transfers if t.success]
    times = np.array([t.time_s for t in ok], dtype=float)
    pos = np.array([t.placement_mm for t in ok], dtype=float).reshape(-1, 3)
    ori = np.array([t.orientation_deg for t in ok], dtype=float).reshape(-1, 3)

    def stats(a: FloatArray) -> tuple[Any, Any, Any]:
        if not len(a):
            return None, None, None
        return (round(float(np.sqrt(np.mean(np.sum(a ** 2, axis=1)))), 4),
                np.round(np.mean(np.abs(a), axis=0), 4).tolist(),
                np.round(np.std(np.abs(a), axis=0), 4).tolist())

    rmse_p, mae_p, std_p = stats(pos)
    rmse_o, mae_o, std_o = stats(ori)
    return {"controller": controller, "task": "peg_transfer", "kind": kind,
            "runs": len({t.trial for t in transfers}), "attempts": len(transfers),
            "success": len(ok), "mean_transfer_s": round(float(times.mean()), 3) if len(ok) else None,
            "std_transfer_s": round(float(times.std()), 3) if len(ok) else None,
            "rmse_pos_mm": rmse_p, "rmse_ori_deg": rmse_o, "mae_pos_mm": mae_p,
            "std_pos_mm": std_p, "mae_ori_deg": mae_o, "std_ori_deg": std_o,
            "samples": len(ok), "truth": None, "tolerance_mm": TOLERANCE_MM, "hold_s": HOLD_S,
            "timeout_s": TIMEOUT_S, "scale": SCALE, "failures": failures,
            "transfers": [{"trial": t.trial, "index": t.index, "target": t.target,
                           "success": t.success, "time_s": t.time_s,
                           "placement_mm": t.placement_mm} for t in transfers]}


def report_lines(entries: list[dict[str, Any]]) -> list[str]:
    """The report's peg transfer section: ours beside the paper's table (section V)."""
    lines = ["## Peg transfer (teleoperated)", "", (__doc__ or "").split("\n\n", 1)[1].strip(),
             "", "| who | mean time (s) | STD (s) | transfers | success |", "|---|---|---|---|---|"]
    for e in entries:
        rate = f"{100.0 * e['success'] / e['attempts']:.1f} %" if e["attempts"] else "–"
        lines.append(f"| {e['controller']} (ours, twin) | {e['mean_transfer_s']} | "
                     f"{e['std_transfer_s']} | {e['success']}/{e['attempts']} | {rate} |")
    lines += [f"| {a} | {b} | {c} | {d} | {r} |" for a, b, c, d, r in PAPER]
    lines += ["", "Placement error at the start of each successful hold (tracker): "
              + "; ".join(f"{e['controller']} RMSE {e['rmse_pos_mm']} mm" for e in entries), "",
              "The times are not the paper's kind of number: the scripted surgeon only moves the "
              "tip from peg to peg (no grasp, lift or release, no hesitation), so they measure "
              "the teleoperation pipeline and the controller's accuracy, not a person's skill. "
              "The success rate and the placement error compare directly.", ""]
    failures = [f"{e['controller']}: {f}" for e in entries for f in e["failures"]]
    if failures:
        lines += ["Trials not completed:", ""] + [f"* {f}" for f in failures] + [""]
    return lines
