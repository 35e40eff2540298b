"""tools/jog: the pure model, and the real prompt_toolkit Application driven by key presses
through a pipe input (DummyOutput) against a fake API client."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from prompt_toolkit.formatted_text import fragment_list_to_text
from prompt_toolkit.input import create_pipe_input
from prompt_toolkit.output import DummyOutput

from daemon.client import ApiError
from tools.lib.jog import model as jm
from tools.lib.jog.model import JogModel, pose_error
from tools.lib.jog.tui import FOOTER, KEYS, JogUI

NAMES = ("prox_0", "prox_90", "dist_45", "dist_135", "rotation", "translation", "forceps")
UNITS = {"rotation": ("deg", 22528 / 180.0)}
RIGHT, LEFT, UP, DOWN = b"\x1b[C", b"\x1b[D", b"\x1b[A", b"\x1b[B"


# --------------------------------------------------------------------------- fake daemon
class FakeApi:
    """Enough of desectd for the tool: states, jog, move_counts, calibration.get/zero.

    The fake tip: x = (raw prox_0 - 3000) / 1000 mm, z = (raw prox_90 + 1000) / 1000 mm, so
    the straight pose is at raw (3000, -1000) and the band is ±500 counts around it.
    ``gates[method]``: the call waits for that event first (a slow daemon)."""

    path = "/fake/desectd.sock"

    def __init__(self, state: str = "DISABLED", start: dict[str, int] | None = None,
                 calibration: bool = True) -> None:
        self.lock = threading.Lock()
        self.state = state
        self.raw = {n: 0 for n in NAMES}
        self.raw.update(start or {})
        self.offset = {n: 0 for n in NAMES}
        self.zeroed: set[str] = set()
        self.has_calibration = calibration
        self.calls: list[tuple[str, Any]] = []
        self.fail: dict[str, ApiError] = {}
        self.gates: dict[str, threading.Event] = {}
        self.entered: dict[str, threading.Event] = {}

    def commands(self, *methods: str) -> list[tuple[str, Any]]:
        with self.lock:
            return [(m, p) for m, p in self.calls if m in methods]

    def call(self, method: str, params: Any = None, timeout: float | None = None) -> Any:
        with self.lock:
            self.calls.append((method, params))
            entered = self.entered.get(method)
        if entered is not None:
            entered.set()
        gate = self.gates.get(method)
        if gate is not None:
            assert gate.wait(20), f"{method} gate never opened"
        with self.lock:
            if method in self.fail:
                raise self.fail.pop(method)
            handler = getattr(self, "_" + method.replace(".", "_"), None)
            if handler is None or (method.startswith("calibration") and not self.has_calibration):
                raise ApiError(-32601, f"method not found: {method}")
            return handler(params)

    def close(self) -> None:
        pass

    def pos(self, name: str) -> int:
        return self.raw[name] - self.offset[name]

    def _status(self, params: Any) -> dict:
        axes = [{"name": n, "node_id": i + 1, "cia402_state": "OPERATION ENABLED"
                 if self.state == "ENABLED" else "SWITCH ON DISABLED",
                 "position_counts": self.pos(n), "target_counts": self.pos(n),
                 "counts_per_unit": UNITS.get(n, ("mm", 22528.0))[1],
                 "unit": UNITS.get(n, ("mm", 22528.0))[0]} for i, n in enumerate(NAMES)]
        x = (self.raw["prox_0"] - 3000) / 1000.0
        z = (self.raw["prox_90"] + 1000) / 1000.0
        pose = {"position": [x, 0.0, z], "quaternion": [1.0, 0.0, 0.0, 0.0]}
        return {"state": self.state, "axes": axes,
                "tracker": {"valid": True, "pose": pose, "frame": "task"},
                "sim": {"true_tip_pose": pose},
                "safety": {"estop": {"keyed": False, "latched": self.state == "ESTOP"}}}

    def _need(self, state: str, what: str) -> None:
        if self.state != state:
            raise ApiError(-32001, f"{what} needs {state}, state is {self.state}")

    def _enable(self, params: Any) -> dict:
        if self.state in ("ESTOP", "FAULT"):
            raise ApiError(-32001, f"cannot enable in {self.state}")
        self.state = "ENABLED"
        return {"state": self.state}

    def _disable(self, params: Any) -> dict:
        if self.state != "ESTOP":
            self.state = "DISABLED"
        return {"state": self.state}

    def _reset(self, params: Any) -> dict:
        if self.state in ("ESTOP", "FAULT"):
            self.state = "DISABLED"
        return {"state": self.state}

    def _jog(self, params: dict) -> dict:
        self._need("ENABLED", "jog")
        name, counts = params["axis"], params["counts"]
        start = self.pos(name)
        if not -180224 <= start + counts <= 180224:
            raise ApiError(-32002, f"jog of {name} to {start + counts} counts leaves the soft "
                           "limits [-180224, 180224]")
        self.raw[name] += counts
        return {"axis": name, "from_counts": start, "to_counts": start + counts}

    def _move_counts(self, params: dict) -> dict:
        self._need("ENABLED", "motion")
        for name, counts in params["counts"].items():
            assert name in jm.KINEMATIC_AXES, name
            self.raw[name] = counts + self.offset[name]
        return {"target_counts": [self.pos(n) for n in jm.KINEMATIC_AXES]}

    def _describe(self) -> dict:
        return {"path": "/fake/calibration.json", "time": "2026-01-01T00:00:00+00:00"
                if self.zeroed else None,
                "axes": {n: {"zero_offset_counts": self.offset[n], "zeroed": n in self.zeroed}
                         for n in NAMES}}

    def _calibration_get(self, params: Any) -> dict:
        return self._describe()

    def _calibration_zero(self, params: Any) -> dict:
        self._need("DISABLED", "calibration.zero")
        for name in (params or {}).get("axes", NAMES):
            self.offset[name] = self.raw[name]
            self.zeroed.add(name)
        return {**self._describe(), "backup": "/fake/calibration.json.bak"}


# --------------------------------------------------------------------------- the model
def _status(state: str = "ENABLED", positions: dict[str, int] | None = None,
            targets: dict[str, int] | None = None) -> dict:
    positions = positions or {}
    targets = targets or positions
    return {"state": state, "tracker": {"valid": False, "pose": None, "frame": "task"},
            "axes": [{"name": n, "node_id": i + 1, "position_counts": positions.get(n, 0),
                      "target_counts": targets.get(n, 0), "counts_per_unit": 22528.0,
                      "unit": "mm"} for i, n in enumerate(NAMES)]}


def _ready(model: JogModel, positions: dict[str, int] | None = None) -> JogModel:
    model.update_status(_status(positions=positions))
    model.update_status(_status(positions=positions))       # twice: at rest, goals learnt
    return model


def test_step_is_clamped_halved_and_doubled() -> None:
    m = JogModel(step=500)
    assert m.double_step() == 1000 and m.halve_step() == 500
    assert m.set_step(0) == jm.MIN_STEP and m.halve_step() == jm.MIN_STEP
    assert m.set_step(10**9) == jm.MAX_STEP and m.double_step() == jm.MAX_STEP
    assert JogModel(step=-5).step == jm.MIN_STEP


def test_selection_wraps_and_refuses_unknown_numbers() -> None:
    m = _ready(JogModel())
    m.move_selection(-1)
    assert m.selected_axis.name == "forceps"
    m.move_selection(+1)
    assert m.selected == 0
    assert m.select(6) and m.selected_axis.name == "forceps"
    assert not m.select(7) and m.selected == 6


def test_pose_error_position_norm_and_rotation_angle() -> None:
    assert pose_error(jm.HOME_POSE) == jm.PoseError(0.0, 0.0)
    e = pose_error({"position": [3.0, 4.0, 0.0], "quaternion": [1, 0, 0, 0]})
    assert e.position_mm == pytest.approx(5.0)
    half = math.radians(90.0) / 2
    e = pose_error({"position": [0, 0, 0], "quaternion": [math.cos(half), math.sin(half), 0, 0]})
    assert e.rotation_deg == pytest.approx(90.0)
    # -q is the same rotation; the quaternion need not be normalised
    e = pose_error({"position": [0, 0, 0], "quaternion": [-2.0, 0, 0, 0]})
    assert e.rotation_deg == pytest.approx(0.0, abs=1e-9)
    target = {"position": [1.0, 2.0, 3.0], "quaternion": [math.cos(half), 0, math.sin(half), 0]}
    assert pose_error(target, target).rotation_deg == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError):
        pose_error({"position": [0, 0, 0], "quaternion": [0, 0, 0, 0]})


@pytest.mark.parametrize("mm, deg, inside", [
    (0.5, 0.3, True), (0.49, 0.0, True), (0.51, 0.0, False), (0.0, 0.31, False)])
def test_the_calibration_band(mm: float, deg: float, inside: bool) -> None:
    half = math.radians(deg) / 2
    pose = {"position": [mm, 0.0, 0.0], "quaternion": [math.cos(half), 0, 0, math.sin(half)]}
    m = JogModel()
    status = _status()
    status["tracker"] = {"valid": True, "pose": pose, "frame": "task"}
    m.update_status(status)
    band = m.band()
    assert band["in_band"] is inside and band["truth"] is None
    assert band["tracker"].position_mm == pytest.approx(mm)
    assert band["tracker"].rotation_deg == pytest.approx(deg, abs=1e-6)


def test_band_is_unknown_without_a_valid_tracker() -> None:
    m = JogModel()
    m.update_status(_status())
    assert m.band()["in_band"] is None


def test_jog_window_around_the_start_until_zeroed() -> None:
    m = _ready(JogModel(step=500, jog_range=1000), {"prox_0": 7000})
    assert m.window("prox_0") == (6000, 8000)
    ok = m.plan_jog(+1)
    assert ok.allowed and (ok.goal_from, ok.goal_to) == (7000, 7500)
    m.begin_jog("prox_0", 500)
    m.begin_jog("prox_0", 500)               # two in flight: the next one would leave
    far = m.plan_jog(+1)
    assert not far.allowed and "jog window" in far.reason and far.goal_to == 8500
    m.finish_jog("prox_0", 500, 7500)
    m.finish_jog("prox_0", 500, 8000)
    assert m.axis("prox_0").expected_goal == 8000 and not m.plan_jog(+1).allowed
    assert m.plan_jog(-1).allowed
    m.update_calibration({"path": "c.json", "time": None,
                          "axes": {"prox_0": {"zeroed": True, "zero_offset_counts": 8000}}})
    assert m.window("prox_0") is None and m.plan_jog(+1).allowed     # soft limits now
    assert m.window("prox_90") == (-1000, 1000)


def test_a_status_does_not_override_the_goal_of_a_moving_axis() -> None:
    m = _ready(JogModel(step=500))
    m.begin_jog("prox_0", 500)
    m.finish_jog("prox_0", 500, 500)
    m.update_status(_status(targets={"prox_0": 120}))     # interpolating towards 500
    m.update_status(_status(targets={"prox_0": 120}))
    assert m.axis("prox_0").expected_goal == 500
    assert m.plan_jog(+1).goal_to == 1000
    m.finish_jog("prox_0", 500, None)                     # an error answer changes no goal
    assert m.axis("prox_0").goal == 500


def test_goals_are_relearnt_after_invalidation_from_two_equal_targets() -> None:
    m = _ready(JogModel())
    old = m.epoch
    m.invalidate_goals()
    assert not m.plan_jog(+1).allowed and "settling" in m.plan_jog(+1).reason
    m.update_status(_status(targets={"prox_0": 900}), epoch=old)   # asked before: ignored
    m.update_status(_status(targets={"prox_0": 900}), epoch=old)
    assert m.axis("prox_0").goal is None
    m.update_status(_status(targets={"prox_0": 900}))
    assert m.axis("prox_0").goal is None                  # once is not at rest yet
    m.update_status(_status(targets={"prox_0": 1000}))
    m.update_status(_status(targets={"prox_0": 1000}))
    assert m.axis("prox_0").goal == 1000 and m.plan_jog(+1).goal_to == 1500


def test_no_jog_unless_enabled_and_the_goal_is_forgotten_meanwhile() -> None:
    m = _ready(JogModel())
    m.update_status(_status(state="DISABLED"))
    plan = m.plan_jog(+1)
    assert not plan.allowed and "ENABLED" in plan.reason
    assert m.axis("prox_0").goal is None


def test_large_jogs_need_a_confirmation() -> None:
    m = _ready(JogModel(step=5000, confirm_above=5000))
    assert not m.plan_jog(+1).needs_confirm
    m.double_step()
    assert m.plan_jog(+1).needs_confirm and m.plan_jog(-1).needs_confirm


def test_identify_alternates_and_ends_where_it_started() -> None:
    m = _ready(JogModel(jog_range=1000), {"prox_0": 500})
    plan = m.plan_identify()
    assert plan.allowed and plan.steps == (200, -200) * 3 and sum(plan.steps) == 0
    m.begin_jog("prox_0", 900)                             # near the window's top: - first
    plan = m.plan_identify()
    assert plan.allowed and plan.steps[0] == -200 and sum(plan.steps) == 0
    assert not JogModel().plan_identify().allowed          # no axes yet


def test_auto_reset_plan() -> None:
    m = _ready(JogModel(jog_range=100000),
               {"prox_0": 90112, "rotation": -1000, "forceps": 3000})
    plan = m.plan_auto_reset()
    assert plan.allowed
    assert plan.kinematic == {n: 0 for n in jm.KINEMATIC_AXES}
    assert plan.jogs == {"forceps": -3000}
    assert plan.duration_s == pytest.approx(90112 / 22528 / jm.RESET_SPEED["mm"])
    m = _ready(JogModel(jog_range=1000), {"prox_0": 45056})
    plan = m.plan_auto_reset()
    assert not plan.allowed and "prox_0" in plan.reason   # zero is outside its window
    m.update_calibration({"axes": {n: {"zeroed": True, "zero_offset_counts": 0} for n in NAMES}})
    assert m.plan_auto_reset().allowed
    m.update_status(_status(state="DISABLED"))
    assert not m.plan_auto_reset().allowed


def test_zero_plan_names_the_axes_and_warns_out_of_band() -> None:
    m = _ready(JogModel(), {"prox_0": 123})
    plan = m.plan_zero()
    assert plan.allowed and plan.axes == ("prox_0",) and "no valid tracker" in plan.question
    assert "prox_0 123" in plan.question
    assert m.plan_zero(all_axes=True).axes == NAMES
    m.update_calibration(None)
    assert not m.plan_zero().allowed and "calibration.zero" in m.plan_zero().reason
    m = JogModel()
    m.update_status(_status(state="ESTOP"))
    assert not m.plan_zero().allowed


# --------------------------------------------------------------------------- the UI
class Harness:
    """Drives the real Application; waits on its redraws (every change of what it shows,
    and every status poll, ends in ``app.invalidate``), never on a fixed sleep."""

    def __init__(self, ui: JogUI, api: Any, inp: Any) -> None:
        self.ui, self.api, self.inp = ui, api, inp
        self._redraws = 0
        self._redrawn = threading.Condition()
        invalidate = ui.app.invalidate

        def counted() -> None:
            invalidate()
            with self._redrawn:
                self._redraws += 1
                self._redrawn.notify_all()

        ui.app.invalidate = counted                     # type: ignore[method-assign]

    @property
    def model(self) -> JogModel:
        return self.ui.model

    def press(self, *keys: bytes | str) -> None:
        for k in keys:
            self.inp.send_bytes(k if isinstance(k, bytes) else k.encode())

    def screen(self) -> str:
        return fragment_list_to_text(self.ui.render_body())

    def settled(self) -> bool:
        return all(a.goal is not None for a in self.model.axes) and bool(self.model.axes)

    def wait(self, predicate: Callable[[], Any], what: str = "", timeout: float = 10.0) -> Any:
        """``predicate`` re-checked after each redraw until true (its value) or the deadline."""
        deadline = time.monotonic() + timeout
        while True:
            seen = self._redraws
            value = predicate()
            if value:
                return value
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out waiting for {what or predicate}")
            with self._redrawn:
                self._redrawn.wait_for(lambda: self._redraws != seen, left)

    def wait_message(self, text: str) -> str:
        """``text`` in one of the messages on the screen: that message."""
        def found() -> str | None:
            return next((m for _, m in list(self.ui.messages) if text in m), None)
        return self.wait(found, f"message {text!r}, got {list(self.ui.messages)!r}")


@pytest.fixture
def make_ui() -> Iterator[Callable[..., Harness]]:
    made: list[tuple[JogUI, Any]] = []

    def make(api: FakeApi | None = None, **model_args: Any) -> Harness:
        api = api or FakeApi(state="ENABLED")
        ctx = create_pipe_input()
        inp = ctx.__enter__()
        ui = JogUI(api, api, model=JogModel(**model_args), input=inp, output=DummyOutput(),
                   poll_hz=50.0)
        made.append((ui, ctx))
        ui.start_in_thread()
        h = Harness(ui, api, inp)
        h.wait(lambda: ui.model.status_count > 0, "first status")
        return h

    yield make
    for ui, ctx in made:
        for gate in getattr(ui.client, "gates", {}).values():
            gate.set()
        ui.exit()
        ctx.__exit__(None, None, None)


def test_keys_select_change_the_step_and_jog(make_ui) -> None:
    h = make_ui()
    h.wait(h.settled, "goals")
    h.press("3")
    h.wait(lambda: h.model.selected_axis.name == "dist_45")
    h.press(DOWN, DOWN)
    h.wait(lambda: h.model.selected_axis.name == "rotation")
    h.press(UP, "1", "]", "]", "[")                       # 500 -> 1000 -> 2000 -> 1000
    h.wait(lambda: h.model.step == 1000 and h.model.selected == 0)
    h.press("+", "-", "-")
    h.wait(lambda: h.model.step == 500)
    h.press(RIGHT, RIGHT, LEFT)
    h.wait(lambda: len(h.api.commands("jog")) == 3 and h.ui.jogs_in_flight == 0)
    assert [p["counts"] for _, p in h.api.commands("jog")] == [500, 500, -500]
    assert {p["axis"] for _, p in h.api.commands("jog")} == {"prox_0"}
    assert h.api.pos("prox_0") == 500 and h.model.axis("prox_0").goal == 500
    h.wait_message("goal 500")


def test_the_window_refuses_without_sending(make_ui) -> None:
    h = make_ui(step=600, jog_range=1000)
    h.wait(h.settled, "goals")
    h.press(RIGHT, RIGHT)
    h.wait_message("jog window")
    h.wait(lambda: h.ui.jogs_in_flight == 0)
    assert [p["counts"] for _, p in h.api.commands("jog")] == [600]


def test_a_large_jog_asks_first(make_ui) -> None:
    h = make_ui(step=4000, confirm_above=5000)
    h.wait(h.settled, "goals")
    h.press("]", RIGHT)
    h.wait(lambda: h.ui.question is not None, "the question")
    assert "+8000" in h.screen() and "y = yes" in h.screen()
    h.press("n")
    h.wait_message("cancelled")
    h.press(RIGHT)
    h.wait(lambda: h.ui.question is not None, "the question again")
    h.press("y")
    h.wait(lambda: h.api.commands("jog"), "the jog")
    assert h.api.commands("jog")[0][1]["counts"] == 8000


def test_a_confirmed_jog_is_checked_again_when_the_answer_comes(make_ui) -> None:
    h = make_ui(step=8000, confirm_above=5000)
    h.wait(h.settled, "goals")
    h.press(RIGHT)
    h.wait(lambda: h.ui.question is not None, "the question")
    h.api.state = "DISABLED"                              # meanwhile, from elsewhere
    h.wait(lambda: h.model.state == "DISABLED")
    h.press("y")
    h.wait_message("not sent")
    assert h.api.commands("jog") == []


def test_calibration_workflow_jog_into_the_band_zero_and_auto_reset(make_ui) -> None:
    h = make_ui(FakeApi(state="DISABLED"), step=1000)
    h.wait(lambda: h.model.calibration_available, "calibration.get")
    assert "OUT" in h.screen() or "not valid" in h.screen()
    h.press("e")
    h.wait(lambda: h.model.state == "ENABLED" and h.settled(), "enabled")
    h.press(RIGHT, RIGHT, RIGHT)                          # prox_0 to 3000: x = 0
    h.press("2", "]", LEFT)                               # prox_90 to -2000 ... too far
    h.wait(lambda: h.api.pos("prox_90") == -2000 and h.ui.jogs_in_flight == 0)
    h.press("[", RIGHT)                                   # ... and back to -1000: z = 0
    h.wait(lambda: h.model.band()["in_band"], "in band")
    h.wait(lambda: "IN BAND" in h.screen(), "IN BAND on the screen")
    h.press("Z")
    h.wait(lambda: h.ui.question is not None and "tip IN BAND" in h.ui.question.text)
    h.press("y")
    zeroed = h.wait_message("zeroed")
    names = [m for m, _ in h.api.calls if m in ("disable", "calibration.zero", "enable")]
    assert names[-3:] == ["disable", "calibration.zero", "enable"]
    assert h.api.commands("calibration.zero")[-1][1] == {"axes": list(NAMES)}
    h.wait(lambda: all(a.zeroed for a in h.model.axes) and h.settled()
           and h.model.axis("prox_0").position == 0, "zeroed, settled")
    assert "backup" in zeroed and "soft limits" in h.screen()
    h.press("1", RIGHT, RIGHT, "3", LEFT, "7", RIGHT)     # move away
    h.wait(lambda: len(h.api.commands("jog")) == 9 and h.ui.jogs_in_flight == 0)
    h.press("a")
    h.wait(lambda: h.ui.question is not None and "Auto-reset" in h.ui.question.text)
    h.press("y")
    h.wait_message("auto-reset done")
    move = h.api.commands("move_counts")[-1][1]
    assert move["counts"] == {n: 0 for n in jm.KINEMATIC_AXES} and move["duration_s"] >= 2.0
    assert h.api.commands("jog")[-1][1] == {"axis": "forceps", "counts": -1000, "wait": True}
    assert all(h.api.pos(n) == 0 for n in NAMES)
    h.wait(lambda: h.model.band()["in_band"])


def test_zero_one_axis_from_disabled_stays_disabled(make_ui) -> None:
    h = make_ui(FakeApi(state="DISABLED", start={"dist_45": 777}))
    h.wait(lambda: h.model.calibration_available)
    h.press("3", "z")
    h.wait(lambda: h.ui.question is not None)
    assert "dist_45 777" in h.ui.question.text
    h.press("y")
    h.wait_message("zeroed dist_45")
    assert h.api.commands("calibration.zero")[-1][1] == {"axes": ["dist_45"]}
    assert h.api.commands("enable") == [] and h.api.state == "DISABLED"
    h.wait(lambda: h.model.axis("dist_45").zeroed and h.model.axis("dist_45").position == 0)
    assert not h.model.axis("prox_0").zeroed


def test_zero_without_calibration_methods_is_refused(make_ui) -> None:
    h = make_ui(FakeApi(state="ENABLED", calibration=False))
    h.wait(lambda: h.model.calibration_available is False)
    h.press("z")
    h.wait_message("no calibration.zero")
    assert "no calibration.get/zero" in h.screen()
    assert h.ui.question is None and h.api.commands("calibration.zero") == []


def test_identify_buzzes_and_returns(make_ui) -> None:
    h = make_ui()
    h.wait(h.settled, "goals")
    h.press("2", "i")
    h.wait_message("buzzed")
    steps = [p for _, p in h.api.commands("jog")]
    assert [s["counts"] for s in steps] == [200, -200] * 3
    assert all(s["axis"] == "prox_90" and s["wait"] for s in steps)
    assert h.api.pos("prox_90") == 0 and h.model.axis("prox_90").goal == 0


def test_errors_are_shown_and_nothing_is_counted_twice(make_ui) -> None:
    h = make_ui()
    h.wait(h.settled, "goals")
    h.api.fail["jog"] = ApiError(-32002, "jog of prox_0 to 500 counts leaves the soft limits")
    h.press(RIGHT)
    assert "-32002" in h.wait_message("soft limits") and h.model.axis("prox_0").expected_goal == 0
    h.press(RIGHT)
    h.wait_message("goal 500")


def test_the_ui_never_waits_on_the_api_and_disable_overtakes(make_ui) -> None:
    api = FakeApi(state="ENABLED")
    api.gates["move_counts"] = threading.Event()
    api.entered["move_counts"] = threading.Event()
    h = make_ui(api, jog_range=100000)
    h.wait(h.settled, "goals")
    h.press(RIGHT)
    h.wait(lambda: h.ui.jogs_in_flight == 0)
    h.press("a", "y")
    assert api.entered["move_counts"].wait(10)            # the daemon is "moving"
    h.press(RIGHT)
    h.wait_message("busy: auto-reset")                    # refused, the UI answers at once
    h.press("4", "]")
    h.wait(lambda: h.model.selected == 3 and h.model.step == 1000, "keys handled meanwhile")
    n_status = h.model.status_count
    h.wait(lambda: h.model.status_count > n_status + 2, "status keeps coming")
    h.press("d")
    h.wait(lambda: api.state == "DISABLED", "disable overtook the blocked command")
    h.wait(lambda: h.model.state == "DISABLED")
    api.gates["move_counts"].set()
    h.wait(lambda: h.ui.busy is None, "auto-reset answered")


def test_reset_and_enable_from_estop(make_ui) -> None:
    h = make_ui(FakeApi(state="ESTOP"))
    h.wait(lambda: "ESTOP" in h.screen())
    h.press(RIGHT)
    h.wait_message("needs ENABLED")
    h.press("e")
    h.wait_message("cannot enable")
    h.press("r")
    h.wait(lambda: h.model.state == "DISABLED")
    h.press("e")
    h.wait(lambda: h.model.state == "ENABLED")


def test_footer_and_help_name_every_key() -> None:
    for word in ("1-7", "jog", "step", "identify", "zero here", "auto-reset", "enable",
                 "disable", "reset", "quit"):
        assert word in FOOTER
    text = " ".join(f"{k} {w}" for k, w in KEYS)
    for word in ("up/down", "left/right", "[", "]", "i", "z / Z", "a", "e / d / r", "q"):
        assert word in text


def test_tools_jog_help_lists_the_options_and_keys() -> None:
    import subprocess
    import sys

    from tools.lib.toolenv import ROOT
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "jog"), "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for word in ("--socket", "--sim", "--step", "--jog-range", "--confirm-above", "left/right",
                 "auto-reset"):
        assert word in out.stdout
