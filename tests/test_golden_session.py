"""Golden transcript of one client session against the real daemon and fake coordinator.

The socket protocol is the product's contract with its clients: this test records a whole
session (VERSION on connect, STATUS, DEVICES, ROBOTS, POSES, MAP, POLL, errors, a WATCH with
its stream) and compares it with ``tests/data/session.golden.json`` after normalising what
changes from run to run (numbers, paths, landmark ids). Object classes, key sets, enum values,
robot ids, ERROR texts and the order of replies are compared exactly.

Regenerate with ``ZIGLOC_REGEN_GOLDEN=1 pytest tests/test_golden_session.py`` and review the
diff: regenerating can record a bug as the desired state (gpsd's regress-driver discipline).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from tests.conftest import MRCLAM, Rig, wait_for

GOLDEN = Path(__file__).parent / "data" / "session.golden.json"

# Numbers whose value is part of the contract; every other number is normalised to its type.
EXACT_NUMBERS = {"robot", "mode", "proto_major", "proto_minor", "product_id", "rate"}
VOLATILE_STRINGS = {"path", "time_iso", "nwk_addr", "last_hop", "pan_id", "extended_pan_id"}
# Counters labelled by what was seen (which commands arrived so far): the label set is timing.
LABELLED_COUNTS = {
    "by_command",
    "rpc_errors_by_command",
    "errors_by_field",
    "by_type",
    "rejected_by_robot",
    "rejected_by_source",
}


def normalise(obj: Any, key: str | None = None) -> Any:
    if isinstance(obj, dict):
        if key in LABELLED_COUNTS:
            return "<counts>"
        return {k: normalise(v, k) for k, v in sorted(obj.items())}
    if isinstance(obj, list):
        items = [normalise(v, key) for v in obj]
        if obj and all(isinstance(v, dict) and "id" in v for v in obj):
            return sorted({json.dumps(i, sort_keys=True) for i in items})  # landmark shapes
        return items
    if isinstance(obj, bool) or obj is None:
        return obj
    if isinstance(obj, int | float):
        return obj if key in EXACT_NUMBERS else "<number>"
    if isinstance(obj, str) and key in VOLATILE_STRINGS:
        return "<string>"
    return obj


def _session(rig: Rig) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    with rig.client() as c:
        out.append({"recv": c.version})
        for req in (
            {"class": "VERSION"},
            {"class": "STATUS"},
            "devices",
            {"class": "ROBOTS"},
            {"class": "POSES"},
            {"class": "MAP"},
            {"class": "POLL"},
            {"class": "NOPE"},
            '{"class": "STATUS"',
            '{"no": "class"}',
            {"class": "WATCH", "rate": -1},
        ):
            c.send(req)
            out.append({"send": req, "recv": c.read()})
        c.send({"class": "WATCH", "rate": 1, "robots": [1, 2]})
        head = [c.read() for _ in range(4)]  # WATCH echo, DEVICES, the two current poses
        out.append({"send": "WATCH", "recv": head})
        stream = [c.read() for _ in range(6)]
        # The stream's interleaving of robots is timing; what is sent, and to whom, is not.
        out.append(
            {
                "stream_classes": sorted({o["class"] for o in stream}),
                "stream_robots": sorted({o.get("robot") for o in stream}),
                "stream_shape": sorted({json.dumps(normalise(o), sort_keys=True) for o in stream}),
            }
        )
    return [normalise(x) for x in out]


def test_session_transcript_matches_golden(rig: Rig) -> None:
    rig.start_fake("--world", f"mrclam:{MRCLAM}", "--duration", "60", "--speed", "2")
    rig.start_daemon("--clock-scale", "2")
    rig.wait_running()

    def settled() -> bool:
        robots = rig.request("ROBOTS")["robots"]
        poses = rig.request("POSES")["poses"]
        landmarks = rig.request("MAP")["landmarks"]
        return (
            len(robots) == 5
            and all(r["state"] == "online" and "battery_mv" in r and "v" in r for r in robots)
            and len(poses) == 5
            and bool(landmarks)
        )

    wait_for(settled, 60, "5 robots online with battery, odometry, poses and a map")
    got = _session(rig)
    if os.environ.get("ZIGLOC_REGEN_GOLDEN"):
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(GOLDEN.read_text())
    assert got == want
