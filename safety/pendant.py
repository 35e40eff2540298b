"""The e-stop pendant's datagrams (CONTRACT.md): codec, verification, replay protection.

* ``STOP``: any datagram whose first 4 bytes are ``b"STOP"``; never authenticated.
* ``BEAT`` / ``ARM!``: exactly 44 bytes, ``type || counter (u64 BE) || HMAC-SHA256(key,
  type || counter)``; the counter must be strictly greater than the last accepted one,
  and that last counter survives restarts (:class:`CounterStore`).

Verification is pure and small enough to check by reading; it changes nothing but the
accepted counter, and only for a datagram whose MAC is valid.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import os
import socket
import struct
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

STOP, BEAT, ARM = b"STOP", b"BEAT", b"ARM!"
AUTH_LEN = 4 + 8 + 32
KEY_LEN = 32


class Kind(enum.Enum):
    STOP = "stop"
    BEAT = "beat"
    ARM = "arm"
    REJECTED = "rejected"


class Reject(enum.Enum):
    SHORT = "short"            # not STOP and not 44 bytes
    UNKNOWN = "unknown"        # 44 bytes, but neither BEAT nor ARM!
    FORGED = "forged"          # MAC does not match
    REPLAYED = "replayed"      # counter not above the last accepted one
    NO_KEY = "no_key"          # authenticated datagram but no key configured


@dataclass(frozen=True)
class Verdict:
    kind: Kind
    counter: int | None = None
    reason: Reject | None = None


def sign(kind: bytes, counter: int, key: bytes) -> bytes:
    """The 44-byte authenticated datagram (what a pendant sends)."""
    if kind not in (BEAT, ARM):
        raise ValueError(f"only BEAT and ARM! are authenticated, not {kind!r}")
    body = kind + struct.pack(">Q", counter)
    return body + hmac.new(key, body, hashlib.sha256).digest()


def load_key(path: str | Path) -> bytes:
    """32-byte key from 64 hex characters; lines starting with '#' are comments."""
    p = Path(path)
    try:
        lines = [ln.strip() for ln in p.read_text().splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: cannot read the e-stop key: {exc}") from None
    hex_lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if len(hex_lines) != 1:
        raise ValueError(f"{p}: expected one line of 64 hex characters, found {len(hex_lines)}")
    try:
        key = bytes.fromhex(hex_lines[0])
    except ValueError:
        raise ValueError(f"{p}: the key is not hexadecimal") from None
    if len(key) != KEY_LEN:
        raise ValueError(f"{p}: the key has {len(key)} bytes, needs {KEY_LEN}")
    return key


class Verifier:
    """Checks datagrams against the key and the last accepted counter."""

    def __init__(self, key: bytes | None, last_counter: int = 0) -> None:
        self._key = key
        self.last_counter = last_counter

    def check(self, data: bytes) -> Verdict:
        if data[:4] == STOP:
            return Verdict(Kind.STOP)
        if len(data) != AUTH_LEN:
            return Verdict(Kind.REJECTED, reason=Reject.SHORT)
        kind = data[:4]
        if kind not in (BEAT, ARM):
            return Verdict(Kind.REJECTED, reason=Reject.UNKNOWN)
        if self._key is None:
            return Verdict(Kind.REJECTED, reason=Reject.NO_KEY)
        expected = hmac.new(self._key, data[:12], hashlib.sha256).digest()
        if not hmac.compare_digest(expected, data[12:]):
            return Verdict(Kind.REJECTED, reason=Reject.FORGED)
        counter = struct.unpack(">Q", data[4:12])[0]
        if counter <= self.last_counter:
            return Verdict(Kind.REJECTED, counter, Reject.REPLAYED)
        self.last_counter = counter
        return Verdict(Kind.BEAT if kind == BEAT else Kind.ARM, counter)


class CounterStore:
    """The last accepted counter on disk, replaced atomically (write, fsync, rename)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def load(self) -> int:
        try:
            text = self.path.read_text().strip()
        except FileNotFoundError:
            return 0
        try:
            value = int(text)
        except ValueError:
            raise ValueError(f"{self.path}: e-stop counter file is corrupt ({text[:40]!r}); "
                             "remove it only if no pendant datagram can be replayed") from None
        if value < 0:
            raise ValueError(f"{self.path}: negative e-stop counter {value}")
        return value

    def store(self, counter: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".estop-counter.")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(f"{counter}\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


class PendantClient:
    """What a pendant sends (tools/estop, tests, the bench): STOP, BEAT, ARM!.

    The counter is the wall clock in nanoseconds, kept strictly increasing, so it stays
    above what the daemon persisted across restarts of either side.
    """

    def __init__(self, host: str, port: int, key: bytes | None = None) -> None:
        self._addr = (host, port)
        self._key = key
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._last = 0

    def _counter(self) -> int:
        self._last = max(time.time_ns(), self._last + 1)
        return self._last

    @property
    def keyed(self) -> bool:
        return self._key is not None

    def stop(self) -> None:
        self._sock.sendto(STOP, self._addr)

    def send(self, kind: bytes) -> int:
        if self._key is None:
            raise ValueError("BEAT and ARM! need the pendant key (--key FILE)")
        counter = self._counter()
        self._sock.sendto(sign(kind, counter, self._key), self._addr)
        return counter

    def beat(self) -> int:
        return self.send(BEAT)

    def arm(self) -> int:
        return self.send(ARM)

    def close(self) -> None:
        self._sock.close()
