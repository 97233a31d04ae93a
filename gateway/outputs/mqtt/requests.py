"""Requests on ``bridge/request/<name>``: the payload parser and the table of handlers.

A request is an empty payload or a JSON object (at most ``MAX_REQUEST_BYTES``), optionally with
a ``transaction`` (a string, number, boolean or null, echoed in the reply). Each handler takes
the gateway state and the parsed request and returns the reply's ``data``; a ``ValueError``
from a handler is an error reply. Adding a request is adding a row to ``REQUESTS``; one the
radio must answer (``permit_join``, ``networkmap``) is a row of ``ASYNC_REQUESTS``, whose
handler returns an awaitable the bridge's shell awaits (the publisher stays sans-I/O).
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable
from typing import Any

from gateway.api import schema
from gateway.api.handlers import GatewayState

MAX_REQUEST_BYTES = 64 * 1024
MAX_TRANSACTION_CHARS = 256

RequestHandler = Callable[[GatewayState, dict[str, Any]], Any]


class BadRequest(ValueError):
    """A request that cannot be answered; its text is the reply's ``error``."""


def parse_request(payload: bytes) -> dict[str, Any]:
    """The request object of a payload; ``BadRequest`` says what is wrong (too large, not
    UTF-8, not JSON, nested too deep for the parser, not an object, a bad ``transaction``)."""
    if len(payload) > MAX_REQUEST_BYTES:
        raise BadRequest(f"request of {len(payload)} bytes; at most {MAX_REQUEST_BYTES}")
    try:
        text = payload.decode("utf-8").strip()
        req = json.loads(text) if text else {}
    except UnicodeDecodeError:
        raise BadRequest("request is not UTF-8") from None
    except RecursionError:
        raise BadRequest("request JSON is nested too deep") from None
    except ValueError as exc:
        raise BadRequest(f"request is not JSON: {exc}") from None
    if not isinstance(req, dict):
        raise BadRequest("a request is a JSON object (or empty)")
    tx = req.get("transaction")
    if not (tx is None or isinstance(tx, bool | int | float | str)) or (
        isinstance(tx, str) and len(tx) > MAX_TRANSACTION_CHARS
    ):
        raise BadRequest(
            f"transaction must be a string (at most {MAX_TRANSACTION_CHARS} chars), number, "
            "boolean or null"
        )
    return req


def transaction_of(payload: bytes) -> Any:
    """The ``transaction`` of a request, or None when it cannot be read."""
    try:
        return parse_request(payload).get("transaction")
    except BadRequest:
        return None


def _health_check(st: GatewayState, req: dict[str, Any]) -> dict[str, Any]:
    s = st.status()
    return {
        "healthy": s["phase"] == "running",
        "phase": s["phase"],
        "status": s["status"],
        "robots": s["robots"],
        "uptime_s": s["uptime_s"],
    }


def _robots(st: GatewayState, req: dict[str, Any]) -> list[dict[str, Any]]:
    return st.robots()


def _map(st: GatewayState, req: dict[str, Any]) -> dict[str, Any]:
    return schema.map_object(st.landmarks())


def _snapshot(st: GatewayState, req: dict[str, Any]) -> dict[str, Any]:
    """Everything a restarted consumer needs, in one reply."""
    return {
        "poses": st.poses(),
        "robots": st.robots(),
        "map": schema.map_object(st.landmarks()),
        "device": st.device(),
    }


REQUESTS: dict[str, RequestHandler] = {
    "health_check": _health_check,
    "robots": _robots,
    "map": _map,
    "snapshot": _snapshot,
}


# --- requests the radio answers (the bridge awaits them; zigbee2mqtt's payloads) -------------
def _network(st: GatewayState) -> Any:
    ops = st.network_ops()
    if ops is None:
        raise ValueError("this gateway does not manage its ZigBee network")
    return ops


async def _permit_join(st: GatewayState, req: dict[str, Any]) -> dict[str, Any]:
    """``{"time": S}`` opens joining for S s (1-254), ``{"time": 0}`` (or ``"value": false``)
    closes it; zigbee2mqtt's older ``{"value": true}`` opens it for 254 s."""
    seconds = req.get("time", 254 if req.get("value", True) else 0)
    if req.get("value") is False:
        seconds = 0
    if not isinstance(seconds, int) or isinstance(seconds, bool) or not 0 <= seconds <= 254:
        raise ValueError("time: whole seconds, 0 (close) to 254")
    await _network(st).permit_join(seconds)
    return {"time": seconds, "value": seconds > 0}


async def _networkmap(st: GatewayState, req: dict[str, Any]) -> dict[str, Any]:
    """``{"type": "raw"|"graphviz"}``: the map from the devices' LQI tables."""
    kind = req.get("type", "raw")
    if kind not in ("raw", "graphviz"):
        raise ValueError("type: raw or graphviz")
    net = await _network(st).network_map()
    value = (
        net["graphviz"] if kind == "graphviz" else {k: v for k, v in net.items() if k != "graphviz"}
    )
    return {"type": kind, "routes": False, "value": value}


AsyncRequestHandler = Callable[[GatewayState, dict[str, Any]], Awaitable[Any]]
ASYNC_REQUESTS: dict[str, AsyncRequestHandler] = {
    "permit_join": _permit_join,
    "networkmap": _networkmap,
}
