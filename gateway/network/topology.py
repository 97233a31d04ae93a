"""The network map from the devices' LQI neighbour tables (ZDO_MGMT_LQI_RSP records), pure.

``build_map(tables, ...)``: ``tables`` maps each device that answered (its NWK address) to its
neighbour records; the result has ``nodes`` (IEEE, NWK, type, the robot bound to it) and
``links`` (reporter -> neighbour, the LQI the reporter measured, the relationship: parent,
child, sibling), the shape zigbee2mqtt's ``networkmap`` raw format has. ``to_graphviz`` turns
it into a DOT graph (an edge per link, labelled with the LQI; a child's edge is solid, a
sibling's dashed), like zigbee2mqtt's graphviz output.
"""

from __future__ import annotations

from typing import Any

DEVICE_TYPES = {0: "coordinator", 1: "router", 2: "end_device"}
RELATIONS = {0: "parent", 1: "child", 2: "sibling", 3: "none", 4: "previous_child"}


def decode_record(r: dict[str, Any]) -> dict[str, Any]:
    b = r["device_type_rx_relation"]
    return {
        "ieee": r["extended_address"],
        "nwk": r["network_address"],
        "type": DEVICE_TYPES.get(b & 0x03, "unknown"),
        "rx_on_when_idle": (b >> 2) & 0x03 == 1,
        "relationship": RELATIONS.get((b >> 4) & 0x07, "unknown"),
        "depth": r["depth"],
        "lqi": r["lqi"],
    }


def build_map(
    tables: dict[int, list[dict[str, Any]]],
    coordinator_ieee: str,
    robots_by_ieee: dict[str, int],
    unreachable: list[int] | None = None,
) -> dict[str, Any]:
    nodes: dict[str, dict[str, Any]] = {
        coordinator_ieee: {"ieee": coordinator_ieee, "nwk": "0x0000", "type": "coordinator"}
    }
    by_nwk = {0: coordinator_ieee}
    links = []
    records = {src: [decode_record(r) for r in rs] for src, rs in tables.items()}
    for rs in records.values():
        for r in rs:
            by_nwk[r["nwk"]] = r["ieee"]
            node = nodes.setdefault(r["ieee"], {"ieee": r["ieee"], "nwk": f"0x{r['nwk']:04x}"})
            node.setdefault("type", r["type"])
            if r["ieee"] in robots_by_ieee:
                node["robot"] = robots_by_ieee[r["ieee"]]
    for src, rs in sorted(records.items()):
        src_ieee = by_nwk.get(src, f"0x{src:04x}")
        for r in rs:
            links.append(
                {
                    "source": src_ieee,
                    "target": r["ieee"],
                    "lqi": r["lqi"],
                    "relationship": r["relationship"],
                    "depth": r["depth"],
                }
            )
    out: dict[str, Any] = {"nodes": list(nodes.values()), "links": links}
    if unreachable:
        out["unreachable"] = [f"0x{n:04x}" for n in unreachable]
    return out


def relays(net: dict[str, Any]) -> dict[str, str]:
    """Child IEEE -> the router relaying it (its parent other than the coordinator)."""
    coord = next(n["ieee"] for n in net["nodes"] if n.get("type") == "coordinator")
    return {
        link["target"]: link["source"]
        for link in net["links"]
        if link["relationship"] == "child" and link["source"] != coord
    }


def _label(n: dict[str, Any]) -> str:
    name = (
        "Coordinator"
        if n.get("type") == "coordinator"
        else f"robot {n['robot']}"
        if "robot" in n
        else n["ieee"]
    )
    return f"{name}\\n{n['ieee']} ({n['nwk']})\\n{n.get('type', '?')}"


def to_graphviz(net: dict[str, Any]) -> str:
    lines = ["digraph G {", '  node [shape=box, style="rounded"];']
    for n in net["nodes"]:
        shape = ", shape=doubleoctagon" if n.get("type") == "coordinator" else ""
        lines.append(f'  "{n["ieee"]}" [label="{_label(n)}"{shape}];')
    for link in net["links"]:
        if link["relationship"] == "parent":
            continue  # the child's record of its parent repeats the parent's record of it
        style = "solid" if link["relationship"] == "child" else "dashed"
        lines.append(
            f'  "{link["source"]}" -> "{link["target"]}" [label="{link["lqi"]}", style={style}];'
        )
    lines.append("}")
    return "\n".join(lines) + "\n"
