"""The fake coordinator speaking zigloc's AT dialect instead of ZNP (``--protocol at``).

Same worlds, impairments and faults as the ZNP fake; robot packets leave as ``+RX`` lines, joins
as ``+JOIN``; a reset answers ``+BOOT``. The world starts once the host has asked for the
network state (``AT+NETINFO?``).
"""

from __future__ import annotations

import asyncio
from typing import Any

from gateway.fake.coordinator import FakeCoordinator, Fault
from protocol.at import AtLineParser, encode_event, encode_value
from protocol.robot import ZIGLOC_CLUSTER_ID, ZIGLOC_ENDPOINT

AT_FIRMWARE = "zigloc-at-1.0"


class AtFakeCoordinator(FakeCoordinator):
    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.lines = AtLineParser()
        self.at_up = False
        self.announced: set[int] = set()

    def _from_host(self, data: bytes) -> None:
        if self.radio.faults.frozen:
            return
        for raw in data.replace(b"\r", b"\n").split(b"\n"):
            line = raw.decode("ascii", errors="replace").strip().upper()
            if not line:
                continue
            self.port.write(self._answer(line))

    def _answer(self, line: str) -> bytes:
        if line == "AT":
            return b"OK\r\n"
        if line == "AT+VER?":
            return encode_value("VER", firmware=AT_FIRMWARE, spec=1) + b"OK\r\n"
        if line == "AT+NETINFO?":
            if self.world_t0 is None:
                self.world_t0 = asyncio.get_running_loop().time()
            self.at_up = True
            return (
                encode_value("NETINFO", role="COORD", channel=11, pan_id=0x1A62, short_addr=0)
                + b"OK\r\n"
            )
        if line == "AT+RESET":
            self.at_up = False
            asyncio.get_running_loop().call_later(
                0.05, self.port.write, encode_event("BOOT", firmware=AT_FIRMWARE)
            )
            return b"OK\r\n"
        if line.startswith("AT+PJOIN=") or line.startswith("AT+SEND="):
            return b"OK\r\n"
        return b"ERROR:1\r\n"

    def _deliver(self, robot: int, payload: bytes, t: float) -> None:
        self.stats["packets"] += 1
        if self.imp.loss and self.rng.random() < self.imp.loss:
            self.stats["lost_injected"] += 1
            return
        if not self.at_up or self.radio.faults.frozen or not self.port_open:
            self.stats["dropped_radio"] += 1
            return
        nwk = 0x1000 + robot
        if robot not in self.announced:
            self.port.write(
                encode_event("JOIN", nwk_addr=nwk, ieee_addr=f"00:12:4b:00:00:00:00:{robot:02x}")
            )
            self.announced.add(robot)
        self.port.write(
            encode_event(
                "RX",
                src_addr=nwk,
                endpoint=ZIGLOC_ENDPOINT,
                cluster_id=ZIGLOC_CLUSTER_ID,
                link_quality=self.world.lqi(robot, t, self.np_rng),
                data=payload,
            )
        )
        self.stats["sent"] += 1

    async def inject(self, f: Fault) -> dict[str, Any]:
        if f.kind == "reset":
            self.at_up = False
            self.stats["resets"] += 1
            self.port.write(encode_event("BOOT", firmware=AT_FIRMWARE))
            return {"ok": True, "fault": f.kind}
        if f.kind == "unplug":
            self.at_up = False
        return await super().inject(f)
