"""Building frames from the command table by name: ``request("SYS_PING")``, ``response(...)``."""

from __future__ import annotations

from typing import Any

from protocol.commands import BY_NAME, RPC_ERROR, CommandDef, CommandType, encode_fields
from protocol.frame import Frame

# Z-Stack answers an SREQ within milliseconds; zigbee-herdsman waits 6 s, zigpy-znp 15 s. A
# longer wait only delays recovery of a hung radio; a shorter one misfires on a busy CC2530.
# The default of ``[radio] sreq_timeout_s`` and of ``ZnpClient.request``.
SREQ_TIMEOUT_S = 6.0


def command(name: str) -> CommandDef:
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown ZNP command {name!r}") from None


def request(name: str, **fields: Any) -> Frame:
    """The SREQ or AREQ frame of command ``name`` (e.g. ``"AF_DATA_REQUEST"``)."""
    c = command(name)
    tail = c.optional_tail if c.type == CommandType.AREQ else 0
    return Frame(c.cmd0, c.cmd_id, encode_fields(c.request, fields, tail))


def response(name: str, **fields: Any) -> Frame:
    """The SRSP frame answering SREQ ``name``."""
    c = command(name)
    if c.type != CommandType.SREQ:
        raise ValueError(f"{name} is not an SREQ")
    return Frame(c.srsp_cmd0, c.cmd_id, encode_fields(c.response, fields, c.optional_tail))


def rpc_error(error_code: int, req_cmd0: int, req_cmd1: int) -> Frame:
    """The RPC error SRSP (60 00) for an SREQ the device could not handle."""
    payload = encode_fields(
        RPC_ERROR.response, {"error_code": error_code, "req_cmd0": req_cmd0, "req_cmd1": req_cmd1}
    )
    return Frame(RPC_ERROR.cmd0, RPC_ERROR.cmd_id, payload)
