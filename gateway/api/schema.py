"""Every object a client can receive, built in one place (gpsd keeps all of its JSON in
``gpsd_json.c``). The socket API, the MQTT bridge, the web map and the CLI all read these.

Units and frames: metres and radians in the world frame; ``yaw`` CCW from +x in (-pi, pi];
covariances row-major in 1-sigma^2 units (not 95 %); times in seconds. Every object carries
``class``; a field with no value is omitted, never ``null``.
"""

from __future__ import annotations

import math
import time
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from gateway.core.registry import RobotLink, lqi_to_rssi
from gateway.estimator.base import RobotEstimate

PROTO_MAJOR = 1  # incompatible changes
PROTO_MINOR = 0  # compatible additions
REQUEST_CLASSES = (
    "VERSION", "STATUS", "DEVICES", "ROBOTS", "POSES", "MAP", "POLL", "WATCH",
    "ZONES", "HISTORY",
    "PERMIT_JOIN", "BACKUP", "UNBIND", "BINDINGS", "NETWORK",
)  # fmt: skip


def _release() -> str:
    try:
        return version("zigloc")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


RELEASE = _release()


def _present(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


def version_object() -> dict[str, Any]:
    return {
        "class": "VERSION",
        "release": RELEASE,
        "rev": RELEASE,
        "proto_major": PROTO_MAJOR,
        "proto_minor": PROTO_MINOR,
    }


def error_object(message: str) -> dict[str, Any]:
    return {"class": "ERROR", "message": message}


def pose_object(
    e: RobotEstimate,
    fleet_now: float,
    mode: int = 3,
    robot_time: float | None = None,
    restarts: int = 0,
) -> dict[str, Any]:
    """A ``POSE``: world frame, metres, radians; ``cov`` 3x3 row-major of (x, y, yaw).

    ``time`` is fleet time (s); ``robot_time`` the same instant on the robot's own clock (s
    since its last boot); ``robot_restarts``, present once the robot rebooted, how often.
    """
    x, y, yaw = e.mean.tolist()  # Python floats, converted in one call
    out = {
        "class": "POSE",
        "robot": e.robot,
        "time": round(e.t, 4),
        "frame": "world",
        "mode": mode,
        "x": round(x, 4),
        "y": round(y, 4),
        "yaw": round(yaw, 5),
        "cov": [round(v, 8) for v in e.cov.reshape(-1).tolist()],
        "n_eff": round(e.n_eff, 1),
        "updates": e.updates,
        "age": round(max(0.0, fleet_now - e.t), 3),
    }
    if robot_time is not None:
        out["robot_time"] = round(robot_time, 4)
    if restarts:
        out["robot_restarts"] = restarts
    return out


def no_fix_pose_object(
    robot: int, t: float, fleet_now: float, reason: str, anchors: int, rejoin: bool
) -> dict[str, Any]:
    """A ``POSE`` with ``mode`` 1 (no fix): the robot is held while its pose is searched
    (no start pose, or re-found after a reboot or a long silence). No position is given;
    ``reason`` says what the search waits for, ``anchors`` how many observations it has."""
    return {
        "class": "POSE",
        "robot": robot,
        "time": round(t, 4) if math.isfinite(t) else None,
        "frame": "world",
        "mode": 1,
        "status": "relocalizing" if rejoin else "joining",
        "reason": reason,
        "anchors": anchors,
        "age": round(max(0.0, fleet_now - t), 3) if math.isfinite(t) else None,
    }


def poses_object(poses: list[dict[str, Any]]) -> dict[str, Any]:
    return {"class": "POSES", "poses": poses}


def robot_object(link: RobotLink, state: str, now: float) -> dict[str, Any]:
    """A ``ROBOT``: link accounting at gateway monotonic ``now`` (s)."""
    out: dict[str, Any] = {
        "class": "ROBOT",
        "robot": link.robot,
        "state": state,
        "messages": link.messages,
        "lost": link.lost,
        "duplicates": link.duplicates,
        "reordered": link.reordered,
        "invalid": link.invalid,
        "relayed": link.relayed,
    }
    out.update(
        _present(
            {
                "nwk_addr": f"0x{link.nwk_addr:04x}" if link.nwk_addr is not None else None,
                "ieee_addr": link.ieee_addr,
                "lqi": link.lqi,
                "rssi_dbm": lqi_to_rssi(link.lqi) if link.lqi is not None else None,
                "last_hop": f"0x{link.last_hop:04x}" if link.last_hop is not None else None,
                "age_s": round(now - link.last_heard, 3) if link.last_heard is not None else None,
                "firmware": link.firmware,
                "battery_mv": link.battery_mv,
                "error_flags": link.error_flags or None,
                "v": link.odometry[0] if link.odometry else None,
                "w": link.odometry[1] if link.odometry else None,
            }
        )
    )
    return out


def robots_object(robots: list[dict[str, Any]]) -> dict[str, Any]:
    return {"class": "ROBOTS", "robots": robots}


def link_object(robot: int, state: str = "online") -> dict[str, Any]:
    """A ``LINK`` event: a robot appeared (watch stream)."""
    return {"class": "LINK", "robot": robot, "state": state}


def landmark_object(lid: int, mean: Any, cov: Any, surveyed: bool = False) -> dict[str, Any]:
    """One landmark: position (m, world) and its 2x2 covariance, row-major; ``surveyed``: it
    came from the configured surveyed map (``[map] landmarks``) and defines the frame."""
    out = {
        "id": lid,
        "x": round(float(mean[0]), 4),
        "y": round(float(mean[1]), 4),
        "cov": [round(float(v), 8) for v in cov.reshape(-1)],
    }
    if surveyed:
        out["surveyed"] = True
    return out


def map_object(landmarks: list[dict[str, Any]]) -> dict[str, Any]:
    return {"class": "MAP", "frame": "world", "landmarks": landmarks}


def device_object(
    path: str, protocol: str, phase: str, info: dict[str, Any], activated: bool | None = None
) -> dict[str, Any]:
    """A ``DEVICE``: the coordinator; ``activated`` is true while the radio is running."""
    d: dict[str, Any] = {
        "class": "DEVICE",
        "path": path,
        "protocol": protocol,
        "activated": phase == "running" if activated is None else activated,
        "phase": phase,
    }
    d.update(_present(info))
    return d


def devices_object(devices: list[dict[str, Any]]) -> dict[str, Any]:
    return {"class": "DEVICES", "devices": devices}


def robot_states(robots: list[dict[str, Any]]) -> dict[str, int]:
    states = {"online": 0, "stale": 0, "offline": 0}
    for r in robots:
        states[r["state"]] += 1
    return states


def status_object(
    *,
    uptime_s: float,
    phase: str,
    status: str,
    device: dict[str, Any],
    estimator: str,
    robots: list[dict[str, Any]],
    counters: dict[str, Any],
    estimator_phase: str = "ready",
    latency: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """``STATUS``: the health of the daemon; ``counters`` by component. ``estimator_phase``:
    ``compiling`` while the estimator's kernels load (events are queued meanwhile), ``ready``,
    or ``failed``. ``latency``: the pose latency's parts in ms (``runtime.feed``)."""
    out = {
        "class": "STATUS",
        "release": RELEASE,
        "uptime_s": round(uptime_s, 1),
        "phase": phase,
        "status": status,
        "device": device,
        "estimator": estimator,
        "estimator_phase": estimator_phase,
        "robots": robot_states(robots),
        "counters": counters,
    }
    if latency is not None:
        out["latency"] = latency
    return out


def poll_object(poses: list[dict[str, Any]], robots: list[dict[str, Any]]) -> dict[str, Any]:
    """``POLL``: the latest pose of every robot and every link, at wall-clock ``time`` (s)."""
    return {
        "class": "POLL",
        "time": round(time.time(), 3),
        "active": sum(1 for r in robots if r["state"] == "online"),
        "poses": poses,
        "robots": robots,
    }


def watch_object(
    enable: bool, rate: float, events: list[str], robots: set[int] | None
) -> dict[str, Any]:
    """The ``WATCH`` policy echoed back: ``rate`` Hz per robot, ``events`` streamed."""
    return {
        "class": "WATCH",
        "enable": enable,
        "rate": rate,
        "events": list(events),
        **({"robots": sorted(robots)} if robots else {}),
    }


# --- objects published on MQTT (gateway.outputs.mqtt) ---------------------------------------
ROBOT_STATE_LINK_FIELDS = ("state", "lqi", "rssi_dbm", "battery_mv", "messages", "lost", "age_s")
ROBOT_STATE_POSE_FIELDS = (
    "x", "y", "yaw", "cov", "time", "n_eff", "mode", "robot_time", "robot_restarts"
)  # fmt: skip


def robot_state_object(
    robot: int, gateway: str, link: dict[str, Any] | None, pose: dict[str, Any] | None
) -> dict[str, Any]:
    """A robot's MQTT state (``<base>/<gateway>/robot_<id>``): its pose (world frame, m, rad,
    ``cov`` 3x3 row-major 1-sigma^2) and link (LQI, RSSI dBm, state, battery mV); ``wall_time``
    (Unix s) is when it was published, for ages across machines."""
    out: dict[str, Any] = {"robot": robot, "gateway": gateway, "wall_time": round(time.time(), 3)}
    if pose is not None:
        out.update({k: pose[k] for k in ROBOT_STATE_POSE_FIELDS if k in pose})
    else:
        out["mode"] = 1  # no estimate
    if link is not None:
        out.update({k: link[k] for k in ROBOT_STATE_LINK_FIELDS if k in link})
    return out


def online_object(online: bool) -> dict[str, Any]:
    """``bridge/state`` and ``robot_<id>/availability``: ``{"state": "online"|"offline"}``."""
    return {"state": "online" if online else "offline"}


def bridge_info_object(
    gateway: str, device: dict[str, Any], estimator: str, config: dict[str, Any]
) -> dict[str, Any]:
    """``bridge/info``: version, coordinator firmware and network, estimator, config summary."""
    return {
        "version": RELEASE,
        "gateway_id": gateway,
        "coordinator": {
            k: device[k]
            for k in ("path", "protocol", "phase", "activated", "firmware", "ieee_addr")
            if k in device
        },
        "estimator": estimator,
        "config": config,
    }


def bridge_event_object(kind: str, **data: Any) -> dict[str, Any]:
    """``bridge/event``: ``robot_joined``, ``robot_left``, ``invalid_message``,
    ``coordinator_reset``, ``radio_up``, ``radio_down``."""
    return {"type": kind, "data": _present(data), "wall_time": round(time.time(), 3)}


def bridge_response_object(
    status: str, data: Any = None, error: str | None = None, transaction: Any = None
) -> dict[str, Any]:
    """``bridge/response/<name>``: ``status`` ok/error, ``data`` or ``error``, ``transaction``
    echoed when the request had one."""
    return _present({"status": status, "data": data, "error": error, "transaction": transaction})


# --- objects streamed to the web map (gateway.outputs.web) ----------------------------------
def sighting_object(robot: int, seen: list[int]) -> dict[str, Any]:
    """``SIGHTING``: robot ``robot`` measured range and bearing to the robots ``seen``."""
    return {"class": "SIGHTING", "robot": robot, "seen": list(seen)}


def truth_object(t: float | None, robots: dict[str, list[float]]) -> dict[str, Any]:
    """``TRUTH``: true poses (x m, y m, yaw rad, world frame) where a simulator knows them,
    at ``t`` s of the world's clock."""
    return _present(
        {
            "class": "TRUTH",
            "time": round(t, 3) if t is not None else None,
            "robots": {k: [round(v, 4) for v in p] for k, p in robots.items()},
        }
    )


# --- the ZigBee network (gateway.runtime.network) -------------------------------------------
def permit_join_object(seconds: int) -> dict[str, Any]:
    """``PERMIT_JOIN``: joining is open for ``seconds`` s (0: closed)."""
    return {"class": "PERMIT_JOIN", "seconds": seconds}


def backup_object(backup: dict[str, Any]) -> dict[str, Any]:
    """``BACKUP``: an open coordinator backup document (it holds the network key)."""
    return {"class": "BACKUP", "backup": backup}


def bindings_object(bindings: list[dict[str, Any]]) -> dict[str, Any]:
    """``BINDINGS``: robot -> the IEEE address allowed to speak for it."""
    return {"class": "BINDINGS", "bindings": bindings}


def unbind_object(robot: int, bindings: list[dict[str, Any]]) -> dict[str, Any]:
    """``UNBIND``: ``robot`` is released (the next node heard as it binds it); the bindings left."""
    return {"class": "UNBIND", "robot": robot, "bindings": bindings}


def network_object(network: dict[str, Any]) -> dict[str, Any]:
    """``NETWORK``: the map from the devices' LQI tables: ``nodes`` and ``links`` (LQI 0-255)."""
    return {"class": "NETWORK", **network}


# --- the site: zones and the pose history (gateway.site, gateway.runtime.history) -----------
def zone_object(
    robot: int,
    zone: str,
    event: str,
    time_s: float,
    probability: float,
    robot_time: float | None = None,
    decided: float | None = None,
    reason: str | None = None,
) -> dict[str, Any]:
    """``ZONE``: robot ``robot`` ``entered`` or ``left`` zone ``zone`` at fleet ``time`` (s,
    when the probability first crossed the threshold; ``decided`` when the dwell had passed),
    ``robot_time`` the same instant on the robot's clock; ``probability`` of being inside.
    ``reason``, only on a ``left`` that is not a crossing: ``offline``, ``left_network`` or
    ``no_fix`` (its position is no longer known; ``time`` is its last pose's)."""
    return _present(
        {
            "class": "ZONE",
            "robot": robot,
            "zone": zone,
            "event": event,
            "time": round(time_s, 4),
            "robot_time": round(robot_time, 4) if robot_time is not None else None,
            "decided": round(decided, 4) if decided is not None else None,
            "probability": round(probability, 3),
            "reason": reason,
        }
    )


def zone_event_object(ev: Any) -> dict[str, Any]:
    """A ``ZONE`` from a bus ``ZoneCrossed`` event."""
    return zone_object(
        ev.robot, ev.zone, ev.kind, ev.time, ev.probability, ev.robot_time, ev.decided, ev.reason
    )


def robot_zone_object(
    robot: int, zone: str, in_zones: list[str], last_event: dict[str, Any] | None
) -> dict[str, Any]:
    """MQTT ``robot_<id>/zone`` (retained): ``zone`` the robot's zone (the one it entered
    last and is still in; ``none`` outside every zone), ``in_zones`` all it is in,
    ``last_event`` the ``ZONE`` that changed it, ``wall_time`` (Unix s) of the publish."""
    return _present(
        {
            "robot": robot,
            "zone": zone,
            "in_zones": list(in_zones),
            "last_event": last_event,
            "wall_time": round(time.time(), 3),
        }
    )


def zones_object(zones: list[dict[str, Any]], robots: list[dict[str, Any]]) -> dict[str, Any]:
    """``ZONES``: every zone (``name``, ``points`` [[x, y]] m in the map frame, ``area_m2``,
    ``robots`` in it now) and every robot's ``zones`` and ``probabilities`` (zone -> P(inside))."""
    return {"class": "ZONES", "zones": zones, "robots": robots}


def history_object(
    query: dict[str, Any], poses: list[dict[str, Any]], truncated: bool = False
) -> dict[str, Any]:
    """``HISTORY``: stored poses (``robot``, Unix ``time`` s, ``x``/``y`` m, ``yaw`` rad, ``cov``
    the 2x2 position covariance m^2, ``yaw_sd`` rad) for ``query`` (``robot``/``from``/``to``
    or ``at``, Unix s); ``truncated`` when the row limit cut it short."""
    out = {"class": "HISTORY", **query, "poses": poses}
    if truncated:
        out["truncated"] = True
    return out


def site_object(plan: dict[str, Any] | None, zones: list[dict[str, Any]]) -> dict[str, Any]:
    """``SITE`` (web map): the floor plan (``url``, ``width_px``, ``height_px``, ``matrix``
    [a, b, c, d, e, f] with x = a u + c v + e, y = b u + d v + f from pixels (u right, v down)
    to map metres, ``corners`` [[x, y]], ``reference_points``) and the zones."""
    return _present({"class": "SITE", "floorplan": plan, "zones": zones})
