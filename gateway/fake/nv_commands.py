"""The SYS NV commands of the fake coordinator (OSAL items on every Z-Stack, the extended
tables on 3.x), answered from its ``ZStackNv`` as the firmware answers them.

Statuses: 0x00 success, 0x09 NV_ITEM_UNINIT (an item created by ITEM_INIT / NV_CREATE, or a
missing one), 0x0A NV_OPER_FAILED (read or write outside an item), 0x0C NV_BAD_ITEM_LEN (a
delete whose length does not match). A read returns at most ``READ_CHUNK_BYTES`` at a time,
so a host must page through a long item as zigpy-znp and zigloc do.
"""

from __future__ import annotations

from typing import Any

from gateway.fake.zstack import ZStackNv
from protocol.znp import response, rpc_error

NV_SUCCESS = 0x00
NV_ITEM_UNINIT = 0x09
NV_OPER_FAILED = 0x0A
NV_BAD_ITEM_LEN = 0x0C
READ_CHUNK_BYTES = 246  # what fits an SRSP with its status and length bytes

Out = list[tuple[float, bytes]]


def _srsp(name: str, **fields: Any) -> tuple[float, bytes]:
    return (0.0, response(name, **fields).to_bytes())


def _write(old: bytes, offset: int, value: bytes) -> bytes | None:
    if offset + len(value) > len(old):
        return None
    return old[:offset] + value + old[offset + len(value) :]


class NvCommands:
    """Mixed into ``FakeRadio``: ``self.nv`` is the coordinator's NV, ``self.product`` its stack."""

    nv: ZStackNv
    product: int

    def _on_sys_osal_nv_read(self, f: dict[str, Any]) -> Out:
        v = self.nv.osal.get(f["id"])
        if v is None or f["offset"] > len(v):
            return [_srsp("SYS_OSAL_NV_READ", status=NV_OPER_FAILED, value=b"")]
        return [_srsp("SYS_OSAL_NV_READ", status=0, value=v[f["offset"] :][:READ_CHUNK_BYTES])]

    def _on_sys_osal_nv_write(self, f: dict[str, Any]) -> Out:
        old = self.nv.osal.get(f["id"])
        new = None if old is None else _write(old, f["offset"], f["value"])
        if new is None:
            return [_srsp("SYS_OSAL_NV_WRITE", status=NV_OPER_FAILED)]
        self.nv.osal[f["id"]] = new
        return [_srsp("SYS_OSAL_NV_WRITE", status=NV_SUCCESS)]

    def _on_sys_osal_nv_item_init(self, f: dict[str, Any]) -> Out:
        if f["id"] in self.nv.osal:
            return [_srsp("SYS_OSAL_NV_ITEM_INIT", status=NV_SUCCESS)]
        init = f["value"][: f["item_len"]]
        self.nv.osal[f["id"]] = init + bytes(f["item_len"] - len(init))
        return [_srsp("SYS_OSAL_NV_ITEM_INIT", status=NV_ITEM_UNINIT)]

    def _on_sys_osal_nv_delete(self, f: dict[str, Any]) -> Out:
        v = self.nv.osal.get(f["id"])
        if v is None:
            return [_srsp("SYS_OSAL_NV_DELETE", status=NV_ITEM_UNINIT)]
        if len(v) != f["item_len"]:
            return [_srsp("SYS_OSAL_NV_DELETE", status=NV_BAD_ITEM_LEN)]
        del self.nv.osal[f["id"]]
        return [_srsp("SYS_OSAL_NV_DELETE", status=NV_SUCCESS)]

    def _on_sys_osal_nv_length(self, f: dict[str, Any]) -> Out:
        return [_srsp("SYS_OSAL_NV_LENGTH", item_len=len(self.nv.osal.get(f["id"], b"")))]

    def _on_sys_osal_nv_read_ext(self, f: dict[str, Any]) -> Out:
        v = self.nv.osal.get(f["id"])
        if v is None or f["offset"] > len(v):
            return [_srsp("SYS_OSAL_NV_READ_EXT", status=NV_OPER_FAILED, value=b"")]
        chunk = v[f["offset"] :][:READ_CHUNK_BYTES]
        return [_srsp("SYS_OSAL_NV_READ_EXT", status=NV_SUCCESS, value=chunk)]

    def _on_sys_osal_nv_write_ext(self, f: dict[str, Any]) -> Out:
        old = self.nv.osal.get(f["id"])
        new = None if old is None else _write(old, f["offset"], f["value"])
        if new is None:
            return [_srsp("SYS_OSAL_NV_WRITE_EXT", status=NV_OPER_FAILED)]
        self.nv.osal[f["id"]] = new
        return [_srsp("SYS_OSAL_NV_WRITE_EXT", status=NV_SUCCESS)]

    # --- Z-Stack 3.x extended items ------------------------------------------------------------
    def _ex(self, name: str, f: dict[str, Any]) -> tuple[Out | None, tuple[int, int, int]]:
        """The extended item's key, or the RPC error a Home 1.2 chip answers (no such command)."""
        key = (f["sys_id"], f["item_id"], f["sub_id"])
        if not self.nv.z3:
            return [(0.0, rpc_error(2, 0x21, _EX_IDS[name]).to_bytes())], key
        return None, key

    def _on_sys_nv_create(self, f: dict[str, Any]) -> Out:
        err, key = self._ex("NV_CREATE", f)
        if err:
            return err
        if key in self.nv.ex:
            return [_srsp("SYS_NV_CREATE", status=NV_SUCCESS)]
        self.nv.ex[key] = bytes(f["length"])
        return [_srsp("SYS_NV_CREATE", status=NV_ITEM_UNINIT)]

    def _on_sys_nv_delete(self, f: dict[str, Any]) -> Out:
        err, key = self._ex("NV_DELETE", f)
        if err:
            return err
        if self.nv.ex.pop(key, None) is None:
            return [_srsp("SYS_NV_DELETE", status=NV_ITEM_UNINIT)]
        return [_srsp("SYS_NV_DELETE", status=NV_SUCCESS)]

    def _on_sys_nv_length(self, f: dict[str, Any]) -> Out:
        err, key = self._ex("NV_LENGTH", f)
        return err or [_srsp("SYS_NV_LENGTH", length=len(self.nv.ex.get(key, b"")))]

    def _on_sys_nv_read(self, f: dict[str, Any]) -> Out:
        err, key = self._ex("NV_READ", f)
        if err:
            return err
        v = self.nv.ex.get(key)
        if v is None or f["offset"] > len(v):
            return [_srsp("SYS_NV_READ", status=NV_OPER_FAILED, value=b"")]
        n = min(f["length"], READ_CHUNK_BYTES)
        return [_srsp("SYS_NV_READ", status=NV_SUCCESS, value=v[f["offset"] : f["offset"] + n])]

    def _on_sys_nv_write(self, f: dict[str, Any]) -> Out:
        err, key = self._ex("NV_WRITE", f)
        if err:
            return err
        old = self.nv.ex.get(key)
        new = None if old is None else _write(old, f["offset"], f["value"])
        if new is None:
            return [_srsp("SYS_NV_WRITE", status=NV_OPER_FAILED)]
        self.nv.ex[key] = new
        return [_srsp("SYS_NV_WRITE", status=NV_SUCCESS)]


_EX_IDS = {
    "NV_CREATE": 0x30,
    "NV_DELETE": 0x31,
    "NV_LENGTH": 0x32,
    "NV_READ": 0x33,
    "NV_WRITE": 0x34,
}
