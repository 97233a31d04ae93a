"""The web map in a real headless browser: Debian's chromium driven through its chromedriver
(Selenium, no browser download), against the real daemon and fake coordinator. The page
connects, draws every robot and landmark the socket API reports at the place it reports, shows
the true poses as ghosts, marks robots offline, reconnects after the daemon restarts, and
leaves a screenshot."""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By

from tests.conftest import MRCLAM, ROOT, Rig, control, free_port, wait_for


def browser() -> webdriver.Chrome:
    exe = shutil.which("chromium")
    driver = shutil.which("chromedriver")
    if not exe or not driver:
        raise RuntimeError("chromium/chromedriver missing: run scripts/system-packages.sh")
    opts = webdriver.ChromeOptions()
    opts.binary_location = exe
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,900",
              "--disable-dev-shm-usage"):  # fmt: skip
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(driver), options=opts)


def drawn(page: webdriver.Chrome, kind: str) -> dict[int, tuple[float, float, str]]:
    out = {}
    for e in page.find_elements(By.CSS_SELECTOR, f"#map [data-{kind}]"):
        out[int(e.get_attribute(f"data-{kind}"))] = (
            float(e.get_attribute("data-x")),
            float(e.get_attribute("data-y")),
            e.get_attribute("data-state") or "",
        )
    return out


def watch_published_poses(rig: Rig) -> dict[int, dict]:
    """Robot -> its last published POSE with a fix, kept up to date by a WATCH client on a
    thread until the daemon closes the connection."""
    last: dict[int, dict] = {}
    client = rig.client()
    client.request("WATCH", events=["pose"], rate=1000)
    client.sock.settimeout(None)

    def read() -> None:
        with contextlib.suppress(ConnectionError, OSError):
            for o in client.stream():
                if o.get("class") == "POSE" and o.get("mode") == 3:
                    last[o["robot"]] = o

    threading.Thread(target=read, daemon=True).start()
    return last


def cli_json(rig: Rig, *args: str) -> list[dict]:
    p = subprocess.run(
        [sys.executable, "-m", "gateway", *args, "--json", "--socket", str(rig.sock)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    return json.loads(p.stdout)


@pytest.fixture
def page():
    b = browser()
    yield b
    b.quit()


def test_live_map_in_a_real_browser(rig: Rig, page: webdriver.Chrome, tmp_path: Path) -> None:
    port = free_port()
    cfg = tmp_path / "web.toml"
    cfg.write_text(
        '[estimator]\nprofile = "mrclam"\n'
        "[radio]\nping_interval_s = 1.0\nsreq_timeout_s = 1.0\n[serial]\nreconnect_max_s = 1.0\n"
        "[state]\nsnapshot_interval_s = 1.0\n[registry]\nstale_after_s = 1.0\n"
        f'offline_after_s = 3.0\n[web]\nlisten = "127.0.0.1:{port}"\n'
        f'truth_control = "{rig.ctl}"\n'
    )
    rig.start_fake("--world", f"mrclam:{MRCLAM}", "--duration", "20", "--speed", "4")
    rig.start_daemon("--clock-scale", "4", config=cfg)
    rig.wait_running()
    published = watch_published_poses(rig)
    # Who relays whom: robot 2 is a router relaying robot 3; the page draws the link.
    assert control(rig.ctl, "relay 3 2")["ok"]
    page.get(f"http://127.0.0.1:{port}/")
    conn = lambda: page.find_element(By.ID, "connection").get_attribute("data-connection")  # noqa: E731
    wait_for(lambda: conn() == "up", 20, "page connected")
    wait_for(lambda: len(drawn(page, "robot")) == 5, 30, "5 robots drawn")
    assert len(drawn(page, "truth")) == 5  # the simulator's true poses, as ghosts
    relays = lambda: page.find_elements(By.CSS_SELECTOR, "#relays line.relay")  # noqa: E731
    wait_for(lambda: len(relays()) == 1, 20, "the relay link drawn")
    # When the world ends the estimates stop moving: the page must match the socket exactly.
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "world finished")
    time.sleep(2.5)  # the last poses and one STATE_PERIOD of MAP
    # The page draws what the daemon published: the last POSE of each robot on the socket's
    # stream (POSES answers the estimator's current estimate, which another robot's later
    # sighting may have moved a little without a new publish).
    poses = dict(published)
    robots = drawn(page, "robot")
    assert set(robots) == set(poses) == {p["robot"] for p in cli_json(rig, "poses")}
    for rid, (x, y, _) in robots.items():
        assert abs(x - poses[rid]["x"]) < 1e-6 and abs(y - poses[rid]["y"]) < 1e-6, rid
    landmarks = {lm["id"]: lm for lm in cli_json(rig, "map")}
    on_page = drawn(page, "landmark")
    assert on_page and set(on_page) == set(landmarks)
    for lid, (x, y, _) in on_page.items():
        assert abs(x - landmarks[lid]["x"]) < 1e-6 and abs(y - landmarks[lid]["y"]) < 1e-6
    rows = page.find_elements(By.CSS_SELECTOR, "#table tbody tr")
    assert len(rows) == 5
    # Silent robots go offline on the page (the registry's offline_after_s is 3 s here).
    wait_for(lambda: {s for _, _, s in drawn(page, "robot").values()} == {"offline"}, 20, "offline")
    shot = tmp_path / "map.png"
    page.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000
    # The daemon restarts: the page says so, reconnects by itself and draws the robots again.
    rig.daemon.stop()
    wait_for(lambda: conn() == "down", 20, "page noticed the daemon went away")
    rig.start_daemon("--clock-scale", "4", config=cfg)
    wait_for(lambda: conn() == "up", 30, "page reconnected")
    wait_for(lambda: len(drawn(page, "robot")) == 5, 30, "robots after restart")


def test_web_listen_refuses_a_non_loopback_address_without_allow_remote(
    rig: Rig, tmp_path: Path
) -> None:
    cfg = tmp_path / "web.toml"
    cfg.write_text('[web]\nlisten = "0.0.0.0:0"\n')
    rig.start_fake("--world", f"mrclam:{MRCLAM}", "--duration", "5")
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "run", "--config", str(cfg), "--device", str(rig.tty),
         "--socket", str(tmp_path / "s.sock"), "--state-dir", str(tmp_path / "st")],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert p.returncode == 1 and "allow_remote" in p.stderr + p.stdout
