"""The radio nodes around the fake coordinator: the world's robots, and strangers (an unlisted
node, a rogue speaking in a robot's name), sans-I/O.

A node holds the credentials of one network (PAN id, extended PAN id, channel, network key) once
it has joined, as a real node keeps them in its own NV. Its frames reach the host only if:

- the coordinator's network is up and is the one the node holds (a coordinator that forms a new
  network loses every node: each must be paired again, counted in ``re_pairings``);
- the coordinator knows the node (its address manager, in NV, lists its IEEE address): frames
  from nodes not joined are refused;
- the coordinator's outgoing NWK frame counter is above the last one the node accepted (a
  coordinator restored with an old counter looks like a replay to its nodes, which then drop its
  acknowledgements and their own frames go unanswered until the counter catches up).

Joining is possible only while the coordinator permits it. ``paired`` robots (the default) are
joined to whatever network runs when the world starts, as an installer would have paired them;
``unpaired`` ones join like any node, when joining is open.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from gateway.fake.zstack import NetworkView
from protocol.znp import request

if TYPE_CHECKING:
    from gateway.fake.radio import FakeRadio

ROGUE_IEEE = "00:12:4b:00:de:ad:be:ef"
STRANGER_LQI = 120
DEVICE_TYPE_ROUTER, DEVICE_TYPE_END_DEVICE = 1, 2
RELATION_PARENT, RELATION_CHILD = 0, 1


def robot_ieee(robot: int) -> str:
    return f"00:12:4b:00:00:00:00:{robot:02x}"


@dataclass
class Node:
    ieee: str
    robot: int | None = None  # the world's robot this node is; None: a stranger
    nwk: int | None = None
    network: tuple[int, str, int, bytes] | None = None  # credentials held (NetworkView.identity)
    last_fc: int = -1  # the coordinator's highest NWK frame counter this node accepted
    pairings: int = 0
    rogue_as: int | None = None  # a rogue sends forged messages in this robot's name
    router: bool = False
    parent: int = 0  # NWK address of its parent (0: the coordinator)


class Nodes:
    def __init__(
        self,
        radio: Callable[[], FakeRadio],
        lqi: Callable[[Node], int],
        paired: bool = True,
        seed: int = 0,
    ) -> None:
        self.radio = radio
        self.lqi = lqi
        self.paired = paired
        self.rng = random.Random(seed ^ 0x0DE5)
        self.nodes: dict[str, Node] = {}
        self.stats: dict[str, int] = {}

    def _count(self, key: str, n: int = 1) -> None:
        self.stats[key] = self.stats.get(key, 0) + n

    def robot(self, rid: int) -> Node:
        ieee = robot_ieee(rid)
        if ieee not in self.nodes:
            self.nodes[ieee] = Node(ieee, robot=rid)
        return self.nodes[ieee]

    def stranger(self, ieee: str, rogue_as: int | None = None) -> Node:
        node = self.nodes.setdefault(ieee, Node(ieee))
        node.rogue_as = rogue_as
        return node

    def by_nwk(self, nwk: int) -> Node | None:
        return next((n for n in self.nodes.values() if n.nwk == nwk and n.network), None)

    # --- joining ---------------------------------------------------------------------------
    def _new_nwk(self, node: Node) -> int:
        used = {n.nwk for n in self.nodes.values()}
        if node.robot is not None and node.pairings == 0 and 0x1000 + node.robot not in used:
            return 0x1000 + node.robot
        while (nwk := self.rng.randrange(0x0001, 0xFFF8)) in used:
            pass
        return nwk

    def _admit(self, node: Node, net: NetworkView) -> list[bytes]:
        radio = self.radio()
        node.nwk = self._new_nwk(node)
        if not radio.nv.add_device(node.ieee, node.nwk):
            self._count("join_table_full")
            return []
        if node.pairings and node.robot is not None:
            self._count("re_pairings")
        node.network = net.identity
        node.pairings += 1
        node.last_fc = radio.nv.count_frame()  # the transport key, secured with the new counter
        self._count("joins")
        return self.announce(node)

    def announce(self, node: Node) -> list[bytes]:
        assert node.nwk is not None
        return [
            request(
                "ZDO_TC_DEV_IND",
                src_nwk_addr=node.nwk,
                src_ieee_addr=node.ieee,
                parent_nwk_addr=node.parent,
            ).to_bytes(),
            request(
                "ZDO_END_DEVICE_ANNCE_IND",
                src_addr=node.nwk,
                nwk_addr=node.nwk,
                ieee_addr=node.ieee,
                capabilities=0x8E if node.router else 0x80,
            ).to_bytes(),
        ]

    def try_join(self, node: Node) -> list[bytes]:
        """An association attempt; frames for the host, or [] if refused (joining closed)."""
        radio = self.radio()
        if radio.network is None or not radio.permit_open:
            self._count("joins_refused")
            return []
        return self._admit(node, radio.network)

    def pair_world(self, robots: list[int]) -> list[bytes]:
        """The installer pairs the world's robots with the running network (``paired`` mode)."""
        net = self.radio().network
        if not self.paired or net is None:
            return []
        out: list[bytes] = []
        for r in robots:
            node = self.robot(r)
            if node.network is None:
                out += self._admit(node, net)
        return out

    def rejoin(self, node: Node) -> list[bytes]:
        """A node rejoins (same network, same IEEE) and gets a new NWK address."""
        radio = self.radio()
        if node.network is None or radio.network is None or node.network != radio.network.identity:
            return []
        node.nwk = self._new_nwk(node)
        radio.nv.add_device(node.ieee, node.nwk)
        self._count("rejoins")
        return self.announce(node)

    # --- the Air protocol of FakeRadio -----------------------------------------------------
    def network_up(self, net: NetworkView) -> list[bytes]:
        """Nodes already joined stay joined silently (they do not announce again)."""
        return []

    def leave(self, nwk: int, ieee: str, rejoin: bool) -> list[bytes]:
        node = self.by_nwk(nwk)
        if node is None or ieee not in (node.ieee, "00:00:00:00:00:00:00:00"):
            return []
        self.radio().nv.remove_device(node.ieee)
        self._count("left_on_request")
        frame = request(
            "ZDO_LEAVE_IND",
            src_addr=nwk,
            ext_addr=node.ieee,
            request=0,
            remove=0,
            rejoin=int(rejoin),
        ).to_bytes()
        node.network, node.nwk = None, None
        return [frame]

    def lqi_table(self, dst: int) -> list[dict[str, Any]] | None:
        radio = self.radio()
        net = radio.network
        if net is None:
            return []
        joined = [n for n in self.nodes.values() if n.network == net.identity and n.nwk is not None]
        if dst == 0:
            members = [n for n in joined if n.parent == 0]
            parent: list[dict[str, Any]] = []
        else:
            me = next((n for n in joined if n.nwk == dst), None)
            if me is None or not me.router:
                return None
            members = [n for n in joined if n.parent == dst]
            parent = [self._record(net, net.coordinator_ieee, 0, 0, RELATION_PARENT, self.lqi(me))]
        return parent + [
            self._record(
                net,
                n.ieee,
                n.nwk or 0,
                DEVICE_TYPE_ROUTER if n.router else DEVICE_TYPE_END_DEVICE,
                RELATION_CHILD,
                self.lqi(n),
            )
            for n in members
        ]

    @staticmethod
    def _record(
        net: NetworkView, ieee: str, nwk: int, dtype: int, relation: int, lqi: int
    ) -> dict[str, Any]:
        return {
            "extended_pan_id": net.extended_pan_id,
            "extended_address": ieee,
            "network_address": nwk,
            "device_type_rx_relation": dtype | (1 << 2) | (relation << 4),
            "permit_joining": 0,
            "depth": 1,
            "lqi": max(0, min(255, lqi)),
        }

    # --- frames from a node ----------------------------------------------------------------
    def uplink(self, node: Node) -> str | None:
        """Whether a frame from ``node`` reaches the host now: None, or why it does not."""
        radio = self.radio()
        net = radio.network
        if net is None or not radio.in_app or radio.faults.frozen:
            return "coordinator_down"
        if node.network is None:
            return "not_joined"
        if node.network != net.identity:
            return "other_network"
        if node.ieee not in radio.nv.devices():
            return "unknown_to_coordinator"
        fc = radio.nv.count_frame()  # the coordinator's APS acknowledgement
        if fc <= node.last_fc:
            return "stale_frame_counter"
        node.last_fc = fc
        return None

    def summary(self) -> dict[str, Any]:
        return {
            **self.stats,
            "nodes": {
                n.ieee: {
                    "robot": n.robot,
                    "nwk": n.nwk,
                    "joined": n.network is not None,
                    "pairings": n.pairings,
                    "rogue_as": n.rogue_as,
                }
                for n in self.nodes.values()
            },
        }
