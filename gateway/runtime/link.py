"""The serial link: open the radio's port (capped exponential backoff, forever), run its
driver's session (probe, start-up, health, recovery), reopen when the port goes away.

Phases (``gateway.radio.znp_session.Phase``): disconnected -> probing -> starting -> running,
recovering when pings go unanswered. The radio going up or down is published on the state bus
(``DeviceChanged``); a coordinator reset seen on the bus re-runs start-up.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from typing import Any

import serial
import structlog

from gateway.api.schema import device_object
from gateway.config import DaemonConfig
from gateway.core.bus import CoordinatorReset, DeviceChanged, StateBus
from gateway.core.counters import Counters
from gateway.radio.base import RadioClient
from gateway.radio.drivers import DRIVERS, FrameSink, Health
from gateway.radio.forming import SessionFatal
from gateway.radio.ports import Backoff, open_port, parse_device
from gateway.radio.znp_session import Phase, SessionError

log = structlog.get_logger("zigloc.daemon")

BOOT_TOGGLE_STEP_S = 0.15  # DTR/RTS sequence step (zigpy-znp's timing)
REOPEN_PAUSE_S = 0.2  # after a session ends, before the port is opened again
READ_TICK_S = 0.01  # with no read for this long, the loop still says up to when it has read
READ_WORD_LAG_S = 0.001  # a read's word older than this after its frames are put: ask the port
LINK_COUNTERS = (
    "port_opens",
    "port_open_failures",
    "port_lost",
    "startups",
    "startup_failures",
    "resets_seen",
    "recoveries",
    "pings_failed",
)


class RadioLink:
    def __init__(
        self,
        cfg: DaemonConfig,
        sink: FrameSink,
        bus: StateBus,
        on_bytes: Callable[[bytes], None],
        on_phase: Callable[[str], None],
    ) -> None:
        self.cfg = cfg
        self.sink = sink
        self.bus = bus
        self.on_bytes = on_bytes
        self.on_phase = on_phase
        # gateway monotonic s -> None: every frame that reached the port before was put (the
        # daemon: the estimator feed's reorder clock); and when that was last said
        self.read_through: Callable[[float], None] = lambda now: None
        self.read_through_at = -math.inf
        # monotonic s -> when the clock needs the loop's word next (inf: not until a frame is
        # queued, ``word_wanted``); the default says it every ``READ_TICK_S``
        self.next_word: Callable[[float], float] = lambda now: now + READ_TICK_S
        self._tick_loop: asyncio.AbstractEventLoop | None = None  # read_through_loop's
        self._tick: asyncio.TimerHandle | None = None  # its next word
        self.after_word: Callable[[], None] = lambda: None  # run on the loop after each word
        self.driver = DRIVERS[cfg.radio.protocol](cfg.radio)
        self.phase = Phase.DISCONNECTED
        self.status_text = "starting"
        self.client: RadioClient | None = None
        self.counters = Counters(LINK_COUNTERS)
        self.parser_totals: Counters = Counters()
        self.last_progress = time.monotonic()
        self._restart_session = asyncio.Event()
        self._backoff = Backoff(cfg.serial.reconnect_min_s, cfg.serial.reconnect_max_s)
        bus.subscribe("link", self._on_reset, CoordinatorReset)

    # --- what the outputs read -----------------------------------------------------------
    def device(self, activated: bool | None = None) -> dict[str, Any]:
        return device_object(
            self.cfg.serial.device,
            self.cfg.radio.protocol,
            self.phase.value,
            self.driver.device_info(),
            activated,
        )

    def parser_counters(self) -> dict[str, int]:
        out = Counters()
        out.update(self.parser_totals)
        if self.client:
            out.update(self.client.parser.counters)
        return dict(out)

    def client_counters(self) -> dict[str, Any]:
        c = self.client
        if c is None:
            return {}
        counts = c.counters.to_json()
        if "lines_in" in counts:  # AT: a line is its frame
            return {"frames_in": counts["lines_in"], **counts}
        return counts

    # --- events --------------------------------------------------------------------------
    def _on_reset(self, ev: CoordinatorReset) -> None:
        self.counters["resets_seen"] += 1
        if self.phase == Phase.RUNNING:
            log.warning("coordinator_reset_detected", reason=ev.reason)
            self._restart_session.set()

    def _on_port_lost(self, exc: Exception | None) -> None:
        self.counters["port_lost"] += 1
        log.warning("port_lost", error=str(exc) if exc else "closed")

    def _on_bytes(self, data: bytes) -> None:
        self.last_progress = time.monotonic()
        self.on_bytes(data)

    def _device_changed(self, up: bool) -> None:
        self.bus.publish(DeviceChanged(up=up, device=self.device(activated=up)))

    def _set_phase(self, phase: Phase, status: str) -> None:
        if phase != self.phase:
            log.info("radio_phase", phase=phase.value)
        self.phase = phase
        self.status_text = status
        self.on_phase(status)

    # --- the loop ------------------------------------------------------------------------
    async def _open(self) -> RadioClient:
        s = self.cfg.serial
        spec = parse_device(s.device)
        _, client = await open_port(
            spec,
            lambda: self.driver.new_client(self.sink, self._on_port_lost, self._on_bytes),
            baudrate=s.baudrate,
            rtscts=s.rtscts,
            exclusive=s.exclusive,
        )
        client.on_read = self.check_read_through
        if spec.is_serial and s.boot_toggle:
            await self._boot_toggle(client)
        return client

    def word_wanted(self) -> None:
        """A new deadline for the loop's word (a frame queued for the worker): the tick
        (``read_through_loop``) looks at ``next_word`` again. Event loop thread only."""
        if self._tick_loop is not None:
            self._arm_tick(time.monotonic())

    def word_due_within(self, seconds: float) -> bool:
        """Whether the tick will run within ``seconds`` (any thread: one attribute read)."""
        tick = self._tick
        return tick is not None and tick.when() <= time.monotonic() + seconds

    def _arm_tick(self, now: float) -> None:
        """Schedule the tick at ``next_word`` (at least ``READ_TICK_S`` from ``now``), unless
        it comes sooner already; none while nothing is held or queued."""
        at = max(self.next_word(now), now + READ_TICK_S)
        tick = self._tick
        if at == math.inf or (tick is not None and tick.when() <= at):
            return
        if tick is not None:
            tick.cancel()
        assert self._tick_loop is not None
        self._tick = self._tick_loop.call_at(at, self._on_tick)  # the loop's clock: monotonic

    def _on_tick(self) -> None:
        self._tick = None
        if time.monotonic() - self.read_through_at >= READ_TICK_S:
            if self.client is not None:
                self.client.read_soon()  # the clock needs the word: a resting reader reads
            self.check_read_through()
        else:
            self.after_word()
        self._arm_tick(time.monotonic())

    def check_read_through(self, drained_at: float | None = None) -> None:
        """After a read's frames were put, or on the loop's tick: every frame that reached the
        port before ``drained_at`` (monotonic s: the read emptied the port then,
        ``ports.PortTransport``) was read and put (``read_through``); without it, or when
        putting them took over ``READ_WORD_LAG_S`` (the loop waited for the GIL), when the
        port holds no unread byte, every frame before now. A port that cannot say
        (``RadioClient.unread`` None) never says so."""
        now = time.monotonic()
        if drained_at is None or now - drained_at > READ_WORD_LAG_S:
            client = self.client  # the read's own word would be late: ask the port
            if (client.unread() if client is not None else 0) == 0:
                drained_at = now
        if drained_at is not None:
            self.read_through_at = drained_at
            self.read_through(drained_at)
        self.after_word()

    async def _boot_toggle(self, client: RadioClient) -> None:
        """(DTR, RTS) = (F,F), (F,T), (F,F): bootloader-entry-avoiding toggle; a pty refuses."""
        ser = getattr(client.transport, "serial", None)
        if ser is None:
            return
        for dtr, rts in ((False, False), (False, True), (False, False)):
            try:
                ser.dtr, ser.rts = dtr, rts
            except (OSError, serial.SerialException):
                return
            await asyncio.sleep(BOOT_TOGGLE_STEP_S)

    async def run(self) -> None:
        s = self.cfg.serial
        backoff = self._backoff = Backoff(s.reconnect_min_s, s.reconnect_max_s)
        while True:
            self._set_phase(Phase.DISCONNECTED, "radio: connecting")
            try:
                self.client = await self._open()
                self.counters["port_opens"] += 1
            except (OSError, serial.SerialException, ValueError) as exc:
                self.counters["port_open_failures"] += 1
                delay = backoff.next()
                log.warning(
                    "port_open_failed", device=s.device, error=str(exc), retry_in_s=round(delay, 2)
                )
                self._set_phase(
                    Phase.DISCONNECTED, f"radio: disconnected, retrying in {delay:.0f}s"
                )
                await asyncio.sleep(delay)
                continue
            client = self.client
            try:
                await self._session(client)
                backoff.reset()
            except SessionFatal:
                self.counters["startup_failures"] += 1
                raise
            except SessionError as exc:
                self.counters["startup_failures"] += 1
                log.error("session_failed", error=str(exc))
                await asyncio.sleep(backoff.next())
            except ConnectionError as exc:
                log.warning("session_port_lost", error=str(exc))
            finally:
                self._merge_parser(client)
                client.close()
                self._device_changed(False)
                self.client = None
            await asyncio.sleep(min(backoff.peek(), REOPEN_PAUSE_S))

    def _merge_parser(self, client: RadioClient) -> None:
        self.parser_totals.update(client.parser.counters)
        client.parser.__init__()

    async def _session(self, client: RadioClient) -> None:
        d = self.driver
        while True:
            self._set_phase(Phase.PROBING, d.probing_status)
            await d.probe(client)
            self._set_phase(Phase.STARTING, "radio: starting network")
            self._restart_session.clear()
            info = await d.start(client)
            self.counters["startups"] += 1
            # A radio that came up resets the backoff, however its session ends later (a lost
            # port raises, it does not return): one unplug after a bad hour must not wait 30 s.
            self._backoff.reset()
            self._set_phase(Phase.RUNNING, d.up_status)
            log.info("coordinator_up", **info)
            self._device_changed(True)
            if not await self._health(client):
                return

    async def _quiet_period(self, client: RadioClient) -> bool:
        """Wait up to one ping interval; True = the radio reset (re-run start-up).
        Raises ConnectionError when the port goes away."""
        lost = asyncio.ensure_future(client.closed.wait())
        restart = asyncio.ensure_future(self._restart_session.wait())
        done, pending = await asyncio.wait(
            {lost, restart},
            timeout=self.cfg.radio.ping_interval_s,
            return_when=asyncio.FIRST_COMPLETED,
        )
        for p in pending:
            p.cancel()
        if lost in done:
            raise ConnectionError("serial port closed")
        if restart in done:
            self._device_changed(False)
            return True
        return False

    async def _health(self, client: RadioClient) -> bool:
        """Watch the radio; True = re-run start-up on this port, False = reopen the port."""
        cfg = self.cfg.radio
        failures = 0
        while True:
            if await self._quiet_period(client):
                return True
            if time.monotonic() - client.last_frame_at < cfg.ping_interval_s:
                failures = 0
                continue
            verdict = await self.driver.check(client)
            if verdict is Health.OK:
                failures = 0
                self.last_progress = time.monotonic()
                continue
            if verdict is Health.RESTART:
                return True
            failures += 1
            self.counters["pings_failed"] += 1
            log.warning("radio_ping_failed", failures=failures)
            if failures < cfg.max_failed_pings:
                continue
            self.counters["recoveries"] += 1
            self._set_phase(Phase.RECOVERING, "radio: not answering, recovering")
            self._device_changed(False)
            return await self.driver.recover(client)


async def read_through_loop(link: RadioLink) -> None:
    """When the clock next needs it (``RadioLink.next_word``: the reorder buffer's next release,
    the deadline of frames queued for the worker; at least ``READ_TICK_S`` apart), and no read
    said it within ``READ_TICK_S``, the loop says up to when the radio is read
    (``RadioLink.check_read_through``), so a frame leaves the reorder buffer on time when no
    later one arrives. Nothing held or queued: it sleeps until a frame is queued
    (``RadioLink.word_wanted``). A loop turn runs its reader callbacks to the end (frames
    parsed and put) before this task's next step; a loop that stalls says it late."""
    link._tick_loop = asyncio.get_running_loop()
    link._arm_tick(time.monotonic())
    try:
        await asyncio.Future()  # the ticks are timer callbacks; this task owns them
    finally:
        if link._tick is not None:
            link._tick.cancel()
        link._tick_loop = link._tick = None
