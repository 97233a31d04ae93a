"""``zigloc record FILE.mcap``: a client of a running daemon's Foxglove server (ws-protocol,
the ``websockets`` library) that subscribes to every channel it advertises and writes what it
receives, with each channel's schema, to an MCAP file (chunked and flushed twice a second, so
a ``kill -9`` loses at most the last chunk). Stops after ``seconds``, on SIGTERM or Ctrl-C
(the file is then closed with its summary).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import struct
import time
from pathlib import Path
from typing import Any

import websockets

from gateway.outputs.foxglove.recording import McapFile
from gateway.outputs.foxglove.schemas import ChannelSchema

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01
FLUSH_PERIOD_S = 0.5
CHUNK_BYTES = 32 * 1024  # uncompressed; what a kill -9 can lose at most


class _Session:
    def __init__(self, out: McapFile) -> None:
        self.out = out
        self.subs: dict[int, tuple[str, ChannelSchema]] = {}
        self.next_sub = 1

    def advertised(self, channels: list[dict[str, Any]]) -> list[dict[str, int]]:
        """Subscriptions for newly advertised channels."""
        new = []
        for c in channels:
            schema = ChannelSchema(
                c.get("schemaName", ""), c.get("schemaEncoding", "jsonschema"),
                c.get("schema", "").encode(),
            )  # fmt: skip
            sid = self.next_sub
            self.next_sub += 1
            self.subs[sid] = (c["topic"], schema)
            new.append({"id": sid, "channelId": c["id"]})
        return new

    def data(self, m: bytes) -> None:
        if len(m) < 13 or m[0] != MESSAGE_DATA:
            return
        sid, log_ns = struct.unpack_from("<IQ", m, 1)
        sub = self.subs.get(sid)
        if sub is not None:
            self.out.write(sub[0], sub[1], m[13:], log_ns)


async def _record(url: str, out: McapFile, seconds: float | None) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        ws = await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=5)
    except (OSError, TimeoutError, websockets.InvalidHandshake) as exc:
        raise OSError(f"no Foxglove server at {url}: {exc}") from None
    session = _Session(out)
    t_end = time.monotonic() + seconds if seconds else float("inf")
    last_flush = time.monotonic()
    async with ws:
        while not stop.is_set() and time.monotonic() < t_end:
            try:
                m = await asyncio.wait_for(ws.recv(), min(FLUSH_PERIOD_S, t_end - time.monotonic()))
            except TimeoutError:
                m = None
            except websockets.ConnectionClosed:
                break
            if isinstance(m, str):
                op = json.loads(m)
                if op.get("op") == "advertise":
                    subs = session.advertised(op["channels"])
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif m is not None:
                session.data(m)
            if time.monotonic() - last_flush >= FLUSH_PERIOD_S:
                out.flush()
                last_flush = time.monotonic()


def record(url: str, path: Path, seconds: float | None = None) -> dict[str, Any]:
    out = McapFile(path, CHUNK_BYTES)
    try:
        asyncio.run(_record(url, out, seconds))
    finally:
        with contextlib.suppress(OSError):
            out.close()
    return {"file": str(path), "messages": out.messages, "bytes": path.stat().st_size}
