"""Robot clock to fleet time: a wrap of the 2^32 ms counter against a reboot (clock from 0)."""

from __future__ import annotations

import pytest

from gateway.core.clock import WRAP_S, ClockMap


def feed(c: ClockMap, t0: float, arrival0: float, n: int = 50, dt: float = 0.1) -> None:
    for i in range(n):
        c.to_fleet(t0 + i * dt, arrival0 + i * dt)


def robot_time(c: ClockMap, fleet_t: float) -> float:
    assert c.offset is not None
    return fleet_t - c.offset  # as the daemon reports it


def test_a_reboot_after_25_days_up_is_not_a_wrap() -> None:
    c = ClockMap()
    up = 30 * 86400.0  # a robot up 30 days: its clock is past half the counter's range
    feed(c, up, 1000.0)
    fleet = c.to_fleet(0.5, 1020.0)  # rebooted: its clock counts from 0 again
    assert c.reboots == 1 and c.wraps == 0
    assert robot_time(c, fleet) == pytest.approx(0.5)
    feed(c, 0.6, 1020.1)
    assert robot_time(c, c.to_fleet(10.0, 1029.5)) == pytest.approx(10.0, abs=0.2)


def test_a_real_wrap_is_unwrapped() -> None:
    c = ClockMap()
    feed(c, WRAP_S - 3.0, 1000.0, n=20)  # 1 s before the counter wraps
    t = c.to_fleet(0.05, 1003.05)  # 2.0 + 0.05 s after the last sample, across the wrap
    assert c.wraps == 1 and c.reboots == 0
    assert robot_time(c, t) == pytest.approx(WRAP_S + 0.05)


def test_a_reboot_after_a_short_uptime_and_a_clock_step() -> None:
    c = ClockMap()
    feed(c, 100.0, 1000.0)
    c.to_fleet(0.2, 1010.0)
    assert c.reboots == 1 and robot_time(c, 1010.0) == pytest.approx(0.2)
    feed(c, 0.3, 1010.1)
    c.to_fleet(2.0, 1015.1)  # stepped back by ~3 s: re-learned, not a reboot
    assert c.steps == 1 and c.reboots == 1


def test_an_odometry_message_bounds_the_offset_by_its_newest_sample() -> None:
    """A hello that queued 0.8 s on the UART sets the offset 0.8 s too large; the next odometry
    message (10 samples, sent 0.05 s after its last, 0.9 s after its header time) corrects it,
    so its samples are not stamped after they arrived. A span beyond MAX_SPAN_S (a claimed
    sample offset of 60 s) does not move the offset."""
    from gateway.core.clock import MAX_SPAN_S

    c = ClockMap()
    c.to_fleet(0.0, 1000.8)  # the hello, sent at robot time 0 s, queued 0.8 s
    t = c.to_fleet(1.0, 1001.95, span_s=0.9)  # header 1.0 s, last sample 1.9 s
    assert t + 0.9 <= 1001.95
    assert c.offset == pytest.approx(1000.05)
    d = ClockMap()
    d.to_fleet(0.0, 1000.0)
    d.to_fleet(1.0, 1001.0, span_s=60.0)
    assert d.offset == pytest.approx(1000.0)
    d.to_fleet(2.0, 1002.0, span_s=MAX_SPAN_S)
    assert d.offset == pytest.approx(1000.0 - MAX_SPAN_S)
