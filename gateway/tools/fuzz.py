"""Seeded fuzzers for the two doors hostile input comes through: the socket API (against a
running daemon) and the robot-message path (radio payloads through the real pipeline, registry
and estimator feed). Used by ``bench/fuzz.py`` (10^5 inputs each) and, short, by the tests.

Every generated input is counted on the way in, and the run checks that each one was answered
(socket) or accounted for (robot messages): nothing raises, nothing is silently lost.
"""

from __future__ import annotations

import json
import random
import socket
import struct
import time
from pathlib import Path
from typing import Any

from gateway.core.pipeline import Pipeline
from gateway.core.registry import Registry
from gateway.estimator.config import FilterConfig
from gateway.runtime.feed import EstimatorFeed
from protocol.at import AtEvent
from protocol.robot import (
    MAX_MESSAGE_BYTES,
    ZIGLOC_CLUSTER_ID,
    ZIGLOC_ENDPOINT,
    Hello,
    Observation,
    Observations,
    Odometry,
    OdomSample,
    encode_message,
)

CLASSES = ["VERSION", "STATUS", "DEVICES", "ROBOTS", "POSES", "MAP", "POLL", "WATCH"]
WEIRD = ["Infinity", "-Infinity", "NaN", "1e400", "-1e400", "null", "true", "[]", "{}", '"x"', "0"]


def socket_line(rng: random.Random, max_line: int = 4096) -> bytes:
    """One request line (no newline inside), from valid to hostile."""
    kind = rng.randrange(10)
    if kind == 0:
        return rng.choice(CLASSES).lower().encode()
    if kind == 1:  # a valid object with odd fields
        fields = {"class": rng.choice(CLASSES)}
        if rng.random() < 0.5:
            fields["rate"] = rng.choice([0.5, 10, -1, 0, 1e9, "fast", None])
        if rng.random() < 0.5:
            fields["robots"] = rng.choice([[1, 2], [], "12", [None], [1.5], [-1], {"a": 1}])
        if rng.random() < 0.3:
            fields["events"] = rng.choice([["pose"], "pose", [1], None])
        return json.dumps(fields).encode()
    if kind == 2:  # JSON literals that json.loads accepts but a request is not
        return ('{"class":"WATCH","robots":[' + rng.choice(WEIRD) + "]}").encode()
    if kind == 3:
        depth = rng.choice([10, 1000, 50_000])
        return ("[" * depth + "]" * depth).encode()[: max_line * 4]
    if kind == 4:  # random bytes
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))).replace(b"\n", b" ")
    if kind == 5:  # an over-long line
        return b"x" * rng.choice([max_line, max_line + 1, 3 * max_line])
    if kind == 6:
        return ('{"class":' + rng.choice(WEIRD) + "}").encode()
    if kind == 7:  # truncated JSON
        s = json.dumps({"class": rng.choice(CLASSES), "rate": 1})
        return s[: rng.randrange(1, len(s))].encode()
    if kind == 8:  # unknown classes, case games, gpsd's '?' prefix
        return rng.choice(["?WATCH", " status ", "Nope", "", "\t", "VERSION;"]).encode()
    return json.dumps({"class": rng.choice(CLASSES), "extra": "é" * rng.randrange(50)}).encode()


def fuzz_socket(path: Path, n: int, seed: int = 0, timeout_s: float = 600.0) -> dict[str, Any]:
    """Send ``n`` lines to the daemon at ``path`` over one connection; count the replies.

    Every non-blank line gets at least one reply (``WATCH`` several); returns the counts and
    whether the connection still answers at the end."""
    rng = random.Random(seed)
    lines = [socket_line(rng) for _ in range(n)]
    expected = sum(1 for ln in lines if ln.strip())
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(10)
    s.connect(str(path))
    buf = bytearray()
    replies = errors = 0
    t_end = time.monotonic() + timeout_s

    def drain(block: bool) -> None:
        nonlocal replies, errors
        s.setblocking(block)
        try:
            chunk = s.recv(1 << 20)
        except (BlockingIOError, TimeoutError):
            return
        finally:
            s.settimeout(10)
        if not chunk:
            raise ConnectionError("the daemon closed the connection")
        buf.extend(chunk)
        while (i := buf.find(b"\n")) >= 0:
            obj = json.loads(bytes(buf[:i]))
            del buf[: i + 1]
            replies += 1
            errors += obj.get("class") == "ERROR"

    drain(True)  # VERSION
    replies = 0
    for k in range(0, n, 50):  # in batches, reading as we go (no unbounded server queue)
        s.sendall(b"".join(ln + b"\n" for ln in lines[k : k + 50]))
        drain(False)
        while replies < min(expected, k + 50) * 0.9 and time.monotonic() < t_end:
            drain(True)
    s.sendall(b'{"class":"VERSION","probe":1}\n')
    while time.monotonic() < t_end:
        before = replies
        drain(True)
        if replies == before:
            continue
        if b'"class":"VERSION"' in bytes(buf) or replies >= expected + 1:
            break
    s.close()
    return {"inputs": n, "non_blank": expected, "replies": replies, "errors": errors}


def robot_payload(rng: random.Random, seq: int) -> tuple[int, bytes]:
    """(nwk, payload): valid messages, mutated ones, and noise."""
    rid = rng.choice([1, 2, 3, 200])
    t = rng.uniform(0, 1000)
    kind = rng.randrange(6)
    if kind == 0:
        start = rng.choice([None, (1.0, 2.0, 0.5)])
        msg: Any = Hello(robot_id=rid, seq=seq, t=t, fw_version=1, max_range_m=5.0, fov_rad=1.0,
                         odom_rate_hz=10, start_pose=start)  # fmt: skip
    elif kind == 1:
        n = rng.randrange(1, 12)
        offs = sorted(rng.uniform(0, 65) for _ in range(n))
        msg = Odometry(robot_id=rid, seq=seq, t=t, samples=[
            OdomSample(dt=round(o, 3), v=rng.uniform(-3, 3), w=rng.uniform(-3, 3)) for o in offs
        ])  # fmt: skip
    else:
        n = rng.randrange(1, 12)
        msg = Observations(robot_id=rid, seq=seq, t=t, items=[
            Observation(subject=rng.randrange(256), kind=rng.randrange(2),
                        range=rng.uniform(0, 65), bearing=rng.uniform(-3.14, 3.14))
            for _ in range(n)
        ])  # fmt: skip
    data = bytearray(encode_message(msg))
    if kind >= 3:  # mutate: flip bytes, cut, extend
        for _ in range(rng.randrange(1, 4)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        if rng.random() < 0.3:
            data = data[: rng.randrange(len(data))]
        if rng.random() < 0.2:
            data += bytes(rng.randrange(256) for _ in range(rng.randrange(1, MAX_MESSAGE_BYTES)))
    if kind == 5 and rng.random() < 0.5:
        data = bytearray(struct.pack("<B", rng.randrange(256)) * rng.randrange(0, 100))
    return 0x1000 + rid, bytes(data)


def fuzz_robot_messages(n: int, seed: int = 0) -> dict[str, Any]:
    """``n`` payloads through the real pipeline, registry and estimator feed (processed on this
    thread); returns the accounting: every payload is accepted, a duplicate, or invalid."""
    rng = random.Random(seed)
    feed = EstimatorFeed(FilterConfig(particles=20), "pso-fastslam", 10**6, lambda p: None)
    registry = Registry()
    pipe = Pipeline(registry, feed)
    now = 0.0
    for i in range(n):
        nwk, data = robot_payload(rng, i & 0xFFFF)
        now += 0.01
        fields = {"endpoint": ZIGLOC_ENDPOINT, "cluster_id": ZIGLOC_CLUSTER_ID, "src_addr": nwk,
                  "link_quality": rng.randrange(256), "data": data}  # fmt: skip
        pipe.handle_at(AtEvent(name="RX", fields=fields, raw=""), now)
        if i % 200 == 0:
            feed.process_pending()
    feed.process_pending()
    c = pipe.counters
    totals = registry.totals()
    accounted = totals["messages"] + c["duplicates_dropped"] + c["robot_errors"]
    return {
        "inputs": n,
        "accepted": totals["messages"],
        "duplicates": c["duplicates_dropped"],
        "invalid": c["robot_errors"],
        "accounted": accounted,
        "future_samples": c["future_samples"],
        "estimator": dict(vars(feed.est.counters)),
        "feed_rejected": feed.counters["rejected"],
    }
