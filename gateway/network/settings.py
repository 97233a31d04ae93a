"""A ZigBee network's settings as zigloc keeps them, and how a new one is chosen.

``NetworkSettings`` is what the coordinator must hold for the robots to stay joined: PAN id,
extended PAN id, channel (and mask), the network key with its sequence number and outgoing
frame counter, the NWK update id, the coordinator's IEEE address, and the devices joined (NWK
and IEEE addresses, link keys where the stack keeps them). Addresses are MSB-first strings
(``"00:12:4b:..."``) and 16-bit integers; keys are 16 bytes in stored order.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field, replace
from typing import Any

from protocol.nv import DEFAULT_NETWORK_KEY

SECURITY_LEVEL = 5  # ENC-MIC-32, the only level Zigbee PRO uses
ALL_CHANNELS = tuple(range(11, 27))
# A restore continues the outgoing frame counter past any value the old coordinator may have
# used since the backup (zigpy adds 10000 on restore; Z-Stack stores the counter every 1000).
FRAME_COUNTER_MARGIN = 10000


@dataclass(frozen=True, slots=True)
class LinkKey:
    key: bytes
    tx_counter: int = 0
    rx_counter: int = 0


@dataclass(frozen=True, slots=True)
class Device:
    ieee: str
    nwk: int | None
    is_child: bool = True
    link_key: LinkKey | None = None


@dataclass(frozen=True, slots=True)
class NetworkSettings:
    pan_id: int
    extended_pan_id: str
    channel: int
    network_key: bytes
    coordinator_ieee: str
    channel_mask: tuple[int, ...] = ()
    key_seq: int = 0
    frame_counter: int = 0
    nwk_update_id: int = 0
    security_level: int = SECURITY_LEVEL
    devices: tuple[Device, ...] = ()
    tclk_seed: bytes | None = None  # Z-Stack 3.x: seed of the hashed link keys
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if len(self.network_key) != 16:
            raise ValueError(f"a network key has 16 bytes, not {len(self.network_key)}")
        if not 11 <= self.channel <= 26:
            raise ValueError(f"channel {self.channel} is not a Zigbee channel (11-26)")
        if not 0 < self.pan_id < 0xFFF8:
            raise ValueError(f"PAN id 0x{self.pan_id:04x} is reserved")

    @property
    def identity(self) -> tuple[int, str, int, bytes]:
        """What a joined node holds: the same identity = the same network."""
        return (self.pan_id, self.extended_pan_id, self.channel, self.network_key)

    def same_network(self, other: NetworkSettings) -> bool:
        return self.identity == other.identity

    @property
    def uses_default_key(self) -> bool:
        return self.network_key == DEFAULT_NETWORK_KEY

    def describe(self) -> str:
        return (
            f"PAN 0x{self.pan_id:04x}, extended PAN {self.extended_pan_id}, "
            f"channel {self.channel}, {len(self.devices)} devices"
        )

    def with_devices(self, devices: tuple[Device, ...]) -> NetworkSettings:
        return replace(self, devices=devices)

    def advanced(self, margin: int = FRAME_COUNTER_MARGIN) -> NetworkSettings:
        """The same network with its frame counters moved past anything used since the backup."""
        devs = tuple(
            replace(d, link_key=replace(d.link_key, tx_counter=d.link_key.tx_counter + margin))
            if d.link_key
            else d
            for d in self.devices
        )
        return replace(self, frame_counter=self.frame_counter + margin, devices=devs)

    def public(self) -> dict[str, Any]:
        """What may be shown (STATUS, logs): everything but the key."""
        return {
            "pan_id": f"0x{self.pan_id:04x}",
            "extended_pan_id": self.extended_pan_id,
            "channel": self.channel,
            "coordinator_ieee": self.coordinator_ieee,
            "devices": len(self.devices),
        }


def random_key() -> bytes:
    """A random 128-bit network key (never Z-Stack's public default)."""
    while (key := secrets.token_bytes(16)) == DEFAULT_NETWORK_KEY:
        pass
    return key


def generate(channel: int, coordinator_ieee: str, mask: tuple[int, ...] = ()) -> NetworkSettings:
    """A new network: random key, PAN id (1..0xFFF7) and extended PAN id, on ``channel``."""
    epid = secrets.token_bytes(8)
    while epid in (bytes(8), b"\xff" * 8):
        epid = secrets.token_bytes(8)
    return NetworkSettings(
        pan_id=secrets.randbelow(0xFFF6) + 1,
        extended_pan_id=":".join(f"{b:02x}" for b in epid),
        channel=channel,
        channel_mask=mask or (channel,),
        network_key=random_key(),
        coordinator_ieee=coordinator_ieee,
        frame_counter=0,
    )


def quietest_channel(energies: dict[int, int], candidates: tuple[int, ...] = ALL_CHANNELS) -> int:
    """The candidate channel with the lowest measured energy (ties: the lower channel)."""
    scored = [(energies[c], c) for c in candidates if c in energies]
    if not scored:
        raise ValueError("the energy scan measured none of the candidate channels")
    return min(scored)[1]
