"""``open_master(kind, **options)``: the one place config turns into a haptic master.

Why a factory: the daemon's config names a backend (``[haptic] kind = "udp"``) and its options;
a typo there must fail at start-up with the list of what is valid, not as a TypeError deep in a
constructor (Klipper's rule: an option no code reads is an error).
"""

from __future__ import annotations

import inspect
from typing import Any

from hal.haptic.base import HapticMaster
from hal.haptic.replay import ReplayMaster
from hal.haptic.scripted import ScriptedMaster
from hal.haptic.sigma7 import Sigma7Master
from hal.haptic.udp import UdpHapticMaster

__all__ = ["KINDS", "make_master", "open_master"]

KINDS: dict[str, type[HapticMaster]] = {
    "sigma7": Sigma7Master,
    "scripted": ScriptedMaster,
    "replay": ReplayMaster,
    "udp": UdpHapticMaster,
}


def _options(cls: type) -> list[str]:
    return [p.name for p in inspect.signature(cls).parameters.values()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def make_master(kind: str, **options: Any) -> HapticMaster:
    """Construct (not open) the backend ``kind``; ValueError for an unknown kind or option."""
    cls = KINDS.get(kind)
    if cls is None:
        raise ValueError(f"unknown haptic master kind {kind!r}; kinds: {', '.join(KINDS)}")
    try:
        inspect.signature(cls).bind(**options)
    except TypeError as exc:
        raise ValueError(f"haptic master {kind!r}: bad options ({exc}); its options: "
                         f"{', '.join(_options(cls))}") from None
    try:
        return cls(**options)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"haptic master {kind!r}: {exc}") from None


def open_master(kind: str, **options: Any) -> HapticMaster:
    """Construct and open the backend ``kind``.

    Raises ValueError (unknown kind, bad option), HapticUnavailable (Sigma.7 SDK or device
    missing: the message says what to install) or OSError (UDP port in use).
    """
    master = make_master(kind, **options)
    master.open()
    return master
