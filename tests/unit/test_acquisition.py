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
