"""The systemd unit verifies; the example config loads; sd_notify works over a real socket."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.config import ConfigError, load_config
from gateway.runtime.notify import Notifier
from tests.conftest import ROOT


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_unit_verifies(tmp_path: Path) -> None:
    unit = (ROOT / "systemd" / "zigloc.service").read_text()
    exe = Path(sys.executable).with_name("zigloc")
    unit = unit.replace("/opt/zigloc/bin/zigloc", str(exe))
    (tmp_path / "zigloc.service").write_text(unit)
    p = subprocess.run(
        ["systemd-analyze", "verify", str(tmp_path / "zigloc.service")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    bad = [
        ln
        for ln in (p.stdout + p.stderr).splitlines()
        if "Unknown" in ln or "Invalid" in ln or "Failed" in ln
    ]
    assert not bad, p.stdout + p.stderr
    for key in (
        "Type=notify",
        "WatchdogSec=",
        "DynamicUser=yes",
        "SupplementaryGroups=dialout",
        "ProtectSystem=strict",
        "DevicePolicy=closed",
        "RuntimeDirectory=zigloc",
        "StateDirectory=zigloc",
    ):
        assert key in unit
    assert "PrivateDevices=yes" not in unit


def test_example_config_loads_and_env_overrides() -> None:
    cfg = load_config(ROOT / "systemd" / "zigloc.toml.example", env={})
    assert cfg.serial.device == "/dev/zigbee-coordinator"
    assert cfg.estimator.filter_config().particles == 100
    assert cfg.estimator.profile == "generic"  # a site copying it gets no MRCLAM calibration
    cfg = load_config(
        ROOT / "systemd" / "zigloc.toml.example", env={"ZIGLOC_SERIAL__DEVICE": "/dev/ttyACM0"}
    )
    assert cfg.serial.device == "/dev/ttyACM0"
    with pytest.raises(ConfigError, match=r"estimator\.name"):
        load_config(ROOT / "systemd" / "zigloc.toml.example", {"estimator": {"name": "x"}}, env={})


def test_bad_estimator_filter_keys_are_a_configuration_error_at_load(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[estimator.filter]\nparticles = -3\n")
    with pytest.raises(ConfigError, match=r"filter\.particles"):
        load_config(bad, env={})
    bad.write_text("[estimator.filter.sensor]\nrange_scale_per_rad2 = -0.45\n")
    with pytest.raises(ConfigError, match="range_calibration_max_bearing_rad"):
        load_config(bad, env={"ZIGLOC_ESTIMATOR__PROFILE": "default"})
    bad.write_text('[estimator]\nprofile = "default"\n[estimator.filter.sensor]\n'
                   "range_scale_per_rad2 = -0.45\n")  # fmt: skip
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "run", "--config", str(bad), "--device", "/nonexistent"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert p.returncode == 2 and p.stderr.startswith("zigloc: configuration error:")
    assert "Traceback" not in p.stderr


def test_sd_notify_datagrams(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind(str(path))
        s.settimeout(2)
        n = Notifier(str(path))
        n.notify(ready=1, status="radio: up")
        assert s.recv(1024) == b"READY=1\nSTATUS=radio: up"
    Notifier("/nonexistent/socket").notify(ready=1)  # errors are ignored
