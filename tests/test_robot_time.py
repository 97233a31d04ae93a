"""``robot_time`` after a robot reboots, through the radio: the rebooted robot's POSEs carry its
own restarted clock (seconds since its boot) and say that it restarted."""

from __future__ import annotations

import time

from tests.conftest import Rig


def test_robot_time_after_a_reboot_is_the_robots_own_clock(rig: Rig) -> None:
    speed = 4.0
    rig.start_fake("--world", "sim:paper-multi", "--robot-count", "3", "--speed", str(speed),
                   "--silence", "2:20:10:reboot")  # fmt: skip
    rig.start_daemon("--clock-scale", str(speed))
    after: list[dict] = []
    t_end = time.monotonic() + 90
    while time.monotonic() < t_end and len(after) < 5:
        poses = {p["robot"]: p for p in rig.request("POSES")["poses"]}
        p = poses.get(2, {})
        if p.get("robot_restarts") and "robot_time" in p:
            after.append(p)
            assert "robot_restarts" not in poses[1]  # never restarted: no count
        time.sleep(1.0)
    assert len(after) >= 5, "robot 2's POSEs after its reboot"
    for p in after:
        # Its clock restarted at 0 when it booted again, a few world seconds ago: the
        # robot's own clock, not 2^32 ms on top of it.
        assert p["robot_restarts"] == 1
        assert -60.0 < p["robot_time"] < 600.0, p["robot_time"]
