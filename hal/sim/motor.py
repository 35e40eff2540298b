"""Motor + lead-screw model of one simulated axis, in encoder counts.

The drive's position loop is modelled as a time-optimal, velocity- and acceleration-limited
follower: good enough to produce realistic following errors, profile timing and quick-stop
ramps. The continuum mechanics (tendons, hysteresis) sit on top of the slider position and
come from the digital twin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class AxisMotor:
    max_velocity: float        # counts/s the motor can reach
    max_acceleration: float    # counts/s^2
    position: float = 0.0
    velocity: float = 0.0

    def track(self, target: float, dt: float, v_limit: float | None = None,
              a_limit: float | None = None) -> None:
        """Move towards ``target`` for ``dt`` seconds without overshooting it."""
        if dt <= 0.0:
            return
        vmax = min(self.max_velocity, v_limit) if v_limit else self.max_velocity
        amax = min(self.max_acceleration, a_limit) if a_limit else self.max_acceleration
        error = target - self.position
        # Fastest velocity that still stops at the target with amax, reached within this step.
        v_stop = math.sqrt(2.0 * amax * abs(error))
        v_want = math.copysign(min(vmax, v_stop, abs(error) / dt), error)
        dv = max(-amax * dt, min(amax * dt, v_want - self.velocity))
        self.velocity += dv
        self.position += self.velocity * dt
        if (target - self.position) * error < 0.0:   # crossed the target: land on it
            self.position, self.velocity = target, 0.0

    def decelerate(self, decel: float, dt: float) -> None:
        """Ramp the velocity to zero with ``decel`` (quick stop / halt)."""
        if dt <= 0.0:
            return
        dv = min(abs(self.velocity), decel * dt)
        self.velocity -= math.copysign(dv, self.velocity)
        self.position += self.velocity * dt

    def coast_to_rest(self) -> None:
        """Torque off: a lead screw is not back-drivable, so the slider stays where it is."""
        self.velocity = 0.0

    @property
    def at_rest(self) -> bool:
        return abs(self.velocity) < 1e-6
