"""ZNP (TI MT over UART) framing: ``FE | LEN | CMD0 | CMD1 | DATA | FCS``, sans-I/O.

:class:`FrameParser` turns byte chunks into :class:`Frame` objects. It never raises on input and
never reads a clock: the caller stamps each chunk with ``now`` (monotonic seconds) and calls
:meth:`FrameParser.expire` on a timer, so a partial frame followed by silence (a stray FE and a
plausible length) can be abandoned after :data:`PARTIAL_FRAME_TIMEOUT_S` of silence.

Silence is judged only by ``expire``, never when bytes arrive: a reader that was late (a busy
event loop) hands over the rest of a frame long after its start, and that rest completes the
frame. ``expire`` abandons a partial only on its second call that finds no bytes for the timeout,
with no bytes in between: the first call may run before the reader had its turn at bytes already
waiting in the port.

Resynchronisation follows zigpy-znp: on a bad start byte, a length over 250 or a bad FCS, the
parser restarts its search for SOF at the byte *after* the failed start, never past the claimed
length (skipping the claimed length lost an SRSP plus confirm in zigbee2mqtt#26015).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from protocol.commands import LAYOUTS, CommandDef, CommandType, Subsystem
from protocol.wire import PayloadError

SOF = 0xFE
MAX_PAYLOAD = 250
# A whole 255-byte frame takes ~22 ms at 115200 baud; 100 ms of mid-frame silence means the
# "frame" was a stray FE plus a plausible length. Shorter risks cutting frames on a loaded USB
# serial adapter; longer delays the frames that follow the junk.
PARTIAL_FRAME_TIMEOUT_S = 0.1


# Fold widths (bits) and masks for XOR-folding an integer of up to 256 bytes down to one byte.
_FOLDS = tuple((w, (1 << w) - 1) for w in (1024, 512, 256, 128, 64, 32, 16, 8))


def fcs(data: bytes | bytearray | memoryview) -> int:
    """XOR of all bytes (the MT frame check sequence over LEN, CMD0, CMD1, DATA).

    The bytes are read as one integer and XOR-folded in halves: a few big-integer operations
    instead of a Python loop over bytes.
    """
    x = int.from_bytes(data, "little")
    bits = x.bit_length()
    for w, mask in _FOLDS:
        if bits > w:
            x = (x >> w) ^ (x & mask)
            bits = w
    return x


@dataclass(frozen=True, slots=True)
class Decoded:
    """A frame's meaning from the command table, or why it has none (``error``)."""

    command: CommandDef | None
    fields: dict[str, Any] | None
    is_response: bool = False
    error: str | None = None


class Frame:
    """One MT frame. ``payload`` is the DATA field; ``decode()`` reads the command table."""

    __slots__ = ("cmd0", "cmd1", "payload")

    def __init__(self, cmd0: int, cmd1: int, payload: bytes = b"") -> None:
        if len(payload) > MAX_PAYLOAD:
            raise ValueError(f"payload {len(payload)} B exceeds {MAX_PAYLOAD}")
        self.cmd0 = cmd0
        self.cmd1 = cmd1
        self.payload = bytes(payload)

    def __repr__(self) -> str:
        return f"Frame({self.name}, {self.payload.hex()})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Frame) and (self.cmd0, self.cmd1, self.payload) == (
            other.cmd0,
            other.cmd1,
            other.payload,
        )

    def __hash__(self) -> int:
        return hash((self.cmd0, self.cmd1, self.payload))

    @property
    def type(self) -> CommandType:
        return CommandType(self.cmd0 >> 5)

    @property
    def subsystem(self) -> Subsystem | int:
        try:
            return Subsystem(self.cmd0 & 0x1F)
        except ValueError:
            return self.cmd0 & 0x1F

    @property
    def command(self) -> CommandDef | None:
        layout = LAYOUTS.get((self.cmd0, self.cmd1))
        return layout.command if layout else None

    @property
    def name(self) -> str:
        layout = LAYOUTS.get((self.cmd0, self.cmd1))
        if layout is not None:
            return layout.command.full_name
        c = self.command
        sub = self.subsystem
        sub_name = sub.name if isinstance(sub, Subsystem) else f"0x{sub:02x}"
        return c.full_name if c else f"{self.type.name}:{sub_name}:0x{self.cmd1:02x}"

    def decode(self) -> Decoded:
        """Decode fields by the table; unknown or misfitting payloads give ``error``, no raise."""
        layout = LAYOUTS.get((self.cmd0, self.cmd1))
        if layout is None:
            return Decoded(None, None, error="unknown command")
        try:
            values = layout.decode(self.payload)
        except PayloadError as exc:
            return Decoded(layout.command, None, layout.is_response, f"bad payload: {exc}")
        return Decoded(layout.command, values, layout.is_response)

    def to_bytes(self) -> bytes:
        body = bytes((len(self.payload), self.cmd0, self.cmd1)) + self.payload
        return bytes((SOF,)) + body + bytes((fcs(body),))


def encode_frame(cmd0: int, cmd1: int, payload: bytes = b"") -> bytes:
    """Bytes of one frame."""
    return Frame(cmd0, cmd1, payload).to_bytes()


DROP_REASONS = ("bad_fcs", "bad_length", "skipped_bytes", "stale_partial")


class FrameParser:
    """Streaming, lossless-resync frame parser. ``feed(chunk, now) -> list[Frame]``."""

    def __init__(self, partial_timeout_s: float = PARTIAL_FRAME_TIMEOUT_S) -> None:
        self._buf = bytearray()
        self._bytes_at: float | None = None  # ``now`` of the last chunk fed
        self._overdue = False  # an expire() found the held bytes silent past the timeout
        self.partial_timeout_s = partial_timeout_s
        self.frames = 0
        self.bad_fcs = 0
        self.bad_length = 0
        self.skipped_bytes = 0
        self.stale_partial = 0

    @property
    def counters(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "bad_fcs": self.bad_fcs,
            "bad_length": self.bad_length,
            "skipped_bytes": self.skipped_bytes,
            "stale_partial": self.stale_partial,
        }

    @property
    def pending(self) -> int:
        """Bytes held for an incomplete frame."""
        return len(self._buf)

    def feed(self, chunk: bytes, now: float | None = None) -> list[Frame]:
        """Add bytes received at ``now``; return the complete frames. Never abandons a partial
        frame: the chunk may be its rest."""
        if chunk:
            self._overdue = False
            if now is not None:
                self._bytes_at = now
        self._buf += chunk
        return self._scan()

    def expire(self, now: float) -> list[Frame]:
        """Abandon held bytes silent for the timeout, on the second such call with no bytes fed
        in between (the first only marks them); return the frames found after them."""
        if not self._buf or self._bytes_at is None:
            return []
        if now - self._bytes_at < self.partial_timeout_s:
            return []
        if not self._overdue:
            self._overdue = True
            return []
        # The held bytes start with SOF: drop it and resync from the byte after it, until what
        # is left holds no partial frame (all of it came before the silence).
        out: list[Frame] = []
        while self._buf:
            self.stale_partial += 1
            del self._buf[:1]
            out += self._scan()
        self._overdue = False
        return out

    def _scan(self) -> list[Frame]:
        buf = self._buf
        n = len(buf)
        pos = 0
        out: list[Frame] = []
        find = buf.find
        new = object.__new__
        check = fcs
        while pos < n:
            if buf[pos] != SOF:
                j = find(b"\xfe", pos)
                if j < 0:
                    self.skipped_bytes += n - pos
                    pos = n
                    break
                self.skipped_bytes += j - pos
                pos = j
            if n - pos < 2:
                break
            length = buf[pos + 1]
            if length > MAX_PAYLOAD:
                self.bad_length += 1
                pos += 1
                continue
            end = pos + length + 5
            if end > n:
                break
            if check(buf[pos + 1 : end]):  # XOR over LEN..FCS is 0 for a good frame
                self.bad_fcs += 1
                pos += 1
                continue
            f = new(Frame)
            f.cmd0 = buf[pos + 2]
            f.cmd1 = buf[pos + 3]
            f.payload = bytes(buf[pos + 4 : end - 1])
            out.append(f)
            pos = end
        if pos:
            del buf[:pos]
        self.frames += len(out)
        return out
