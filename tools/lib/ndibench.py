"""NDI BX decoding throughput: ``find_bx_frame`` + ``parse_bx`` on a realistic byte stream.

The stream is what a driver reading an Aurora over serial sees: back-to-back BX frames
(reply option 0x0801) with 3 valid 6DOF handles each, moving poses and frame numbers that
step by 8, built once with ``encode_bx``. The timed loop is the driver's loop: append a
chunk of bytes (a serial ``read()``), then find and parse every complete frame and drop
the consumed bytes. Chunks are cut so frames straddle reads.
"""

from __future__ import annotations

import math
import time
from typing import Any

from hal.ndi import encode_bx, find_bx_frame, parse_bx, valid_pose

HANDLES = 3
CHUNK = 509          # bytes per simulated read(); not a multiple of the 137-byte frame


def build_stream(frames: int = 1000, handles: int = HANDLES) -> bytes:
    """``frames`` consecutive BX frames with ``handles`` valid handles each."""
    out = []
    for k in range(frames):
        poses = []
        for h in range(handles):
            a = 0.01 * k + h
            q = (math.cos(a / 2), 0.0, math.sin(a / 2) * 0.6, math.sin(a / 2) * 0.8)
            p = (40.0 * math.sin(a) + 30 * h, 25.0 * math.cos(a) - 20 * h, -180.0 - 15 * h)
            poses.append(valid_pose(0x0A + h, q, p, 0.05 + 0.01 * h, 0x3F, 8 * k))
        out.append(encode_bx(poses))
    return b"".join(out)


def bx_parse_rate(seconds: float = 2.0) -> dict[str, Any]:
    """Frames per second decoded by ``find_bx_frame`` + ``parse_bx`` on this machine."""
    n_frames = 1000
    stream = build_stream(n_frames)
    chunks = [stream[i:i + CHUNK] for i in range(0, len(stream), CHUNK)]
    frames = passes = 0
    buf = bytearray()
    deadline = time.perf_counter() + seconds
    t0 = time.perf_counter()
    while True:
        for chunk in chunks:
            buf += chunk
            while True:
                frame, used = find_bx_frame(buf)
                if used:
                    del buf[:used]
                if frame is None:
                    break
                parse_bx(frame)
                frames += 1
        passes += 1
        if buf or frames != passes * n_frames:       # the decoder must not lose a frame
            raise RuntimeError(f"decoded {frames} of {passes * n_frames} frames, "
                               f"{len(buf)} bytes left over")
        if time.perf_counter() >= deadline:
            break
    elapsed = time.perf_counter() - t0
    return {"ndi_bx_frames_per_s": round(frames / elapsed, 1), "ndi_bx_handles": HANDLES}


if __name__ == "__main__":      # python -m tools.lib.ndibench  (from the repository root)
    import json

    print(json.dumps(bx_parse_rate()))
