"""Short runs of the seeded fuzzers (``bench/fuzz.py`` runs 10^5 inputs each): the socket API
against a real daemon, and radio payloads through the real pipeline. No traceback, no exit,
every bad input answered (socket) or counted (robot messages)."""

from __future__ import annotations

from gateway.logs import setup_logging
from gateway.tools.fuzz import fuzz_robot_messages, fuzz_socket
from tests.conftest import Rig


def test_socket_api_fuzz_every_line_answered_and_the_daemon_unharmed(rig: Rig) -> None:
    rig.start_daemon()
    rep = fuzz_socket(rig.sock, 2000, seed=1)
    assert rep["replies"] >= rep["non_blank"], rep  # one reply per line at least (WATCH: more)
    assert rep["errors"] > 0.3 * rep["inputs"], rep
    assert rig.daemon.alive() and rig.request("STATUS")["class"] == "STATUS"
    assert "Traceback" not in rig.daemon.text()


def test_robot_message_fuzz_every_payload_accounted_for() -> None:
    setup_logging("error")
    rep = fuzz_robot_messages(5000, seed=2)
    assert rep["accounted"] == rep["inputs"], rep
    assert rep["invalid"] > 500 and rep["accepted"] > 1000 and rep["feed_rejected"] == 0, rep
