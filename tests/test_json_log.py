"""Every line in the JSON log: other libraries' records (asyncio's "Future exception was never
retrieved", aiohttp's refused requests) and the event loop's unhandled errors, in a real
process whose stderr is read back."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import ROOT

PROGRAM = """
import asyncio, gc, logging
from gateway.logs import setup_logging
from gateway.runtime.daemon import log_loop_exception

setup_logging("info", "json")

async def lost_future(handler):
    loop = asyncio.get_running_loop()
    if handler:
        loop.set_exception_handler(log_loop_exception)
    fut = loop.create_future()
    fut.set_exception(ConnectionError("broker gone"))
    del fut  # never retrieved, as aiomqtt's on a broker loss
    gc.collect()
    await asyncio.sleep(0)

asyncio.run(lost_future(False))
asyncio.run(lost_future(True))
try:
    raise KeyError("x")
except KeyError:
    logging.getLogger("somelib").exception("Unhandled thing")
for _ in range(5):
    logging.getLogger("somelib").warning("again")
"""


def test_foreign_records_and_loop_errors_are_one_json_line_each() -> None:
    p = subprocess.run([sys.executable, "-c", PROGRAM], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert p.returncode == 0, p.stderr
    lines = [json.loads(line) for line in p.stderr.splitlines()]  # each line is JSON
    events = [x["event"] for x in lines]
    assert events[0].startswith("Future exception was never retrieved")
    assert lines[0]["logger"] == "asyncio" and "broker gone" in lines[0]["exception"]
    assert events[1] == "asyncio_unhandled" and "broker gone" in lines[1]["error"]
    assert events[2] == "Unhandled thing" and "KeyError" in lines[2]["exception"]
    assert events[3:] == ["again"] * 3  # rate-limited like the gateway's own events
