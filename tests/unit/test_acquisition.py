"""tools/lib/acquisition.py: how many faults an acquisition on the simulator may reset."""

from __future__ import annotations

from tools.lib.acquisition import FaultBudget


def test_occasional_faults_are_reset_but_a_machine_that_cannot_keep_up_ends_the_run() -> None:
    budget = FaultBudget(max_faults=3, window_s=300.0)
    # One fault every two minutes, for an hour: always within the budget.
    assert not any(budget.exceeded(t) for t in range(0, 3600, 120))
    # Then a burst: the fourth within 300 s is one too many.
    burst = FaultBudget(max_faults=3, window_s=300.0)
    assert [burst.exceeded(t) for t in (1000.0, 1010.0, 1020.0, 1030.0)] == [False] * 3 + [True]


def test_faults_older_than_the_window_no_longer_count() -> None:
    budget = FaultBudget(max_faults=3, window_s=300.0)
    assert not any(budget.exceeded(t) for t in (0.0, 10.0, 20.0))
    assert not budget.exceeded(305.0)       # 0 has left the window: 10, 20, 305
    assert budget.exceeded(309.0)           # 10, 20, 305, 309: four within 300 s


def test_waypoints_bent_as_far_as_the_daemons_bending_limit_are_refused_before_any_motion(
        tmp_path) -> None:
    """A daemon configured with a lower bending limit than the excitation's bend would fault
    on the first waypoint: refused, nothing moved, nothing written."""
    import numpy as np
    import pytest

    from controllers.base import ControlContext
    from controllers.kinematics import KINEMATIC_AXES
    from daemon.config import load_config
    from tools.lib.acquisition import context_from_status, run_acquisition
    from tools.lib.excitation import ExcitationSpace

    config = load_config("config/sim.toml")
    ctx = ControlContext.from_config(config)
    status = {"state": "ENABLED",
              "axes": [{"name": n, "counts_per_unit": float(c)}
                       for n, c in zip(KINEMATIC_AXES, ctx.counts_per_unit)],
              "controller": {"geometry": ctx.geometry.to_dict(),
                             "limits_counts": {"min": ctx.min_counts.tolist(),
                                               "max": ctx.max_counts.tolist(),
                                               "max_per_s": ctx.max_counts_per_s.tolist()}},
              "safety": {"workspace": {"max_bend_deg": 80.0, "dome_radius_mm": 20.0,
                                       "dome_height_mm": 30.0}}}
    assert np.isclose(context_from_status(status)[0].joint_limits.theta_max_deg, 80.0)

    class Client:
        def __init__(self) -> None:
            self.calls: list[str] = []

        def call(self, method: str, params=None, timeout=None):
            self.calls.append(method)
            return status

    client = Client()
    out = tmp_path / "run.npz"
    with pytest.raises(RuntimeError, match="not below the daemon's bending limit 80°"):
        run_acquisition(client, client, out, duration_s=1.0, rate_hz=10.0, seed=0,
                        space=ExcitationSpace(max_bend_deg=85.0))
    assert client.calls == ["status"] and not out.exists()
