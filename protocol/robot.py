"""Robot node radio messages (the firmware contract in ``firmware_spec/SPEC.md``), sans-I/O.

Fixed-point, packed, little-endian. Every message starts with the 9-byte header
``spec_version u8 | msg_type u8 | robot_id u8 | seq u16 | t_ms u32`` and fits in
:data:`MAX_MESSAGE_BYTES` (80) so it travels in one unfragmented APS frame with security on.

Units on the wire: millimetres, milliradians, milliseconds, mm/s, mrad/s. Units in the decoded
pydantic models: metres, radians, seconds (robot clock), m/s, rad/s.

:func:`decode_message` never raises on remote input: it returns a model or a
:class:`RobotMessageError` naming the offending field. :func:`decode_frame` makes the same
checks and gives odometry and observations as frames of rows (:class:`OdometryFrame`,
:class:`ObservationsFrame`), no model per sample: the gateway's pipeline, once per radio frame.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, model_validator

SPEC_VERSION = 1
MAX_MESSAGE_BYTES = 80
HEADER = struct.Struct("<BBBHI")  # version, type, robot_id, seq, t_ms
HELLO = struct.Struct("<HHHBBiih")  # fw, max_range_mm, fov_mrad, odom_hz, flags, start x, y, yaw
STATUS = struct.Struct("<HHHH")  # battery_mv, error_flags, odom_dropped, tx_retries
ODOM_SAMPLE = struct.Struct("<Hhh")  # offset_ms, v_mm_s, w_mrad_s
OBS_ITEM = struct.Struct("<BBHh")  # subject_id, kind, range_mm, bearing_mrad
RANGE_ITEM = struct.Struct("<BBHh")  # subject_id, kind, range_mm, quality (see RangeQuality)
MAX_ODOM_SAMPLES = (MAX_MESSAGE_BYTES - HEADER.size - 1) // ODOM_SAMPLE.size  # 11
MAX_OBSERVATIONS = (MAX_MESSAGE_BYTES - HEADER.size - 1) // OBS_ITEM.size  # 11
MAX_RANGES = (MAX_MESSAGE_BYTES - HEADER.size - 2) // RANGE_ITEM.size  # 11
MAX_SIGMA_MM = 32767  # a range sigma is 1..32767 mm
MIN_RSSI_CDBM, MAX_RSSI_CDBM = -15000, 3000  # RSSI -150.00 .. +30.00 dBm, in 0.01 dBm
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
    RANGES = 5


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


class RangeQuality(enum.IntEnum):
    """What the items' ``quality`` field of a ranges message holds (one kind per message)."""

    NONE = 0  # nothing: the gateway's configured range noise applies
    SIGMA = 1  # the range's standard deviation, mm (1..32767)
    RSSI = 2  # the received signal strength the range was derived from, 0.01 dBm


class RangeItem(BaseModel):
    """One range-only reading: the distance to a landmark (anchor) or robot, no bearing."""

    model_config = _frozen
    subject: int = Field(ge=0, le=255)
    kind: SubjectKind
    range: float = Field(ge=0, le=65.534, description="metres")
    sigma: float | None = Field(None, ge=0.001, le=32.767, description="range std, metres")
    rssi: float | None = Field(None, ge=-150.0, le=30.0, description="RSSI, dBm")

    @model_validator(mode="after")
    def _one_quality(self) -> RangeItem:
        if self.sigma is not None and self.rssi is not None:
            raise ValueError("a range item carries a sigma or an RSSI, not both")
        return self

    @property
    def quality(self) -> RangeQuality:
        if self.sigma is not None:
            return RangeQuality.SIGMA
        return RangeQuality.NONE if self.rssi is None else RangeQuality.RSSI


class Ranges(Header):
    """A range-only sensor frame (type 5): every item shares the header time and one quality
    kind (all with a sigma, all with an RSSI, or none)."""

    type: Literal["ranges"] = "ranges"
    items: list[RangeItem] = Field(min_length=1, max_length=MAX_RANGES)

    @model_validator(mode="after")
    def _same_quality(self) -> Ranges:
        if len({o.quality for o in self.items}) > 1:
            raise ValueError("the items of one ranges message share one quality kind")
        return self

    @property
    def quality(self) -> RangeQuality:
        return self.items[0].quality


class Status(Header):
    type: Literal["status"] = "status"
    battery_mv: int = Field(ge=0, le=0xFFFF)
    error_flags: int = Field(ge=0, le=0xFFFF)
    odom_dropped: int = Field(ge=0, le=0xFFFF)
    tx_retries: int = Field(ge=0, le=0xFFFF)


RobotMessage = Hello | Odometry | Observations | Status | Ranges


class OdomRow(NamedTuple):
    """One odometry sample as the wire decoder reads it: ``dt`` s after the header time,
    forward speed ``v`` m/s, turn rate ``w`` rad/s (the fields of :class:`OdomSample`)."""

    dt: float
    v: float
    w: float


class ObsRow(NamedTuple):
    """One observation as the wire decoder reads it: ``subject`` id, its ``kind``, ``range``
    m, ``bearing`` rad, body frame, CCW + (the fields of :class:`Observation`)."""

    subject: int
    kind: SubjectKind
    range: float
    bearing: float


@dataclass(frozen=True, slots=True)
class OdometryFrame:
    """An odometry message as :func:`decode_frame` gives it: the values of :class:`Odometry`,
    its samples as rows, no model built per sample. Every constraint of the model holds (the
    wire decoder checks them all); :meth:`model` builds the validated model."""

    robot_id: int
    seq: int
    t: float  # robot clock, s
    samples: tuple[OdomRow, ...]
    type: ClassVar[str] = "odometry"

    def model(self) -> Odometry:
        samples = [s._asdict() for s in self.samples]
        return Odometry(robot_id=self.robot_id, seq=self.seq, t=self.t, samples=samples)


@dataclass(frozen=True, slots=True)
class ObservationsFrame:
    """An observations message as :func:`decode_frame` gives it: the values of
    :class:`Observations`, its items as rows (see :class:`OdometryFrame`)."""

    robot_id: int
    seq: int
    t: float  # robot clock, s
    items: tuple[ObsRow, ...]
    type: ClassVar[str] = "observations"

    def model(self) -> Observations:
        items = [o._asdict() for o in self.items]
        return Observations(robot_id=self.robot_id, seq=self.seq, t=self.t, items=items)


WireMessage = Hello | OdometryFrame | ObservationsFrame | Status | Ranges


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
    mtype, body = _ENCODERS[type(msg)]
    t_ms = _round(msg.t, 1000, "t", 0, 0xFFFFFFFF)
    head = HEADER.pack(SPEC_VERSION, mtype, msg.robot_id, msg.seq, t_ms)
    return head + body(msg)


def _hello_bytes(msg: Hello) -> bytes:
    return HELLO.pack(
        msg.fw_version,
        _round(msg.max_range_m, 1000, "max_range_m", 0, INVALID_RANGE_MM - 1),
        _round(msg.fov_rad, 1000, "fov_rad", 0, 6283),
        msg.odom_rate_hz,
        msg.flags,
        *_start_pose(msg.start_pose),
    )


def _odometry_bytes(msg: Odometry) -> bytes:
    out = bytearray([len(msg.samples)])
    for s in msg.samples:
        out += ODOM_SAMPLE.pack(
            _round(s.dt, 1000, "dt", 0, 0xFFFF),
            _round(s.v, 1000, "v", -32767, 32767),
            _round(s.w, 1000, "w", -32767, 32767),
        )
    return bytes(out)


def _observations_bytes(msg: Observations) -> bytes:
    out = bytearray([len(msg.items)])
    for o in msg.items:
        out += OBS_ITEM.pack(
            o.subject,
            int(o.kind),
            _round(o.range, 1000, "range", 0, INVALID_RANGE_MM - 1),
            _round(o.bearing, 1000, "bearing", -MAX_BEARING_MRAD, MAX_BEARING_MRAD),
        )
    return bytes(out)


def _ranges_bytes(msg: Ranges) -> bytes:
    quality = msg.quality
    out = bytearray([len(msg.items), int(quality)])
    for o in msg.items:
        out += RANGE_ITEM.pack(
            o.subject,
            int(o.kind),
            _round(o.range, 1000, "range", 0, INVALID_RANGE_MM - 1),
            _quality_value(o, quality),
        )
    return bytes(out)


def _quality_value(o: RangeItem, quality: RangeQuality) -> int:
    if quality == RangeQuality.SIGMA:
        return _round(o.sigma or 0.0, 1000, "sigma", 1, MAX_SIGMA_MM)
    if quality == RangeQuality.RSSI:
        return _round(o.rssi or 0.0, 100, "rssi", MIN_RSSI_CDBM, MAX_RSSI_CDBM)
    return 0


def _status_bytes(msg: Status) -> bytes:
    return STATUS.pack(msg.battery_mv, msg.error_flags, msg.odom_dropped, msg.tx_retries)


def _start_pose(p: tuple[float, float, float] | None) -> tuple[int, int, int]:
    if p is None:
        return INVALID_I32, INVALID_I32, INVALID_I16
    return (
        _round(p[0], 1000, "start_x", -(2**31) + 1, 2**31 - 1),
        _round(p[1], 1000, "start_y", -(2**31) + 1, 2**31 - 1),
        _round(p[2], 1000, "start_yaw", -MAX_BEARING_MRAD, MAX_BEARING_MRAD),
    )


def decode_message(data: bytes) -> RobotMessage | RobotMessageError:
    """Decode one AF payload into its model. Never raises for bad input: returns a
    RobotMessageError."""
    msg = decode_frame(data)
    return msg.model() if isinstance(msg, OdometryFrame | ObservationsFrame) else msg


def decode_frame(data: bytes) -> WireMessage | RobotMessageError:
    """Decode one AF payload as :func:`decode_message` does (the same checks, values and
    errors), odometry and observations as frames of rows (:class:`OdometryFrame`,
    :class:`ObservationsFrame`): the gateway's pipeline, once per radio frame."""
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


def _decode(data: bytes) -> WireMessage:
    if len(data) > MAX_MESSAGE_BYTES:
        raise _Invalid("length", f"{len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    _need(data, HEADER.size, "header")
    version, mtype, robot_id, seq, t_ms = HEADER.unpack_from(data)
    if version != SPEC_VERSION:
        raise _Invalid("spec_version", f"unsupported version {version} (gateway speaks 1)")
    if not MIN_ROBOT_ID <= robot_id <= MAX_ROBOT_ID:
        raise _Invalid("robot_id", f"{robot_id} is reserved")
    body_decoder = _DECODERS.get(mtype)
    if body_decoder is None:
        raise _Invalid("msg_type", f"unknown message type {mtype}")
    return body_decoder(data[HEADER.size :], (robot_id, seq, t_ms / 1000))


def _hello(body: bytes, head: tuple[int, int, float]) -> Hello:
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
        **_head(head),
        fw_version=fw,
        max_range_m=rng / 1000,
        fov_rad=fov / 1000,
        odom_rate_hz=rate,
        flags=flags,
        start_pose=start,
    )


def _head(head: tuple[int, int, float]) -> dict[str, Any]:
    return {"robot_id": head[0], "seq": head[1], "t": head[2]}


def _odometry(body: bytes, head: tuple[int, int, float]) -> OdometryFrame:
    """The samples: an offset u16 ms (0..65.535 s), v and w i16 mm/s, mrad/s (|.| <= 32.767
    once the sentinel is refused): every bound of :class:`OdomSample` holds by the layout."""
    _count(body, 1, MAX_ODOM_SAMPLES, ODOM_SAMPLE.size, "samples")
    samples = []
    last = -1
    row = tuple.__new__  # a NamedTuple's own __new__ is a Python call; this is the C one
    for i, (off, v, w) in enumerate(ODOM_SAMPLE.iter_unpack(body[1:])):
        if v == INVALID_I16:
            raise _Invalid(f"samples[{i}].v", "invalid value (NaN sentinel)")
        if w == INVALID_I16:
            raise _Invalid(f"samples[{i}].w", "invalid value (NaN sentinel)")
        if off < last:
            raise _Invalid(f"samples[{i}].offset_ms", "offsets must not decrease")
        last = off
        samples.append(row(OdomRow, (off / 1000, v / 1000, w / 1000)))
    return OdometryFrame(*head, tuple(samples))


def _subject(i: int, kind: int, rng: int) -> None:
    if kind not in (0, 1):
        raise _Invalid(f"items[{i}].kind", f"unknown kind {kind}")
    if rng == INVALID_RANGE_MM:
        raise _Invalid(f"items[{i}].range_mm", "invalid value 0xFFFF")


def _observations(body: bytes, head: tuple[int, int, float]) -> ObservationsFrame:
    """Subject u8, kind 0/1, range u16 mm (0xFFFF refused), bearing |.| <= 3142 mrad: every
    bound of :class:`Observation` holds once checked here."""
    _count(body, 1, MAX_OBSERVATIONS, OBS_ITEM.size, "items")
    items = []
    row = tuple.__new__
    for i, (subject, kind, rng, bearing) in enumerate(OBS_ITEM.iter_unpack(body[1:])):
        _subject(i, kind, rng)
        if bearing == INVALID_I16:
            raise _Invalid(f"items[{i}].bearing_mrad", "invalid value (NaN sentinel)")
        if abs(bearing) > MAX_BEARING_MRAD:
            raise _Invalid(f"items[{i}].bearing_mrad", f"{bearing} outside [-3142, 3142]")
        items.append(row(ObsRow, (subject, _KINDS[kind], rng / 1000, bearing / 1000)))
    return ObservationsFrame(*head, tuple(items))


def _ranges(body: bytes, head: tuple[int, int, float]) -> Ranges:
    _count(body, 2, MAX_RANGES, RANGE_ITEM.size, "items")
    if body[1] not in RangeQuality.__members__.values():
        raise _Invalid("quality_kind", f"unknown quality kind {body[1]}")
    quality = RangeQuality(body[1])
    items = []
    for i, (subject, kind, rng, value) in enumerate(RANGE_ITEM.iter_unpack(body[2:])):
        _subject(i, kind, rng)
        items.append(
            RangeItem(
                subject=subject,
                kind=SubjectKind(kind),
                range=rng / 1000,
                **_quality_fields(i, quality, value),
            )
        )
    return Ranges(**_head(head), items=items)


def _quality_fields(i: int, quality: RangeQuality, value: int) -> dict[str, float]:
    """An item's quality value (wire units) as the model's fields, checked for ``quality``."""
    if quality == RangeQuality.SIGMA:
        if value < 1:
            raise _Invalid(f"items[{i}].quality", f"range sigma {value} mm must be >= 1")
        return {"sigma": value / 1000}
    if quality == RangeQuality.RSSI:
        if not MIN_RSSI_CDBM <= value <= MAX_RSSI_CDBM:
            raise _Invalid(f"items[{i}].quality", f"RSSI {value / 100} dBm outside [-150, 30] dBm")
        return {"rssi": value / 100}
    if value != 0:
        raise _Invalid(f"items[{i}].quality", f"{value}: must be 0 with quality kind 0 (none)")
    return {}


def _status(body: bytes, head: tuple[int, int, float]) -> Status:
    _exact(body, STATUS.size, "status")
    bat, err, dropped, retries = STATUS.unpack(body)
    return Status(
        **_head(head), battery_mv=bat, error_flags=err, odom_dropped=dropped, tx_retries=retries
    )


# The message table: wire type -> body decoder, model -> (wire type, body encoder).
_KINDS = (SubjectKind.LANDMARK, SubjectKind.ROBOT)  # a checked kind byte -> its enum
_DECODERS: dict[int, Callable[[bytes, tuple[int, int, float]], WireMessage]] = {
    MsgType.HELLO: _hello,
    MsgType.ODOMETRY: _odometry,
    MsgType.OBSERVATIONS: _observations,
    MsgType.STATUS: _status,
    MsgType.RANGES: _ranges,
}
_ENCODERS: dict[type, tuple[MsgType, Callable[[Any], bytes]]] = {
    Hello: (MsgType.HELLO, _hello_bytes),
    Odometry: (MsgType.ODOMETRY, _odometry_bytes),
    Observations: (MsgType.OBSERVATIONS, _observations_bytes),
    Status: (MsgType.STATUS, _status_bytes),
    Ranges: (MsgType.RANGES, _ranges_bytes),
}


def _exact(body: bytes, size: int, field: str) -> None:
    _need(body, size, field)
    if len(body) > size:
        raise _Invalid(field, f"{len(body) - size} trailing bytes")


def _count(body: bytes, head_size: int, max_n: int, item_size: int, field: str) -> int:
    """A counted body: ``count`` (1..max_n) first, ``head_size`` bytes, then the items."""
    _need(body, 1, f"{field}.count")
    n = body[0]
    if n == 0:
        raise _Invalid(f"{field}.count", "must be at least 1")
    if n > max_n:
        raise _Invalid(f"{field}.count", f"{n} exceeds {max_n}")
    _need(body, head_size, field)
    _exact(body[head_size:], n * item_size, field)
    return n


# Where robot messages travel (SPEC.md section 2): a private profile, a manufacturer cluster.
ZIGLOC_ENDPOINT = 0x0A
ZIGLOC_PROFILE_ID = 0xC25D
ZIGLOC_DEVICE_ID = 0x0001
ZIGLOC_CLUSTER_ID = 0xFC10
