"""Logging: JSON lines off a TTY, per-component levels, repeats rate-limited with a count."""

from __future__ import annotations

import io
import json

import structlog

from gateway.logs import RateLimiter, setup_logging


def test_json_lines_levels_and_rate_limit() -> None:
    buf = io.StringIO()
    setup_logging("info", "json", {"radio.frames": "error"}, stream=buf)
    log = structlog.get_logger("zigloc.radio")
    for _ in range(10):
        log.warning("port_open_failed", device="/dev/ttyUSB0")
    structlog.get_logger("zigloc.radio.frames").warning("hidden")
    lines = [json.loads(x) for x in buf.getvalue().splitlines()]
    assert [x["event"] for x in lines] == ["port_open_failed"] * 3  # burst of 3, then quiet
    assert lines[0]["logger"] == "zigloc.radio" and lines[0]["level"] == "warning"


def test_rate_limiter_reports_suppressed_count_after_window() -> None:
    rl = RateLimiter(window_s=0.0, burst=1)
    ev = {"logger": "x", "event": "e"}
    rl(None, "warning", dict(ev))
    rl.state[("x", "e")][2] = 5  # five were suppressed in the last window
    out = rl(None, "warning", dict(ev))
    assert out["suppressed_similar"] == 5
