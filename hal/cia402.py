"""CiA 402 drive state machine, master side: statusword in, controlword out, once per cycle.

The table below is the whole policy. Each entry names the standard's transition number, so
it can be checked against the CiA 402 state diagram by reading. Nothing here blocks or
talks to the bus: :meth:`Cia402Driver.step` is called by the cycle with the statusword of
the latest TPDO and returns the controlword for the next RPDO.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass


class State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


# (mask, value, state) in the order the standard lists them; the first match wins.
_SW_PATTERNS: tuple[tuple[int, int, State], ...] = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

# Statusword bits.
SW_READY, SW_SWITCHED_ON, SW_OP_ENABLED, SW_FAULT = 0x0001, 0x0002, 0x0004, 0x0008
SW_VOLTAGE, SW_QUICK_STOP_OFF, SW_SWITCH_ON_DISABLED, SW_WARNING = 0x0010, 0x0020, 0x0040, 0x0080
SW_REMOTE, SW_TARGET_REACHED, SW_INTERNAL_LIMIT = 0x0200, 0x0400, 0x0800
SW_SETPOINT_ACK = 0x1000          # PP: set-point acknowledge; CSP: drive follows the command
SW_FOLLOWING_ERROR = 0x2000

_SW_BIT_NAMES = (
    (SW_READY, "ready to switch on"), (SW_SWITCHED_ON, "switched on"),
    (SW_OP_ENABLED, "operation enabled"), (SW_FAULT, "fault"), (SW_VOLTAGE, "voltage enabled"),
    (SW_QUICK_STOP_OFF, "quick stop off"), (SW_SWITCH_ON_DISABLED, "switch on disabled"),
    (SW_WARNING, "warning"), (SW_REMOTE, "remote"), (SW_TARGET_REACHED, "target reached"),
    (SW_INTERNAL_LIMIT, "internal limit active"), (SW_SETPOINT_ACK, "set-point ack / following"),
    (SW_FOLLOWING_ERROR, "following error"),
)


#: RPDO1 as bring-up maps it (hal/axes.py): controlword (U16) + target position (I32);
#: packed directly by the cycle and by both stop paths
RPDO1 = struct.Struct("<Hi")


class Cw(enum.IntEnum):
    """Controlword commands (bits 7,3,2,1,0)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


CW_NEW_SETPOINT = 0x0010       # PP: bit 4, latched on the rising edge
CW_CHANGE_IMMEDIATELY = 0x0020  # PP: bit 5
CW_HALT = 0x0100


class Goal(enum.Enum):
    """What the daemon wants from an axis."""

    ENABLED = "enabled"        # Operation Enabled, following targets
    DISABLED = "disabled"      # Switch On Disabled, no torque
    QUICK_STOP = "quick_stop"  # decelerate on the drive's quick-stop ramp


def decode(statusword: int) -> State:
    """The CiA 402 state; a pattern outside the standard's table reads as not ready.

    A drive reporting an invalid combination must not be driven: NOT READY maps to
    "disable voltage" for every goal.
    """
    for mask, value, state in _SW_PATTERNS:
        if statusword & mask == value:
            return state
    return State.NOT_READY_TO_SWITCH_ON


def describe_statusword(statusword: int) -> str:
    bits = [name for bit, name in _SW_BIT_NAMES if statusword & bit]
    return f"0x{statusword:04X} ({decode(statusword).value}: {', '.join(bits) or 'no bits'})"


# (state, goal) -> (controlword, transition number or None when waiting for the drive).
# FAULT is handled apart: leaving it needs a fault-reset rising edge that the daemon must ask for.
TRANSITIONS: dict[tuple[State, Goal], tuple[Cw, int | None]] = {
    # towards Operation Enabled
    (State.NOT_READY_TO_SWITCH_ON, Goal.ENABLED): (Cw.DISABLE_VOLTAGE, None),     # 1 is automatic
    (State.SWITCH_ON_DISABLED, Goal.ENABLED): (Cw.SHUTDOWN, 2),
    (State.READY_TO_SWITCH_ON, Goal.ENABLED): (Cw.SWITCH_ON, 3),
    (State.SWITCHED_ON, Goal.ENABLED): (Cw.ENABLE_OPERATION, 4),
    (State.OPERATION_ENABLED, Goal.ENABLED): (Cw.ENABLE_OPERATION, None),         # hold
    (State.QUICK_STOP_ACTIVE, Goal.ENABLED): (Cw.DISABLE_VOLTAGE, 12),            # re-enable via 2
    (State.FAULT_REACTION_ACTIVE, Goal.ENABLED): (Cw.DISABLE_VOLTAGE, None),      # 14 is automatic
    # towards Switch On Disabled
    (State.NOT_READY_TO_SWITCH_ON, Goal.DISABLED): (Cw.DISABLE_VOLTAGE, None),
    (State.SWITCH_ON_DISABLED, Goal.DISABLED): (Cw.DISABLE_VOLTAGE, None),
    (State.READY_TO_SWITCH_ON, Goal.DISABLED): (Cw.DISABLE_VOLTAGE, 7),
    (State.SWITCHED_ON, Goal.DISABLED): (Cw.DISABLE_VOLTAGE, 10),
    (State.OPERATION_ENABLED, Goal.DISABLED): (Cw.DISABLE_VOLTAGE, 9),
    (State.QUICK_STOP_ACTIVE, Goal.DISABLED): (Cw.DISABLE_VOLTAGE, 12),
    (State.FAULT_REACTION_ACTIVE, Goal.DISABLED): (Cw.DISABLE_VOLTAGE, None),
    # quick stop: the drive ramps down; with 0x605A = 1/2 it ends in Switch On Disabled (12)
    (State.NOT_READY_TO_SWITCH_ON, Goal.QUICK_STOP): (Cw.DISABLE_VOLTAGE, None),
    (State.SWITCH_ON_DISABLED, Goal.QUICK_STOP): (Cw.DISABLE_VOLTAGE, None),
    (State.READY_TO_SWITCH_ON, Goal.QUICK_STOP): (Cw.QUICK_STOP, 7),
    (State.SWITCHED_ON, Goal.QUICK_STOP): (Cw.QUICK_STOP, 10),
    (State.OPERATION_ENABLED, Goal.QUICK_STOP): (Cw.QUICK_STOP, 11),
    (State.QUICK_STOP_ACTIVE, Goal.QUICK_STOP): (Cw.QUICK_STOP, None),
    (State.FAULT_REACTION_ACTIVE, Goal.QUICK_STOP): (Cw.DISABLE_VOLTAGE, None),
}


@dataclass
class StepResult:
    controlword: int
    state: State
    transition: int | None


class Cia402Driver:
    """Per-axis, per-cycle state machine step.

    The fault reset is a rising edge on bit 7: one cycle with the bit clear, one with it
    set, then clear again, so a drive that latched the edge sees a clean sequence.
    """

    def __init__(self) -> None:
        self.goal = Goal.DISABLED
        self._reset_phase = 0      # 0 idle, 1 send low, 2 send high
        self.last_state: State | None = None
        self.last_statusword = 0

    def request_fault_reset(self) -> None:
        self._reset_phase = 1

    @property
    def resetting(self) -> bool:
        return self._reset_phase != 0

    def step(self, statusword: int) -> StepResult:
        state = decode(statusword)
        self.last_state, self.last_statusword = state, statusword
        if state is State.FAULT:
            if self._reset_phase == 1:
                self._reset_phase = 2
                return StepResult(Cw.DISABLE_VOLTAGE, state, None)
            if self._reset_phase == 2:
                self._reset_phase = 1          # repeat the edge until the drive leaves FAULT
                return StepResult(Cw.FAULT_RESET, state, 15)
            return StepResult(Cw.DISABLE_VOLTAGE, state, None)
        self._reset_phase = 0
        cw, transition = TRANSITIONS[(state, self.goal)]
        return StepResult(int(cw), state, transition)

    def at_goal(self, goal: Goal) -> bool:
        """Whether the last statusword shows ``goal`` reached."""
        state = self.last_state
        if goal is Goal.ENABLED:
            return state is State.OPERATION_ENABLED
        if goal is Goal.DISABLED:
            return state in (State.SWITCH_ON_DISABLED, State.NOT_READY_TO_SWITCH_ON)
        return state in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)


def likely_cause(goal: Goal, statusword: int) -> str:
    """An operator hint for a transition that did not complete."""
    state = decode(statusword)
    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        return "the drive is in FAULT: read its EMCY / 0x603F and reset"
    if goal is Goal.ENABLED and state is State.SWITCH_ON_DISABLED and not statusword & SW_VOLTAGE:
        return "no DC-link voltage or hardware enable (STO) low: check power and the enable input"
    if goal is Goal.ENABLED and state is State.READY_TO_SWITCH_ON:
        return "drive refuses to switch on: main voltage missing or motor not commutated"
    if goal is Goal.ENABLED and state is State.SWITCHED_ON:
        return "drive refuses to enable operation: check the operating mode and the enable input"
    if state is State.QUICK_STOP_ACTIVE:
        return "the drive is in quick stop: disable, then enable again"
    if not statusword & SW_REMOTE:
        return "drive is not in remote mode (statusword bit 9): it ignores the controlword"
    return "drive did not follow the controlword: check the RPDO reaches it (NMT OPERATIONAL?)"


class PpSetpoint:
    """Profile Position set-point handshake, advanced once per cycle.

    1. the new target goes out in the RPDO with bit 4 (new set-point) and bit 5 (change
       immediately) raised; 2. the drive acknowledges with statusword bit 12; 3. bit 4 is
       lowered; 4. the drive drops bit 12 and is ready for the next set-point.
    """

    def __init__(self) -> None:
        self._pending: int | None = None
        self._raised = False
        self.target = 0

    def request(self, target: int) -> None:
        self._pending = target

    def bits(self, statusword: int) -> int:
        """Controlword bits 4-5 for this cycle; ``target`` is what the RPDO must carry."""
        acked = bool(statusword & SW_SETPOINT_ACK)
        if self._raised:
            if acked:
                self._raised = False                   # step 3
            return CW_NEW_SETPOINT | CW_CHANGE_IMMEDIATELY if not acked else 0
        if self._pending is not None and not acked:    # step 4 done: ready for the next
            self.target, self._pending = self._pending, None
            self._raised = True
            return CW_NEW_SETPOINT | CW_CHANGE_IMMEDIATELY
        return 0
