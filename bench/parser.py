"""Frame parser throughput: zigloc vs zigpy-znp on the same stream, 64-byte chunks, one run.

Prints frames/s for both and the ratio (target >= 10x). Run: ``.venv/bin/python bench/parser.py``.
"""

from __future__ import annotations

import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol.frame import Frame, FrameParser

CHUNK = 64


def make_stream(n_frames: int, seed: int = 0) -> tuple[bytes, int]:
    """Mostly AF_INCOMING_MSG with robot-sized payloads, some short SRSPs, a little noise."""
    rng = random.Random(seed)
    out = bytearray()
    for i in range(n_frames):
        if i % 10 == 0:
            out += Frame(0x61, 0x01, b"\x59\x01").to_bytes()
        else:
            out += Frame(
                0x44, 0x81, bytes(rng.randrange(256) for _ in range(17 + rng.randrange(60)))
            ).to_bytes()
        if i % 100 == 0:
            out += bytes(rng.randrange(256) for _ in range(7))
    return bytes(out), n_frames


def bench_zigloc(stream: bytes) -> tuple[int, float]:
    p = FrameParser()
    n = 0
    t0 = time.perf_counter()
    now = 0.0
    for i in range(0, len(stream), CHUNK):
        now += 0.0001
        n += len(p.feed(stream[i : i + CHUNK], now=now))
    return n, time.perf_counter() - t0


def bench_zigpy(stream: bytes) -> tuple[int, float] | None:
    try:
        from zigpy_znp.uart import ZnpMtProtocol
    except ImportError:
        return None

    class Sink:
        n = 0

        def frame_received(self, frame: object) -> None:
            Sink.n += 1

    proto = ZnpMtProtocol(Sink())
    import logging

    logging.getLogger("zigpy_znp").setLevel(logging.WARNING)
    t0 = time.perf_counter()
    for i in range(0, len(stream), CHUNK):
        proto.data_received(stream[i : i + CHUNK])
    return Sink.n, time.perf_counter() - t0


def main() -> None:
    stream, n = make_stream(60000)
    n_ours, t_ours = bench_zigloc(stream)
    res = bench_zigpy(stream)
    print(f"stream: {len(stream)} bytes, {n} frames, {CHUNK}-byte chunks")
    print(f"zigloc   : {n_ours} frames in {t_ours:.3f} s = {n_ours / t_ours:,.0f} frames/s")
    if res is None:
        print("zigpy-znp: not installed (pip install -e '.[test]')")
        return
    n_z, t_z = res
    print(f"zigpy-znp: {n_z} frames in {t_z:.3f} s = {n_z / t_z:,.0f} frames/s")
    print(f"ratio    : {(n_ours / t_ours) / (n_z / t_z):.1f}x")


if __name__ == "__main__":
    main()
