"""Velocity/acceleration-limited motion: the simulated motor (hal.sim.motor.AxisMotor) and the
daemon's set-point generator (daemon.robot.Trapezoid).

Both are sampled once per step. The checks use the motion the samples imply, as a drive or a
plot would see it: v_k = (p_k - p_{k-1}) / dt and a_k = (v_k - v_{k-1}) / dt, starting and
ending at rest. Expected durations come from the analytic profile:
triangle t = 2 sqrt(d / a) when d < v^2 / a, else trapezoid t = d / v + v / a.
"""

from __future__ import annotations

import functools
import math
import random

import pytest

from daemon.robot import Trapezoid
from hal.sim.motor import AxisMotor

REL = 1e-6  # float slack on the limits

# (vmax counts/s, amax counts/s^2) of the sim.toml axes (sliders, rotation, forceps) and the
# simulated motors (x2 headroom), plus a slow one.
LIMITS = [(225_280.0, 2_252_800.0), (11_264.04, 112_640.4), (112_640.0, 1_126_400.0),
          (450_560.0, 4_505_600.0), (1_000.0, 500.0)]
DTS = [0.004, 0.001]
DISTANCES = [1.0, 7.0, 78.0, 350.0, 1_000.0, 4_321.0, 22_528.0, 45_056.0, 180_224.0, -22_528.0,
             -77.0, 0.4, 12_345.678]


def t_min(d: float, v: float, a: float) -> float:
    d = abs(d)
    return d / v + v / a if d >= v * v / a else 2.0 * math.sqrt(d / a)


class Run:
    def __init__(self, positions: list[float], velocities: list[float], dt: float,
                 steps: int) -> None:
        self.p, self.v_model, self.dt, self.steps = positions, velocities, dt, steps
        self.v = [(b - a) / dt for a, b in zip(positions, positions[1:])]
        padded = [0.0, *self.v, 0.0]
        self.a = [(b - a) / dt for a, b in zip(padded, padded[1:])]


def run_motor(target: float, v: float, a: float, dt: float, start: float = 0.0) -> Run:
    m = AxisMotor(max_velocity=v, max_acceleration=a, position=start)
    ps, vs, n = [m.position], [m.velocity], 0
    while not (m.position == target and m.at_rest):
        m.track(target, dt)
        ps.append(m.position)
        vs.append(m.velocity)
        n += 1
        assert n < 1_000_000
    for _ in range(5):                    # and it stays there
        m.track(target, dt)
        ps.append(m.position)
        vs.append(m.velocity)
    return Run(ps, vs, dt, n)


def run_trapezoid(target: float, v: float, a: float, dt: float, start: float = 0.0) -> Run:
    t = Trapezoid(start, v, a)
    t.goal = target
    ps, vs, n = [t.position], [t.velocity], 0
    while t.moving:
        ps.append(t.step(dt))
        vs.append(t.velocity)
        n += 1
        assert n < 1_000_000
    for _ in range(5):
        ps.append(t.step(dt))
        vs.append(t.velocity)
    return Run(ps, vs, dt, n)


RUNNERS = {"motor": run_motor, "trapezoid": run_trapezoid}
GRID = [(v, a, dt, d) for (v, a) in LIMITS for dt in DTS for d in DISTANCES
        if t_min(d, v, a) / dt < 20_000]          # keep each run short


@functools.lru_cache(maxsize=None)
def cached_run(kind: str, case: tuple[float, float, float, float]) -> Run:
    v, a, dt, d = case
    return RUNNERS[kind](d, v, a, dt)


def grid_failures(kind: str, check) -> list[str]:
    """Run ``check(run, v, a, dt, d)`` over the grid; it returns None or a failure text."""
    failures = []
    for case in GRID:
        v, a, dt, d = case
        problem = check(cached_run(kind, case), v, a, dt, d)
        if problem:
            failures.append(f"v={v:g} a={a:g} dt={dt:g} d={d:g}: {problem}")
    return failures


def report(failures: list[str]) -> str:
    return f"{len(failures)} of {len(GRID)} moves, e.g.:\n  " + "\n  ".join(failures[:6])


KINDS = sorted(RUNNERS)


@pytest.mark.parametrize("kind", KINDS)
def test_never_exceeds_velocity_limit(kind: str) -> None:
    def check(run: Run, v: float, a: float, dt: float, d: float) -> str | None:
        worst = max(max(abs(x) for x in run.v), max(abs(x) for x in run.v_model))
        return f"|v| = {worst / v:.4f} x limit" if worst > v * (1 + REL) else None
    failures = grid_failures(kind, check)
    assert not failures, report(failures)


@pytest.mark.parametrize("kind", KINDS)
def test_never_overshoots_and_ends_on_target(kind: str) -> None:
    def check(run: Run, v: float, a: float, dt: float, d: float) -> str | None:
        sign = math.copysign(1.0, d)
        worst = max((p - d) * sign for p in run.p)
        if worst > 1e-9 * max(1.0, abs(d)):
            k = max(range(len(run.p)), key=lambda i: (run.p[i] - d) * sign)
            return f"overshoot by {worst:.4g} at step {k}: p={run.p[max(0, k - 2):k + 2]}"
        if not all(p == d for p in run.p[-5:]) or run.v_model[-1] != 0.0:
            return f"does not settle on the target: {run.p[-5:]}"
        if any((b - a_) * sign < -1e-9 for a_, b in zip(run.p, run.p[1:])):
            return "moves backwards"
        return None
    failures = grid_failures(kind, check)
    assert not failures, report(failures)


@pytest.mark.parametrize("kind", KINDS)
def test_reaches_target_no_later_than_time_optimal(kind: str) -> None:
    def check(run: Run, v: float, a: float, dt: float, d: float) -> str | None:
        ideal = t_min(d, v, a)
        late = run.steps * dt - ideal
        return f"{late / dt:.1f} steps late (ideal {ideal:.4f} s)" if late > 2 * dt else None
    failures = grid_failures(kind, check)
    assert not failures, report(failures)


@pytest.mark.parametrize("kind", KINDS)
def test_reaches_target_no_sooner_than_physics_allows(kind: str) -> None:
    """With |v_k+1 - v_k| <= a dt a sampled profile covers at most a dt^2 (n+1)^2 / 4 in n
    steps, so it cannot arrive more than one step before the analytic duration. Arriving
    sooner means it braked harder than the limit."""
    def check(run: Run, v: float, a: float, dt: float, d: float) -> str | None:
        ideal = t_min(d, v, a)
        early = ideal - run.steps * dt
        return f"{early / dt:.1f} steps early (ideal {ideal:.4f} s)" if early > dt * (1 + REL) \
            else None
    failures = grid_failures(kind, check)
    assert not failures, report(failures)


@pytest.mark.parametrize("kind", KINDS)
def test_never_exceeds_acceleration_limit(kind: str) -> None:
    """Including the last step: arriving with speed and stopping dead is an acceleration
    far above the limit (a drive fed this command would see a deceleration spike)."""
    def check(run: Run, v: float, a: float, dt: float, d: float) -> str | None:
        k = max(range(len(run.a)), key=lambda i: abs(run.a[i]))
        if abs(run.a[k]) <= a * (1 + REL):
            return None
        return (f"|a| = {abs(run.a[k]) / a:.2f} x limit at step {k} of {run.steps}; "
                f"implied v before/after: {[round(x) for x in run.v[max(0, k - 2):k + 1]]}")
    failures = grid_failures(kind, check)
    assert not failures, report(failures)


@pytest.mark.parametrize("kind", KINDS)
def test_acceleration_limit_holds_before_the_last_step(kind: str) -> None:
    """Everything but the arrival is within the limit (locates the defect above)."""
    def check(run: Run, v: float, a: float, dt: float, d: float) -> str | None:
        body = run.a[:max(0, run.steps - 2)]
        worst = max((abs(x) for x in body), default=0.0)
        return f"|a| = {worst / a:.2f} x limit mid-move" if worst > a * (1 + REL) else None
    failures = grid_failures(kind, check)
    assert not failures, report(failures)


@pytest.mark.parametrize("kind", KINDS)
def test_random_sweep_limits_and_overshoot(kind: str) -> None:
    runner = RUNNERS[kind]
    rng = random.Random(20261214)
    for _ in range(300):
        v, a = rng.uniform(10, 1e6), rng.uniform(10, 1e7)
        dt = rng.choice([0.0005, 0.001, 0.004, 0.01])
        d = rng.choice([1, -1]) * rng.choice([1.0, 100.0, 1e4, 1e6]) * rng.random()
        run = runner(d, v, a, dt)
        sign = math.copysign(1.0, d)
        assert max(abs(x) for x in run.v) <= v * (1 + REL)
        assert max((p - d) * sign for p in run.p) <= 1e-9 * max(1.0, abs(d)), (v, a, dt, d)
        assert run.steps * dt <= t_min(d, v, a) + 2 * dt, (v, a, dt, d)


def test_motor_does_not_move_without_time_and_honours_call_limits() -> None:
    m = AxisMotor(max_velocity=1000.0, max_acceleration=10_000.0)
    m.track(500.0, 0.0)
    m.track(500.0, -1.0)
    assert m.position == 0.0 and m.velocity == 0.0
    # v_limit / a_limit (PP profile velocity/acceleration) lower the physical limits
    prev_v, steps = 0.0, 0
    while m.position != 100.0:
        m.track(100.0, 0.001, v_limit=100.0, a_limit=1000.0)
        steps += 1
        assert abs(m.velocity) <= 100.0 * (1 + REL)
        if m.position != 100.0:            # the landing step is checked in the grid tests
            assert abs(m.velocity - prev_v) <= 1000.0 * 0.001 * (1 + REL)
        prev_v = m.velocity
        assert steps < 3000
    assert steps * 0.001 >= 100.0 / 100.0         # v_limit applied: no faster on average
    # ... but never raise them
    m2 = AxisMotor(max_velocity=100.0, max_acceleration=1000.0)
    for _ in range(3000):
        m2.track(1e6, 0.001, v_limit=1e9, a_limit=1e9)
        assert abs(m2.velocity) <= 100.0 * (1 + REL)


def test_trapezoid_holds_still_at_goal_and_hold_resets() -> None:
    t = Trapezoid(123.0, 1000.0, 10_000.0)
    assert not t.moving and t.step(0.004) == 123.0
    t.goal = 200.0
    assert t.moving
    t.step(0.004)
    t.hold(150.0)
    assert not t.moving and t.position == 150.0 and t.velocity == 0.0
    assert t.step(0.004) == 150.0


def test_trapezoid_new_goal_mid_move_keeps_limits() -> None:
    v, a, dt = 225_280.0, 2_252_800.0, 0.004
    t = Trapezoid(0.0, v, a)
    t.goal = 180_224.0
    ps = [0.0]
    for _ in range(25):
        ps.append(t.step(dt))
    t.goal = -50_000.0                    # reverse while at speed
    for _ in range(2000):
        if not t.moving:
            break
        ps.append(t.step(dt))
    assert not t.moving and ps[-1] == -50_000.0
    vel = [(b - a_) / dt for a_, b in zip(ps, ps[1:])]
    assert max(abs(x) for x in vel) <= v * (1 + REL)
    acc = [(b - a_) / dt for a_, b in zip(vel, vel[1:])]
    # the reversal itself must be within the limit (the landing is checked elsewhere)
    assert max(abs(x) for x in acc[:-3]) <= a * (1 + REL)
    assert min(ps) >= -50_000.0 - 1e-6


@pytest.mark.parametrize("v0,decel,dt", [(450_560.0, 1_000_000.0, 0.001), (-12_000.0, 5_000.0, 0.004),
                                         (7.0, 1_000_000.0, 0.001), (1_000.0, 333.0, 0.01)])
def test_decelerate_reaches_zero_at_the_given_rate(v0: float, decel: float, dt: float) -> None:
    m = AxisMotor(max_velocity=1e9, max_acceleration=1e9, position=10.0, velocity=v0)
    steps, prev, pos = 0, v0, m.position
    while not m.at_rest:
        m.decelerate(decel, dt)
        steps += 1
        assert abs(prev) - abs(m.velocity) <= decel * dt * (1 + REL)       # not harder
        assert m.velocity == 0.0 or math.copysign(1, m.velocity) == math.copysign(1, v0)
        assert (m.position - pos) * math.copysign(1, v0) >= 0.0             # no reversal
        prev, pos = m.velocity, m.position
        assert steps < 100_000
    assert m.velocity == 0.0
    assert steps == math.ceil(abs(v0) / (decel * dt) - 1e-9)                # not softer
    # the braking distance is that of the ramp (within one step of travel)
    expected = v0 * abs(v0) / (2 * decel)
    assert abs((m.position - 10.0) - expected) <= abs(v0) * dt + 1e-9
    m.decelerate(decel, dt)
    assert m.velocity == 0.0 and m.position == pos
    m.decelerate(decel, 0.0)
    assert m.position == pos


def test_coast_to_rest_keeps_position() -> None:
    m = AxisMotor(max_velocity=1.0, max_acceleration=1.0, position=42.0, velocity=0.5)
    assert not m.at_rest
    m.coast_to_rest()
    assert m.at_rest and m.position == 42.0
