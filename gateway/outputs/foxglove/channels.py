"""zigloc's state as Foxglove channels: the socket API's objects (``POSE``, ``MAP``,
``ROBOTS``, ``STATUS``, ``SIGHTING``, ``TRUTH``, faults) in, ``Message`` values (topic, schema,
JSON message, stamp) out. Shared by the live server, the MCAP recorder and ``zigloc export``.
No I/O, no clock: the caller says the time.

Frames and units: everything is in the frame ``map`` (zigloc's world frame: metres, yaw CCW
from +x), z = 0; each robot also has the frame ``robot_<id>`` (its transform map -> robot_<id>
on ``/tf``). Stamps are nanoseconds of ``fleet time + epoch_s`` (fleet time is the
estimator's time axis; the live daemon picks ``epoch_s`` so stamps read as Unix time, an
export keeps fleet time). Ellipses are 1 sigma: a flat cylinder whose diameters are twice the
square roots of the position covariance's eigenvalues, turned along its major axis. A robot's
ellipse, arrow and label are one entity locked to its frame ``robot_<id>``: the transform
moves it at the pose rate, the entity is re-sent when its ellipse changes (or once a second).

Poses come in ticks (``ChannelBuilder.pose_tick``: the live output's ``pose_hz``, an export's
estimator steps): each tick is one message per topic with every robot in it, not one per
robot, so the cost per second does not grow with messages times robots.

Topics (``TOPICS`` lists them with their schemas):

- ``/tf`` ``foxglove.FrameTransforms`` (map -> robot_<id> of each robot with a new pose: the
  poses themselves), ``/robots/poses`` ``foxglove.PosesInFrame`` (every robot, id order);
- ``/zigloc/estimates`` ``zigloc.Estimates``: the poses with their covariance and sigmas
  (``robots[]``, for plots);
- ``/scene/robots``, ``/scene/landmarks``, ``/scene/sightings`` ``foxglove.SceneUpdate``;
- ``/zigloc/links`` (``ROBOTS``), ``/zigloc/status`` (``STATUS``) JSON;
- ``/zigloc/log`` ``foxglove.Log`` (faults: invalid messages, leaves, resets, radio down);
- ``/truth/robots/<id>/pose`` ``foxglove.PoseInFrame`` (simulations: the true poses);
- ``/zigloc/raw/znp``, ``/zigloc/raw/robot`` (``zigloc export --raw``: decoded frames).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gateway.outputs.foxglove import schemas
from gateway.outputs.foxglove.schemas import ChannelSchema

MAP_FRAME = "map"
SIGHTING_LIFETIME_S = 0.5  # a robot-robot sighting's line stays this long
SCENE_PERIOD_S = 1.0  # a robot's scene entity is sent again at least this often (fleet s)
SCENE_CHANGE = 0.2  # or when its covariance changed by this fraction of its trace
SCENE_MIN_PERIOD_S = 0.5  # but not more often than this (fleet s)
ESTIMATE_PERIOD_S = 0.5  # /zigloc/estimates (plots) at most this often per robot (fleet s)
ROBOT_COLOR = {"r": 0.15, "g": 0.45, "b": 0.95, "a": 0.35}
SURVEYED_COLOR = {"r": 0.45, "g": 0.45, "b": 0.45, "a": 0.45}
MAPPED_COLOR = {"r": 0.95, "g": 0.55, "b": 0.1, "a": 0.45}
SIGHTING_COLOR = {"r": 0.1, "g": 0.8, "b": 0.3, "a": 0.9}
TEXT_COLOR = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4
ROBOT_COLOR_JSON, SURVEYED_COLOR_JSON, MAPPED_COLOR_JSON, TEXT_COLOR_JSON = (
    json.dumps(c, separators=(",", ":"))
    for c in (ROBOT_COLOR, SURVEYED_COLOR, MAPPED_COLOR, TEXT_COLOR)
)
IDENTITY_JSON = '{"x":0.0,"y":0.0,"z":0.0,"w":1.0}'

TOPICS: dict[str, ChannelSchema] = {
    "/tf": schemas.FRAME_TRANSFORMS,
    "/robots/poses": schemas.POSES_IN_FRAME,
    "/zigloc/estimates": schemas.ESTIMATES,
    "/scene/robots": schemas.SCENE_UPDATE,
    "/scene/landmarks": schemas.SCENE_UPDATE,
    "/scene/sightings": schemas.SCENE_UPDATE,
    "/zigloc/links": schemas.LINKS,
    "/zigloc/status": schemas.STATUS,
    "/zigloc/log": schemas.LOG,
    "/truth/robots/<id>/pose": schemas.POSE_IN_FRAME,
    "/zigloc/raw/znp": schemas.RAW_FRAME,
    "/zigloc/raw/robot": schemas.RAW_ROBOT,
}


@dataclass(frozen=True, slots=True)
class Message:
    """One message for one channel: ``stamp_ns`` is its log time (ns). ``message`` is the
    JSON value; the hot ones (a tick's transforms and poses) come already encoded as
    ``encoded`` instead (the same JSON, made by format strings)."""

    topic: str
    schema: ChannelSchema
    message: dict[str, Any] | None
    stamp_ns: int
    encoded: bytes | None = None

    def data(self) -> bytes:
        """The message as compact JSON (UTF-8)."""
        if self.encoded is not None:
            return self.encoded
        return json.dumps(self.message, separators=(",", ":")).encode()

    def value(self) -> dict[str, Any]:
        """The message as a JSON value."""
        return self.message if self.message is not None else json.loads(self.data())


def _every(topic: str) -> bool:
    return True


def _num(v: float) -> str:
    """A float as JSON with 9 decimals (a nanometre, a nanoradian; the socket's poses have 4
    and 5), for the format-string messages: three times cheaper than ``repr``."""
    return f"{v:.9f}"


def _planar_json(x: float, y: float, yaw: float) -> tuple[str, str]:
    """A planar pose's position and orientation (about +z) as JSON objects (as ``_num``)."""
    half = yaw / 2
    return (
        f'{{"x":{x:.9f},"y":{y:.9f},"z":0.0}}',
        f'{{"x":0.0,"y":0.0,"z":{math.sin(half):.9f},"w":{math.cos(half):.9f}}}',
    )


def truth_topic(robot: int) -> str:
    return f"/truth/robots/{robot}/pose"


def robot_frame(robot: int) -> str:
    return f"robot_{robot}"


def stamp(ns: int) -> dict[str, int]:
    """A Foxglove time ``{sec, nsec}`` of ``ns`` nanoseconds."""
    sec, nsec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def yaw_quaternion(yaw: float) -> dict[str, float]:
    """A rotation of ``yaw`` rad about +z."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def planar_pose(x: float, y: float, yaw: float = 0.0, z: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": yaw_quaternion(yaw)}


def ellipse(cov: list[float], n: int) -> tuple[float, float, float]:
    """The 1-sigma ellipse of the top-left 2x2 of the ``n`` x ``n`` row-major ``cov``:
    (major sigma m, minor sigma m, angle of the major axis rad)."""
    a, b, d = cov[0], cov[1], cov[n + 1]
    mean, diff = (a + d) / 2, (a - d) / 2
    r = math.hypot(diff, b)
    return (
        math.sqrt(max(mean + r, 0.0)),
        math.sqrt(max(mean - r, 0.0)),
        0.5 * math.atan2(2 * b, a - d),
    )


def _text(x: float, y: float, text: str) -> dict[str, Any]:
    return {
        "pose": planar_pose(x, y, 0.0, 0.3),
        "billboard": True,
        "font_size": 14.0,
        "scale_invariant": True,
        "color": TEXT_COLOR,
        "text": text,
    }


def scene_update(entities: list[dict[str, Any]], deletions: list | None = None) -> dict:
    return {"deletions": deletions or [], "entities": entities}


def _entity(eid: str, ts: dict[str, int], **primitives: Any) -> dict[str, Any]:
    return {"timestamp": ts, "frame_id": MAP_FRAME, "id": eid, "frame_locked": False, **primitives}


class ChannelBuilder:
    """Turns zigloc objects into ``Message`` values. ``epoch_s`` is added to fleet times to
    make stamps. It remembers the newest pose of each robot (a sighting's line joins them)
    and the landmarks drawn (so one that disappears is deleted)."""

    def __init__(self, epoch_s: float = 0.0) -> None:
        self.epoch_s = epoch_s
        self.poses: dict[int, dict[str, Any]] = {}
        self._landmarks: set[int] = set()
        self._scene: dict[int, tuple[int, float, float, float]] = {}  # robot -> ns, xx, xy, yy
        self._estimate_sent: dict[int, int] = {}  # robot -> stamp of its last estimate (ns)
        self._pose_json: dict[int, tuple[str, str]] = {}  # robot -> its position, orientation
        self._entity_json: dict[int, str] = {}  # robot -> its entity's constant part (JSON)

    def ns(self, fleet_t: float) -> int:
        return round((fleet_t + self.epoch_s) * 1e9)

    def pose_tick(
        self, batch: list[dict[str, Any]], want: Callable[[str], bool] = _every
    ) -> list[Message]:
        """One tick's ``POSE`` objects (the newest of each robot since the last tick) as at
        most four messages, each built only when ``want(topic)`` (a sink reads it):

        - ``/tf``: one ``FrameTransforms``, map -> robot_<id> for each robot with a fix here;
        - ``/robots/poses``: one ``PosesInFrame`` of every robot with a fix (robot id order);
        - ``/zigloc/estimates``: those due (``ESTIMATE_PERIOD_S``) and those without a fix
          (mode 1: why it is held), in one ``zigloc.Estimates``;
        - ``/scene/robots``: the entities due (``_scene_due``) in one ``SceneUpdate``.

        Stamped with the newest pose's time; each transform has its own pose's time."""
        fixed: list[tuple[dict[str, Any], int]] = []
        held: list[tuple[dict[str, Any], int]] = []
        ns = -1
        epoch, poses, pose_json = self.epoch_s, self.poses, self._pose_json
        for p in batch:
            n = round(((p.get("time") or 0.0) + epoch) * 1e9)
            ns = max(ns, n)
            if p.get("mode", 3) < 2:
                held.append((p, n))
                continue
            rid = p["robot"]
            poses[rid] = p
            pose_json[rid] = _planar_json(p["x"], p["y"], p["yaw"])
            fixed.append((p, n))
        if ns < 0:
            return []
        out: list[Message] = []
        if fixed and want("/tf"):
            out.append(self._transforms(fixed, ns))
        if fixed and want("/robots/poses"):
            out.append(self._poses_in_frame(ns))
        if want("/zigloc/estimates"):
            due = [(p, n) for p, n in fixed if self._due(self._estimate_sent, p["robot"], n)]
            if due or held:
                out.append(_estimates(due, held, ns))
        if fixed and want("/scene/robots"):
            ents = [
                self._robot_entity(p["robot"], p, n)
                for p, n in fixed
                if self._scene_due(p["robot"], n, p["cov"])
            ]
            if ents:
                data = f'{{"deletions":[],"entities":[{",".join(ents)}]}}'.encode()
                out.append(Message("/scene/robots", schemas.SCENE_UPDATE, None, ns, data))
        return out

    def _transforms(self, fixed: list[tuple[dict[str, Any], int]], ns: int) -> Message:
        parts = []
        for p, n in fixed:
            rid = p["robot"]
            position, orientation = self._pose_json[rid]
            sec, nsec = divmod(n, 1_000_000_000)
            parts.append(
                f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"parent_frame_id":"{MAP_FRAME}",'
                f'"child_frame_id":"{robot_frame(rid)}","translation":{position},'
                f'"rotation":{orientation}}}'
            )
        data = f'{{"transforms":[{",".join(parts)}]}}'.encode()
        return Message("/tf", schemas.FRAME_TRANSFORMS, None, ns, data)

    def _poses_in_frame(self, ns: int) -> Message:
        sec, nsec = divmod(ns, 1_000_000_000)
        poses = ",".join(
            f'{{"position":{pos},"orientation":{ori}}}'
            for _, (pos, ori) in sorted(self._pose_json.items())
        )
        data = (
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":"{MAP_FRAME}",'
            f'"poses":[{poses}]}}'
        ).encode()
        return Message("/robots/poses", schemas.POSES_IN_FRAME, None, ns, data)

    @staticmethod
    def _due(sent: dict[int, int], rid: int, ns: int) -> bool:
        last = sent.get(rid)
        if last is not None and 0 <= ns - last < ESTIMATE_PERIOD_S * 1e9:
            return False
        sent[rid] = ns
        return True

    def _scene_due(self, rid: int, ns: int, cov: list[float]) -> bool:
        """A robot's entity rides on its frame (``frame_locked``): the transform moves it at
        the pose rate, the entity itself is sent again only when its position covariance
        changed (an entry of its 2x2 by more than ``SCENE_CHANGE`` of the old trace; at most
        every ``SCENE_MIN_PERIOD_S``) or ``SCENE_PERIOD_S`` has passed (fleet time)."""
        last = self._scene.get(rid)
        a, b, d = cov[0], cov[1], cov[4]
        if last is not None:
            t0, a0, b0, d0 = last
            age = ns - t0
            if 0 <= age < SCENE_MIN_PERIOD_S * 1e9:
                return False
            bound = SCENE_CHANGE * (a0 + d0)
            same = abs(a - a0) <= bound and abs(d - d0) <= bound and abs(b - b0) <= bound
            if same and age < SCENE_PERIOD_S * 1e9:
                return False
        self._scene[rid] = (ns, a, b, d)
        return True

    def _robot_entity(self, rid: int, p: dict[str, Any], ns: int) -> str:
        """The robot's 1-sigma ellipse, heading arrow and label, in its own frame, as JSON:
        the ellipse and stamp by format string, the rest made once per robot."""
        rest = self._entity_json.get(rid)
        if rest is None:
            rest = self._entity_json[rid] = json.dumps(
                {
                    "frame_id": robot_frame(rid),
                    "id": robot_frame(rid),
                    "frame_locked": True,
                    "arrows": [
                        {"pose": planar_pose(0.0, 0.0), "shaft_length": 0.25,
                         "shaft_diameter": 0.04, "head_length": 0.1, "head_diameter": 0.1,
                         "color": ROBOT_COLOR}
                    ],
                    "texts": [_text(0.0, 0.0, f"robot {rid}")],
                    "metadata": [{"key": "robot", "value": str(rid)}],
                },
                separators=(",", ":"),
            )  # fmt: skip
        major, minor, angle = ellipse(p["cov"], 3)
        half = (angle - p["yaw"]) / 2
        sec, nsec = divmod(ns, 1_000_000_000)
        cyl = (
            f'{{"pose":{{"position":{{"x":0.0,"y":0.0,"z":0.0}},"orientation":{{"x":0.0,'
            f'"y":0.0,"z":{_num(math.sin(half))},"w":{_num(math.cos(half))}}}}},'
            f'"size":{{"x":{_num(2 * major)},"y":{_num(2 * minor)},"z":0.01}},'
            f'"bottom_scale":1.0,"top_scale":1.0,"color":{ROBOT_COLOR_JSON}}}'
        )
        return f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"cylinders":[{cyl}],{rest[1:]}'

    def landmarks(self, map_obj: dict[str, Any], fleet_t: float) -> list[Message]:
        """A ``MAP``: one SceneUpdate with every landmark's ellipse, marker and label (grey:
        surveyed, orange: mapped), deleting those no longer in the map."""
        ns = self.ns(fleet_t)
        sec, nsec = divmod(ns, 1_000_000_000)
        ts = f'{{"sec":{sec},"nsec":{nsec}}}'
        ids = {lm["id"] for lm in map_obj["landmarks"]}
        entities = ",".join(_landmark_entity(lm, ts) for lm in map_obj["landmarks"])
        deletions = ",".join(
            f'{{"timestamp":{ts},"type":0,"id":"landmark_{i}"}}'
            for i in sorted(self._landmarks - ids)
        )
        self._landmarks = ids
        data = f'{{"deletions":[{deletions}],"entities":[{entities}]}}'.encode()
        return [Message("/scene/landmarks", schemas.SCENE_UPDATE, None, ns, data)]

    def sightings(self, seen_by: list[tuple[int, list[int]]], fleet_t: float) -> list[Message]:
        """A tick's robot-robot sightings, (robot, the robots it saw): one SceneUpdate with a
        line from each robot to each it saw, between their newest poses, gone after
        ``SIGHTING_LIFETIME_S``; a robot with no pose yet draws no line."""
        ns = self.ns(fleet_t)
        ts = stamp(ns)
        life = stamp(round(SIGHTING_LIFETIME_S * 1e9))
        entities: dict[str, dict[str, Any]] = {}  # one line per pair: the newest sighting
        for robot, seen in seen_by:
            a = self.poses.get(robot)
            for s in seen:
                b = self.poses.get(s)
                if a is None or b is None:
                    continue
                line = {
                    "type": 0,
                    "pose": planar_pose(0.0, 0.0),
                    "thickness": 0.03,
                    "scale_invariant": False,
                    "points": [
                        {"x": a["x"], "y": a["y"], "z": 0.05},
                        {"x": b["x"], "y": b["y"], "z": 0.05},
                    ],
                    "color": SIGHTING_COLOR,
                }
                eid = f"sighting_{robot}_{s}"
                entities[eid] = {**_entity(eid, ts, lines=[line]), "lifetime": life}
        if not entities:
            return []
        update = scene_update(list(entities.values()))
        return [Message("/scene/sightings", schemas.SCENE_UPDATE, update, ns)]

    def links(self, robots_obj: dict[str, Any], fleet_t: float) -> list[Message]:
        """A ``ROBOTS`` object (LQI, RSSI, lost, battery per robot) on ``/zigloc/links``."""
        return [Message("/zigloc/links", schemas.LINKS, robots_obj, self.ns(fleet_t))]

    def status(self, status_obj: dict[str, Any], fleet_t: float) -> list[Message]:
        """A ``STATUS`` object (estimator and link counters) on ``/zigloc/status``."""
        return [Message("/zigloc/status", schemas.STATUS, status_obj, self.ns(fleet_t))]

    def log(self, level: int, name: str, text: str, fleet_t: float) -> list[Message]:
        """A fault as a ``foxglove.Log`` on ``/zigloc/log``."""
        ns = self.ns(fleet_t)
        msg = {"timestamp": stamp(ns), "level": level, "message": text, "name": name,
               "file": "", "line": 0}  # fmt: skip
        return [Message("/zigloc/log", schemas.LOG, msg, ns)]

    def truth(self, truth_obj: dict[str, Any], fleet_t: float) -> list[Message]:
        """A ``TRUTH`` object (a simulator's true poses) as a PoseInFrame per robot."""
        ns = self.ns(fleet_t)
        ts = stamp(ns)
        out = []
        for rid, (x, y, yaw) in sorted(
            truth_obj.get("robots", {}).items(), key=lambda kv: int(kv[0])
        ):
            msg = {"timestamp": ts, "frame_id": MAP_FRAME, "pose": planar_pose(x, y, yaw)}
            out.append(Message(truth_topic(int(rid)), schemas.POSE_IN_FRAME, msg, ns))
        return out

    def raw_frame(self, obj: dict[str, Any], fleet_t: float) -> list[Message]:
        """A decoded ZNP frame (as ``zigloc decode`` prints it) on ``/zigloc/raw/znp``."""
        return [Message("/zigloc/raw/znp", schemas.RAW_FRAME, obj, self.ns(fleet_t))]

    def raw_robot(self, obj: dict[str, Any], fleet_t: float) -> list[Message]:
        """A decoded robot message (or its validation error) on ``/zigloc/raw/robot``."""
        return [Message("/zigloc/raw/robot", schemas.RAW_ROBOT, obj, self.ns(fleet_t))]


def _estimates(
    due: list[tuple[dict[str, Any], int]], held: list[tuple[dict[str, Any], int]], ns: int
) -> Message:
    """``zigloc.Estimates``: a row per robot (id order). With a fix, the schema's fields
    by format string (time, pose, ``cov``, ``sigma_xy_m`` = sqrt of the mean position
    variance m, ``sigma_yaw_rad``, ``n_eff``, ``robot_time``); without one, the ``POSE``
    object as it is (its reason)."""
    rows: list[tuple[int, str]] = []
    for p, _ in due:
        cov = p["cov"]
        sxy = math.sqrt(max(0.0, (cov[0] + cov[4]) / 2))
        syaw = math.sqrt(max(0.0, cov[8]))
        rt = p.get("robot_time")
        rows.append((
            p["robot"],
            f'{{"robot":{p["robot"]},"time":{_num(p.get("time") or 0.0)},"mode":{p["mode"]},'
            f'"x":{_num(p["x"])},"y":{_num(p["y"])},"yaw":{_num(p["yaw"])},'
            f'"cov":[{",".join([f"{c:.9g}" for c in cov])}],"sigma_xy_m":{_num(sxy)},'
            f'"sigma_yaw_rad":{_num(syaw)},"n_eff":{_num(p.get("n_eff", 0.0))}'
            + (f',"robot_time":{_num(rt)}}}' if rt is not None else "}"),
        ))  # fmt: skip
    for p, _ in held:
        row = {k: v for k, v in p.items() if k != "class"}
        rows.append((p["robot"], json.dumps(row, separators=(",", ":"))))
    rows.sort(key=lambda r: r[0])
    sec, nsec = divmod(ns, 1_000_000_000)
    data = (
        f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"robots":[{",".join(r for _, r in rows)}]}}'
    ).encode()
    return Message("/zigloc/estimates", schemas.ESTIMATES, None, ns, data)


def _landmark_entity(lm: dict[str, Any], ts: str) -> str:
    """A landmark's entity as JSON (format strings): its 1-sigma ellipse, a 5 cm marker
    and its label at its position in ``map``, metadata ``landmark`` and ``kind``."""
    lid = lm["id"]
    kind = "surveyed" if lm.get("surveyed") else "mapped"
    color = SURVEYED_COLOR_JSON if kind == "surveyed" else MAPPED_COLOR_JSON
    x, y = _num(lm["x"]), _num(lm["y"])
    major, minor, angle = ellipse(lm["cov"], 2)
    ori = f'{{"x":0.0,"y":0.0,"z":{_num(math.sin(angle / 2))},"w":{_num(math.cos(angle / 2))}}}'
    cyl = (
        f'{{"pose":{{"position":{{"x":{x},"y":{y},"z":0.0}},"orientation":{ori}}},'
        f'"size":{{"x":{_num(2 * major)},"y":{_num(2 * minor)},"z":0.01}},'
        f'"bottom_scale":1.0,"top_scale":1.0,"color":{color}}}'
    )
    marker = (
        f'{{"pose":{{"position":{{"x":{x},"y":{y},"z":0.0}},"orientation":{IDENTITY_JSON}}},'
        f'"size":{{"x":0.1,"y":0.1,"z":0.01}},"bottom_scale":1.0,"top_scale":1.0,'
        f'"color":{color}}}'
    )
    text = (
        f'{{"pose":{{"position":{{"x":{x},"y":{y},"z":0.3}},"orientation":{IDENTITY_JSON}}},'
        f'"billboard":true,"font_size":14.0,"scale_invariant":true,"color":{TEXT_COLOR_JSON},'
        f'"text":"L{lid}"}}'
    )
    return (
        f'{{"timestamp":{ts},"frame_id":"{MAP_FRAME}","id":"landmark_{lid}",'
        f'"frame_locked":false,"cylinders":[{cyl},{marker}],"texts":[{text}],'
        f'"metadata":[{{"key":"landmark","value":"{lid}"}},{{"key":"kind","value":"{kind}"}}]}}'
    )


def fault_log(ev: Any) -> tuple[int, str, str] | None:
    """The ``/zigloc/log`` entry (level, logger name, text) of a bus event that is a fault,
    or None. Events are matched by class name, so this module needs no bus import."""
    kind = type(ev).__name__
    if kind == "InvalidMessage":
        who = f"robot {ev.robot}" if ev.robot is not None else f"nwk 0x{ev.nwk:04x}"
        return (
            LOG_WARNING,
            "zigloc.pipeline",
            f"invalid message from {who}: {ev.field}: {ev.reason}",
        )
    if kind == "RobotLeft":
        who = f"robot {ev.robot}" if ev.robot is not None else f"nwk 0x{ev.nwk:04x}"
        return (
            LOG_WARNING,
            "zigloc.pipeline",
            f"{who} left the network" + (" (to rejoin)" if ev.rejoin else ""),
        )
    if kind == "CoordinatorReset":
        return LOG_ERROR, "zigloc.radio", f"coordinator reset ({ev.reason})"
    if kind == "DeviceChanged":
        if ev.up:
            return LOG_INFO, "zigloc.radio", "radio up"
        return LOG_ERROR, "zigloc.radio", "radio down"
    return None
