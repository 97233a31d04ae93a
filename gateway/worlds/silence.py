"""Radio silences: a robot that sends nothing for a while (and maybe reboots), in a replayed
event stream (``zigloc eval --silence``) or in a fake coordinator's world of packets; and
whole-fleet radio outages over a stream of estimator events (``FleetOutages``)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, TypeVar

from gateway.worlds.robots import Packet
from gateway.worlds.world import World
from protocol.robot import Hello, encode_message


@dataclass(frozen=True, slots=True)
class Silence:
    """Robot ``robot`` sends nothing from ``start_s`` (data seconds after the start) for
    ``seconds``, its true motion continuing; ``reboot``: then it says hello without a start
    pose (a reboot), else it just resumes (moved while silent: a kidnapping)."""

    robot: int
    start_s: float
    seconds: float
    reboot: bool = False

    @classmethod
    def parse(cls, spec: str) -> Silence:
        """``ROBOT:START:SECONDS[:reboot]`` (the CLI's ``--silence``)."""
        parts = spec.split(":")
        if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] != "reboot"):
            raise ValueError(f"{spec!r}: use ROBOT:START:SECONDS or ROBOT:START:SECONDS:reboot")
        return cls(int(parts[0]), float(parts[1]), float(parts[2]), len(parts) == 4)


E = TypeVar("E", bound=Any)


class FleetOutages:
    """Radio outages of the whole fleet over a time-ordered stream of estimator events: an
    event inside a window ``(start, end)`` (event time s) is lost; each robot's first event
    after it lost one is marked ``after_loss``, as the gateway's pipeline marks it."""

    def __init__(self, windows: list[tuple[float, float]]) -> None:
        self.windows = windows
        self.silenced: set[int] = set()

    def passes(self, event: E) -> E | None:
        """``event`` as the gateway sees it, or None: lost on the radio."""
        if any(a <= event.t < b for a, b in self.windows):
            self.silenced.add(event.robot)
            return None
        if event.robot in self.silenced:  # the first message after the loss, command or frame
            self.silenced.discard(event.robot)
            return replace(event, after_loss=True)
        return event


def silence(world: World, s: Silence) -> World:
    """Robot ``s.robot``'s packets from ``s.start_s`` (world s) for ``s.seconds`` are never
    sent (its true motion continues); with ``s.reboot`` it then boots again: a hello without
    a start pose, its sequence from 0 and its clock from 0 (a real reboot; the hello may be
    lost, the gateway also sees sequence and clock go back)."""
    rid, start, seconds, reboot = s.robot, s.start_s, s.seconds, s.reboot
    t_off, t_on = world.epoch + start, world.epoch + start + seconds
    out: list[Packet] = []
    seq = 0
    booted = False
    for p in world.packets:
        if p.robot != rid or p.t < t_off:
            out.append(p)
            continue
        if p.t < t_on:
            continue
        if not reboot:
            out.append(p)
            continue
        if not booted:
            booted = True
            hello = next(q.message for q in world.packets if q.robot == rid and
                         isinstance(q.message, Hello))  # fmt: skip
            msg = hello.model_copy(update={"seq": 0, "t": 0.0, "start_pose": None})
            out.append(Packet(t_on, rid, encode_message(msg), msg))
            seq = 1
        msg = p.message.model_copy(
            update={
                "seq": seq & 0xFFFF,
                "t": round(max(0.0, p.message.t - (t_on - world.epoch)), 3),
            }
        )
        seq += 1
        out.append(Packet(p.t, rid, encode_message(msg), msg))
    return World(world.name, out, world.truth, world.landmarks, world.epoch, world.lqi_scale_m)
