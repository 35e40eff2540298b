"""The interactive pendant: one key stops, heartbeats go out on a timer."""

from __future__ import annotations

import contextlib
import os
import select
import termios
import time
import tty
from collections.abc import Iterator
from typing import TextIO

from safety.pendant import PendantClient

HELP = "SPACE/ENTER: STOP   type arm+ENTER: ARM!   q: quit"


@contextlib.contextmanager
def _raw(stream: TextIO) -> Iterator[None]:
    """cbreak mode when on a terminal, so one key press is one read; else as it is."""
    if not stream.isatty():
        yield
        return
    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    tty.setcbreak(fd)
    try:
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def run_terminal(pendant: PendantClient, rate_hz: float, stdin: TextIO, stdout: TextIO) -> int:
    """Until q or end of input; BEAT every 1/rate_hz s when the pendant has a key."""
    keyed = pendant.keyed
    period = 1.0 / rate_hz if keyed and rate_hz > 0 else None
    next_beat = time.monotonic()
    typed = ""
    stdout.write(HELP + ("" if keyed else "   (no key: no BEAT/ARM!)") + "\n")
    stdout.flush()
    fd = stdin.fileno()
    with _raw(stdin):
        while True:
            if period is not None and time.monotonic() >= next_beat:
                pendant.beat()
                next_beat += period
            timeout = None if period is None else max(0.0, next_beat - time.monotonic())
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                continue
            chunk = os.read(fd, 64).decode(errors="replace")
            if not chunk:
                return 0
            for ch in chunk:
                if ch in " \n\r" and typed.strip().lower() != "arm":
                    pendant.stop()
                    stdout.write("STOP sent\n")
                    typed = ""
                elif ch in "\n\r":
                    if keyed:
                        pendant.arm()
                        stdout.write("ARM! sent: now `desectctl reset`, then `enable`\n")
                    else:
                        stdout.write("no key: ARM! needs --key\n")
                    typed = ""
                elif ch == "q" and not typed:
                    return 0
                else:
                    typed += ch
                stdout.flush()
