"""CiA 402 master-side state machine: statusword decoding, the (state, goal) policy table,
fault reset edges and the Profile Position set-point handshake.

The expected values are written down here from the standard (canopen.md §3.1/§3.2), not
copied from ``hal.cia402``, and a small reference drive model closes the loop.
"""

from __future__ import annotations

import itertools
import random

import pytest

from hal.cia402 import (
    CW_CHANGE_IMMEDIATELY,
    CW_NEW_SETPOINT,
    SW_SETPOINT_ACK,
    TRANSITIONS,
    Cia402Driver,
    Cw,
    Goal,
    PpSetpoint,
    State,
    decode,
    describe_statusword,
    likely_cause,
)

S = State

# canopen.md §3.1: (state, mask, value).
SW_TABLE = [
    (S.NOT_READY_TO_SWITCH_ON, 0x4F, 0x00),
    (S.SWITCH_ON_DISABLED, 0x4F, 0x40),
    (S.READY_TO_SWITCH_ON, 0x6F, 0x21),
    (S.SWITCHED_ON, 0x6F, 0x23),
    (S.OPERATION_ENABLED, 0x6F, 0x27),
    (S.QUICK_STOP_ACTIVE, 0x6F, 0x07),
    (S.FAULT_REACTION_ACTIVE, 0x4F, 0x0F),
    (S.FAULT, 0x4F, 0x08),
]

# A representative statusword for each state (remote bit 9 set, as a real drive reports).
SW_OF = {state: value | 0x0200 | (0x10 if state not in (S.NOT_READY_TO_SWITCH_ON,
                                                          S.SWITCH_ON_DISABLED, S.FAULT) else 0)
         for state, _mask, value in SW_TABLE}


def expected_state(sw: int) -> State | None:
    matches = [state for state, mask, value in SW_TABLE if sw & mask == value]
    assert len(matches) <= 1, f"reference patterns overlap at 0x{sw:04X}"
    return matches[0] if matches else None


# ------------------------------------------------------------------------- statusword
@pytest.mark.parametrize("state,mask,value", SW_TABLE, ids=[s.name for s, _, _ in SW_TABLE])
def test_decode_pattern_with_random_dont_care_bits(state: State, mask: int, value: int) -> None:
    rng = random.Random(0x402 ^ value)
    samples = [value, value | (0xFFFF & ~mask)] + [value | (rng.getrandbits(16) & ~mask)
                                                    for _ in range(500)]
    for sw in samples:
        assert decode(sw) is state, f"0x{sw:04X} should decode to {state}"


def test_decode_every_listed_statusword_in_the_16_bit_space() -> None:
    listed = 0
    for sw in range(0x10000):
        want = expected_state(sw)
        if want is not None:
            listed += 1
            assert decode(sw) is want, f"0x{sw:04X}"
    # 12 of the 64 combinations of bits 0-3, 5, 6 are states; bits 4 and 7-15 are free.
    assert listed == 12 * 0x10000 // 64


def test_decode_never_raises_on_a_statusword_outside_the_table() -> None:
    """A corrupt or unspecified statusword (e.g. 0x0001) must not crash the cycle, and must
    never be taken for OPERATION ENABLED."""
    unlisted = [sw for sw in range(0x10000) if expected_state(sw) is None]
    assert 0x0001 in unlisted and 0x0041 in unlisted
    failures = []
    for sw in unlisted:
        try:
            state = decode(sw)
        except Exception as exc:   # noqa: BLE001 - any exception is the failure
            failures.append(f"0x{sw:04X}: {type(exc).__name__}")
            continue
        assert state is not S.OPERATION_ENABLED, f"0x{sw:04X}"
    assert not failures, f"{len(failures)} statuswords raise, e.g. {failures[:4]}"


def test_describe_statusword_names_the_state_and_only_the_set_bits() -> None:
    text = describe_statusword(0x0637)
    assert text.startswith("0x0637 (OPERATION ENABLED:")
    for name in ("ready to switch on", "switched on", "operation enabled", "voltage enabled",
                 "quick stop off", "remote", "target reached"):
        assert name in text
    assert "fault" not in text and "internal limit" not in text and "warning" not in text
    assert describe_statusword(0x0000) == "0x0000 (NOT READY TO SWITCH ON: no bits)"
    assert "FAULT" in describe_statusword(0x0008) and "fault" in describe_statusword(0x0008)


# ------------------------------------------------------------------------- transition table
CMD = {"shutdown": 0x06, "switch_on": 0x07, "enable": 0x0F, "disable_voltage": 0x00,
       "quick_stop": 0x02}

# canopen.md §3.2: every (state, goal) -> (controlword, transition number or None = wait/hold).
EXPECTED_TABLE = {
    (S.NOT_READY_TO_SWITCH_ON, Goal.ENABLED): (0x00, None),
    (S.SWITCH_ON_DISABLED, Goal.ENABLED): (0x06, 2),
    (S.READY_TO_SWITCH_ON, Goal.ENABLED): (0x07, 3),
    (S.SWITCHED_ON, Goal.ENABLED): (0x0F, 4),
    (S.OPERATION_ENABLED, Goal.ENABLED): (0x0F, None),
    (S.QUICK_STOP_ACTIVE, Goal.ENABLED): (0x00, 12),
    (S.FAULT_REACTION_ACTIVE, Goal.ENABLED): (0x00, None),
    (S.NOT_READY_TO_SWITCH_ON, Goal.DISABLED): (0x00, None),
    (S.SWITCH_ON_DISABLED, Goal.DISABLED): (0x00, None),
    (S.READY_TO_SWITCH_ON, Goal.DISABLED): (0x00, 7),
    (S.SWITCHED_ON, Goal.DISABLED): (0x00, 10),
    (S.OPERATION_ENABLED, Goal.DISABLED): (0x00, 9),
    (S.QUICK_STOP_ACTIVE, Goal.DISABLED): (0x00, 12),
    (S.FAULT_REACTION_ACTIVE, Goal.DISABLED): (0x00, None),
    (S.NOT_READY_TO_SWITCH_ON, Goal.QUICK_STOP): (0x00, None),
    (S.SWITCH_ON_DISABLED, Goal.QUICK_STOP): (0x00, None),
    (S.READY_TO_SWITCH_ON, Goal.QUICK_STOP): (0x02, 7),
    (S.SWITCHED_ON, Goal.QUICK_STOP): (0x02, 10),
    (S.OPERATION_ENABLED, Goal.QUICK_STOP): (0x02, 11),
    (S.QUICK_STOP_ACTIVE, Goal.QUICK_STOP): (0x02, None),
    (S.FAULT_REACTION_ACTIVE, Goal.QUICK_STOP): (0x00, None),
}
NON_FAULT_STATES = [s for s in State if s is not S.FAULT]


def test_table_covers_every_non_fault_state_and_goal() -> None:
    assert set(TRANSITIONS) == set(itertools.product(NON_FAULT_STATES, Goal))
    assert set(EXPECTED_TABLE) == set(TRANSITIONS)


@pytest.mark.parametrize("state,goal", sorted(EXPECTED_TABLE, key=lambda k: (k[0].name, k[1].name)),
                         ids=lambda v: v.name)
def test_step_yields_the_standard_controlword_and_transition(state: State, goal: Goal) -> None:
    want_cw, want_transition = EXPECTED_TABLE[(state, goal)]
    driver = Cia402Driver()
    driver.goal = goal
    mask = next(m for st, m, _v in SW_TABLE if st is state)
    for sw in (SW_OF[state], SW_OF[state] | (0xFFFF & ~mask)):
        result = driver.step(sw)
        assert result.state is state
        assert result.controlword == want_cw, f"{state} -> {goal}: 0x{result.controlword:02X}"
        assert result.transition == want_transition
        assert driver.last_state is state and driver.last_statusword == sw


@pytest.mark.parametrize("state,goal,cw,transition", [
    (S.SWITCH_ON_DISABLED, Goal.ENABLED, 0x06, 2),
    (S.OPERATION_ENABLED, Goal.QUICK_STOP, 0x02, 11),
    (S.OPERATION_ENABLED, Goal.DISABLED, 0x00, 9),
])
def test_named_examples_from_the_brief(state: State, goal: Goal, cw: int, transition: int) -> None:
    driver = Cia402Driver()
    driver.goal = goal
    result = driver.step(SW_OF[state])
    assert (result.controlword, result.transition) == (cw, transition)


# Reference drive (canopen.md §3.2): (state, command) -> (next state, transition).
def ref_command(cw: int) -> str | None:
    if cw & 0x80:
        return None
    if cw & 0x82 == 0x00:
        return "disable_voltage"
    if cw & 0x86 == 0x02:
        return "quick_stop"
    if cw & 0x87 == 0x06:
        return "shutdown"
    if cw & 0x8F == 0x07:
        return "switch_on"
    if cw & 0x8F == 0x0F:
        return "enable"
    return None


REF_MOVES = {
    (S.SWITCH_ON_DISABLED, "shutdown"): (S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, "switch_on"): (S.SWITCHED_ON, 3),
    (S.READY_TO_SWITCH_ON, "enable"): (S.OPERATION_ENABLED, 3),
    (S.READY_TO_SWITCH_ON, "disable_voltage"): (S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, "quick_stop"): (S.SWITCH_ON_DISABLED, 7),
    (S.SWITCHED_ON, "enable"): (S.OPERATION_ENABLED, 4),
    (S.SWITCHED_ON, "shutdown"): (S.READY_TO_SWITCH_ON, 6),
    (S.SWITCHED_ON, "disable_voltage"): (S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, "quick_stop"): (S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, "switch_on"): (S.SWITCHED_ON, 5),
    (S.OPERATION_ENABLED, "shutdown"): (S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, "disable_voltage"): (S.SWITCH_ON_DISABLED, 9),
    (S.OPERATION_ENABLED, "quick_stop"): (S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, "disable_voltage"): (S.SWITCH_ON_DISABLED, 12),
}


class RefDrive:
    """Minimal CiA 402 device: commands per §3.2, automatic 1, 12 (option 2), 14, 15 on edge."""

    def __init__(self, state: State) -> None:
        self.state = state
        self.prev_cw = 0
        self.transitions: list[int] = []

    @property
    def statusword(self) -> int:
        return SW_OF[self.state]

    def apply(self, cw: int) -> int | None:
        rising = cw & ~self.prev_cw
        self.prev_cw = cw
        move: tuple[State, int] | None = None
        if self.state is S.FAULT:
            if rising & 0x80:
                move = (S.SWITCH_ON_DISABLED, 15)
        else:
            command = ref_command(cw)
            if command is not None:
                move = REF_MOVES.get((self.state, command))
        if move is None:   # automatic transitions at the end of the cycle
            move = {S.NOT_READY_TO_SWITCH_ON: (S.SWITCH_ON_DISABLED, 1),
                    S.FAULT_REACTION_ACTIVE: (S.FAULT, 14)}.get(self.state)
        if move is None:
            return None
        self.state, transition = move
        self.transitions.append(transition)
        return transition


@pytest.mark.parametrize("state,goal", sorted(EXPECTED_TABLE, key=lambda k: (k[0].name, k[1].name)),
                         ids=lambda v: v.name)
def test_reported_transition_is_the_one_the_controlword_triggers(state: State, goal: Goal) -> None:
    driver = Cia402Driver()
    driver.goal = goal
    drive = RefDrive(state)
    result = driver.step(drive.statusword)
    transition = drive.apply(result.controlword)
    if result.transition is not None:
        assert transition == result.transition, (state, goal, hex(result.controlword))
    elif state is S.OPERATION_ENABLED and goal is Goal.ENABLED:
        assert drive.state is S.OPERATION_ENABLED           # hold: no transition
    elif state in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
        assert transition in (1, 14)                         # waiting on an automatic one
    else:
        assert transition is None and drive.state is state   # waiting, nothing commanded


GOAL_STATES = {Goal.ENABLED: {S.OPERATION_ENABLED}, Goal.DISABLED: {S.SWITCH_ON_DISABLED},
               Goal.QUICK_STOP: {S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED}}


@pytest.mark.parametrize("start", list(State), ids=lambda s: s.name)
@pytest.mark.parametrize("goal", list(Goal), ids=lambda g: g.name)
def test_closed_loop_reaches_every_goal_from_every_state(start: State, goal: Goal) -> None:
    driver = Cia402Driver()
    driver.goal = goal
    drive = RefDrive(start)
    for _ in range(12):
        result = driver.step(drive.statusword)
        if drive.state in GOAL_STATES[goal] and driver.at_goal(goal):
            break
        if result.state is S.FAULT and not driver.resetting:
            driver.request_fault_reset()      # as the daemon does once it sees FAULT
        drive.apply(result.controlword)
    assert drive.state in GOAL_STATES[goal], (start, goal, drive.transitions)
    assert driver.at_goal(goal)


def test_at_goal_per_state() -> None:
    driver = Cia402Driver()
    assert not driver.at_goal(Goal.ENABLED)                 # nothing seen yet
    expect = {
        S.OPERATION_ENABLED: {Goal.ENABLED},
        S.SWITCH_ON_DISABLED: {Goal.DISABLED, Goal.QUICK_STOP},
        S.NOT_READY_TO_SWITCH_ON: {Goal.DISABLED},
        S.QUICK_STOP_ACTIVE: {Goal.QUICK_STOP},
        S.READY_TO_SWITCH_ON: set(), S.SWITCHED_ON: set(), S.FAULT: set(),
        S.FAULT_REACTION_ACTIVE: set(),
    }
    for state, goals in expect.items():
        driver.step(SW_OF[state])
        assert {g for g in Goal if driver.at_goal(g)} == goals, state


# ------------------------------------------------------------------------- fault reset
@pytest.mark.parametrize("goal", list(Goal), ids=lambda g: g.name)
def test_fault_without_request_gets_disable_voltage(goal: Goal) -> None:
    driver = Cia402Driver()
    driver.goal = goal
    for _ in range(6):
        result = driver.step(SW_OF[S.FAULT])
        assert result.controlword == 0x00 and result.state is S.FAULT
        assert result.transition is None
    assert not driver.resetting


def test_fault_reset_is_a_rising_edge_repeated_while_in_fault() -> None:
    driver = Cia402Driver()
    driver.goal = Goal.ENABLED
    driver.request_fault_reset()
    assert driver.resetting
    cws = [driver.step(SW_OF[S.FAULT]) for _ in range(6)]
    words = [r.controlword for r in cws]
    # low, high, low, high, ...: each high is preceded by a low cycle.
    assert words == [0x00, 0x80, 0x00, 0x80, 0x00, 0x80]
    assert [r.transition for r in cws] == [None, 15, None, 15, None, 15]
    assert Cw.FAULT_RESET == 0x80
    # The drive leaves FAULT: bit 7 drops and the goal is pursued again.
    result = driver.step(SW_OF[S.SWITCH_ON_DISABLED])
    assert result.controlword == 0x06 and not result.controlword & 0x80
    assert not driver.resetting
    # A new fault later does not reuse the old request.
    assert driver.step(SW_OF[S.FAULT]).controlword == 0x00
    assert driver.step(SW_OF[S.FAULT]).controlword == 0x00


def test_fault_reset_edge_is_seen_by_an_edge_triggered_drive() -> None:
    driver = Cia402Driver()
    driver.goal = Goal.ENABLED
    drive = RefDrive(S.FAULT)
    drive.prev_cw = 0x80          # the bit was left high from before: a level would not do
    driver.request_fault_reset()
    for _ in range(3):
        drive.apply(driver.step(drive.statusword).controlword)
    assert 15 in drive.transitions and drive.state is not S.FAULT


# ------------------------------------------------------------------------- hints
def test_likely_cause_hints() -> None:
    assert "FAULT" in likely_cause(Goal.ENABLED, 0x0008)
    assert "FAULT" in likely_cause(Goal.DISABLED, 0x000F)
    assert "voltage" in likely_cause(Goal.ENABLED, 0x0240)          # SOD without bit 4
    assert "switch on" in likely_cause(Goal.ENABLED, 0x0231)
    assert "enable operation" in likely_cause(Goal.ENABLED, 0x0233)
    assert "quick stop" in likely_cause(Goal.ENABLED, 0x0217)
    assert "remote" in likely_cause(Goal.ENABLED, 0x0050)           # SOD, voltage, no remote
    assert "RPDO" in likely_cause(Goal.ENABLED, 0x0250)             # remote, yet not following
    for sw in (0x0000, 0x0240, 0x0637):
        for goal in Goal:
            assert likely_cause(goal, sw)


# ------------------------------------------------------------------------- PP handshake
class RefPpDrive:
    """PP set-point handling: latch on the bit-4 edge, ack with bit 12, drop ack when bit 4 drops.
    Like a real drive it answers in the statusword of the next cycle."""

    def __init__(self) -> None:
        self.ack = False
        self.prev_cw = 0
        self.latched: list[int] = []

    @property
    def statusword(self) -> int:
        return SW_OF[S.OPERATION_ENABLED] | (SW_SETPOINT_ACK if self.ack else 0)

    def apply(self, cw: int, target: int) -> None:
        if cw & ~self.prev_cw & CW_NEW_SETPOINT and not self.ack:
            self.latched.append(target)
            self.ack = True
        elif not cw & CW_NEW_SETPOINT:
            self.ack = False
        self.prev_cw = cw


def test_pp_handshake_sequence() -> None:
    pp = PpSetpoint()
    raised = CW_NEW_SETPOINT | CW_CHANGE_IMMEDIATELY
    assert pp.bits(0) == 0                              # nothing requested
    pp.request(1000)
    assert pp.bits(0) == raised and pp.target == 1000    # 1: raise with the new target
    assert pp.bits(0) == raised and pp.target == 1000    # held until the drive acks
    assert pp.bits(SW_SETPOINT_ACK) == 0                 # 3: ack seen -> lower
    pp.request(2000)
    assert pp.bits(SW_SETPOINT_ACK) == 0                 # ack still high: wait
    assert pp.target == 1000
    assert pp.bits(0) == raised and pp.target == 2000    # 4: ack dropped -> next set-point
    assert pp.bits(SW_SETPOINT_ACK) == 0
    assert pp.bits(0) == 0                               # nothing pending: stay low


def test_pp_handshake_closed_loop_latches_every_setpoint_once() -> None:
    pp, drive = PpSetpoint(), RefPpDrive()
    requests = [100, 200, 300]
    sent_cws = []
    for cycle in range(40):
        if cycle in (0, 1, 9):         # 200 arrives while 100 is still in the handshake
            pp.request(requests[(0, 1, 9).index(cycle)])
        cw = 0x0F | pp.bits(drive.statusword)
        sent_cws.append(cw)
        drive.apply(cw, pp.target)
    assert drive.latched == [100, 200, 300]
    rises = sum(1 for a, b in zip(sent_cws, sent_cws[1:]) if b & ~a & CW_NEW_SETPOINT)
    rises += 1 if sent_cws[0] & CW_NEW_SETPOINT else 0
    assert rises == 3
    assert not sent_cws[-1] & CW_NEW_SETPOINT
