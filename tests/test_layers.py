"""The module boundaries of the README's layout table, checked on the code's own imports.

- ``protocol/``, ``gateway/core/`` and ``gateway/estimator/`` do no I/O: no sockets, serial
  ports, event loops, threads or processes, and nothing from the layers that own I/O.
- ``gateway/radio/`` and ``gateway/api/`` may use core, protocol and estimator, not each other's
  runtime (api may not import radio; radio may not import api), nor runtime, tools or the CLI.
- ``gateway/runtime/`` composes api, core, radio and estimator; it never imports the offline
  tools, the fake coordinator or the CLI (a daemon must not need them).
- ``gateway/outputs/`` (MQTT, metrics, web) are bus subscribers: they may import api and core,
  never runtime, radio, tools or each other.
- ``gateway/datasets/`` read data sets for the estimator; ``gateway/worlds/`` (simulated and
  recorded worlds) build estimator events and robot packets from them; ``gateway/fake/`` (the
  fake coordinator) plays worlds; ``gateway/tools/`` may use anything but the CLI.
- ``gateway/site/`` (floor plan, zones, the zone tracker) is geometry: numpy and the standard
  library only, no I/O modules, no other gateway layer.
- ``gateway/network/`` (network settings, the backup format, state files, the map) does no
  I/O beyond its files, and imports nothing of the layers that use it.
- ``gateway/outputs/foxglove/`` is one output in a folder: its modules import each other, api
  and core, never runtime, radio, tools, the CLI or another output.
- Every folder has a rule, and the README's layout table names every module (both checked).
"""

from __future__ import annotations

import ast
import re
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

G = "gateway."
PACKAGES = (
    "api", "cli", "core", "datasets", "estimator", "fake", "network", "outputs", "radio",
    "runtime", "site",
)  # fmt: skip
EVERY = {G + m for m in (*PACKAGES, "tools", "worlds")}


def _all_but(*allowed: str) -> set[str]:
    return EVERY - {G + a for a in allowed}


RULES: dict[str, tuple[set[str], bool]] = {
    # folder: (packages it must not import, whether it must be free of I/O modules)
    "protocol": ({"gateway"}, True),
    "gateway": (set(), False),  # config.py, logs.py, __main__.py (checked as files below)
    "gateway/core": (_all_but("core", "estimator"), True),
    "gateway/estimator": (_all_but("estimator"), True),
    "gateway/datasets": (_all_but("datasets", "estimator"), True),
    "gateway/worlds": (_all_but("worlds", "estimator", "datasets"), True),
    "gateway/radio": (_all_but("radio", "core", "estimator", "network"), False),
    "gateway/api": (_all_but("api", "core", "estimator"), False),
    "gateway/runtime": ({G + "tools", G + "cli", G + "fake", G + "worlds"}, False),
    "gateway/outputs": (_all_but("outputs", "api", "core", "estimator"), False),
    "gateway/fake": (_all_but("fake", "worlds", "core", "estimator", "datasets"), False),
    "gateway/tools": ({G + "cli"}, False),
    "gateway/cli": (set(), False),
    # zigloc's network (settings, backup format, state files, map): file I/O only, no sockets,
    # serial ports or event loops; the radio and the daemon use it, never the reverse.
    "gateway/network": (_all_but("network", "core"), True),
    # the site (floor plan, zones, the zone tracker): geometry only, no I/O, no other layer
    "gateway/site": (_all_but("site"), True),
    "gateway/outputs/foxglove": (
        _all_but("outputs", "api", "core", "estimator")
        | {G + "outputs.mqtt", G + "outputs.web", G + "outputs.metrics"},
        False,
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
    files = (ROOT / folder).glob("*.py") if folder == "gateway" else (ROOT / folder).rglob("*.py")
    for f in sorted(files):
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


def _packages() -> list[str]:
    dirs = [ROOT / "protocol", ROOT / "gateway"]
    dirs += [d for d in (ROOT / "gateway").iterdir() if (d / "__init__.py").exists()]
    return sorted(str(d.relative_to(ROOT)) for d in dirs)


def test_every_folder_has_a_rule() -> None:
    assert [p for p in _packages() if p not in RULES] == []


def _layout_table() -> dict[str, str]:
    """README's layout table: folder (no trailing slash) -> its "what runs there" cell."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0].startswith("`"):
            rows[cells[0].strip("`").rstrip("/")] = cells[1]
    return rows


def test_the_readme_layout_table_names_every_module() -> None:
    """Each package's row names each of its modules, and names no module that is not there."""
    rows = _layout_table()
    problems = []
    for pkg in _packages():
        if pkg not in rows:
            problems.append(f"README layout table has no row for {pkg}/")
            continue
        named = set(re.findall(r"`([\w/]+\.py)`", rows[pkg]))
        present = {f.name for f in (ROOT / pkg).glob("*.py") if f.name != "__init__.py"}
        problems += [f"{pkg}/{m} is not in the README layout table" for m in present - named]
        problems += [f"README names {pkg}/{m}, which does not exist" for m in named - present]
    assert sorted(problems) == []


MAX_CLASS_LINES, MAX_FUNCTION_LINES = 300, 80
# CLI argument tables: one add_argument call per option, nothing else
ARGUMENT_TABLES = {("gateway/cli/daemon.py", "register"), ("gateway/cli/offline.py", "register")}


def oversized(root: Path) -> list[str]:
    """Every class over :data:`MAX_CLASS_LINES` and function over :data:`MAX_FUNCTION_LINES`
    lines (decorators and docstrings included) under ``protocol/`` and ``gateway/``."""
    out = []
    for folder in ("protocol", "gateway"):
        for f in sorted((root / folder).rglob("*.py")):
            rel = str(f.relative_to(root))
            for node in ast.walk(ast.parse(f.read_text(), rel)):
                if not isinstance(node, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                    continue
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                lines = (node.end_lineno or node.lineno) - first + 1
                limit = MAX_CLASS_LINES if isinstance(node, ast.ClassDef) else MAX_FUNCTION_LINES
                if lines > limit and (rel, node.name) not in ARGUMENT_TABLES:
                    out.append(f"{rel}: {node.name} has {lines} lines (at most {limit})")
    return out


def test_no_class_over_300_lines_and_no_function_over_80() -> None:
    assert oversized(ROOT) == []


def test_the_size_check_sees_a_long_function(tmp_path: Path) -> None:
    (tmp_path / "protocol").mkdir()
    (tmp_path / "gateway").mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(80))
    (tmp_path / "gateway" / "m.py").write_text(f"def long():\n{body}\n\ndef short():\n    pass\n")
    assert oversized(tmp_path) == ["gateway/m.py: long has 81 lines (at most 80)"]
