"""The network's pure parts: NV struct layouts, the start-up plan, the backup format (against
its JSON schema), bindings, and the one-line errors of bad backup files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from gateway.core.bindings import Bindings
from gateway.network.backup import (
    SCHEMA_PATH,
    BackupError,
    check_restorable,
    from_backup,
    read_backup,
    to_backup,
)
from gateway.network.plan import Action, plan
from gateway.network.settings import Device, LinkKey, generate, quietest_channel
from gateway.network.store import NetworkStore, StateFileError
from gateway.network.topology import build_map, relays, to_graphviz
from protocol import nv

jsonschema = pytest.importorskip("jsonschema")
IEEE = "00:12:4b:00:1c:a1:b2:c3"


@pytest.mark.parametrize(
    ("struct", "packed", "aligned"),
    [(nv.NIB, 110, 116), (nv.ADDR_MGR_ENTRY, 11, 12), (nv.TCLK_DEV_ENTRY, 19, 20),
     (nv.NWK_SEC_MATERIAL, 12, 12), (nv.NWK_KEY_DESC, 17, 17), (nv.APS_KEY_DATA, 24, 24)],
)  # fmt: skip
def test_struct_sizes_match_the_firmware(struct: nv.NvStruct, packed: int, aligned: int) -> None:
    assert (struct.size(False), struct.size(True)) == (packed, aligned)


def test_nib_offsets_packed_and_aligned() -> None:
    """The offsets zigpy-znp's NVRAM fixtures show (notes/znp_network.md section 1)."""
    for field, p, a in (("nwkPanId", 33, 36), ("extendedPANID", 53, 57), ("nwkUpdateId", 109, 114),
                        ("channelList", 36, 40), ("nwkKeyLoaded", 61, 65)):  # fmt: skip
        assert (nv.NIB.offset(field, False), nv.NIB.offset(field, True)) == (p, a)
    v = {"nwkPanId": 0x1A62, "extendedPANID": "dd:dd:dd:dd:dd:dd:dd:01", "channelList": 1 << 15}
    for aligned in (False, True):
        assert {k: nv.NIB.decode(nv.NIB.encode(v, aligned), aligned)[k] for k in v} == v


def test_generated_networks_are_random_and_never_the_default_key() -> None:
    nets = [generate(15, IEEE) for _ in range(20)]
    assert len({n.network_key for n in nets}) == 20 and len({n.extended_pan_id for n in nets}) == 20
    assert all(not n.uses_default_key and 0 < n.pan_id < 0xFFF8 for n in nets)
    assert quietest_channel({11: 90, 15: 30, 20: 30, 25: 200}, (11, 15, 20, 25)) == 15


def test_backup_validates_against_the_schema_and_round_trips() -> None:
    schema = json.loads(SCHEMA_PATH.read_text())
    s = generate(20, IEEE).with_devices(
        (
            Device("00:12:4b:00:00:00:00:01", 0x1001),
            Device("00:12:4b:00:00:00:00:02", None, False, LinkKey(bytes(range(16)), 7, 3)),
        )
    )
    doc = to_backup(dataclasses.replace(s, tclk_seed=bytes(16)), "zigloc@test")
    jsonschema.validate(doc, schema)
    assert from_backup(doc) == dataclasses.replace(s, tclk_seed=bytes(16))
    doc["pan_id"] = doc["pan_id"].lstrip("0")  # zigbee-herdsman writes it unpadded
    assert from_backup(doc).pan_id == s.pan_id
    with pytest.raises(jsonschema.ValidationError):  # the schema can fail
        jsonschema.validate({**doc, "channel": 27}, schema)


def test_plan_table() -> None:
    ours = generate(15, IEEE)
    other = generate(20, IEEE)
    default = dataclasses.replace(other, network_key=nv.DEFAULT_NETWORK_KEY)
    assert plan(None, None, None, False).action is Action.FORM
    assert plan(default, None, None, False).action is Action.FORM
    assert plan(ours, ours, None, False).action is Action.RESUME
    assert plan(None, ours, ours, False).action is Action.RESTORE
    refused = plan(other, ours, None, False)
    assert refused.action is Action.REFUSE and "--form-new" in refused.reason
    assert plan(other, None, None, False).action is Action.REFUSE
    assert plan(other, ours, None, True).action is Action.FORM
    # a network zigloc began writing onto this coordinator and did not finish is not foreign
    unfinished = plan(other, None, None, False, unfinished=True)
    assert unfinished.action is Action.FORM and "did not finish" in unfinished.reason
    again = plan(other, ours, ours, False, unfinished=True)
    assert again.action is Action.RESTORE and again.settings == ours


def test_the_forming_record_names_the_coordinator_until_the_network_runs(tmp_path) -> None:
    store = NetworkStore(tmp_path, "zigloc@test")
    assert store.writing_onto() is None
    store.begin_writing(IEEE, "form")
    assert store.writing_onto() == IEEE
    assert (tmp_path / "forming.json").stat().st_mode & 0o777 == 0o600
    store.end_writing()
    assert store.writing_onto() is None
    (tmp_path / "forming.json").write_text("[1, 2]")
    with pytest.raises(StateFileError, match=r"forming\.json: not a forming record"):
        store.writing_onto()


def test_bindings_bind_first_reject_others_and_follow_a_new_nwk() -> None:
    saved: list[dict] = []
    b = Bindings(on_change=lambda x: saved.append(x))
    b.learn(0x1003, "00:12:4b:00:00:00:00:03")
    b.learn(0x6666, "00:12:4b:00:de:ad:be:ef")
    assert b.check(3, 0x1003) is None  # first heard: bound
    r = b.check(3, 0x6666)
    assert r is not None and r.ieee == "00:12:4b:00:de:ad:be:ef"
    assert b.check(3, 0x4242) is not None  # unknown source: cannot be checked, rejected
    b.learn(0x2222, "00:12:4b:00:00:00:00:03")  # rejoined with a new NWK address
    assert b.check(3, 0x2222) is None and b.robots[3]["nwk"] == 0x2222
    c = b.counters.to_json()
    assert c["rejected"] == 2 and c["rejected_by_robot"] == {"3": 2}
    assert c["rejected_by_source"] == {"00:12:4b:00:de:ad:be:ef": 1, "0x4242": 1}
    assert saved[-1][3]["ieee"] == "00:12:4b:00:00:00:00:03"
    assert Bindings(saved[-1]).check(3, 0x2222) is None  # survives a restart
    assert b.unbind(3) and not b.unbind(3)


def test_bad_backup_files_are_one_line_errors(tmp_path: Path) -> None:
    good = json.dumps(to_backup(generate(15, IEEE), "zigloc@test"), indent=2)
    cases = {
        "torn.json": good[: len(good) // 2],
        "empty.json": "",
        "notjson.json": "hello",
        "other.json": json.dumps({"metadata": {"version": 1}, "devices": []}),
        "badkey.json": good.replace('"key": "', '"key": "zz', 1),
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(BackupError) as e:
            read_backup(tmp_path / name)
        assert "\n" not in str(e.value) and name in str(e.value)
    with pytest.raises(BackupError, match="torn"):
        read_backup(tmp_path / "torn.json")


def test_backup_for_another_coordinator_model_is_refused() -> None:
    keyed = generate(15, IEEE).with_devices(
        (Device("00:12:4b:00:00:00:00:02", 0x1002, False, LinkKey(bytes(16))),)
    )
    with pytest.raises(BackupError, match=r"Home 1\.2"):
        check_restorable(keyed, z_stack_3=False, capacity=24)
    many = generate(15, IEEE).with_devices(
        tuple(Device(f"00:12:4b:00:00:00:01:{i:02x}", i + 1) for i in range(30))
    )
    with pytest.raises(BackupError, match="holds 24"):
        check_restorable(many, z_stack_3=True, capacity=24)
    check_restorable(keyed, z_stack_3=True, capacity=24)


def test_state_files_are_private_and_unreadable_ones_are_refused(tmp_path: Path) -> None:
    st = NetworkStore(tmp_path, "zigloc@test", keep=3)
    s = generate(15, IEEE)
    st.save_network(s)
    assert st.network_path.stat().st_mode & 0o777 == 0o600
    assert st.load_network() == s
    for _ in range(5):
        st.write_backup(s)
    assert len(st.backups()) == 3 and all(p.stat().st_mode & 0o777 == 0o600 for p in st.backups())
    st.backups()[-1].write_text("{")  # a torn newest backup: the one before it is used
    assert st.latest_backup() == s
    st.network_path.write_text("garbage")
    with pytest.raises(StateFileError) as e:
        st.load_network()
    assert "\n" not in str(e.value) and st.network_path.read_text() == "garbage"


def test_network_map_and_graphviz() -> None:
    rec = lambda ieee, nwk, dtype, rel, lqi: {  # noqa: E731
        "extended_pan_id": "dd:dd:dd:dd:dd:dd:dd:dd", "extended_address": ieee,
        "network_address": nwk, "device_type_rx_relation": dtype | 4 | rel << 4,
        "permit_joining": 0, "depth": 1, "lqi": lqi,
    }  # fmt: skip
    r1, r2 = "00:12:4b:00:00:00:00:01", "00:12:4b:00:00:00:00:02"
    tables = {
        0: [rec(r1, 0x1001, 1, 1, 200)],
        0x1001: [rec(IEEE, 0, 0, 0, 190), rec(r2, 0x1002, 2, 1, 90)],
    }
    net = build_map(tables, IEEE, {r1: 1, r2: 2})
    assert {n.get("robot") for n in net["nodes"]} == {None, 1, 2}
    assert relays(net) == {r2: r1}  # robot 1 relays robot 2
    dot = to_graphviz(net)
    assert dot.startswith("digraph") and f'"{r1}" -> "{r2}" [label="90"' in dot
