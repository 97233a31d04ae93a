"""Control-socket commands of the fake coordinator about its network, and the rogue node.

- ``rogue R [IEEE]``: a stranger (IEEE ``ROGUE_IEEE`` unless given) tries to join every
  ``ROGUE_RETRY_S`` (refused while joining is closed); once joined, after each message of robot
  R it sends a forged one in R's name (odometry faster and turning, observations at half range),
  numbered one past R's, so that R's next real message looks like a duplicate.
- ``join IEEE``: a stranger that joins once (when permitted) and sends nothing.
- ``rejoin R``: robot R rejoins and gets a new NWK address (same IEEE).
- ``replace``: the coordinator dies and a factory-fresh one (another chip, same model) takes
  its place on the same port; the nodes keep their credentials.
- ``nodes``: every node, joined or not, and the join / drop counters; ``nv``: the NV image.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Any

from gateway.fake.nodes import ROGUE_IEEE, Node
from gateway.fake.zstack import ZStackNv
from protocol.robot import (
    Observation,
    Observations,
    Odometry,
    OdomSample,
    RobotEncodeError,
    decode_message,
    encode_message,
)

if TYPE_CHECKING:
    from gateway.fake.coordinator import FakeCoordinator

ROGUE_RETRY_S = 1.0
REPLACEMENT_IEEE = "00:12:4b:00:2b:c4:d5:e6"  # the new chip's factory address
REPLACE_DOWN_S = 0.5  # the port is gone this long while the dongle is swapped
DRAIN_S = 0.3  # the host reads what the dead dongle had sent


def forge(payload: bytes) -> bytes | None:
    """A forged message in the same robot's name, or None for messages not worth forging."""
    msg = decode_message(payload)
    seq = (getattr(msg, "seq", 0) + 1) & 0xFFFF
    try:
        if isinstance(msg, Odometry):
            samples = [OdomSample(dt=s.dt, v=min(s.v + 1.5, 3.0), w=s.w + 0.8) for s in msg.samples]
            return encode_message(msg.model_copy(update={"seq": seq, "samples": samples}))
        if isinstance(msg, Observations):
            items = [
                Observation(subject=o.subject, kind=o.kind, range=o.range * 0.5, bearing=o.bearing)
                for o in msg.items
            ]
            return encode_message(msg.model_copy(update={"seq": seq, "items": items}))
    except (RobotEncodeError, ValueError):
        return None
    return None


class NetworkControl:
    def __init__(self, coord: FakeCoordinator) -> None:
        self.c = coord
        self.tasks: list[asyncio.Task[None]] = []

    @property
    def nodes(self):
        return self.c.nodes

    def _write(self, frames: list[bytes]) -> None:
        for f in frames:
            self.c.port.write(f)

    async def command(self, cmd: str) -> dict[str, Any] | None:
        parts = cmd.split()
        if not parts:
            return None
        word, args = parts[0], parts[1:]
        if word == "rogue":
            node = self.nodes.stranger(args[1] if len(args) > 1 else ROGUE_IEEE, int(args[0]))
            self.tasks.append(asyncio.create_task(self._keep_joining(node)))
            return {"ok": True, "rogue": node.ieee, "as_robot": node.rogue_as}
        if word == "join":
            node = self.nodes.stranger(args[0])
            frames = self.nodes.try_join(node)
            self._write(frames)
            return {"ok": True, "joined": bool(frames), "nwk": node.nwk}
        if word == "rejoin":
            node = self.nodes.robot(int(args[0]))
            frames = self.nodes.rejoin(node)
            self._write(frames)
            return {"ok": bool(frames), "nwk": node.nwk}
        if word == "replace":
            await self.replace()
            return {"ok": True, "coordinator": self.c.radio.nv.hw_ieee}
        if word == "nodes":
            return {"ok": True, **self.nodes.summary()}
        if word == "nv":
            return {"ok": True, "image": self.c.radio.nv.to_image()}
        return None

    async def _keep_joining(self, node: Node) -> None:
        while True:
            if node.network is None:
                self._write(self.nodes.try_join(node))
            await asyncio.sleep(ROGUE_RETRY_S)

    async def replace(self) -> None:
        """A dead coordinator swapped for a blank one of the same model."""
        c = self.c
        # It dies first (forwards nothing more), then its port goes; what it had sent by then
        # reached the host (a pty, unlike a USB-serial driver, would drop unread bytes).
        c.radio.faults.frozen = True
        await asyncio.sleep(DRAIN_S)
        c.port.close()
        c.stats["replacements"] = c.stats.get("replacements", 0) + 1
        await asyncio.sleep(REPLACE_DOWN_S)
        c.radio = c.new_radio(ZStackNv.blank(c.product != 0, REPLACEMENT_IEEE, c.seed + 1))
        c.reopen_port()

    def after_delivery(self, robot: int, payload: bytes, lqi: int, ticks: int) -> None:
        """A rogue speaking as ``robot`` sends its forged message right after the real one."""
        for node in self.nodes.nodes.values():
            if node.rogue_as != robot:
                continue
            forged = forge(payload)
            if forged is None:
                continue
            why = self.nodes.uplink(node)
            if why is not None:
                self.c.count(f"forged_dropped_{why}")
                continue
            frame = self.c.incoming_frame(node, forged, lqi, ticks)
            if frame is not None:
                self.c.port.write(frame)
                self.c.count("forged_sent")

    def stop(self) -> None:
        for t in self.tasks:
            t.cancel()
