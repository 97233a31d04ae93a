"""Requests on ``bridge/request/<name>``: the payload parser and the table of handlers.

A request is an empty payload or a JSON object (at most ``MAX_REQUEST_BYTES``), optionally with
a ``transaction`` (a string, number, boolean or null, echoed in the reply). Each handler takes
the gateway state and the parsed request and returns the reply's ``data``; a ``ValueError``
from a handler is an error reply. Adding a request is adding a row to ``REQUESTS``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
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
