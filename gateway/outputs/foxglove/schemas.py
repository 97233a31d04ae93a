"""The JSON schemas of the channels: Foxglove's well-known types (``foxglove.PoseInFrame``,
``foxglove.PosesInFrame``, ``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``,
``foxglove.Log``; the fields zigloc fills, named and typed as in Foxglove's own schemas, so
the app's 3D, Log and Plot panels read them) and zigloc's JSON channels
(``zigloc.Estimates``, ``zigloc.Links``, ...). Every message is JSON-encoded; a schema is a
``ChannelSchema`` (name, ``jsonschema``, its text). No I/O.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class ChannelSchema:
    """A channel's schema: ``name`` (Foxglove matches well-known types by it), ``encoding``
    (always ``jsonschema``) and ``data`` (the JSON schema's UTF-8 text)."""

    name: str
    encoding: str
    data: bytes


def _obj(props: dict[str, Any], title: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": props}
    if title:
        out["title"] = title
    return out


NUM = {"type": "number"}
INT = {"type": "integer"}
STR = {"type": "string"}
BOOL = {"type": "boolean"}
TIME = _obj({"sec": INT, "nsec": INT})  # seconds and nanoseconds (Unix time, or fleet time)
VEC3 = _obj({"x": NUM, "y": NUM, "z": NUM})
QUAT = _obj({"x": NUM, "y": NUM, "z": NUM, "w": NUM})
POSE = _obj({"position": VEC3, "orientation": QUAT})
COLOR = _obj({"r": NUM, "g": NUM, "b": NUM, "a": NUM})
KEY_VALUE = _obj({"key": STR, "value": STR})


def _array(item: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": item}


CYLINDER = _obj({"pose": POSE, "size": VEC3, "bottom_scale": NUM, "top_scale": NUM, "color": COLOR})
LINE = _obj(
    {
        "type": {"type": "integer", "description": "0 strip, 1 loop, 2 list"},
        "pose": POSE,
        "thickness": NUM,
        "scale_invariant": BOOL,
        "points": _array(VEC3),
        "color": COLOR,
    }
)
TEXT = _obj(
    {"pose": POSE, "billboard": BOOL, "font_size": NUM, "scale_invariant": BOOL,
     "color": COLOR, "text": STR}
)  # fmt: skip
ARROW = _obj(
    {"pose": POSE, "shaft_length": NUM, "shaft_diameter": NUM, "head_length": NUM,
     "head_diameter": NUM, "color": COLOR}
)  # fmt: skip
ENTITY = _obj(
    {
        "timestamp": TIME,
        "frame_id": STR,
        "id": STR,
        "lifetime": _obj({"sec": INT, "nsec": INT}),
        "frame_locked": BOOL,
        "metadata": _array(KEY_VALUE),
        "arrows": _array(ARROW),
        "cylinders": _array(CYLINDER),
        "lines": _array(LINE),
        "texts": _array(TEXT),
    }
)
DELETION = _obj({"timestamp": TIME, "type": INT, "id": STR})


def _schema(name: str, body: dict[str, Any]) -> ChannelSchema:
    body = {**body, "title": name, "$comment": "JSON-encoded; zigloc's subset of the fields"}
    return ChannelSchema(name, "jsonschema", json.dumps(body, sort_keys=True).encode())


POSE_IN_FRAME = _schema(
    "foxglove.PoseInFrame", _obj({"timestamp": TIME, "frame_id": STR, "pose": POSE})
)
POSES_IN_FRAME = _schema(
    "foxglove.PosesInFrame", _obj({"timestamp": TIME, "frame_id": STR, "poses": _array(POSE)})
)
TRANSFORM = _obj(
    {"timestamp": TIME, "parent_frame_id": STR, "child_frame_id": STR,
     "translation": VEC3, "rotation": QUAT}
)  # fmt: skip
FRAME_TRANSFORMS = _schema("foxglove.FrameTransforms", _obj({"transforms": _array(TRANSFORM)}))
SCENE_UPDATE = _schema(
    "foxglove.SceneUpdate", _obj({"deletions": _array(DELETION), "entities": _array(ENTITY)})
)
LOG = _schema(
    "foxglove.Log",
    _obj(
        {"timestamp": TIME, "level": {"type": "integer", "description": "2 info, 3 warning, 4 "
         "error"}, "message": STR, "name": STR, "file": STR, "line": INT}
    ),
)  # fmt: skip
ESTIMATE = _obj(
    {"robot": INT, "time": NUM, "x": NUM, "y": NUM, "yaw": NUM,
     "cov": _array(NUM), "sigma_xy_m": NUM, "sigma_yaw_rad": NUM, "n_eff": NUM,
     "mode": INT, "robot_time": NUM}
)  # fmt: skip
ESTIMATES = _schema("zigloc.Estimates", _obj({"timestamp": TIME, "robots": _array(ESTIMATE)}))
LINKS = _schema("zigloc.Links", _obj({"class": STR, "robots": _array(_obj({"robot": INT}))}))
STATUS = _schema("zigloc.Status", _obj({"class": STR, "counters": {"type": "object"}}))
RAW_FRAME = _schema("zigloc.ZnpFrame", _obj({"type": STR, "command": STR, "payload": STR}))
RAW_ROBOT = _schema("zigloc.RobotMessage", _obj({"nwk": INT, "robot": {"type": "object"}}))
