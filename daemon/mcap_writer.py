"""The recorder's MCAP writer, a process of its own: ``python -m daemon.mcap_writer PATH``.

Why a process: the foxglove-sdk writer compresses each full chunk (zstd) inside the
``log`` call that fills it, holding the interpreter lock: 1-4 ms per 256 KiB chunk on
the 2-core VM, every ~2 s at 250 Hz, which in the daemon was a whole control period with
the cycle thread locked out. Here it holds only this process's lock.

The daemon sends frames on this process's stdin (``frame``): a header ``<BIQ`` (kind,
payload length, log time in ns) and the payload, a cycle message's JSON or a metadata
record ``{"name", "values"}``. End of input is the end of the recording: the writer
finishes the file (chunk, summary, footer) and exits 0, so a daemon that is killed, even
with SIGKILL, still leaves a complete file holding every frame it had sent. SIGINT and
SIGTERM are ignored for that reason (a Ctrl-C or systemd's stop reaches the whole process
group; the daemon's closing the pipe is what ends the writer). Once the file is open it
says so with one line on stdout.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import sys
from pathlib import Path
from typing import BinaryIO

import foxglove
from foxglove.mcap import MCAPWriteOptions

from daemon.telemetry_schema import CYCLE_SCHEMA, CYCLE_TOPIC

HEADER = struct.Struct("<BIQ")
MESSAGE, METADATA = 1, 2
CHUNK_BYTES = 256 * 1024
READY_LINE = b"ready\n"


def frame(kind: int, payload: bytes, log_time_ns: int = 0) -> bytes:
    return HEADER.pack(kind, len(payload), log_time_ns) + payload


def metadata_frame(name: str, values: dict[str, str]) -> bytes:
    return frame(METADATA, json.dumps({"name": name, "values": values}).encode())


def copy_frames(source: BinaryIO, path: Path) -> int:
    """Write the frames read from ``source`` to an MCAP file until its end; returns the
    number of messages. A frame cut short (the sender died mid-write) is left out."""
    context = foxglove.Context()
    writer = foxglove.open_mcap(path, context=context,
                                writer_options=MCAPWriteOptions(chunk_size=CHUNK_BYTES))
    channel = foxglove.Channel(CYCLE_TOPIC, schema=CYCLE_SCHEMA, context=context)
    sys.stdout.buffer.write(READY_LINE)
    sys.stdout.buffer.flush()
    messages = 0
    try:
        while len(header := source.read(HEADER.size)) == HEADER.size:
            kind, length, log_time = HEADER.unpack(header)
            payload = source.read(length)
            if len(payload) < length:
                break
            if kind == MESSAGE:
                channel.base.log(payload, log_time)
                messages += 1
            elif kind == METADATA:
                record = json.loads(payload)
                writer.write_metadata(record["name"], record["values"])
            else:
                raise ValueError(f"unknown frame kind {kind}")
    finally:
        writer.close()
    return messages


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m daemon.mcap_writer PATH  (frames on stdin)", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:        # compression is background work: never a real-time thread's inherited policy
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    copy_frames(sys.stdin.buffer, Path(argv[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
