"""Which radio node speaks for which robot: robot N is bound to the IEEE address of the first
node heard as robot N; a message for robot N from any other node is rejected before it reaches
the registry or the estimator, and counted by robot and by source.

Sans-I/O. The address book (NWK -> IEEE) is filled from the coordinator's device table at
start-up, from join announcements (TC_DEV_IND, END_DEVICE_ANNCE) and from the saved bindings;
a NWK address may change when a robot rejoins, its IEEE address does not, so bindings are by
IEEE. A message from a NWK address whose IEEE address is unknown is rejected too (it cannot be
checked). ``on_change`` is called with the bindings whenever one is made or released (the
daemon saves them in the state directory).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gateway.core.counters import Counters

BINDING_COUNTERS = ("accepted", "rejected", "rejected_unknown_source", "bound", "unbound")


@dataclass(frozen=True, slots=True)
class Rejection:
    robot: int
    nwk: int
    ieee: str | None  # None: a NWK address with no known IEEE address
    bound_to: str | None


class Bindings:
    def __init__(
        self,
        saved: dict[int, dict[str, Any]] | None = None,
        on_change: Callable[[dict[int, dict[str, Any]]], None] | None = None,
    ) -> None:
        self.robots: dict[int, dict[str, Any]] = {}
        self.addresses: dict[int, str] = {}
        self.on_change = on_change
        self.counters = Counters(BINDING_COUNTERS)
        self.counters.group("rejected_by_robot")
        self.counters.group("rejected_by_source")
        for rid, b in (saved or {}).items():
            self.robots[int(rid)] = {"ieee": str(b["ieee"]).lower(), "nwk": b.get("nwk")}
            if b.get("nwk") is not None:
                self.addresses.setdefault(int(b["nwk"]), str(b["ieee"]).lower())

    def learn(self, nwk: int, ieee: str) -> None:
        """NWK ``nwk`` is the node with IEEE ``ieee`` (a join, a rejoin, the device table)."""
        ieee = ieee.lower()
        for other in [n for n, i in self.addresses.items() if i == ieee and n != nwk]:
            del self.addresses[other]
        self.addresses[nwk] = ieee

    def forget(self, nwk: int) -> None:
        self.addresses.pop(nwk, None)

    def check(self, robot: int, nwk: int) -> Rejection | None:
        """None if the node at ``nwk`` may speak for ``robot`` (binding it if it is the first)."""
        ieee = self.addresses.get(nwk)
        bound = self.robots.get(robot)
        if ieee is None:
            return self._reject(Rejection(robot, nwk, None, bound["ieee"] if bound else None))
        if bound is None:
            self.robots[robot] = {"ieee": ieee, "nwk": nwk}
            self.counters["bound"] += 1
            self._changed()
        elif bound["ieee"] != ieee:
            return self._reject(Rejection(robot, nwk, ieee, bound["ieee"]))
        elif bound.get("nwk") != nwk:
            bound["nwk"] = nwk
            self._changed()
        self.counters["accepted"] += 1
        return None

    def _reject(self, r: Rejection) -> Rejection:
        self.counters["rejected"] += 1
        if r.ieee is None:
            self.counters["rejected_unknown_source"] += 1
        self.counters.by("rejected_by_robot", str(r.robot))
        self.counters.by("rejected_by_source", r.ieee or f"0x{r.nwk:04x}")
        return r

    def unbind(self, robot: int) -> bool:
        if self.robots.pop(robot, None) is None:
            return False
        self.counters["unbound"] += 1
        self._changed()
        return True

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change({k: dict(v) for k, v in self.robots.items()})

    def to_json(self) -> list[dict[str, Any]]:
        return [
            {
                "robot": r,
                "ieee_addr": b["ieee"],
                **({"nwk_addr": f"0x{b['nwk']:04x}"} if b.get("nwk") is not None else {}),
            }
            for r, b in sorted(self.robots.items())
        ]
