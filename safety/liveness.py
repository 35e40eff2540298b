"""One liveness registry: everything that must keep talking, its deadline and its reaction.

Each source is registered with a function that tells when it was last heard of (its own
timestamp: a drive's heartbeat, the pendant's BEAT, the cycle's last start), so nothing is
copied around per cycle. :meth:`Liveness.check` reports each source once when it goes
stale and again only after it came back; the owner of the reaction acts on that.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Source:
    name: str
    deadline_s: float
    reaction: str                              # what happens on expiry, for operators
    last_seen: Callable[[], float | None]      # monotonic time, None = never heard
    since: float = field(default_factory=time.monotonic)   # grace from registration
    expired: bool = False
    back_at: float | None = None               # when it last came back from being stale

    def age(self, now: float) -> float:
        last = self.last_seen()
        return now - (last if last is not None else self.since)


class Liveness:
    def __init__(self) -> None:
        self._sources: dict[str, Source] = {}

    def register(self, name: str, deadline_s: float, reaction: str,
                 last_seen: Callable[[], float | None]) -> None:
        if name in self._sources:
            raise ValueError(f"liveness source {name!r} registered twice")
        # Copy on write: the cycle iterates the dict while the API thread adds or removes.
        self._sources = {**self._sources, name: Source(name, deadline_s, reaction, last_seen)}

    def unregister(self, name: str) -> None:
        """For sources that exist only while in use (the haptic master during teleop)."""
        self._sources = {k: v for k, v in self._sources.items() if k != name}

    def set_deadline(self, name: str, deadline_s: float) -> None:
        """For sources whose deadline follows the present use (the active controller's rate)."""
        self._sources[name].deadline_s = deadline_s

    def check(self, now: float | None = None) -> list[Source]:
        """Sources that went stale since the last check (each reported once per episode)."""
        now = time.monotonic() if now is None else now
        newly = []
        for src in self._sources.values():
            stale = src.age(now) > src.deadline_s
            if stale and not src.expired:
                newly.append(src)
            elif src.expired and not stale:
                src.back_at = now
            src.expired = stale
        return newly

    def stale(self, prefix: str = "", now: float | None = None) -> list[Source]:
        """Sources stale right now (e.g. reset blockers), optionally by name prefix."""
        now = time.monotonic() if now is None else now
        return [s for s in self._sources.values()
                if s.name.startswith(prefix) and s.age(now) > s.deadline_s]

    def back_within(self, prefix: str, window_s: float, now: float | None = None) -> list[Source]:
        """Sources that came back from being stale less than ``window_s`` ago: what the
        silence set off at the other end (a drive's own consumer timeout) may still happen."""
        now = time.monotonic() if now is None else now
        return [s for s in self._sources.values() if s.name.startswith(prefix)
                and s.back_at is not None and now - s.back_at < window_s]

    def status(self, now: float | None = None) -> dict[str, dict[str, Any]]:
        now = time.monotonic() if now is None else now
        out = {}
        for src in self._sources.values():
            last = src.last_seen()
            out[src.name] = {
                "alive": src.age(now) <= src.deadline_s,
                "age_ms": None if last is None else round((now - last) * 1000.0, 1),
                "deadline_ms": round(src.deadline_s * 1000.0, 1),
                "reaction": src.reaction,
            }
        return out
