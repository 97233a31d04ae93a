"""Robot node radio messages (the firmware contract in ``firmware_spec/SPEC.md``), sans-I/O.

Fixed-point, packed, little-endian. Every message starts with the 9-byte header
``spec_version u8 | msg_type u8 | robot_id u8 | seq u16 | t_ms u32`` and fits in
:data:`MAX_MESSAGE_BYTES` (80) so it travels in one unfragmented APS frame with security on.

Units on the wire: millimetres, milliradians, milliseconds, mm/s, mrad/s. Units in the decoded
pydantic models: metres, radians, seconds (robot clock), m/s, rad/s.

:func:`decode_message` never raises on remote input: it returns a model or a
:class:`RobotMessageError` naming the offending field.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

SPEC_VERSION = 1
MAX_MESSAGE_BYTES = 80
HEADER = struct.Struct("<BBBHI")  # version, type, robot_id, seq, t_ms
HELLO = struct.Struct("<HHHBBiih")  # fw, max_range_mm, fov_mrad, odom_hz, flags, start x, y, yaw
STATUS = struct.Struct("<HHHH")  # battery_mv, error_flags, odom_dropped, tx_retries
ODOM_SAMPLE = struct.Struct("<Hhh")  # offset_ms, v_mm_s, w_mrad_s
OBS_ITEM = struct.Struct("<BBHh")  # subject_id, kind, range_mm, bearing_mrad
MAX_ODOM_SAMPLES = (MAX_MESSAGE_BYTES - HEADER.size - 1) // ODOM_SAMPLE.size  # 11
MAX_OBSERVATIONS = (MAX_MESSAGE_BYTES - HEADER.size - 1) // OBS_ITEM.size  # 11
INVALID_I16 = -32768  # "no value" (NaN) sentinel for signed fields
INVALID_RANGE_MM = 0xFFFF
INVALID_I32 = -(2**31)  # "unknown" start position
MAX_BEARING_MRAD = 3142  # |bearing| <= pi, rounded up
MIN_ROBOT_ID, MAX_ROBOT_ID = 1, 254


class MsgType(enum.IntEnum):
    HELLO = 1
    ODOMETRY = 2
    OBSERVATIONS = 3
    STATUS = 4


class SubjectKind(enum.IntEnum):
    LANDMARK = 0
    ROBOT = 1


_frozen = ConfigDict(frozen=True, extra="forbid")
RobotId = Annotated[int, Field(ge=MIN_ROBOT_ID, le=MAX_ROBOT_ID)]


class Header(BaseModel):
    model_config = _frozen
    robot_id: RobotId
    seq: int = Field(ge=0, le=0xFFFF)
    t: float = Field(ge=0, description="robot clock, seconds (ms resolution, wraps at 2^32 ms)")


class Hello(Header):
    type: Literal["hello"] = "hello"
    fw_version: int = Field(ge=0, le=0xFFFF, description="major << 8 | minor")
    max_range_m: float = Field(ge=0, le=65.534)
    fov_rad: float = Field(ge=0, le=6.283)
    odom_rate_hz: int = Field(ge=0, le=255)
    flags: int = Field(default=0, ge=0, le=255)
    start_pose: tuple[float, float, float] | None = Field(
        None, description="where the operator placed the robot: x m, y m, yaw rad (world frame)"
    )


class OdomSample(BaseModel):
    model_config = _frozen
    dt: float = Field(ge=0, le=65.535, description="s after the header time")
    v: float = Field(ge=-32.767, le=32.767, description="forward speed, m/s")
    w: float = Field(ge=-32.767, le=32.767, description="turn rate, rad/s")


class Odometry(Header):
    type: Literal["odometry"] = "odometry"
    samples: list[OdomSample] = Field(min_length=1, max_length=MAX_ODOM_SAMPLES)


class Observation(BaseModel):
    model_config = _frozen
    subject: int = Field(ge=0, le=255)
    kind: SubjectKind
    range: float = Field(ge=0, le=65.534, description="metres")
    bearing: float = Field(ge=-3.142, le=3.142, description="radians, body frame, CCW +")


class Observations(Header):
    type: Literal["observations"] = "observations"
    items: list[Observation] = Field(min_length=1, max_length=MAX_OBSERVATIONS)


class Status(Header):
    type: Literal["status"] = "status"
    battery_mv: int = Field(ge=0, le=0xFFFF)
    error_flags: int = Field(ge=0, le=0xFFFF)
    odom_dropped: int = Field(ge=0, le=0xFFFF)
    tx_retries: int = Field(ge=0, le=0xFFFF)


RobotMessage = Hello | Odometry | Observations | Status


@dataclass(frozen=True, slots=True)
class RobotMessageError:
    """Why a payload is not a valid robot message: ``field`` names the offending field."""

    field: str
    reason: str

    def __str__(self) -> str:
        return f"{self.field}: {self.reason}"


class RobotEncodeError(ValueError):
    """Local error: a value cannot be represented on the wire."""


def _round(x: float, scale: float, field: str, lo: int, hi: int) -> int:
    if not math.isfinite(x):
        raise RobotEncodeError(f"{field} is not finite: {x}")
    v = round(x * scale)
    if not lo <= v <= hi:
        raise RobotEncodeError(f"{field} out of range: {x}")
    return v


def encode_message(msg: RobotMessage) -> bytes:
    """Encode a validated message; rounding is to nearest (ties to even)."""
    types = {Hello: MsgType.HELLO, Odometry: MsgType.ODOMETRY}
    types |= {Observations: MsgType.OBSERVATIONS, Status: MsgType.STATUS}
    t_ms = _round(msg.t, 1000, "t", 0, 0xFFFFFFFF)
    out = bytearray(HEADER.pack(SPEC_VERSION, types[type(msg)], msg.robot_id, msg.seq, t_ms))
    if isinstance(msg, Hello):
        out += HELLO.pack(
            msg.fw_version,
            _round(msg.max_range_m, 1000, "max_range_m", 0, INVALID_RANGE_MM - 1),
            _round(msg.fov_rad, 1000, "fov_rad", 0, 6283),
            msg.odom_rate_hz,
            msg.flags,
            *_start_pose(msg.start_pose),
        )
    elif isinstance(msg, Odometry):
        out.append(len(msg.samples))
        for s in msg.samples:
            out += ODOM_SAMPLE.pack(
                _round(s.dt, 1000, "dt", 0, 0xFFFF),
                _round(s.v, 1000, "v", -32767, 32767),
                _round(s.w, 1000, "w", -32767, 32767),
            )
    elif isinstance(msg, Observations):
        out.append(len(msg.items))
        for o in msg.items:
            out += OBS_ITEM.pack(
                o.subject,
                int(o.kind),
                _round(o.range, 1000, "range", 0, INVALID_RANGE_MM - 1),
                _round(o.bearing, 1000, "bearing", -MAX_BEARING_MRAD, MAX_BEARING_MRAD),
            )
    else:
        out += STATUS.pack(msg.battery_mv, msg.error_flags, msg.odom_dropped, msg.tx_retries)
    return bytes(out)


def _start_pose(p: tuple[float, float, float] | None) -> tuple[int, int, int]:
    if p is None:
        return INVALID_I32, INVALID_I32, INVALID_I16
    return (
        _round(p[0], 1000, "start_x", -(2**31) + 1, 2**31 - 1),
        _round(p[1], 1000, "start_y", -(2**31) + 1, 2**31 - 1),
        _round(p[2], 1000, "start_yaw", -MAX_BEARING_MRAD, MAX_BEARING_MRAD),
    )


def decode_message(data: bytes) -> RobotMessage | RobotMessageError:
    """Decode one AF payload. Never raises for bad input: returns a RobotMessageError."""
    try:
        return _decode(bytes(data))
    except _Invalid as exc:
        return RobotMessageError(exc.field, exc.reason)


class _Invalid(Exception):
    def __init__(self, field: str, reason: str) -> None:
        super().__init__(field, reason)
        self.field, self.reason = field, reason


def _need(data: bytes, size: int, field: str) -> None:
    if len(data) < size:
        raise _Invalid(field, f"truncated: need {size} bytes, have {len(data)}")


def _decode(data: bytes) -> RobotMessage:
    if len(data) > MAX_MESSAGE_BYTES:
        raise _Invalid("length", f"{len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    _need(data, HEADER.size, "header")
    version, mtype, robot_id, seq, t_ms = HEADER.unpack_from(data)
    if version != SPEC_VERSION:
        raise _Invalid("spec_version", f"unsupported version {version} (gateway speaks 1)")
    if not MIN_ROBOT_ID <= robot_id <= MAX_ROBOT_ID:
        raise _Invalid("robot_id", f"{robot_id} is reserved")
    head = {"robot_id": robot_id, "seq": seq, "t": t_ms / 1000}
    body = data[HEADER.size :]
    if mtype == MsgType.HELLO:
        _exact(body, HELLO.size, "hello")
        fw, rng, fov, rate, flags, sx, sy, syaw = HELLO.unpack(body)
        if rng == INVALID_RANGE_MM:
            raise _Invalid("max_range_mm", "invalid value 0xFFFF")
        if fov > 6283:
            raise _Invalid("fov_mrad", f"{fov} exceeds 2*pi")
        unknown = (sx == INVALID_I32, sy == INVALID_I32, syaw == INVALID_I16)
        if any(unknown) and not all(unknown):
            raise _Invalid("start_pose", "partly unknown: all three or none must be the sentinel")
        if not any(unknown) and abs(syaw) > MAX_BEARING_MRAD:
            raise _Invalid("start_yaw_mrad", f"{syaw} outside [-3142, 3142]")
        start = None if all(unknown) else (sx / 1000, sy / 1000, syaw / 1000)
        return Hello(
            **head,
            fw_version=fw,
            max_range_m=rng / 1000,
            fov_rad=fov / 1000,
            odom_rate_hz=rate,
            flags=flags,
            start_pose=start,
        )
    if mtype == MsgType.ODOMETRY:
        n = _count(body, MAX_ODOM_SAMPLES, ODOM_SAMPLE.size, "samples")
        samples = []
        last = -1
        for i, (off, v, w) in enumerate(ODOM_SAMPLE.iter_unpack(body[1:])):
            if v == INVALID_I16:
                raise _Invalid(f"samples[{i}].v", "invalid value (NaN sentinel)")
            if w == INVALID_I16:
                raise _Invalid(f"samples[{i}].w", "invalid value (NaN sentinel)")
            if off < last:
                raise _Invalid(f"samples[{i}].offset_ms", "offsets must not decrease")
            last = off
            samples.append(OdomSample(dt=off / 1000, v=v / 1000, w=w / 1000))
        assert len(samples) == n
        return Odometry(**head, samples=samples)
    if mtype == MsgType.OBSERVATIONS:
        _count(body, MAX_OBSERVATIONS, OBS_ITEM.size, "items")
        items = []
        for i, (subject, kind, rng, bearing) in enumerate(OBS_ITEM.iter_unpack(body[1:])):
            if kind not in (0, 1):
                raise _Invalid(f"items[{i}].kind", f"unknown kind {kind}")
            if rng == INVALID_RANGE_MM:
                raise _Invalid(f"items[{i}].range_mm", "invalid value 0xFFFF")
            if bearing == INVALID_I16:
                raise _Invalid(f"items[{i}].bearing_mrad", "invalid value (NaN sentinel)")
            if abs(bearing) > MAX_BEARING_MRAD:
                raise _Invalid(f"items[{i}].bearing_mrad", f"{bearing} outside [-3142, 3142]")
            items.append(
                Observation(
                    subject=subject,
                    kind=SubjectKind(kind),
                    range=rng / 1000,
                    bearing=bearing / 1000,
                )
            )
        return Observations(**head, items=items)
    if mtype == MsgType.STATUS:
        _exact(body, STATUS.size, "status")
        bat, err, dropped, retries = STATUS.unpack(body)
        return Status(
            **head, battery_mv=bat, error_flags=err, odom_dropped=dropped, tx_retries=retries
        )
    raise _Invalid("msg_type", f"unknown message type {mtype}")


def _exact(body: bytes, size: int, field: str) -> None:
    _need(body, size, field)
    if len(body) > size:
        raise _Invalid(field, f"{len(body) - size} trailing bytes")


def _count(body: bytes, max_n: int, item_size: int, field: str) -> int:
    _need(body, 1, f"{field}.count")
    n = body[0]
    if n == 0:
        raise _Invalid(f"{field}.count", "must be at least 1")
    if n > max_n:
        raise _Invalid(f"{field}.count", f"{n} exceeds {max_n}")
    _exact(body[1:], n * item_size, field)
    return n


# Where robot messages travel (SPEC.md section 2): a private profile, a manufacturer cluster.
ZIGLOC_ENDPOINT = 0x0A
ZIGLOC_PROFILE_ID = 0xC25D
ZIGLOC_DEVICE_ID = 0x0001
ZIGLOC_CLUSTER_ID = 0xFC10
