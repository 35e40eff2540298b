"""The terminal UI of ``tools/jog`` (prompt_toolkit), with its API workers.

The UI never waits on the daemon. Two threads own one API connection each:

- the command thread runs motion commands (jog, identify, auto-reset, zero, enable, reset)
  one at a time, first in first out, on the client it was given;
- the status thread polls ``status`` at ``poll_hz`` (and ``calibration.get`` now and then)
  on a second connection to the same socket, and runs ``disable`` between two polls: it
  must not queue behind a running auto-reset.

Their results come back to the UI's event loop (``call_soon_threadsafe``), where all state
lives (``JogModel``, the message line, the confirmation). Keys: ``KEYS`` (footer, --help).
"""

from __future__ import annotations

import asyncio
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from prompt_toolkit.application import Application
from prompt_toolkit.filters import Condition
from prompt_toolkit.formatted_text import StyleAndTextTuples
from prompt_toolkit.input import Input
from prompt_toolkit.key_binding import KeyBindings, KeyPressEvent
from prompt_toolkit.layout import HSplit, Layout, Window
from prompt_toolkit.layout.controls import FormattedTextControl
from prompt_toolkit.output import Output
from prompt_toolkit.styles import Style

from daemon.client import ApiError
from tools.lib.jog.model import JogModel

_P = TypeVar("_P")          # one of the model's plans (each has .allowed and .reason)

METHOD_NOT_FOUND = -32601

#: (keys, what) for the footer and ``tools/jog --help``.
KEYS: tuple[tuple[str, str], ...] = (
    ("up/down, 1-7", "select the axis"),
    ("left/right", "jog the selected axis by -/+ one step"),
    ("[ or -, ] or +", "halve / double the step"),
    ("i", "identify: buzz the selected axis (3 x +-200 counts, ends where it started)"),
    ("z / Z", "zero here: the selected axis / all axes (asks; disables, zeroes, re-enables)"),
    ("a", "auto-reset: all axes back to zero counts (asks)"),
    ("e / d / r", "enable / disable / reset (r sends the pendant's ARM! first with --key)"),
    ("y", "answer yes to a question; any other key answers no"),
    ("q, Ctrl-C", "quit (a motion under way is not stopped: d or the pendant)"),
)


def keys_help() -> str:
    width = max(len(k) for k, _ in KEYS)
    return "\n".join(f"  {k:<{width}}  {what}" for k, what in KEYS)


FOOTER = ("up/dn 1-7 axis  left/right jog -/+  [ ] step /2 x2  i identify  z/Z zero here  "
          "a auto-reset  e enable  d disable  r reset  q quit")

STYLE = Style.from_dict({
    "title": "bold", "sel": "reverse", "ok": "ansigreen bold", "bad": "ansired bold",
    "warn": "ansiyellow bold", "dim": "ansibrightblack", "ask": "reverse ansiyellow bold",
    "footer": "reverse",
})

Post = Callable[[Callable[[], None]], None]
Done = Callable[[Any, BaseException | None], None]


# ----------------------------------------------------------------------------- workers
class ApiWorkers:
    """The command and status threads (module docstring); ``post`` runs a callable in the
    UI's loop."""

    def __init__(self, command_client: Any, status_client: Any, post: Post,
                 on_status: Callable[[dict, int], None],
                 on_calibration: Callable[[dict | None], None],
                 on_poll_error: Callable[[BaseException], None],
                 epoch: Callable[[], int], poll_hz: float = 10.0,
                 calibration_every_s: float = 5.0) -> None:
        self.command_client, self.status_client = command_client, status_client
        self._post = post
        self._on_status, self._on_calibration = on_status, on_calibration
        self._on_poll_error = on_poll_error
        self._epoch = epoch
        self.period = 1.0 / poll_hz
        self.calibration_every_s = calibration_every_s
        self._commands: queue.Queue[tuple[Callable[[Any], Any], Done] | None] = queue.Queue()
        self._urgent: queue.Queue[tuple[Callable[[Any], Any], Done] | None] = queue.Queue()
        self._stop = threading.Event()
        self._calibration_due = threading.Event()
        self._calibration_due.set()
        self._threads = [threading.Thread(target=self._command_loop, name="jog-commands",
                                          daemon=True),
                         threading.Thread(target=self._status_loop, name="jog-status",
                                          daemon=True)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        self._commands.put(None)
        self._urgent.put(None)
        for t in self._threads:
            t.join(timeout)

    def submit(self, fn: Callable[[Any], Any], done: Done) -> None:
        """Run ``fn(client)`` on the command thread after those before it."""
        self._commands.put((fn, done))

    def submit_urgent(self, fn: Callable[[Any], Any], done: Done) -> None:
        """Run ``fn(client)`` on the status thread, before its next poll."""
        self._urgent.put((fn, done))

    def refresh_calibration(self) -> None:
        self._calibration_due.set()

    def _run(self, client: Any, fn: Callable[[Any], Any], done: Done) -> None:
        try:
            result, error = fn(client), None
        except Exception as exc:               # an API error, a lost connection: say it
            result, error = None, exc
        self._post(lambda: done(result, error))

    def _command_loop(self) -> None:
        while not self._stop.is_set():
            item = self._commands.get()
            if item is None:
                return
            self._run(self.command_client, *item)

    def _status_loop(self) -> None:
        client = self.status_client
        next_calibration = 0.0
        while not self._stop.is_set():
            started = time.monotonic()
            epoch = self._epoch()
            try:
                status = client.call("status")
                self._post(lambda s=status, e=epoch: self._on_status(s, e))
                if self._calibration_due.is_set() or started >= next_calibration:
                    self._calibration_due.clear()
                    next_calibration = started + self.calibration_every_s
                    try:
                        calibration = client.call("calibration.get")
                    except ApiError as exc:
                        if exc.code != METHOD_NOT_FOUND:
                            raise
                        calibration = None
                    self._post(lambda c=calibration: self._on_calibration(c))
                wait = self.period - (time.monotonic() - started)
            except Exception as exc:
                self._post(lambda x=exc: self._on_poll_error(x))
                wait = 1.0
            # The pause between polls is where urgent commands run, at once.
            deadline = time.monotonic() + max(0.0, wait)
            while not self._stop.is_set():
                try:
                    item = self._urgent.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if item is None:
                    return
                self._run(client, *item)


# ----------------------------------------------------------------------------- the UI
@dataclass
class Question:
    text: str
    on_yes: Callable[[], None]


class JogUI:
    """The application. ``client`` runs the commands; ``status_client`` (default: a second
    connection to ``client.path``) the polls. ``key``: e-stop key for the ARM! before reset."""

    def __init__(self, client: Any, status_client: Any = None, *, model: JogModel | None = None,
                 key: bytes | None = None, input: Input | None = None,
                 output: Output | None = None, poll_hz: float = 10.0, title: str = "") -> None:
        if status_client is None:
            from daemon.client import ApiClient
            status_client = ApiClient(client.path)
            self._own_status_client = status_client
        else:
            self._own_status_client = None
        self.client, self.status_client = client, status_client
        self.model = model or JogModel()
        self.key = key
        self.title = title or f"tools/jog  {getattr(client, 'path', '')}"
        self.poll_hz = poll_hz
        self.messages: deque[tuple[str, str]] = deque([("dim", "connecting ...")], maxlen=4)
        self.question: Question | None = None
        self.busy: str | None = None           # a long command is running (its name)
        self.jogs_in_flight = 0
        self.connected = False
        self.last_status_at: float | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.workers: ApiWorkers | None = None
        self._thread: threading.Thread | None = None
        self.app: Application[int] = Application(
            layout=self._layout(), key_bindings=self._bindings(), style=STYLE,
            full_screen=True, input=input, output=output, min_redraw_interval=0.05,
            mouse_support=False)

    # ------------------------------------------------------------------ running
    def run(self) -> int:
        """Blocking, in this thread (the terminal tool)."""
        return asyncio.run(self.run_async(handle_sigint=True))

    async def run_async(self, handle_sigint: bool = False) -> int:
        self.loop = asyncio.get_running_loop()
        loop = self.loop

        def post(fn: Callable[[], None]) -> None:
            try:
                loop.call_soon_threadsafe(fn)
            except RuntimeError:              # the loop has closed: the UI is gone
                pass

        self.workers = ApiWorkers(self.client, self.status_client, post, self._on_status,
                                  self._on_calibration, self._on_poll_error,
                                  lambda: self.model.epoch, self.poll_hz)
        self.workers.start()
        try:
            return await self.app.run_async(handle_sigint=handle_sigint)
        finally:
            self.workers.stop()
            if self._own_status_client is not None:
                self._own_status_client.close()

    def start_in_thread(self) -> threading.Thread:
        """Run the application in a background thread (tests, the benchmark)."""
        ready = threading.Event()

        async def main() -> int:
            ready.set()
            return await self.run_async()

        self._thread = threading.Thread(target=lambda: asyncio.run(main()), name="jog-ui",
                                        daemon=True)
        self._thread.start()
        ready.wait(10.0)
        return self._thread

    def exit(self, timeout: float = 5.0) -> None:
        """Stop an application started with ``start_in_thread``."""
        if self.loop is not None and self.app.is_running:
            self.loop.call_soon_threadsafe(lambda: self.app.is_running and self.app.exit(0))
        if self._thread is not None:
            self._thread.join(timeout)

    # ------------------------------------------------------------------ callbacks (UI loop)
    @property
    def message(self) -> str:
        """The last message (the screen shows the last few, newest last)."""
        return self.messages[-1][1]

    def say(self, text: str, style: str = "") -> None:
        self.messages.append((style, text))
        self.app.invalidate()

    def _on_status(self, status: dict, epoch: int) -> None:
        if not self.connected:
            self.connected = True
            if self.message == "connecting ...":
                self.messages.clear()
                self.say("connected", "dim")
        self.model.update_status(status, epoch)
        self.last_status_at = time.monotonic()
        self.app.invalidate()

    def _on_calibration(self, calibration: dict | None) -> None:
        self.model.update_calibration(calibration)
        self.app.invalidate()

    def _on_poll_error(self, exc: BaseException) -> None:
        self.connected = False
        self.say(f"status failed: {_text(exc)}", "bad")

    def _failed(self, what: str, exc: BaseException) -> None:
        self.say(f"{what}: {_text(exc)}", "bad")

    # ------------------------------------------------------------------ actions (UI loop)
    def _submit(self, fn: Callable[[Any], Any], done: Done, busy: str | None = None) -> None:
        assert self.workers is not None
        if busy is not None:
            self.busy = busy
        self.workers.submit(fn, done)

    def _refuse_busy(self) -> bool:
        if self.busy is not None:
            self.say(f"busy: {self.busy} is running (d disables)", "warn")
            return True
        return False

    def _planned(self, make: Callable[[], _P]) -> _P | None:
        """The plan for a key, or None (and the screen says why) when busy or refused."""
        if self._refuse_busy():
            return None
        plan = make()
        if not plan.allowed:
            self.say(plan.reason or "refused", "warn")
            return None
        return plan

    def _still_allowed(self, plan: Any, what: str) -> bool:
        """After a confirmation: things may have changed while the question was up."""
        if self.busy is not None or not plan.allowed:
            self.say(f"{what}: {plan.reason or f'{self.busy} is running'}", "warn")
            return False
        return True

    def jog(self, direction: int) -> None:
        plan = self._planned(lambda: self.model.plan_jog(direction))
        if plan is None:
            return
        if plan.needs_confirm:
            self.ask(f"Jog {plan.axis} by {plan.counts:+d} counts (more than "
                     f"{self.model.confirm_above})?",
                     lambda: self._confirmed_jog(plan.axis, plan.counts))
            return
        self._send_jog(plan.axis, plan.counts)

    def _confirmed_jog(self, axis: str, counts: int) -> None:
        if self._still_allowed(self.model.plan_jog(1, axis, counts), "not sent"):
            self._send_jog(axis, counts)

    def _send_jog(self, axis: str, counts: int) -> None:
        self.model.begin_jog(axis, counts)
        self.jogs_in_flight += 1

        def done(result: Any, exc: BaseException | None) -> None:
            self.jogs_in_flight -= 1
            if exc is not None:
                self.model.finish_jog(axis, counts, None)
                self._failed(f"jog {axis} {counts:+d}", exc)
                return
            self.model.finish_jog(axis, counts, result.get("to_counts"))
            self.say(f"jog {axis} {counts:+d} -> goal {result.get('to_counts')}", "")

        self.workers.submit(lambda c: c.call("jog", {"axis": axis, "counts": counts}), done)

    def identify(self) -> None:
        plan = self._planned(self.model.plan_identify)
        if plan is None:
            return
        axis, steps = plan.axis, plan.steps
        for s in steps:
            self.model.begin_jog(axis, s)

        def run(c: Any) -> tuple[list[int], BaseException | None]:
            reached: list[int] = []
            for s in steps:
                try:
                    reached.append(c.call("jog", {"axis": axis, "counts": s, "wait": True})
                                   ["to_counts"])
                except Exception as exc:
                    return reached, exc
            return reached, None

        def done(result: Any, exc: BaseException | None) -> None:
            self.busy = None
            reached, err = result if result is not None else ([], exc)
            for i, s in enumerate(steps):
                self.model.finish_jog(axis, s, reached[i] if i < len(reached) else None)
            if err is not None:
                self._failed(f"identify {axis}", err)
            else:
                self.say(f"identify {axis}: buzzed {len(steps)} steps of {steps[0]:+d}, "
                         f"back at {reached[-1]}", "ok")

        self.say(f"identify {axis} ...", "dim")
        self._submit(run, done, busy=f"identify {axis}")

    def auto_reset(self) -> None:
        plan = self._planned(self.model.plan_auto_reset)
        if plan is None:
            return
        moves = ", ".join(f"{n} {g}" for n, g in (
            (a.name, a.expected_goal) for a in self.model.axes) if g)
        self.ask(f"Auto-reset: all axes to 0 counts over {plan.duration_s:.1f} s "
                 f"(from {moves or 'where they are'})?", self._run_auto_reset)

    def _run_auto_reset(self) -> None:
        plan = self.model.plan_auto_reset()          # again: the answer may come late
        if not self._still_allowed(plan, "not started"):
            return

        def run(c: Any) -> Any:
            if plan.kinematic:
                c.call("move_counts", {"counts": plan.kinematic, "duration_s": plan.duration_s},
                       timeout=plan.duration_s + 30.0)
            for name, counts in plan.jogs.items():
                c.call("jog", {"axis": name, "counts": counts, "wait": True},
                       timeout=plan.duration_s + 30.0)
            return None

        def done(result: Any, exc: BaseException | None) -> None:
            self.busy = None
            self.model.invalidate_goals()
            if exc is not None:
                self._failed("auto-reset", exc)
            else:
                self.say("auto-reset done: all axes at 0 counts", "ok")

        self.model.invalidate_goals()
        self.say("auto-reset ...", "dim")
        self._submit(run, done, busy="auto-reset")

    def zero(self, all_axes: bool) -> None:
        plan = self._planned(lambda: self.model.plan_zero(all_axes))
        if plan is None:
            return
        self.ask(plan.question, lambda: self._run_zero(plan.axes))

    def _run_zero(self, axes: Sequence[str]) -> None:
        was_enabled = self.model.state == "ENABLED"

        def run(c: Any) -> Any:
            c.call("disable")
            result = c.call("calibration.zero", {"axes": list(axes)})
            if was_enabled:
                c.call("enable")
            return result

        def done(result: Any, exc: BaseException | None) -> None:
            self.busy = None
            self.model.invalidate_goals()
            assert self.workers is not None
            self.workers.refresh_calibration()
            if exc is not None:
                if isinstance(exc, ApiError) and exc.code == METHOD_NOT_FOUND:
                    self.model.update_calibration(None)
                self._failed("zero", exc)
                return
            self.model.update_calibration(result)
            backup = result.get("backup")
            self.say(f"zeroed {', '.join(axes)}: written to {result.get('path')}"
                     + (f" (backup {backup})" if backup else ""), "ok")

        self.model.invalidate_goals()
        self.say("zeroing ...", "dim")
        self._submit(run, done, busy="zero")

    def enable(self) -> None:
        if self._refuse_busy():
            return
        self.say("enable ...", "dim")
        self._submit(lambda c: c.call("enable"), self._state_done("enable"))

    def reset(self) -> None:
        if self._refuse_busy():
            return
        key = self.key

        def run(c: Any) -> Any:
            if key is not None:
                from tools.lib.daemonproc import release_pendant
                try:
                    release_pendant(c, key)
                except SystemExit as exc:          # its way of saying "no ARM! taken"
                    raise RuntimeError(str(exc)) from None
            return c.call("reset")

        self.say("reset ...", "dim")
        self._submit(run, self._state_done("reset"))

    def disable(self) -> None:
        """At once, on the status connection: not behind a running command."""
        assert self.workers is not None
        self.say("disable ...", "dim")
        self.workers.submit_urgent(lambda c: c.call("disable"), self._state_done("disable"))

    def _state_done(self, what: str) -> Done:
        def done(result: Any, exc: BaseException | None) -> None:
            self.model.invalidate_goals()
            if exc is not None:
                self._failed(what, exc)
            else:
                self.say(f"{what}: state {(result or {}).get('state')}", "ok")
        return done

    def ask(self, text: str, on_yes: Callable[[], None]) -> None:
        self.question = Question(text, on_yes)
        self.app.invalidate()

    def answer(self, yes: bool) -> None:
        q, self.question = self.question, None
        if q is None:
            return
        if yes:
            q.on_yes()
        else:
            self.say("cancelled", "dim")

    # ------------------------------------------------------------------ keys
    def _bindings(self) -> KeyBindings:
        kb = KeyBindings()
        asking = Condition(lambda: self.question is not None)
        idle = ~asking

        @kb.add("y", filter=asking)
        def _(event: KeyPressEvent) -> None:
            self.answer(True)

        @kb.add("<any>", filter=asking)
        def _(event: KeyPressEvent) -> None:
            self.answer(False)

        @kb.add("c-c")
        @kb.add("q", filter=idle)
        def _(event: KeyPressEvent) -> None:
            event.app.exit(0)

        @kb.add("up", filter=idle)
        def _(event: KeyPressEvent) -> None:
            self.model.move_selection(-1)

        @kb.add("down", filter=idle)
        def _(event: KeyPressEvent) -> None:
            self.model.move_selection(+1)

        for i in range(9):
            @kb.add(str(i + 1), filter=idle)
            def _(event: KeyPressEvent, i: int = i) -> None:
                if not self.model.select(i):
                    self.say(f"no axis {i + 1}", "warn")

        @kb.add("left", filter=idle)
        def _(event: KeyPressEvent) -> None:
            self.jog(-1)

        @kb.add("right", filter=idle)
        def _(event: KeyPressEvent) -> None:
            self.jog(+1)

        @kb.add("[", filter=idle)
        @kb.add("-", filter=idle)
        def _(event: KeyPressEvent) -> None:
            self.model.halve_step()

        @kb.add("]", filter=idle)
        @kb.add("+", filter=idle)
        @kb.add("=", filter=idle)
        def _(event: KeyPressEvent) -> None:
            self.model.double_step()

        simple: dict[str, Callable[[], None]] = {
            "i": self.identify, "z": lambda: self.zero(False), "Z": lambda: self.zero(True),
            "a": self.auto_reset, "e": self.enable, "d": self.disable, "r": self.reset}
        for k, fn in simple.items():
            @kb.add(k, filter=idle)
            def _(event: KeyPressEvent, fn: Callable[[], None] = fn) -> None:
                fn()
        return kb

    # ------------------------------------------------------------------ screen
    def _layout(self) -> Layout:
        body = Window(FormattedTextControl(self.render_body), wrap_lines=True)
        footer = Window(FormattedTextControl(lambda: [("class:footer", FOOTER)]), height=2,
                        wrap_lines=True)
        return Layout(HSplit([body, footer]))

    def render_body(self) -> StyleAndTextTuples:
        m = self.model
        out: StyleAndTextTuples = []
        add = out.append
        state = m.state or "?"
        state_style = {"ENABLED": "class:ok", "ESTOP": "class:bad", "FAULT": "class:bad"}.get(
            state, "class:warn")
        add(("class:title", self.title + "\n"))
        add(("", "state "))
        add((state_style, f"{state:<9}"))
        add(("", f"  step {m.step} counts  jog window ±{m.jog_range} until zeroed  "
                 f"confirm above {m.confirm_above}"))
        if self.busy:
            add(("class:warn", f"  [{self.busy} running]"))
        if self.jogs_in_flight:
            add(("class:dim", f"  [{self.jogs_in_flight} jog(s) in flight]"))
        if not self.connected:
            add(("class:bad", "  [no status]"))
        add(("", "\n\n"))
        add(("class:title", f"   #  {'axis':<12}{'node':>4}  {'position':>10}  {'target':>10}  "
                            f"{'goal':>10}  {'zeroed':<6}  {'in units':>12}  window / drive\n"))
        for i, a in enumerate(m.axes):
            sel = i == m.selected
            zeroed = {True: "yes", False: "no", None: "?"}[a.zeroed]
            win = m.window(a.name)
            where = "soft limits" if win is None else f"{win[0]}..{win[1]}"
            units = ("" if a.position is None or not a.counts_per_unit
                     else f"{a.position / a.counts_per_unit:8.3f} {a.unit or '':<3}")
            goal = a.expected_goal
            line = (f"{'>' if sel else ' '} {i + 1:>2}  {a.name:<12}{a.node_id or '':>4}  "
                    f"{_n(a.position):>10}  {_n(a.target):>10}  {_n(goal):>10}  {zeroed:<6}  "
                    f"{units:>12}  {where}  {a.cia402_state or ''}\n")
            add(("class:sel" if sel else "", line))
        add(("", "\n"))
        band = m.band()
        tp = m.target_pose
        add(("", f"target pose  p {_vec(tp['position'])} mm  q {_vec(tp['quaternion'], 4)}   "
                 f"band <= {m.band_mm} mm, <= {m.band_deg} deg\n"))
        tracker = m.tracker or {}
        if tracker.get("valid") and tracker.get("pose"):
            pose = tracker["pose"]
            add(("", f"tip (tracker) p {_vec(pose['position'])} mm  "
                     f"q {_vec(pose.get('quaternion') or [1, 0, 0, 0], 4)}\n"))
            err = band["tracker"]
            add(("", f"  error {err.position_mm:7.3f} mm {err.rotation_deg:7.3f} deg   "))
            add(("class:ok", "IN BAND\n") if band["in_band"] else ("class:bad", "OUT\n"))
        else:
            reason = tracker.get("reason") if tracker else "no status yet"
            add(("class:bad", f"tip (tracker) not valid: {reason}\n"))
        if m.true_pose:
            err = band["truth"]
            add(("class:dim", f"tip (sim truth) p {_vec(m.true_pose['position'])} mm  "
                              f"error {err.position_mm:7.3f} mm {err.rotation_deg:7.3f} deg  "
                              f"{'in band' if band['truth_in_band'] else 'out'}\n"))
        cal = m.calibration
        if cal is not None:
            add(("class:dim", f"calibration {cal.get('path')}  time {cal.get('time') or '-'}\n"))
        elif m.calibration_available is False:
            add(("class:warn", "calibration: this daemon has no calibration.get/zero\n"))
        add(("", "\n"))
        if self.question is not None:
            add(("class:ask", self.question.text + "  [y = yes, any other key = no]"))
            add(("", "\n\n"))
        for style, text in self.messages:
            add((f"class:{style}" if style else "", text + "\n"))
        return out


def _n(v: int | None) -> str:
    return "-" if v is None else str(v)


def _vec(v: Sequence[float], digits: int = 3) -> str:
    return "[" + ", ".join(f"{float(x):.{digits}f}" if math.isfinite(float(x)) else "nan"
                           for x in v) + "]"


def _text(exc: BaseException) -> str:
    if isinstance(exc, ApiError):
        return f"{exc.message} ({exc.code})"
    return str(exc) or type(exc).__name__
