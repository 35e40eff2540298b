"""Motor + lead-screw model of one simulated axis, in encoder counts.

The drive's position loop is modelled as a time-optimal, velocity- and acceleration-limited
follower: good enough to produce realistic following errors, profile timing and quick-stop
ramps. The continuum mechanics (tendons, hysteresis) sit on top of the slider position and
come from the digital twin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controllers.profile import step_towards


@dataclass
class AxisMotor:
    max_velocity: float        # counts/s the motor can reach
    max_acceleration: float    # counts/s^2
    position: float = 0.0
    velocity: float = 0.0

    def track(self, target: float, dt: float, v_limit: float | None = None,
              a_limit: float | None = None) -> None:
        """Move towards ``target`` for ``dt`` seconds without overshooting it."""
        vmax = min(self.max_velocity, v_limit) if v_limit else self.max_velocity
        amax = min(self.max_acceleration, a_limit) if a_limit else self.max_acceleration
        self.position, self.velocity = step_towards(self.position, self.velocity, target,
                                                    vmax, amax, dt)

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
