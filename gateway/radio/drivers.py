"""Radio drivers, one per coordinator transport, with the same small interface (gpsd picks its
drivers from a table the same way): make the client, ``probe`` for a live radio, ``start`` the
network, ``check`` its health once, ``recover`` a radio that stopped answering.

The link loop (``gateway.runtime.link``) owns the port, the phases and the backoff, and calls
these; a driver owns what its protocol says. ``DRIVERS`` maps ``radio.protocol`` to a driver.
"""

from __future__ import annotations

import abc
import asyncio
import enum
import time
from collections.abc import Callable
from typing import Any, ClassVar, Protocol

import structlog

from gateway.config import RadioConfig
from gateway.radio.at_client import AtClient, AtCommandError, AtTimeout
from gateway.radio.base import RadioClient
from gateway.radio.forming import NetworkKeeper
from gateway.radio.znp_client import ZnpClient, ZnpTimeout
from gateway.radio.znp_session import (
    SKIP_BOOTLOADER_BURST,
    RadioInfo,
    SessionError,
    probe,
    start_network,
)
from protocol.at import AtEvent
from protocol.frame import Decoded, Frame

log = structlog.get_logger("zigloc.radio")


class FrameSink(Protocol):
    """Where unsolicited radio traffic goes (``gateway.core.pipeline.Pipeline``)."""

    def handle(self, frame: Frame, dec: Decoded, now: float) -> None: ...
    def handle_at(self, ev: AtEvent, now: float) -> None: ...


class Health(enum.Enum):
    OK = "ok"  # the radio answered
    RESTART = "restart"  # it answered, but its network is gone: run start-up again
    NO_ANSWER = "no_answer"  # it did not answer in time


class RadioDriver(abc.ABC):
    protocol: ClassVar[str]
    probing_status: ClassVar[str] = "radio: probing"
    up_status: ClassVar[str] = "radio: up"

    def __init__(self, cfg: RadioConfig) -> None:
        self.cfg = cfg

    @abc.abstractmethod
    def new_client(
        self,
        sink: FrameSink,
        on_lost: Callable[[Exception | None], None],
        on_bytes: Callable[[bytes], None],
    ) -> RadioClient:
        """A protocol object for a freshly opened port."""

    @abc.abstractmethod
    async def probe(self, client: Any) -> None:
        """Find a live radio on the port; ``SessionError`` says what was seen."""

    @abc.abstractmethod
    async def start(self, client: Any) -> dict[str, Any]:
        """Bring the network up; returns what to log. ``SessionError`` names the step."""

    @abc.abstractmethod
    async def check(self, client: Any) -> Health:
        """One health check of a radio that has been quiet for a ping interval."""

    async def recover(self, client: Any) -> bool:
        """Try to revive a radio that stopped answering: True = run start-up on this port
        again, False = reopen the port."""
        return False

    @abc.abstractmethod
    def device_info(self) -> dict[str, Any]:
        """Fields of the ``DEVICE`` object (firmware, addresses, capabilities)."""


class ZnpDriver(RadioDriver):
    """TI ZNP (Z-Stack Home 1.2 and 3.x coordinator images)."""

    protocol = "znp"

    def __init__(self, cfg: RadioConfig) -> None:
        super().__init__(cfg)
        self.radio = RadioInfo()
        self.keeper: NetworkKeeper | None = None  # set by the daemon: zigloc owns the network

    def new_client(self, sink, on_lost, on_bytes) -> ZnpClient:  # type: ignore[no-untyped-def]
        return ZnpClient(
            lambda frame, dec: sink.handle(frame, dec, time.monotonic()),
            on_lost=on_lost,
            on_bytes=on_bytes,
        )

    async def probe(self, client: ZnpClient) -> None:
        self.radio = await probe(client, self.cfg)

    async def start(self, client: ZnpClient) -> dict[str, Any]:
        await start_network(client, self.cfg, self.radio, self.keeper)
        return self.radio.to_json()

    async def check(self, client: ZnpClient) -> Health:
        try:
            await client.request("SYS_PING", timeout=self.cfg.sreq_timeout_s)
            return Health.OK
        except ZnpTimeout:
            return Health.NO_ANSWER

    async def recover(self, client: ZnpClient) -> bool:
        """Recovery ladder: skip-boot burst + ping, then a soft reset."""
        cfg = self.cfg
        client.write_raw(SKIP_BOOTLOADER_BURST)
        await asyncio.sleep(min(0.5, cfg.skip_bootloader_wait_s))
        try:
            await client.request("SYS_PING", timeout=cfg.probe_ping_timeout_s * 2)
            return True
        except ZnpTimeout:
            pass
        w = client.expect("SYS_RESET_IND")
        client.send("SYS_RESET_REQ", type=1)
        try:
            await client.wait(w, min(cfg.startup_timeout_s, 5.0))
            return True
        except ZnpTimeout:
            log.error("radio_unresponsive_reopening_port")
            return False

    def device_info(self) -> dict[str, Any]:
        return self.radio.to_json()


class AtDriver(RadioDriver):
    """The line-based AT dialect of some CC2530 module firmwares (``firmware_spec/AT.md``)."""

    protocol = "at"
    probing_status = "radio: probing (AT)"
    up_status = "radio: up (AT)"

    def __init__(self, cfg: RadioConfig) -> None:
        super().__init__(cfg)
        self.at_info: dict[str, Any] = {}
        self._version: str | None = None

    def new_client(self, sink, on_lost, on_bytes) -> AtClient:  # type: ignore[no-untyped-def]
        return AtClient(
            lambda ev: sink.handle_at(ev, time.monotonic()), on_lost=on_lost, on_bytes=on_bytes
        )

    async def probe(self, client: AtClient) -> None:
        """AT -> OK, then the firmware version."""
        try:
            await client.command("", timeout=self.cfg.probe_ping_timeout_s * 4)
            ver = await client.command("VER", query=True)
        except (AtTimeout, AtCommandError) as exc:
            raise SessionError(f"AT probe: {exc}") from None
        self._version = ver[0].fields.get("firmware") if ver else None

    async def start(self, client: AtClient) -> dict[str, Any]:
        """The module forms its network itself; read its state."""
        try:
            net = await client.command("NETINFO", query=True)
        except (AtTimeout, AtCommandError) as exc:
            raise SessionError(f"AT probe: {exc}") from None
        self.at_info = {"firmware": self._version, **(net[0].fields if net else {})}
        return {"protocol": "at", **self.at_info}

    async def check(self, client: AtClient) -> Health:
        # The health ping asks for the network state, not just "AT": a module that rebooted
        # without us hearing +BOOT still answers AT but has no network.
        try:
            net = await client.command("NETINFO", query=True, timeout=self.cfg.sreq_timeout_s)
        except AtCommandError:
            return Health.RESTART
        except AtTimeout:
            return Health.NO_ANSWER
        if not net or net[0].fields.get("role") != "COORD":
            log.warning("at_network_down_restarting")
            return Health.RESTART
        return Health.OK

    def device_info(self) -> dict[str, Any]:
        return {k: v for k, v in self.at_info.items() if v is not None}


DRIVERS: dict[str, type[RadioDriver]] = {d.protocol: d for d in (ZnpDriver, AtDriver)}
