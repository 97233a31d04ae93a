"""zigloc's network files in the state directory, each written atomically with mode 0600
(the network key is in them):

- ``network.json``: the network zigloc formed (or restored), in the open coordinator backup
  format; it is what "zigloc's network" means when a coordinator is checked at start-up;
- ``backups/backup-<UTC time>.json``: a backup written at every start and network change, the
  newest ``keep`` kept;
- ``bindings.json``: which IEEE address speaks for which robot;
- ``forming.json``: present only while zigloc writes a network onto a coordinator (form or
  restore); it names that coordinator's IEEE address, so a start-up that was cut off midway
  (a timeout, a reset, a kill) finishes the job on the next attempt instead of taking the
  half-written network for a foreign one.

A file that exists but cannot be read or parsed is a ``StateFileError`` (one line naming the
file); nothing is then written over it.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
from pathlib import Path
from typing import Any

from gateway.network.backup import BackupError, from_backup, read_backup, to_backup
from gateway.network.settings import NetworkSettings

NETWORK_FILE = "network.json"
BINDINGS_FILE = "bindings.json"
FORMING_FILE = "forming.json"
BACKUP_DIR = "backups"
BACKUPS_KEPT = 10
FILE_MODE = 0o600


class StateFileError(RuntimeError):
    """A state file exists but is unusable; the message is one line."""


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temp file, fsync, rename), mode 0600."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _read_json(path: Path) -> Any:
    try:
        text = path.read_bytes().decode("utf-8")
        return json.loads(text)
    except PermissionError:
        raise StateFileError(f"{path}: permission denied (the service user must read it)") from None
    except OSError as exc:
        raise StateFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StateFileError(f"{path}: unreadable ({exc}); fix or remove it") from None


class NetworkStore:
    def __init__(self, state_dir: str | Path, source: str, keep: int = BACKUPS_KEPT) -> None:
        self.dir = Path(state_dir)
        self.source = source
        self.keep = keep

    @property
    def network_path(self) -> Path:
        return self.dir / NETWORK_FILE

    # --- zigloc's network ------------------------------------------------------------------
    def load_network(self) -> NetworkSettings | None:
        p = self.network_path
        if not p.exists():
            return None
        try:
            return from_backup(_read_json(p))
        except BackupError as exc:
            raise StateFileError(f"{p}: {exc}; fix or remove it") from None

    def save_network(self, s: NetworkSettings, stack: dict[str, Any] | None = None) -> None:
        write_private(self.network_path, json.dumps(to_backup(s, self.source, stack), indent=2))

    # --- a network being written ------------------------------------------------------------
    def begin_writing(self, coordinator_ieee: str, action: str) -> None:
        doc = {"coordinator_ieee": coordinator_ieee, "action": action}
        write_private(self.dir / FORMING_FILE, json.dumps(doc))

    def writing_onto(self) -> str | None:
        """The IEEE address of the coordinator zigloc began writing a network onto and did not
        finish, or None."""
        p = self.dir / FORMING_FILE
        if not p.exists():
            return None
        data = _read_json(p)
        if not isinstance(data, dict) or not isinstance(data.get("coordinator_ieee"), str):
            raise StateFileError(f"{p}: not a forming record; fix or remove it")
        return data["coordinator_ieee"]

    def end_writing(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            (self.dir / FORMING_FILE).unlink()

    # --- backups ---------------------------------------------------------------------------
    def backups(self) -> list[Path]:
        d = self.dir / BACKUP_DIR
        return sorted(d.glob("backup-*.json")) if d.is_dir() else []

    def write_backup(self, s: NetworkSettings, stack: dict[str, Any] | None = None) -> Path:
        now = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        p = self.dir / BACKUP_DIR / f"backup-{now}.json"
        write_private(p, json.dumps(to_backup(s, self.source, stack), indent=2))
        for old in self.backups()[: -self.keep]:
            with contextlib.suppress(FileNotFoundError):
                old.unlink()
        return p

    def latest_backup(self) -> NetworkSettings | None:
        """The newest readable backup (a torn newest one is skipped: an older one still works)."""
        for p in reversed(self.backups()):
            try:
                return read_backup(p)
            except BackupError:
                continue
        return None

    # --- bindings --------------------------------------------------------------------------
    def load_bindings(self) -> dict[int, dict[str, Any]]:
        p = self.dir / BINDINGS_FILE
        if not p.exists():
            return {}
        data = _read_json(p)
        try:
            return {int(k): dict(v) for k, v in data["robots"].items()}
        except (KeyError, TypeError, ValueError, AttributeError):
            raise StateFileError(f"{p}: not a bindings file; fix or remove it") from None

    def save_bindings(self, bindings: dict[int, dict[str, Any]]) -> None:
        doc = {"robots": {str(k): v for k, v in sorted(bindings.items())}}
        write_private(self.dir / BINDINGS_FILE, json.dumps(doc, indent=2))
