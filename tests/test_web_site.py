"""The web map's site layer in a real headless Chromium against the real daemon on the demo
world: the floor plan lies where its reference points say, the zones are drawn with their
occupants, the first view holds every robot, landmark and the plan, and the time scrubber
moves the robots to their stored poses (checked against ``zigloc history --at``)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from selenium.webdriver.common.by import By

from gateway.tools.demo import site_toml, write_config
from gateway.tools.sim import scenario_config
from tests.conftest import ROOT, Proc, Rig, free_port, wait_for
from tests.test_web import browser, drawn

WORLD = "sim:mrclam-arena"

SCREEN_OF = """
const [kind, a, b] = arguments;
const svg = document.getElementById('map');
const el = document.getElementById(kind === 'pixel' ? 'plan-image' : 'world');
const p = svg.createSVGPoint(); p.x = a; p.y = b;
const q = p.matrixTransform(el.getScreenCTM());
return [q.x, q.y];
"""
CENTRE_OF = """
const r = arguments[0].getBoundingClientRect();
return [r.left + r.width / 2, r.top + r.height / 2];
"""


def test_plan_zones_first_view_and_scrubber(rig: Rig, tmp_path: Path) -> None:
    port = free_port()
    cfg = tmp_path / "web.toml"
    filt = scenario_config("mrclam-arena").model_dump(include={"motion", "sensor", "robot_sensor"})
    write_config(cfg, filt, "pso-fastslam", "generic", port, rig.ctl)
    with cfg.open("a") as f:
        f.write("\n[history]\nbatch_interval_s = 0.5\nmin_interval_s = 0.2\n" + site_toml(WORLD))
    rig.fake = Proc(["fake-coordinator", "--link", str(rig.tty), "--control", str(rig.ctl),
                     "--world", WORLD, "--speed", "2", "--loop"], rig.tmp / "fake.log")  # fmt: skip
    wait_for(lambda: rig.tty.exists() and rig.ctl.exists(), 120, "fake coordinator")
    rig.start_daemon("--clock-scale", "2", config=cfg)
    rig.wait_running(60)
    page = browser()
    try:
        page.get(f"http://127.0.0.1:{port}/")
        wait_for(lambda: len(drawn(page, "robot")) == 5, 60, "5 robots drawn")
        # --- the plan: each reference pixel of the image is where its map point is drawn ---
        refs = page.find_elements(By.CSS_SELECTOR, "#map [data-refpoint]")
        assert len(refs) == 3
        for r in refs:
            u, v = float(r.get_attribute("data-u")), float(r.get_attribute("data-v"))
            x, y = float(r.get_attribute("data-x")), float(r.get_attribute("data-y"))
            via_image = page.execute_script(SCREEN_OF, "pixel", u, v)
            via_map = page.execute_script(SCREEN_OF, "map", x, y)
            drawn_at = page.execute_script(CENTRE_OF, r)
            assert abs(via_image[0] - via_map[0]) < 0.5 and abs(via_image[1] - via_map[1]) < 0.5
            assert abs(drawn_at[0] - via_map[0]) < 1.5 and abs(drawn_at[1] - via_map[1]) < 1.5
        assert {(float(r.get_attribute("data-x")), float(r.get_attribute("data-y")))
                for r in refs} == {(-1.5, 5.0), (4.5, 5.0), (4.5, -5.0)}  # fmt: skip
        # --- zones drawn as configured, with the socket's occupants -------------------------
        zones = {z["name"]: z for z in rig.request("ZONES")["zones"]}
        polys = page.find_elements(By.CSS_SELECTOR, "#map polygon[data-zone]")
        assert {p.get_attribute("data-zone") for p in polys} == set(zones)
        for p in polys:
            pts = [[float(c) for c in xy.split(",")] for xy in p.get_attribute("points").split()]
            assert pts == zones[p.get_attribute("data-zone")]["points"]

        def occupants_match() -> bool:
            now = {z["name"]: z["robots"] for z in rig.request("ZONES")["zones"]}
            polys = page.find_elements(By.CSS_SELECTOR, "#map polygon[data-zone]")
            shown = {p.get_attribute("data-zone"): p.get_attribute("data-occupants") for p in polys}
            return shown == {k: ",".join(map(str, v)) for k, v in now.items()}

        wait_for(occupants_match, 20, "zone occupants as ZONES reports them")
        # --- the first view holds every robot, landmark and the plan ------------------------
        box = page.find_element(By.ID, "map").rect

        def inside(e) -> bool:
            cx, cy = page.execute_script(CENTRE_OF, e)
            return (box["x"] <= cx <= box["x"] + box["width"]
                    and box["y"] <= cy <= box["y"] + box["height"])  # fmt: skip

        wait_for(lambda: len(drawn(page, "landmark")) == len(rig.request("MAP")["landmarks"]),
                 10, "every mapped landmark drawn")  # fmt: skip
        things = page.find_elements(By.CSS_SELECTOR, "#map [data-robot], #map [data-landmark]")
        assert len(things) >= 5 + 10 and all(inside(e) for e in things)
        img = page.find_element(By.ID, "plan-image").rect
        assert img["x"] >= box["x"] and img["x"] + img["width"] <= box["x"] + box["width"] + 1
        assert img["y"] >= box["y"] and img["y"] + img["height"] <= box["y"] + box["height"] + 1
        # --- the scrubber: robots move to their stored poses at the chosen time -------------
        time.sleep(6)  # some seconds of history
        wait_for(lambda: page.find_element(By.ID, "scrubber").is_displayed(), 20, "scrubber")
        page.execute_script(
            "const s = document.getElementById('scrub');"
            "s.value = (+s.max - 3).toString(); s.dispatchEvent(new Event('input'));"
        )
        mp = page.find_element(By.ID, "map")
        t = float(wait_for(lambda: mp.get_attribute("data-replay-at"), 10, "replay"))
        out = subprocess.run([sys.executable, "-m", "gateway", "history", "--at", repr(t), "--json",
                              "--socket", str(rig.sock)], capture_output=True, text=True,
                             cwd=ROOT, timeout=60)  # fmt: skip
        stored = {p["robot"]: p for p in json.loads(out.stdout)}
        assert len(stored) == 5
        want = {k: (p["x"], p["y"]) for k, p in stored.items()}
        wait_for(lambda: {k: v[:2] for k, v in drawn(page, "robot").items()} == want, 10, "at T")
        page.find_element(By.ID, "live").click()
        assert mp.get_attribute("data-replay-at") is None
    finally:
        page.quit()
