"""Issue 23, the event loop's side: the serial port read from its descriptor (a read that
emptied the port says so, a lost port is seen), and the pipeline's radio frames decoded as
rows that carry exactly the validated models' values."""

from __future__ import annotations

import asyncio
import os
import struct
import time

import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.radio import ports
from gateway.radio.base import RadioClient
from protocol.robot import (
    Observations,
    ObservationsFrame,
    Odometry,
    OdometryFrame,
    RobotMessageError,
    SubjectKind,
    decode_frame,
    decode_message,
    encode_message,
)
from tests.test_robot_codec import msg_st


class _Recorder(RadioClient):
    """A radio client that keeps what each read gave it and what it said after the read."""

    def __init__(self) -> None:
        super().__init__(on_lost=self._gone)
        self.reads: list[int] = []  # bytes of each read
        self.said: list[float | None] = []  # ``on_read``'s drained time after each read
        self.lost: list[Exception | None] = []
        self.on_read = self.said.append

    def _received(self, data: bytes) -> None:
        self.reads.append(len(data))

    def _gone(self, exc: Exception | None) -> None:
        self.lost.append(exc)


async def _until(cond, timeout: float = 5.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        await asyncio.sleep(0.005)


def test_a_read_that_empties_the_port_says_when_and_a_full_one_does_not(monkeypatch) -> None:
    """On a real pty opened as the daemon opens a serial port: a read that returns fewer bytes
    than it asked for says the port was empty (the time before that read), so the link needs
    no FIONREAD after it; a full read says nothing (more may wait); every byte arrives."""
    monkeypatch.setattr(ports, "READ_BYTES", 8)  # a full read is 8 bytes

    async def go() -> tuple[_Recorder, float, float, asyncio.BaseTransport]:
        master, slave = os.openpty()
        client = _Recorder()
        try:
            spec = ports.parse_device(os.ttyname(slave))
            transport, _ = await ports.open_port(spec, lambda: client)
            t0 = time.monotonic()
            os.write(master, b"\xfe\x00\x21\x01\x20")  # 5 bytes: one short read
            await _until(lambda: sum(client.reads) == 5)
            transport.pause_reading()  # 20 bytes wait on the port, then are read 8, 8, 4
            os.write(master, bytes(range(20)))
            await asyncio.sleep(0.1)
            transport.resume_reading()
            await _until(lambda: sum(client.reads) == 25)
            t1 = time.monotonic()
            transport.close()
            await _until(lambda: client.lost)
            return client, t0, t1, transport
        finally:
            os.close(master)
            os.close(slave)

    client, t0, t1, transport = asyncio.run(go())
    assert isinstance(transport, ports.PortTransport)
    assert client.reads[1:] == [8, 8, 4], client.reads
    full = [d for n, d in zip(client.reads, client.said, strict=True) if n == 8]
    short = [d for n, d in zip(client.reads, client.said, strict=True) if n < 8]
    assert full == [None, None]
    assert all(d is not None and t0 <= d <= t1 for d in short), (short, t0, t1)
    assert short[-1] > short[0]


class _Asking(_Recorder):
    """A client that awaits an answer (as ``ZnpClient`` does while a request is out)."""

    awaiting_answer = True


def test_after_a_read_that_empties_the_port_the_reader_rests_until_a_write_or_a_tick(
    monkeypatch,
) -> None:
    """A read that emptied the port lets the next frames gather (the loop is not woken for
    each): bytes that come meanwhile wait on the port until the rest ends, which a write (a
    request's answer follows) or ``read_soon`` (the reorder clock's tick) ends at once; a
    client awaiting an answer is read at once."""
    monkeypatch.setattr(ports, "READ_GATHER_S", 30.0)  # a rest that only those can end

    async def go(client: _Recorder) -> tuple[list[int], list[int], list[int], bytes]:
        master, slave = os.openpty()
        try:
            transport, _ = await ports.open_port(
                ports.parse_device(os.ttyname(slave)), lambda: client
            )
            os.write(master, b"12345")
            await _until(lambda: client.reads)
            os.write(master, b"678")  # comes while the reader rests
            await asyncio.sleep(0.2)
            resting = list(client.reads)
            client.read_soon()  # the tick: what waits is read
            await _until(lambda: sum(client.reads) == 8)
            after_tick = list(client.reads)
            os.write(master, b"90")
            await asyncio.sleep(0.2)
            transport.write(b"\xfe")  # a request: its answer must not wait
            await _until(lambda: sum(client.reads) == 10)
            sent = os.read(master, 16)
            transport.close()
            return resting, after_tick, list(client.reads), sent
        finally:
            os.close(master)
            os.close(slave)

    resting, after_tick, after_write, sent = asyncio.run(go(_Recorder()))
    assert resting == [5], resting
    assert after_tick == [5, 3] and after_write == [5, 3, 2] and sent == b"\xfe"
    resting, *_ = asyncio.run(go(_Asking()))
    assert resting == [5, 3], "a client awaiting an answer must not rest"


def test_a_port_that_goes_away_closes_its_transport() -> None:
    """The coordinator unplugged (the pty's other end closed): the read fails, the transport
    closes and the client hears the loss as a serial error, as with pyserial's own read."""

    async def go() -> list[Exception | None]:
        master, slave = os.openpty()
        client = _Recorder()
        try:
            spec = ports.parse_device(os.ttyname(slave))
            await ports.open_port(spec, lambda: client)
            os.write(master, b"\xfe")
            await _until(lambda: client.reads)
            os.close(master)
            await _until(lambda: client.lost)
            return client.lost
        finally:
            os.close(slave)

    lost = asyncio.run(go())
    assert len(lost) == 1 and isinstance(lost[0], serial.SerialException), lost


def _values(m: object) -> tuple:
    """A message's values as plain data: its type, header and rows (model or frame)."""
    if isinstance(m, Odometry | OdometryFrame):
        rows = [(s.dt, s.v, s.w) for s in m.samples]
    elif isinstance(m, Observations | ObservationsFrame):
        rows = [(o.subject, o.kind, o.range, o.bearing) for o in m.items]
        assert all(type(o.kind) is SubjectKind for o in m.items)
    else:
        return (m,)
    return (m.type, m.robot_id, m.seq, m.t, rows)


@settings(max_examples=300, deadline=None)
@given(msg_st)
def test_the_pipelines_frames_carry_the_models_values(msg) -> None:
    """Every message the firmware can send decodes, as the pipeline reads it, into the values
    of the validated model it was encoded from: odometry and observations as frames of rows
    (no model built per sample), the others as their models."""
    frame = decode_frame(encode_message(msg))
    if isinstance(msg, Odometry):
        assert isinstance(frame, OdometryFrame)
    elif isinstance(msg, Observations):
        assert isinstance(frame, ObservationsFrame)
    else:
        assert frame == msg
    assert _values(frame) == _values(msg)


EDGES = st.sampled_from([-32768, -32767, -3143, -3142, 0, 3142, 3143, 32767])
ODOM_ITEMS = st.lists(
    st.tuples(st.integers(0, 0xFFFF), EDGES | st.integers(-32768, 32767), EDGES), max_size=11
).map(lambda rows: ("<Hhh", 2, rows))
OBS_ITEMS = st.lists(
    st.tuples(
        st.integers(0, 255),
        st.sampled_from([0, 1, 2]),
        st.sampled_from([0, 65534, 65535]) | st.integers(0, 0xFFFF),
        EDGES | st.integers(-3142, 3142),
    ),
    max_size=11,
).map(lambda rows: ("<BBHh", 3, rows))


@settings(max_examples=400, deadline=None)
@given(
    st.integers(1, 254), st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1), ODOM_ITEMS | OBS_ITEMS
)
def test_a_frame_the_wire_decoder_accepts_passes_the_models_validation(
    robot: int, seq: int, t_ms: int, body: tuple
) -> None:
    """Odometry and observations bodies of items at and beyond their bounds (sentinels,
    decreasing offsets, unknown kinds, bearings past pi, no item): what ``decode_frame``
    accepts validates as the model (the wire checks cover every constraint of the model)
    with the same values; what it refuses, ``decode_message`` refuses with the same error."""
    layout, mtype, rows = body
    raw = struct.pack("<BBBHIB", 1, mtype, robot, seq, t_ms, len(rows))
    raw += b"".join(struct.pack(layout, *r) for r in rows)
    frame, model = decode_frame(raw), decode_message(raw)
    if isinstance(frame, RobotMessageError):
        assert model == frame
        return
    assert isinstance(frame, OdometryFrame | ObservationsFrame)
    validated = type(model).model_validate(
        {"robot_id": frame.robot_id, "seq": frame.seq, "t": frame.t,
         **{k: [r._asdict() for r in getattr(frame, k)]
            for k in ("samples", "items") if hasattr(frame, k)}}
    )  # fmt: skip
    assert _values(validated) == _values(frame) == _values(model)
