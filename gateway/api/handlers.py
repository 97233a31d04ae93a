"""Request handlers of the socket API: one function per request class, read from a table.

Handlers read the gateway's state through ``GatewayState`` (implemented by the daemon) and
build their replies with ``gateway.api.schema``. A handler raises ``ValueError``/``TypeError``/
``KeyError`` for a bad request; the server answers that with an ``ERROR``.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any, Protocol

from gateway.api import schema
from gateway.api.watch import Subscription, WatchPolicy


class GatewayState(Protocol):
    """What the outputs may read of the daemon (every value is a schema object)."""

    def status(self) -> dict[str, Any]: ...
    def device(self) -> dict[str, Any]: ...
    def robots(self) -> list[dict[str, Any]]: ...
    def poses(self) -> list[dict[str, Any]]: ...
    def landmarks(self) -> list[dict[str, Any]]: ...
    def network_ops(self) -> Any: ...  # gateway.runtime.network.NetworkManager, or None
    def zones(self) -> dict[str, Any]: ...
    def site_object(self) -> dict[str, Any]: ...
    def history(self, req: dict[str, Any]) -> dict[str, Any]: ...


Replies = list[dict[str, Any]]
Handler = Callable[
    [GatewayState, Subscription, dict[str, Any], float], Replies | Awaitable[Replies]
]


def _version(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.version_object()]


def _status(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [st.status()]


def _devices(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.devices_object([st.device()])]


def _robots(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.robots_object(st.robots())]


def _poses(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.poses_object(st.poses())]


def _map(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.map_object(st.landmarks())]


def _poll(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.poll_object(st.poses(), st.robots())]


def _watch(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    policy = WatchPolicy.from_request(req, hz)
    sub.set_policy(policy)
    out: list[dict[str, Any]] = [policy.echo(), schema.devices_object([st.device()])]
    if policy.enable:
        out += [p for p in st.poses() if policy.robots is None or p["robot"] in policy.robots]
    return out


def _ops(st: GatewayState) -> Any:
    ops = st.network_ops()
    if ops is None:
        raise ValueError("this daemon does not manage the network")
    return ops


async def _permit_join(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    seconds = int(req.get("seconds", 60))
    if not 0 <= seconds <= 254:
        raise ValueError("seconds: 0 (close) to 254")
    await _ops(st).permit_join(seconds)
    return [schema.permit_join_object(seconds)]


async def _backup(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.backup_object(await _ops(st).backup_now())]


def _unbind(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    robot = int(req["robot"])
    b = _ops(st).bindings
    if not b.unbind(robot):
        raise ValueError(f"robot {robot} is not bound")
    return [schema.unbind_object(robot, b.to_json())]


def _bindings(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.bindings_object(_ops(st).bindings.to_json())]


async def _network(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [schema.network_object(await _ops(st).network_map())]


def _zones(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [st.zones()]


def _history(st: GatewayState, sub: Subscription, req: dict[str, Any], hz: float) -> list:
    return [st.history(req)]


HANDLERS: dict[str, Handler] = {
    "VERSION": _version,
    "STATUS": _status,
    "DEVICES": _devices,
    "ROBOTS": _robots,
    "POSES": _poses,
    "MAP": _map,
    "POLL": _poll,
    "WATCH": _watch,
    "PERMIT_JOIN": _permit_join,
    "BACKUP": _backup,
    "UNBIND": _unbind,
    "BINDINGS": _bindings,
    "NETWORK": _network,
    "ZONES": _zones,
    "HISTORY": _history,
}
assert set(HANDLERS) == set(schema.REQUEST_CLASSES)


def handle(
    state: GatewayState, sub: Subscription, cls: str, req: dict[str, Any], default_hz: float
) -> Replies | Awaitable[Replies]:
    """Replies to one request of class ``cls`` (already validated by the codec); requests
    that talk to the radio (PERMIT_JOIN, BACKUP, NETWORK) return an awaitable of them."""
    return HANDLERS[cls](state, sub, req, default_hz)
