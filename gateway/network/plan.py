"""What to do with the network a coordinator holds at start-up, decided from three things:
the network in its NV (``current``), the one zigloc keeps in the state directory (``ours``),
and the newest backup. Pure: ``plan(...)`` returns a ``Plan``; the radio carries it out.

| coordinator holds            | zigloc has a network           | action  |
|------------------------------|--------------------------------|---------|
| ours (same PAN, EPID, channel, key) | yes                     | resume  |
| nothing, or the default key  | no                             | form    |
| nothing, or the default key  | yes (and a backup of it)       | restore |
| what zigloc began writing onto this coordinator and did not finish | no / yes | form / restore |
| another network              | no / yes                       | refuse, unless --form-new: form |

"Began writing and did not finish": forming writes a temporary network (random key) before the
real one, so a start-up cut off midway leaves a network no one chose; the state directory's
forming record (``gateway.network.store``) names the coordinator it was being written onto.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from gateway.network.settings import NetworkSettings


class Action(enum.Enum):
    RESUME = "resume"
    FORM = "form"
    RESTORE = "restore"
    REFUSE = "refuse"


@dataclass(frozen=True, slots=True)
class Plan:
    action: Action
    reason: str
    settings: NetworkSettings | None = None  # what to restore (RESTORE), or keep (RESUME)


def plan(
    current: NetworkSettings | None,
    ours: NetworkSettings | None,
    backup: NetworkSettings | None,
    form_new: bool,
    unfinished: bool = False,
) -> Plan:
    """``unfinished``: zigloc began writing a network onto this coordinator and did not finish."""
    blank = current is None or current.uses_default_key
    if ours is not None and current is not None and current.same_network(ours):
        return Plan(Action.RESUME, "the coordinator holds zigloc's network", current)
    if blank or unfinished:
        if ours is None:
            if current is None:
                why = "no network"
            elif blank:
                why = "a network with Z-Stack's default key"
            else:
                why = "the network zigloc did not finish forming"
            return Plan(Action.FORM, f"the coordinator holds {why}: forming zigloc's own")
        src = backup if backup is not None and backup.same_network(ours) else ours
        why = "is blank" if blank else "holds the network zigloc did not finish writing"
        return Plan(Action.RESTORE, f"the coordinator {why}: restoring zigloc's network", src)
    assert current is not None
    if form_new:
        return Plan(
            Action.FORM, f"--form-new: replacing the coordinator's network ({current.describe()})"
        )
    theirs = current.describe()
    mine = f"; zigloc's is {ours.describe()}" if ours is not None else ""
    return Plan(
        Action.REFUSE,
        f"the coordinator holds a network zigloc did not form ({theirs}{mine}); it is not "
        "overwritten: run with --form-new to form zigloc's own (its devices must re-pair), "
        "or restore a backup with 'zigloc restore FILE'",
    )
