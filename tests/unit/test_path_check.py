"""The preflight in its own process: same answers as in-process, and it never outlives the daemon."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from controllers.base import ControlContext
from controllers.preflight import PreflightError, check_reference
from controllers.trajectory import PoseMove
from daemon.config import load_config
from daemon.path_check import PathChecker, PathCheckUnavailable
from safety.workspace import Dome
from tests.processes import ended, exit_event, gone_within

CTX = ControlContext.from_config(load_config("config/sim.toml"))


def _move(target: list[float], duration: float = 3.0) -> PoseMove:
    return PoseMove(np.zeros(3), np.eye(3), np.asarray(target, float), np.eye(3), 0.0, duration)


@pytest.fixture
def checker() -> Iterator[PathChecker]:
    c = PathChecker()
    yield c
    c.close()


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
    assert gone_within(first, 10.0)
    assert checker.check(_move([3.0, 10.0, 2.0]), 0.0, np.zeros(6), CTX, Dome()).samples > 50
    assert checker.pid not in (None, first)


def test_after_close_a_request_is_refused_not_restarted(checker) -> None:
    checker.start()
    pid = checker.pid
    checker.close()
    assert pid is not None and gone_within(pid, 10.0)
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
        event = exit_event(child)             # opened while the owner still holds the child
        assert event is not None and not ended(event, 0.0)
    finally:
        owner.kill()
        owner.wait()
    try:
        assert ended(event, 20.0), "the path checker outlived its daemon"
    finally:
        os.close(event)
