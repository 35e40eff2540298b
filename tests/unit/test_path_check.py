"""The preflight in its own process: same answers as in-process, and it never outlives the daemon."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from controllers.base import ControlContext
from controllers.preflight import PreflightError, check_reference
from controllers.trajectory import PoseMove
from daemon.config import load_config
from daemon.path_check import PathChecker, PathCheckUnavailable
from safety.workspace import Dome

CTX = ControlContext.from_config(load_config("config/sim.toml"))


def _move(target: list[float], duration: float = 3.0) -> PoseMove:
    return PoseMove(np.zeros(3), np.eye(3), np.asarray(target, float), np.eye(3), 0.0, duration)


@pytest.fixture
def checker() -> Iterator[PathChecker]:
    c = PathChecker()
    yield c
    c.close()


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's zombie may wait for a reaper that never comes)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def _gone_within(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while _running(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_the_check_runs_in_another_process_and_answers_as_in_process(checker) -> None:
    ref = _move([3.0, 10.0, 2.0])
    there = checker.check(ref, 0.0, np.zeros(6), CTX, Dome())
    assert checker.pid is not None and checker.pid != os.getpid()
    assert there == check_reference(ref, 0.0, np.zeros(6), CTX, Dome())


def test_a_refusal_comes_back_with_its_named_limit(checker) -> None:
    with pytest.raises(PreflightError, match=r"velocity limit.*allow at least"):
        checker.check(_move([3.0, 10.0, 2.0], duration=0.5), 0.0, np.zeros(6), CTX, Dome())
    with pytest.raises(PreflightError, match="dome limit"):
        checker.check(_move([0.0, -5.0, 0.0]), 0.0, np.zeros(6), CTX, Dome())


def test_a_killed_checker_is_replaced_by_the_next_request(checker) -> None:
    checker.start()
    first = checker.pid
    assert first is not None
    os.kill(first, signal.SIGKILL)
    assert _gone_within(first, 10.0)
    assert checker.check(_move([3.0, 10.0, 2.0]), 0.0, np.zeros(6), CTX, Dome()).samples > 50
    assert checker.pid not in (None, first)


def test_after_close_a_request_is_refused_not_restarted(checker) -> None:
    checker.start()
    pid = checker.pid
    checker.close()
    assert pid is not None and _gone_within(pid, 10.0)
    with pytest.raises(PathCheckUnavailable, match="stopping"):
        checker.check(_move([3.0, 10.0, 2.0]), 0.0, np.zeros(6), CTX, Dome())


def test_the_checker_ends_when_its_daemon_is_killed() -> None:
    owner = subprocess.Popen(
        [sys.executable, "-c",
         "import sys\nfrom daemon.path_check import PathChecker\n"
         "c = PathChecker(); c.start(); print(c.pid, flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert owner.stdout is not None
        child = int(owner.stdout.readline())
        assert _running(child)
    finally:
        owner.kill()
        owner.wait()
    assert _gone_within(child, 20.0), "the path checker outlived its daemon"
