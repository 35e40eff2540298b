"""tools/jog against a real `desectd --sim`: the real Application driven by key presses
through a pipe input, checked through an independent API client."""

from __future__ import annotations

import fcntl
import os
import pty
import select
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Iterator

import pytest
from prompt_toolkit.input import create_pipe_input
from prompt_toolkit.output import DummyOutput

from daemon.client import ApiClient
from safety.pendant import load_key
from tests.e2e.conftest import KEY_FILE, ROOT, DaemonProc
from tests.unit.test_jog import LEFT, RIGHT, Harness
from tools.lib.jog.model import KINEMATIC_AXES, JogModel
from tools.lib.jog.tui import JogUI


def _axis(d: DaemonProc, name: str) -> dict:
    return next(a for a in d.call("status")["axes"] if a["name"] == name)


def _at(d: DaemonProc, name: str, counts: int, tol: int = 2) -> bool:
    a = _axis(d, name)
    return abs(a["position_counts"] - counts) <= tol and a["target_counts"] == counts


@pytest.fixture
def jog(daemon_sim: DaemonProc) -> Iterator[Harness]:
    with create_pipe_input() as inp:
        ui = JogUI(ApiClient(daemon_sim.socket), key=load_key(KEY_FILE), input=inp,
                   output=DummyOutput(), model=JogModel(step=2000, jog_range=20000))
        ui.start_in_thread()
        h = Harness(ui, None, inp)
        h.wait(lambda: ui.model.state == "ESTOP", "the boot latch on the screen", 30)
        try:
            yield h
        finally:
            ui.exit()
            ui.client.close()


def _enable(h: Harness) -> None:
    h.press("r")                                  # ARM! with the sim key, then reset
    h.wait(lambda: h.model.state == "DISABLED", "DISABLED", 30)
    h.press("e")
    h.wait(lambda: h.model.state == "ENABLED" and h.settled(), "ENABLED, goals known", 30)


def test_reset_enable_jog_identify_and_the_window(jog: Harness, daemon_sim: DaemonProc) -> None:
    h, d = jog, daemon_sim
    _enable(h)
    assert d.call("status")["state"] == "ENABLED"
    h.press("1", RIGHT, RIGHT, LEFT)
    h.wait(lambda: _at(d, "prox_0", 2000), "prox_0 at 2000", 20)
    assert h.model.axis("prox_0").goal == 2000
    h.press("2", "i")
    h.wait_message("buzzed")
    assert _at(d, "prox_90", 0)
    h.press("7", "]", "]", "]")                  # 16000 counts: asks, then the window stops it
    h.wait(lambda: h.model.step == 16000)
    h.press(RIGHT)
    h.wait(lambda: h.ui.question is not None, "the large-move question")
    h.press("y")
    h.wait(lambda: _at(d, "forceps", 16000), "forceps at 16000", 20)
    h.press(RIGHT, "y")
    h.wait_message("jog window")
    assert _axis(d, "forceps")["target_counts"] == 16000
    assert h.model.band()["truth"] is not None            # sim truth is shown
    h.press("d")
    h.wait(lambda: d.call("status")["state"] == "DISABLED", "disabled", 20)


def test_zero_here_and_auto_reset(jog: Harness, daemon_sim: DaemonProc) -> None:
    h, d = jog, daemon_sim
    h.wait(lambda: h.model.calibration_available, "calibration.get", 20)
    assert not any(a.zeroed for a in h.model.axes)
    _enable(h)
    h.press("3", RIGHT)                                   # dist_45 +2000, then zero it there
    h.wait(lambda: _at(d, "dist_45", 2000), "dist_45 at 2000", 20)
    h.press("z")
    h.wait(lambda: h.ui.question is not None and "dist_45" in h.ui.question.text)
    h.press("y")
    h.wait_message("zeroed dist_45")
    h.wait(lambda: h.model.state == "ENABLED" and h.settled(), "re-enabled", 30)
    cal = d.call("calibration.get")
    assert cal["axes"]["dist_45"]["zeroed"] and not cal["axes"]["prox_0"]["zeroed"]
    assert abs(_axis(d, "dist_45")["position_counts"]) <= 2
    assert h.model.axis("dist_45").zeroed and h.model.window("dist_45") is None
    h.press("1", RIGHT, "3", LEFT, "6", RIGHT)            # move three axes away from zero
    h.wait(lambda: _at(d, "prox_0", 2000) and _at(d, "dist_45", -2000)
           and _at(d, "translation", 2000), "moved away", 20)
    h.wait(lambda: h.ui.jogs_in_flight == 0 and h.settled())
    h.press("a")
    h.wait(lambda: h.ui.question is not None and "Auto-reset" in h.ui.question.text)
    h.press("y")
    h.wait_message("auto-reset done")
    status = d.call("status")
    for a in status["axes"]:
        assert abs(a["position_counts"]) <= 50, a
    assert all(a["target_counts"] == 0 for a in status["axes"] if a["name"] in KINEMATIC_AXES)


def test_tools_jog_sim_runs_in_a_terminal_and_quits() -> None:
    """The executable: its own desectd --sim, a real (pseudo-)terminal, q quits."""
    main, child = pty.openpty()
    fcntl.ioctl(child, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    os.set_blocking(main, False)
    proc = subprocess.Popen([sys.executable, str(ROOT / "tools" / "jog"), "--sim"],
                            stdin=child, stdout=child, stderr=child, cwd=ROOT,
                            env={**os.environ, "TERM": "xterm", "COLUMNS": "120",
                                 "LINES": "40"})
    os.close(child)
    seen = b""
    try:
        deadline = time.monotonic() + 90
        # The screen arrives in pieces: wait for all of it, not only the first marker.
        while not all(mark in seen for mark in (b"ESTOP", b"prox_0", b"q quit")):
            assert proc.poll() is None, seen.decode(errors="replace")[-2000:]
            assert time.monotonic() < deadline, seen.decode(errors="replace")[-2000:]
            if select.select([main], [], [], 0.5)[0]:
                try:
                    seen += os.read(main, 65536)
                except OSError:
                    break
        assert b"prox_0" in seen and b"q quit" in seen
        os.write(main, b"q")
        end = time.monotonic() + 40
        while proc.poll() is None and time.monotonic() < end:  # drain, or it may block
            if select.select([main], [], [], 0.2)[0]:
                try:
                    os.read(main, 65536)
                except OSError:
                    pass
        assert proc.wait(5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(main)
