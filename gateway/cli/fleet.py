"""``zigloc fleet --mqtt URL``: every robot of every gateway on a broker, from the retained
topics the MQTT bridges publish (``<base>/<gateway>/bridge/state``, ``.../robot_<id>``), like
``zigloc robots`` for one daemon. A gateway whose ``bridge/state`` is ``offline`` (its Will, or
a clean stop) shows its robots offline."""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from typing import Any

from gateway.cli.common import EXIT_DAEMON_ERROR, EXIT_EMPTY, EXIT_OK

QUIET_S = 0.5  # retained messages arrive at once on subscribe: stop after this much silence


def register(sub: Any) -> None:
    f = sub.add_parser("fleet", help="every robot of every gateway on an MQTT broker")
    f.add_argument("--mqtt", required=True, help="mqtt://host:port")
    f.add_argument("--base-topic", default="zigloc")
    f.add_argument("--timeout", type=float, default=5.0, help="give up after S seconds")
    f.add_argument("--json", action="store_true")
    f.set_defaults(run=cmd_fleet)


async def collect(url: str, base: str, timeout: float) -> list[dict[str, Any]]:
    import aiomqtt

    from gateway.outputs.mqtt import parse_url

    _, host, port = parse_url(url)
    gateways: dict[str, str] = {}
    robots: dict[tuple[str, int], dict[str, Any]] = {}
    async with aiomqtt.Client(host, port, identifier=f"zigloc-fleet-{time.time_ns()}") as client:
        await client.subscribe(f"{base}/+/bridge/state")
        await client.subscribe(f"{base}/+/+")
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            try:
                msg = await asyncio.wait_for(anext(client.messages), QUIET_S)
            except TimeoutError:
                break
            parts = msg.topic.value.split("/")
            try:
                obj = json.loads(bytes(msg.payload or b"{}"))
            except ValueError:
                continue
            if parts[2:] == ["bridge", "state"]:
                gateways[parts[1]] = obj.get("state", "?")
            elif len(parts) == 3 and parts[2].startswith("robot_") and "robot" in obj:
                robots[(parts[1], int(obj["robot"]))] = obj
    now = time.time()
    out = []
    for (gw, rid), r in sorted(robots.items()):
        gw_state = gateways.get(gw, "unknown")
        row = {
            "gateway": gw,
            "gateway_state": gw_state,
            "robot": rid,
            "state": r.get("state", "offline") if gw_state == "online" else "offline",
            "age_s": round(now - r["wall_time"], 1) if "wall_time" in r else None,
        }
        row.update({k: r[k] for k in ("x", "y", "yaw", "mode") if k in r})
        out.append({k: v for k, v in row.items() if v is not None})
    return out


def cmd_fleet(args: argparse.Namespace) -> int:
    try:
        rows = asyncio.run(collect(args.mqtt, args.base_topic, args.timeout))
    except Exception as exc:  # aiomqtt.MqttError, OSError: the broker is not there
        print(f"zigloc fleet: cannot read {args.mqtt}: {exc}")
        return EXIT_DAEMON_ERROR
    if args.json:
        print(json.dumps(rows))
        return EXIT_OK if rows else EXIT_EMPTY
    print(f"{'gateway':>12} {'robot':>5} {'state':>8} {'x m':>8} {'y m':>8} {'age s':>6}")
    for r in rows:
        x = f"{r['x']:.2f}" if "x" in r else "-"
        y = f"{r['y']:.2f}" if "y" in r else "-"
        print(
            f"{r['gateway']:>12} {r['robot']:>5} {r['state']:>8} {x:>8} {y:>8} "
            f"{r.get('age_s', '-')!s:>6}"
        )
    return EXIT_OK if rows else EXIT_EMPTY
