"""Monte-Carlo data acquisition through a running daemon (tools/acquire).

The real pipeline: random motor-space waypoints go to the daemon as ``move_counts`` (over
CAN to the drives), and the samples are what the daemon reports at the sample rate: the
targets it sent, the drives' positions and the Aurora's tip pose (plus, in sim mode, the
twin's truth). Samples whose measured tip is outside the training dome are kept but marked
unusable. The dataset is saved atomically every ``checkpoint_s`` and on any failure or
interrupt, so what was recorded is never lost.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from controllers import dataset
from controllers.base import ControlContext
from controllers.kinematics import KINEMATIC_AXES, JointLimits, RobotGeometry
from daemon.client import ApiClient, ApiError
from safety.workspace import Dome
from tools.lib.excitation import Excitation, ExcitationSpace
from daemon.version import code_version

CHUNK_S = 20.0          # motor-space waypoints sent per move_counts call
FLAGS = ("tracker_valid", "in_dome", "usable")


def context_from_status(status: dict[str, Any]) -> tuple[ControlContext, Dome]:
    """The limits the excitation must respect, as the daemon reports them."""
    axes = {a["name"]: a for a in status["axes"]}
    missing = [n for n in KINEMATIC_AXES if n not in axes]
    if missing:
        raise SystemExit(f"the daemon has no axes {missing}: cannot acquire")
    limits = status["controller"].get("limits_counts")
    if limits is None:
        raise SystemExit("the daemon reports no controller limits (too old a desectd?)")
    ws = status["safety"]["workspace"]
    ctx = ControlContext(
        geometry=RobotGeometry.from_dict(status["controller"]["geometry"]),
        counts_per_unit=np.array([axes[n]["counts_per_unit"] for n in KINEMATIC_AXES]),
        min_counts=np.array(limits["min"], dtype=float),
        max_counts=np.array(limits["max"], dtype=float),
        max_counts_per_s=np.array(limits["max_per_s"], dtype=float),
        joint_limits=JointLimits(theta_max_deg=ws["max_bend_deg"]))
    return ctx, Dome(ws["dome_radius_mm"], ws["dome_height_mm"])


@dataclass
class Recorder:
    """Samples in memory, saved as a dataset (controllers/dataset.py)."""

    rate_hz: float
    dome: Dome
    meta: dict[str, Any]
    rows: dict[str, list[Any]] = field(default_factory=lambda: {k: [] for k in dataset.ARRAYS})
    t0: float = field(default_factory=time.monotonic)

    def add(self, status: dict[str, Any], t: float) -> None:
        axes = {a["name"]: a for a in status["axes"]}
        tracker = status["tracker"]
        pose = tracker.get("pose") if tracker.get("valid") else None
        truth = (status.get("sim") or {}).get("true_tip_pose")
        nan3, nan4 = [math.nan] * 3, [math.nan] * 4
        p = pose["position"] if pose else nan3
        inside = pose is not None and self.dome.contains(p)
        r = self.rows
        r["t_s"].append(t - self.t0)
        r["commanded_counts"].append([axes[n]["target_counts"] for n in KINEMATIC_AXES])
        r["measured_counts"].append([axes[n]["position_counts"] for n in KINEMATIC_AXES])
        r["tracker_valid"].append(pose is not None)
        r["tracker_position"].append(p)
        r["tracker_quaternion"].append(pose["quaternion"] if pose else nan4)
        r["true_position"].append(truth["position"] if truth else nan3)
        r["true_quaternion"].append(truth["quaternion"] if truth else nan4)
        r["in_dome"].append(inside)
        r["usable"].append(inside)

    def __len__(self) -> int:
        return len(self.rows["t_s"])

    def save(self, path: Path) -> str:
        n = len(self)
        arrays = {}
        for key, width in dataset.ARRAYS.items():
            dtype = bool if key in FLAGS else float
            arrays[key] = np.asarray(self.rows[key], dtype=dtype).reshape((n,) if width == 1
                                                                         else (n, width))
        valid, inside = arrays["tracker_valid"], arrays["in_dome"]
        meta = {**self.meta, "samples": n,
                "duration_s": float(arrays["t_s"][-1]) if n else 0.0,
                "usable": int(arrays["usable"].sum()),
                "outside_dome": int((valid & ~inside).sum()),
                "tracker_invalid": int((~valid).sum())}
        return dataset.save(path, arrays, meta)


class FaultBudget:
    """At most ``max_faults`` recoveries in any ``window_s``: an occasional fault on a busy
    machine is reset and the run goes on, but a machine that cannot keep the simulation in
    real time at all would fill the dataset with gaps; then the acquisition stops."""

    def __init__(self, max_faults: int = 3, window_s: float = 300.0) -> None:
        self.max_faults = max_faults
        self.window_s = window_s
        self._times: deque[float] = deque()

    def exceeded(self, t: float) -> bool:
        """Count a fault at time ``t`` (s); True when the window now holds too many."""
        self._times.append(t)
        while self._times[0] < t - self.window_s:
            self._times.popleft()
        return len(self._times) > self.max_faults


def run_acquisition(client: ApiClient, motion_client: ApiClient, out: Path, *, duration_s: float,
                    rate_hz: float, seed: int, checkpoint_s: float = 60.0,
                    progress: Callable[[int], None] | None = None,
                    recover: Callable[[], None] | None = None,
                    space: ExcitationSpace | None = None) -> dict[str, Any]:
    """Drive random waypoints and record for ``duration_s``; returns the saved meta.

    ``recover`` (sim only): called when the robot leaves ENABLED (a fault on a busy machine);
    it must bring it back to ENABLED. The sample before the gap is marked unusable, so no
    training window spans it, and the faults are counted in the metadata; more than
    :class:`FaultBudget` allows end the acquisition. Without it, the first fault ends the
    acquisition (on hardware the operator decides). ``space``: where the waypoints are
    drawn (default :class:`ExcitationSpace`); it is saved in ``meta.excitation``.
    """
    status = client.call("status")
    if status["state"] != "ENABLED":
        raise SystemExit(f"the robot must be ENABLED to acquire (state {status['state']})")
    ctx, dome = context_from_status(status)
    space = space or ExcitationSpace()
    limit = float(status["safety"]["workspace"]["max_bend_deg"])
    if space.max_bend_deg >= limit:
        raise RuntimeError(f"the waypoints' bend {space.max_bend_deg:g}° is not below the "
                           f"daemon's bending limit {limit:g}° (safety.max_bend_deg)")
    excitation = Excitation(ctx, dome, seed, space)
    sim = status.get("sim")
    twin_hash = client.call("sim.info").get("twin_params_hash", "") if sim else ""
    meta = {"format_version": dataset.FORMAT_VERSION, "rate_hz": rate_hz, "seed": seed,
            "twin_params_hash": twin_hash or "hardware", "axes": list(KINEMATIC_AXES),
            "counts_per_unit": [float(v) for v in ctx.counts_per_unit],
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "code_version": code_version(), "requested_duration_s": duration_s,
            "source": "sim" if sim else "hardware", "tool": "tools/acquire",
            "excitation": dataclasses.asdict(space)}
    rec = Recorder(rate_hz, dome, meta)
    stop = threading.Event()
    failure: list[str] = []
    mover = threading.Thread(target=_drive, args=(motion_client, excitation, stop, failure),
                             name="acquire-motion", daemon=True)
    mover.start()
    period = 1.0 / rate_hz
    next_t = time.monotonic()
    last_save = next_t
    meta["recoveries"] = []
    budget = FaultBudget()
    try:
        while len(rec) < int(round(duration_s * rate_hz)) and not failure:
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            status = client.call("status")
            if status["state"] != "ENABLED":
                why = (f"the robot left ENABLED ({status['state']}): "
                       + "; ".join(f["message"] for f in status["faults"][-2:]))
                if recover is None:
                    failure.append(why)
                    break
                meta["recoveries"].append({"sample": len(rec), "cause": why})
                if len(rec):
                    rec.rows["usable"][-1] = False
                if budget.exceeded(time.monotonic()):
                    failure.append(f"{budget.max_faults + 1} faults within "
                                   f"{budget.window_s:.0f} s: this machine cannot run the "
                                   f"simulation in real time now (last: {why})")
                    break
                if not _recovered(recover):
                    failure.append(why)
                    break
                next_t = time.monotonic()
                continue
            rec.add(status, time.monotonic())
            if progress is not None:
                progress(1)
            if time.monotonic() - last_save > checkpoint_s:
                rec.save(out)
                last_save = time.monotonic()
    finally:
        stop.set()
        try:
            client.call("stop_motion")
        except Exception:                   # the daemon may be gone; the data is saved below
            pass
        if len(rec):
            rec.save(out)
        mover.join(5.0)
    if failure:
        raise RuntimeError(f"{failure[0]} (the {len(rec)} samples so far are saved in {out})")
    return dataset.load(out).meta


def _recovered(recover: Callable[[], None], attempts: int = 10) -> bool:
    """Try to get back to ENABLED; a cause that is still there makes reset refuse a while."""
    for _ in range(attempts):
        try:
            recover()
            return True
        except ApiError:
            time.sleep(1.0)
    return False


def _drive(client: ApiClient, excitation: Excitation, stop: threading.Event,
           failure: list[str]) -> None:
    """Motion thread: chunks of random waypoints, one blocking move_counts each. A chunk
    cut short by a fault is simply followed by the next once the robot is ENABLED again;
    the sampler decides whether that ends the acquisition."""
    while not stop.is_set():
        try:
            status = client.call("status")
            if status["state"] != "ENABLED":
                stop.wait(0.2)
                continue
            axes = {a["name"]: a for a in status["axes"]}
            here = np.array([axes[n]["target_counts"] for n in KINEMATIC_AXES], dtype=float)
            points, times = excitation.chunk(here, CHUNK_S)
            client.call("move_counts", {"waypoints": points.round().tolist(),
                                        "times": times.tolist()},
                        timeout=float(times[-1]) + 10.0)
        except ApiError:
            stop.wait(0.2)              # the robot left ENABLED mid-chunk: the sampler sees it
        except Exception as exc:        # the daemon is gone
            if not stop.is_set():
                failure.append(f"motion failed: {exc}")
            return
