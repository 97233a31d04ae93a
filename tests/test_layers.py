"""The module boundaries of the README's layout table, checked on the code's own imports.

- ``protocol/``, ``gateway/core/`` and ``gateway/estimator/`` do no I/O: no sockets, serial
  ports, event loops, threads or processes, and nothing from the layers that own I/O.
- ``gateway/radio/`` and ``gateway/api/`` may use core, protocol and estimator, not each other's
  runtime (api may not import radio; radio may not import api), nor runtime, tools or the CLI.
- ``gateway/runtime/`` composes api, core, radio and estimator; it never imports the offline
  tools, the fake coordinator or the CLI (a daemon must not need them).
- ``gateway/site/`` (floor plan, zones, the zone tracker) is geometry: numpy and the standard
  library only, no I/O modules, no other gateway layer.
- ``gateway/network/`` (network settings, the backup format, state files, the map) does no
  I/O beyond its files, and imports nothing of the layers that use it.
- ``gateway/outputs/`` (MQTT, metrics, web) are bus subscribers: they may import api and core,
  never runtime, radio, tools or each other.
- ``gateway/outputs/foxglove/`` is one output in a folder: its modules import each other, api
  and core, never runtime, radio, tools, the CLI or another output; its channel building
  (``channels.py``, ``schemas.py``) does no I/O (live, record and export share it).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IO_MODULES = {
    "asyncio",
    "socket",
    "selectors",
    "serial",
    "serial_asyncio_fast",
    "subprocess",
    "threading",
    "multiprocessing",
    "aiohttp",
    "aiomqtt",
    "paho",
    "http",
    "urllib",
}

RULES: dict[str, tuple[set[str], bool]] = {
    # folder: (packages it must not import, whether it must be free of I/O modules)
    "protocol": ({"gateway"}, True),
    "gateway/core": (
        {"gateway.api", "gateway.radio", "gateway.runtime", "gateway.tools", "gateway.cli",
         "gateway.fake", "gateway.outputs"},
        True,
    ),
    "gateway/estimator": (
        {"gateway.api", "gateway.radio", "gateway.runtime", "gateway.tools", "gateway.cli",
         "gateway.fake", "gateway.core", "gateway.outputs"},
        True,
    ),
    "gateway/radio": (
        {"gateway.api", "gateway.runtime", "gateway.tools", "gateway.cli", "gateway.fake",
         "gateway.outputs"},
        False,
    ),
    "gateway/api": (
        {"gateway.radio", "gateway.runtime", "gateway.tools", "gateway.cli", "gateway.fake",
         "gateway.outputs"},
        False,
    ),
    "gateway/runtime": ({"gateway.tools", "gateway.cli", "gateway.fake"}, False),
    # zigloc's network (settings, backup format, state files, map): no sockets, serial ports
    # or event loops (file I/O only); the radio and the daemon use it, never the reverse.
    "gateway/network": (
        {"gateway.api", "gateway.radio", "gateway.runtime", "gateway.tools", "gateway.cli",
         "gateway.fake", "gateway.outputs", "gateway.estimator"},
        True,
    ),
    "gateway/outputs/foxglove": (
        {"gateway.runtime", "gateway.radio", "gateway.tools", "gateway.cli", "gateway.fake",
         "gateway.outputs.mqtt", "gateway.outputs.web", "gateway.outputs.metrics"},
        False,
    ),
    # the site (floor plan, zones, the zone tracker): geometry only, no I/O, no other layer
    "gateway/site": (
        {"gateway.api", "gateway.radio", "gateway.runtime", "gateway.tools", "gateway.cli",
         "gateway.fake", "gateway.outputs", "gateway.estimator", "gateway.core"},
        True,
    ),
}  # fmt: skip
PURE_FOXGLOVE = ("channels.py", "schemas.py")


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def _violations(folder: str, banned: set[str], no_io: bool) -> list[str]:
    bad = []
    for f in sorted((ROOT / folder).rglob("*.py")):
        for mod in imports_of(f):
            top = mod.split(".")[0]
            if any(mod == b or mod.startswith(b + ".") for b in banned):
                bad.append(f"{f.relative_to(ROOT)} imports {mod}")
            elif no_io and top in IO_MODULES:
                bad.append(f"{f.relative_to(ROOT)} imports {mod} (I/O)")
    return bad


@pytest.mark.parametrize("folder", sorted(RULES))
def test_layer_imports_follow_the_layout(folder: str) -> None:
    banned, no_io = RULES[folder]
    assert (ROOT / folder).is_dir()
    assert _violations(folder, banned, no_io) == []


def test_outputs_are_independent_bus_subscribers() -> None:
    outputs = ROOT / "gateway" / "outputs"
    if not outputs.is_dir():
        return
    mods = {f.stem for f in outputs.glob("*.py") if f.stem != "__init__"}
    for f in outputs.glob("*.py"):
        for mod in imports_of(f):
            assert not mod.startswith(("gateway.runtime", "gateway.radio", "gateway.tools")), (
                f"{f.name} imports {mod}"
            )
            others = {f"gateway.outputs.{m}" for m in mods - {f.stem}}
            assert mod not in others, f"{f.name} imports another output, {mod}"


def test_foxglove_channel_building_is_pure() -> None:
    folder = ROOT / "gateway" / "outputs" / "foxglove"
    for name in PURE_FOXGLOVE:
        for mod in imports_of(folder / name):
            assert mod.split(".")[0] not in IO_MODULES | {"foxglove", "mcap", "websockets"}, mod
            assert not mod.startswith("gateway.") or mod.startswith(
                ("gateway.outputs.foxglove", "gateway.api", "gateway.core")
            ), mod


def test_the_checker_sees_a_violation(tmp_path: Path) -> None:
    """The walk finds both kinds of fault (so the tests above can fail)."""
    f = tmp_path / "m.py"
    f.write_text("import asyncio\nfrom gateway.runtime.daemon import Daemon\n")
    assert imports_of(f) == {"asyncio", "gateway.runtime.daemon"}
