"""Motor-space limits applied to every target before it leaves the daemon.

Three checks per axis and cycle, in counts: the soft limits (also written to the drive's
0x607D), the step per cycle (velocity) and the change of step (acceleration), each with a
margin over what the trajectory generator is allowed, so a correct command never trips
them. A violation is clipped and named; ``fault_after`` violations in a row latch FAULT.
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.config import AxisConfig

MARGIN = 1.05              # tolerance over the configured velocity/acceleration
FAULT_AFTER = 3            # consecutive violating cycles that latch FAULT


@dataclass
class AxisLimiter:
    name: str
    lo: int
    hi: int
    max_step: float        # counts per cycle
    max_dstep: float       # change of counts per cycle, per cycle
    last: float | None = None
    last_step: float = 0.0
    streak: int = 0
    violations: int = 0

    @classmethod
    def for_axis(cls, axis: AxisConfig, dt: float) -> AxisLimiter:
        c = axis.counts_per_unit
        return cls(axis.name, axis.min_counts, axis.max_counts,
                   max_step=axis.max_velocity * c * dt * MARGIN,
                   max_dstep=axis.max_acceleration * c * dt * dt * MARGIN + 1.0)

    def reset(self, position: int) -> None:
        """Re-seed from the measured position (enable, hold): no step is implied."""
        self.last, self.last_step, self.streak = float(position), 0.0, 0

    def apply(self, target: float) -> tuple[int, str | None]:
        """The target to send, and which limit it violated (None if none)."""
        violation = None
        if self.last is None:
            self.last = float(target)
        step = target - self.last
        lo_step = max(-self.max_step, self.last_step - self.max_dstep)
        hi_step = min(self.max_step, self.last_step + self.max_dstep)
        if not lo_step - 1e-9 <= step <= hi_step + 1e-9:
            violation = "velocity" if abs(step) > self.max_step else "acceleration"
            step = min(hi_step, max(lo_step, step))
        # An axis that is already outside (enabled there after an overshoot or a zero) may
        # hold and come back, never go further out: else it could never be moved again.
        lo, hi = min(self.lo, self.last), max(self.hi, self.last)
        value = self.last + step
        if not lo - 1e-6 <= value <= hi + 1e-6:      # float dust is not a violation
            violation = violation or "soft limit"
            value = min(hi, max(lo, value))
            step = value - self.last
        self.last, self.last_step = value, step
        if violation is None:
            self.streak = 0
        else:
            self.streak += 1
            self.violations += 1
        return int(round(value)), violation
