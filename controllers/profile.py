"""Time-optimal, velocity- and acceleration-limited motion towards a target, in steps.

One function serves the daemon's trajectory generator and the simulated drives' position
loops. The braking speed is the discrete one: the largest speed from which steps of
``amax * dt`` still stop exactly at the target. The continuous ``sqrt(2 a e)`` arrives
with speed left and then stops in one step, i.e. at several times ``amax``.
"""

from __future__ import annotations

import math


def stopping_speed(distance: float, amax: float, dt: float) -> float:
    """Highest speed that can brake to rest within ``distance`` in steps of ``amax*dt``."""
    adt = amax * dt
    if adt <= 0.0 or dt <= 0.0:
        return 0.0
    e = distance / (adt * dt)                      # distance in units of one braking step
    m = math.floor((math.sqrt(1.0 + 8.0 * e) - 1.0) / 2.0)
    return adt * (m + (e - m * (m + 1) / 2.0) / (m + 1))


def step_towards(position: float, velocity: float, target: float, vmax: float, amax: float,
                 dt: float, snap: bool = True) -> tuple[float, float]:
    """One step of length ``dt``: the new (position, velocity); lands exactly on the target.

    ``snap=False`` never sets the velocity to zero on arrival (which can be a change of more
    than ``amax * dt`` when the speed came from outside, e.g. a moving reference): every step
    then changes the velocity by at most ``amax * dt`` and may overshoot a little instead.
    """
    if dt <= 0.0:
        return position, velocity
    error = target - position
    if abs(error) <= 1e-9 * max(1.0, abs(target)) and abs(velocity) <= amax * dt:
        return (target, 0.0) if snap else (position + velocity * dt, velocity)
    v_want = math.copysign(min(vmax, stopping_speed(abs(error), amax, dt)), error)
    dv = max(-amax * dt, min(amax * dt, v_want - velocity))
    start, before = position, velocity
    velocity += dv
    position += velocity * dt
    if not snap:
        return position, velocity
    remaining = target - position
    if remaining * error <= 0.0 or abs(remaining) <= 1e-9 * max(1.0, abs(target)):
        landing = (target - start) / dt          # the speed this step has when it lands
        if abs(velocity) <= amax * dt * (1.0 + 1e-9) \
                and abs(landing - before) <= amax * dt * (1.0 + 1e-9):
            # Land on the target carrying that speed (not zero): a goal reversed right
            # after arrival then changes the step by at most amax*dt², where zero here and
            # amax*dt the other way next step would be twice that.
            return target, landing
        # Landing would brake harder than amax (the target moved towards us): overshoot a
        # little and come back instead.
    return position, velocity
