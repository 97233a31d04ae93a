"""The C firmware codec (``firmware_spec/c/``) against the specification and the gateway:

- ``make test`` there: every valid vector encodes to its hex and decodes back, every invalid
  vector is rejected with its field, and the example node loop (batching, splitting, sequence
  and clock wrap) sends only messages that decode; gcc with -Werror and ASan/UBSan.
- The randomized cross-check: generated messages (wire units); the C codec (through
  ``zl_cli``) encodes them and the Python codec decodes and re-encodes them byte for byte, the
  Python codec encodes them and the C codec decodes them; mutated bytes are judged the same by
  both (accepted with the same fields, or rejected with the same field). One generator:
  hypothesis searches and shrinks 1000 each way, a seeded generator sends 10 000 each way.
- The 8051 proof: SDCC builds the codec and the example for the CC2530's core, and the codec,
  run in the s51 simulator, encodes and decodes the worst-case messages in bounded stack.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.robot import (
    Hello,
    Observation,
    Observations,
    Odometry,
    OdomSample,
    RangeItem,
    Ranges,
    RobotMessageError,
    Status,
    SubjectKind,
    decode_message,
    encode_message,
)
from tests.conftest import ROOT

C_DIR = ROOT / "firmware_spec" / "c"
SEARCH_BATCH = 40  # messages per hypothesis example (25 examples: 1000 searched, shrunk on failure)
BULK = 10_000  # seeded messages each way, and as many mutated


def make(*targets: str) -> str:
    p = subprocess.run(
        ["make", "-s", "-C", str(C_DIR), *targets], capture_output=True, text=True, timeout=300
    )
    assert p.returncode == 0, p.stdout + p.stderr
    return p.stdout


class CCodec:
    """The C codec behind ``zl_cli``'s line protocol, one process for the whole test."""

    def __init__(self) -> None:
        make("cli")
        self.p = subprocess.Popen(
            [str(C_DIR / "build" / "zl_cli")],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )

    def ask(self, lines: list[str], chunk: int = 100) -> list[str]:
        """One answer per line; sent ``chunk`` lines at a time, so neither pipe fills up."""
        assert self.p.stdin and self.p.stdout
        out = []
        for k in range(0, len(lines), chunk):
            part = lines[k : k + chunk]
            self.p.stdin.write("".join(line + "\n" for line in part))
            self.p.stdin.flush()
            out += [self.p.stdout.readline().strip() for _ in part]
        return out

    def close(self) -> int:
        assert self.p.stdin
        self.p.stdin.close()
        return self.p.wait(10)


_codec: CCodec | None = None


def codec() -> CCodec:
    global _codec
    if _codec is None or _codec.p.poll() is not None:
        _codec = CCodec()
    return _codec


# --- messages in wire units -----------------------------------------------------------------
# One generator, two sources of integers: hypothesis (searches edge cases and shrinks a
# failure) and a seeded numpy generator (the 10 000-message bulk, fast). ``pick(lo, hi)`` is
# an integer in [lo, hi], both ends included.
Pick = Callable[[int, int], int]
I32_MIN, I16_MIN = -(2**31), -32768
QUALITY_VALUES = {0: (0, 0), 1: (1, 32767), 2: (-15000, 3000)}  # none, sigma mm, RSSI 0.01 dBm


def wire_fields(pick: Pick) -> list[int]:
    """One robot message as its wire fields (kind, robot, seq, t_ms, body...)."""
    kind = pick(1, 5)
    head = [kind, pick(1, 254), pick(0, 0xFFFF), pick(0, 2**32 - 1)]
    if kind == 1:
        body = [pick(0, 0xFFFF), pick(0, 0xFFFE), pick(0, 6283), pick(0, 255), pick(0, 255)]
        no_pose = pick(0, 1) == 0
        pose = (
            [I32_MIN, I32_MIN, I16_MIN]
            if no_pose
            else [pick(I32_MIN + 1, 2**31 - 1), pick(I32_MIN + 1, 2**31 - 1), pick(-3142, 3142)]
        )
        return [*head, *body, *pose]
    if kind == 4:
        return [*head, *(pick(0, 0xFFFF) for _ in range(4))]
    n = pick(1, 11)
    if kind == 2:
        out = [*head, n]
        for o in sorted(pick(0, 0xFFFF) for _ in range(n)):
            out += [o, pick(-32767, 32767), pick(-32767, 32767)]
        return out
    if kind == 3:
        out = [*head, n]
        for _ in range(n):
            out += [pick(0, 255), pick(0, 1), pick(0, 0xFFFE), pick(-3142, 3142)]
        return out
    quality = pick(0, 2)
    out = [*head, n, quality]
    for _ in range(n):
        out += [pick(0, 255), pick(0, 1), pick(0, 0xFFFE), pick(*QUALITY_VALUES[quality])]
    return out


def mutation(pick: Pick) -> tuple[list[tuple[int, int]], int]:
    """Up to three (position, new byte) changes and a length change of -3..3 bytes."""
    return [(pick(0, 90), pick(0, 255)) for _ in range(pick(0, 3))], pick(-3, 3)


@st.composite
def wire_message(draw: st.DrawFn) -> list[int]:
    return wire_fields(lambda lo, hi: draw(st.integers(lo, hi)))


@st.composite
def mutated_message(draw: st.DrawFn) -> tuple[list[int], list[tuple[int, int]], int]:
    pick = lambda lo, hi: draw(st.integers(lo, hi))  # noqa: E731
    return (wire_fields(pick), *mutation(pick))


def seeded_picks(seed: int) -> Pick:
    rng = np.random.default_rng(seed)
    return lambda lo, hi: int(rng.integers(lo, hi, endpoint=True))


QUALITY_FIELD = {1: ("sigma", 1000), 2: ("rssi", 100)}


def m(v: int) -> float:
    return v / 1000


def to_model(f: list[int]):  # wire units -> the Python codec's model (physical units)
    kind, rid, seq, t = f[:4]
    head = {"robot_id": rid, "seq": seq, "t": m(t)}
    if kind == 1:
        pose = None if f[9] == -(2**31) else (m(f[9]), m(f[10]), m(f[11]))
        return Hello(**head, fw_version=f[4], max_range_m=m(f[5]), fov_rad=m(f[6]),
                     odom_rate_hz=f[7], flags=f[8], start_pose=pose)  # fmt: skip
    if kind == 2:
        s = [OdomSample(dt=m(f[5 + 3 * i]), v=m(f[6 + 3 * i]), w=m(f[7 + 3 * i]))
             for i in range(f[4])]  # fmt: skip
        return Odometry(**head, samples=s)
    if kind == 3:
        items = [Observation(subject=f[5 + 4 * i], kind=SubjectKind(f[6 + 4 * i]),
                             range=m(f[7 + 4 * i]), bearing=m(f[8 + 4 * i]))
                 for i in range(f[4])]  # fmt: skip
        return Observations(**head, items=items)
    if kind == 5:
        q = QUALITY_FIELD.get(f[5])
        items = [RangeItem(subject=f[6 + 4 * i], kind=SubjectKind(f[7 + 4 * i]),
                           range=m(f[8 + 4 * i]),
                           **({q[0]: f[9 + 4 * i] / q[1]} if q else {}))
                 for i in range(f[4])]  # fmt: skip
        return Ranges(**head, items=items)
    return Status(**head, battery_mv=f[4], error_flags=f[5], odom_dropped=f[6], tx_retries=f[7])


def to_wire(msg) -> list[int]:  # the Python codec's model -> wire units
    r = lambda x: round(x * 1000)  # noqa: E731
    head = [msg.robot_id, msg.seq, r(msg.t)]
    if isinstance(msg, Hello):
        pose = (
            [-(2**31), -(2**31), -32768]
            if msg.start_pose is None
            else [r(v) for v in msg.start_pose]
        )
        return [1, *head, msg.fw_version, r(msg.max_range_m), r(msg.fov_rad), msg.odom_rate_hz,
                msg.flags, *pose]  # fmt: skip
    if isinstance(msg, Odometry):
        return [
            2,
            *head,
            len(msg.samples),
            *[v for s in msg.samples for v in (r(s.dt), r(s.v), r(s.w))],
        ]
    if isinstance(msg, Observations):
        return [3, *head, len(msg.items), *[v for o in msg.items
                for v in (o.subject, int(o.kind), r(o.range), r(o.bearing))]]  # fmt: skip
    if isinstance(msg, Ranges):
        out = [5, *head, len(msg.items), int(msg.quality)]
        for o in msg.items:
            q = 0 if o.rssi is None else round(o.rssi * 100)
            q = r(o.sigma) if o.sigma is not None else q
            out += [o.subject, int(o.kind), r(o.range), q]
        return out
    return [4, *head, msg.battery_mv, msg.error_flags, msg.odom_dropped, msg.tx_retries]


def text(f: list[int]) -> str:
    return " ".join(map(str, f))


def test_c_codec_passes_the_vectors_and_the_example_node_loop() -> None:
    out = make("test")
    assert "66 passed, 0 failed" in out and out.count(" 0 failed") == 2, out


def check_both_ways(batch: list[list[int]]) -> None:
    c = codec()
    # C encodes; Python decodes it to the same message and re-encodes the same bytes.
    hexes = c.ask([f"E {text(f)}" for f in batch])
    for f, h in zip(batch, hexes, strict=True):
        assert not h.startswith("ERR"), (f, h)
        msg = decode_message(bytes.fromhex(h))
        assert not isinstance(msg, RobotMessageError), (f, h, msg)
        assert to_wire(msg) == f
        assert encode_message(to_model(f)).hex() == h
    # Python encodes; C decodes it to the same message.
    py = [encode_message(to_model(f)).hex() for f in batch]
    for f, r in zip(batch, c.ask([f"D {h}" for h in py]), strict=True):
        assert r == f"OK {text(f)}", (f, r)


def check_mutations(batch: list[tuple[list[int], list[tuple[int, int]], int]]) -> None:
    """Valid messages with bytes changed and the length cut or extended: both decoders accept
    the same ones with the same fields, and reject the rest naming the same field."""
    data = []
    for f, flips, cut in batch:
        b = bytearray(encode_message(to_model(f)))
        for pos, val in flips:
            if pos < len(b):
                b[pos] = val
        b = b[: len(b) + cut] if cut < 0 else b + bytes(cut) if cut else b
        data.append(bytes(b))
    for b, r in zip(data, codec().ask([f"D {b.hex()}" for b in data]), strict=True):
        msg = decode_message(b)
        if isinstance(msg, RobotMessageError):
            assert r == f"ERR {msg.field}", (b.hex(), r, msg)
        else:
            assert r == f"OK {text(to_wire(msg))}", (b.hex(), r)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(wire_message(), min_size=SEARCH_BATCH, max_size=SEARCH_BATCH))
def test_c_and_python_codecs_agree_both_ways(batch: list[list[int]]) -> None:
    check_both_ways(batch)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(mutated_message(), min_size=SEARCH_BATCH, max_size=SEARCH_BATCH))
def test_c_and_python_decoders_judge_mutated_bytes_alike(batch) -> None:
    check_mutations(batch)


def test_ten_thousand_seeded_messages_agree_both_ways_and_mutated_alike() -> None:
    pick = seeded_picks(2530)
    check_both_ways([wire_fields(pick) for _ in range(BULK)])
    check_mutations([(wire_fields(pick), *mutation(pick)) for _ in range(BULK)])


def test_sdcc_builds_the_codec_and_the_example_for_the_8051() -> None:
    rep = json.loads(make("sdcc").strip().splitlines()[-1])
    assert 0 < rep["codec"]["CSEG"] < 12 * 1024  # the CC2530F256 has 256 KB flash
    assert rep["node_image"]["code_bytes"] > rep["lib_image"]["code_bytes"]
    stack = rep["codec_stack"]
    assert stack is not None, "s51 (sdcc-ucsim) is missing: run scripts/system-packages.sh"
    assert stack["all_calls_ok"] == 1 and 0 < stack["stack_bytes"] < 64
    Path(C_DIR / "build" / "sizes.json").write_text(json.dumps(rep, indent=1))
