"""Daemon configuration: a TOML file (``/etc/zigloc/zigloc.toml``), ``ZIGLOC_*`` environment
variables, then command-line flags, each overriding the one before. A bad file fails with a
message naming the file and the key.
"""

from __future__ import annotations

import os
import socket
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from gateway.estimator.config import EstimatorName, FilterConfig, mrclam_config
from protocol.znp import SREQ_TIMEOUT_S

DEFAULT_CONFIG_PATH = Path("/etc/zigloc/zigloc.toml")
DEFAULT_SOCKET = "/run/zigloc/zigloc.sock"
DEFAULT_STATE_DIR = "/var/lib/zigloc"


def _deep_update(base: dict[str, Any], upd: dict[str, Any]) -> None:
    for k, v in upd.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _deep_update(base[k], v)
        else:
            base[k] = v


class ConfigError(ValueError):
    """The configuration is invalid; the message names the source and key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SerialConfig(_Section):
    device: str = Field(
        "/dev/ttyUSB0", description="tty path, /dev/serial/by-id/..., or socket://host:port"
    )
    baudrate: int = Field(115200, gt=0)
    rtscts: bool = Field(False, description="TI stock ZNP images need it on; most builds off")
    boot_toggle: bool = Field(True, description="DTR/RTS bootloader toggling (best-effort)")
    exclusive: bool = True
    reconnect_min_s: float = Field(0.5, gt=0)
    reconnect_max_s: float = Field(30.0, gt=0)


class RadioConfig(_Section):
    protocol: Literal["znp", "at"] = "znp"
    sreq_timeout_s: float = Field(SREQ_TIMEOUT_S, gt=0, description="an SREQ's answer, s")
    probe_ping_timeout_s: float = Field(0.5, gt=0)
    skip_bootloader_wait_s: float = Field(2.5, ge=0)
    probe_total_s: float = Field(10.0, gt=0)
    startup_timeout_s: float = Field(30.0, gt=0)
    ping_interval_s: float = Field(30.0, gt=0, description="watchdog ping period")
    max_failed_pings: int = Field(2, ge=1)
    soft_reset_on_start: bool = True


class ServerConfig(_Section):
    socket: str = DEFAULT_SOCKET
    socket_mode: str = Field(
        "0660",
        pattern=r"^0?[0-7]{3}$",
        description='permissions of the Unix socket, an octal string such as "0660"',
    )
    tcp: str | None = Field(None, description="host:port; loopback unless allow_remote")
    allow_remote: bool = False
    max_clients: int = Field(64, ge=1)
    max_line_bytes: int = Field(4096, ge=64)
    client_queue: int = Field(256, ge=4)
    stall_timeout_s: float = Field(5.0, gt=0)
    idle_timeout_s: float = Field(900.0, gt=0, description="non-watching clients")
    default_watch_hz: float = Field(10.0, gt=0)

    @field_validator("socket_mode", mode="before")
    @classmethod
    def _mode_is_an_octal_string(cls, v: Any) -> Any:
        if not isinstance(v, str):
            raise ValueError(
                f'write the mode as an octal string, e.g. socket_mode = "0660" (got {v!r}: '
                "a number is ambiguous, 660 would be read as decimal)"
            )
        return v

    @model_validator(mode="after")
    def _tcp_is_loopback_unless_allowed(self) -> ServerConfig:
        """Refuse a non-loopback ``tcp`` when the file is read, not after start-up."""
        if self.tcp:
            from gateway.core.addresses import is_loopback, parse_host_port

            host, _ = parse_host_port(self.tcp)
            if not self.allow_remote and not is_loopback(host):
                raise ValueError(
                    f"tcp {self.tcp!r} is not loopback; set allow_remote = true to bind it"
                )
        return self

    @property
    def socket_mode_bits(self) -> int:
        return int(self.socket_mode, 8)


class RegistryConfig(_Section):
    stale_after_s: float = Field(5.0, gt=0)
    offline_after_s: float = Field(30.0, gt=0)


Profile = Literal["generic", "mrclam", "default"]
PROFILES: tuple[str, ...] = ("generic", "mrclam")


class EstimatorSettings(_Section):
    """``profile``: the sensor and motion model the filter starts from. ``generic`` (the
    default; ``default`` means the same): no range calibration, 0.1 m / 0.02 rad sensor, 1 m/s
    robots. ``mrclam``: the UTIAS MRCLAM robots and cameras, their bearing-dependent range
    correction included; pick it for MRCLAM replays only (``zigloc calibrate`` fits your own)."""

    name: EstimatorName = "pso-fastslam"
    profile: Profile = "generic"
    filter: dict[str, Any] = Field(default_factory=dict, description="FilterConfig overrides")
    queue_size: int = Field(20000, ge=16)
    publish_hz: float = Field(20.0, gt=0)
    reorder_window_s: float = Field(
        0.3,
        ge=0,
        le=10,
        description="event time (s) the estimator holds events to sort them by time (radio "
        "frames arrive out of order)",
    )
    clock_scale: float = Field(1.0, gt=0, description="robot seconds per gateway second (replays)")

    @model_validator(mode="after")
    def _filter_overrides_are_valid(self) -> EstimatorSettings:
        """Refuse bad ``[estimator.filter]`` keys when the file is read, not when the daemon
        builds its estimator (a traceback then)."""
        try:
            self.filter_config()
        except ValidationError as exc:
            raise ValueError(
                "; ".join(
                    f"filter.{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()
                )
            ) from None
        return self

    def filter_config(self) -> FilterConfig:
        base = mrclam_config() if self.profile == "mrclam" else FilterConfig()  # generic
        data = base.model_dump()
        _deep_update(data, self.filter)
        return FilterConfig.model_validate(data)


class StateConfig(_Section):
    state_dir: str = DEFAULT_STATE_DIR
    snapshot_interval_s: float = Field(10.0, gt=0)
    journal: bool = True
    journal_max_bytes: int = Field(16 * 1024 * 1024, ge=4096)
    journal_files: int = Field(4, ge=1)


class LogConfig(_Section):
    level: str = "info"
    format: Literal["auto", "json", "console"] = "auto"
    levels: dict[str, str] = Field(default_factory=dict, description="per component, e.g. radio")


def _default_gateway_id() -> str:
    return socket.gethostname().split(".")[0] or "zigloc"


class MqttConfig(_Section):
    """The MQTT bridge (``gateway.outputs.mqtt``); the section absent = the bridge is off."""

    url: str = Field("mqtt://127.0.0.1:1883", description="mqtt://host:port or mqtts://host:port")
    base_topic: str = Field("zigloc", min_length=1)
    gateway_id: str = Field(default_factory=_default_gateway_id, pattern=r"^[A-Za-z0-9_-]+$")
    keepalive_s: int = Field(30, ge=2, le=65535)
    discovery_prefix: str = Field("homeassistant", description="empty turns discovery off")
    username: str | None = None
    password: str | None = None
    tls_ca_file: str | None = None
    tls_cert_file: str | None = None
    tls_key_file: str | None = None
    tls_insecure: bool = Field(False, description="skip the broker certificate's host check")
    pose_hz: float = Field(1.0, gt=0, le=50, description="robot state publishes per robot per s")
    map_interval_s: float = Field(5.0, gt=0, description="the map at most this often")
    queue_size: int = Field(1000, ge=16, description="events waiting for the broker")
    reconnect_max_s: float = Field(30.0, gt=0)

    @model_validator(mode="after")
    def _url_is_mqtt(self) -> MqttConfig:
        scheme, sep, rest = self.url.partition("://")
        if not sep or scheme not in ("mqtt", "mqtts") or not rest:
            raise ValueError(f"url {self.url!r}: use mqtt://host[:port] or mqtts://host[:port]")
        return self


class MetricsConfig(_Section):
    """The Prometheus endpoint (``gateway.outputs.metrics``); absent = off."""

    listen: str = Field("127.0.0.1:9108", description="host:port; loopback unless allow_remote")
    allow_remote: bool = False
    max_connections: int = Field(64, ge=1, description="open scrapes at once; more get 503")
    header_timeout_s: float = Field(10.0, gt=0, description="a request's headers within this")


class WebConfig(_Section):
    """The live web map (``gateway.outputs.web``); absent = off (``zigloc demo`` turns it on)."""

    listen: str = Field("127.0.0.1:8080", description="host:port; loopback unless allow_remote")
    allow_remote: bool = False
    max_connections: int = Field(64, ge=1, description="open connections at once; more get 503")
    header_timeout_s: float = Field(10.0, gt=0, description="a request's headers within this")
    pose_hz: float = Field(10.0, gt=0, le=60, description="poses per robot per s per browser")
    client_queue: int = Field(256, ge=8)
    truth_control: str | None = Field(
        None, description="a fake coordinator's control socket: draw the true poses (demo)"
    )


def _foxglove_extra_installed(section: str) -> None:
    """A one-line error when the ``foxglove`` extra is missing (not a traceback at start)."""
    from importlib.util import find_spec

    missing = [m for m in ("foxglove", "mcap") if find_spec(m) is None]
    if missing:
        raise ValueError(
            f"[{section}] needs the foxglove extra ({', '.join(missing)} missing): "
            "pip install 'zigloc[foxglove]'"
        )


class FoxgloveConfig(_Section):
    """The Foxglove WebSocket server (``gateway.outputs.foxglove``); absent = off."""

    listen: str = Field("127.0.0.1:8765", description="host:port; loopback unless allow_remote")
    allow_remote: bool = False
    pose_hz: float = Field(10.0, gt=0, le=60, description="poses and scene per robot per s")
    queue: int = Field(1024, ge=16, description="bus events waiting for the Foxglove worker")
    client_backlog: int = Field(1024, ge=16, description="messages buffered per slow client")
    truth_control: str | None = Field(
        None, description="a fake coordinator's control socket: publish the true poses (sims)"
    )

    @model_validator(mode="after")
    def _listen_is_loopback_unless_allowed(self) -> FoxgloveConfig:
        from gateway.core.addresses import is_loopback, parse_host_port

        host, _ = parse_host_port(self.listen)
        if not self.allow_remote and not is_loopback(host):
            raise ValueError(
                f"listen {self.listen!r} is not loopback; set allow_remote = true to bind it"
            )
        _foxglove_extra_installed("foxglove")
        return self


class RecordConfig(_Section):
    """Rotating MCAP recordings of the Foxglove channels (``[record] mcap = "DIR"``)."""

    mcap: str = Field(description="directory for zigloc-*.mcap files")
    file_bytes: int = Field(64 * 1024 * 1024, ge=64 * 1024, description="a file rotates here")
    file_age_s: float = Field(3600.0, gt=0, description="or when it is this old")
    keep_files: int = Field(48, ge=1, description="the oldest beyond this many are deleted")
    chunk_bytes: int = Field(128 * 1024, ge=4096, description="a kill -9 loses one chunk")
    queue: int = Field(8192, ge=16, description="messages waiting for the disk")

    @model_validator(mode="after")
    def _extra_installed(self) -> RecordConfig:
        _foxglove_extra_installed("record")
        return self


class MapConfig(_Section):
    """A surveyed map (``[map] landmarks = "FILE"``, CSV ``id,x,y[,sigma_x,sigma_y]``,
    ``gateway.datasets.survey``): every pose is in its frame. The daemon reads the file when
    it starts (``gateway.runtime.daemon.surveyed_map``); the configuration names it only."""

    landmarks: str | None = Field(None, description="CSV file; relative to the config file")
    default_sigma_m: float = Field(0.01, gt=0, description="sigma of rows without one, m")


class NetworkConfig(_Section):
    """The ZigBee network zigloc forms and guards (``gateway.runtime.network``)."""

    manage: bool = Field(
        True, description="form/restore/check the coordinator's network (ZNP); off: use as is"
    )
    channel: int | None = Field(
        None, ge=11, le=26, description="the channel of a new network; unset: the quietest"
    )
    scan_channels: list[int] = Field(
        default_factory=lambda: [11, 15, 20, 25],
        description="channels an energy scan may pick (Zigbee Light Link's, clear of Wi-Fi 1/6/11)",
    )
    allow: list[str] | None = Field(
        None, description="IEEE addresses allowed to join; others are asked to leave"
    )
    frame_counter_margin: int = Field(10000, ge=0, description="added on a restore (as zigpy)")
    backups_kept: int = Field(10, ge=1)
    form_new: bool = Field(False, description="replace a foreign network (CLI --form-new)")

    @field_validator("scan_channels")
    @classmethod
    def _channels(cls, v: list[int]) -> list[int]:
        if not v or any(not 11 <= c <= 26 for c in v):
            raise ValueError("scan_channels: one or more channels 11-26")
        return v

    @field_validator("allow")
    @classmethod
    def _ieee_list(cls, v: list[str] | None) -> list[str] | None:
        if v is None:
            return v
        out = []
        for a in v:
            h = a.replace(":", "").replace("-", "").lower()
            if len(h) != 16 or any(ch not in "0123456789abcdef" for ch in h):
                raise ValueError(f"allow: {a!r} is not an IEEE address (00:12:4b:00:...)")
            out.append(":".join(h[i : i + 2] for i in range(0, 16, 2)))
        return out


class SiteConfig(_Section):
    """The site (``gateway.site``): a floor plan under the web map and named zones, all in the
    map frame (metres). Files are read, and every polygon and placement checked, when the
    config is: a bad one is a one-line error at load."""

    floorplan: str | None = Field(None, description="PNG or SVG; relative to the config file")
    reference_points: list[dict[str, Any]] | None = Field(
        None, description="2 or 3 of {pixel = [u, v], map = [x, y]} (pixels from the top-left)"
    )
    metres_per_pixel: float | None = Field(None, description="with origin_pixel, rotation_deg")
    origin_pixel: tuple[float, float] = Field((0.0, 0.0), description="the pixel at map (0, 0)")
    rotation_deg: float = Field(0.0, description="the image's +u from map +x, CCW")
    zones: list[dict[str, Any]] = Field(default_factory=list, description="name, points [[x, y]]")
    zones_file: str | None = Field(None, description="GeoJSON polygons in map metres")
    enter_probability: float = Field(0.7, gt=0, le=1, description="P(inside) to enter")
    leave_probability: float = Field(0.3, ge=0, lt=1, description="P(inside) to leave")
    min_dwell_s: float = Field(0.5, ge=0, description="a change must hold this long, s")
    _plan: Any = PrivateAttr(default=None)
    _zones: list[Any] = PrivateAttr(default_factory=list)

    @model_validator(mode="after")
    def _read_the_site(self) -> SiteConfig:
        from gateway.site.plan import PlanError, load_plan
        from gateway.site.zones import (
            ZoneError,
            check_unique,
            zones_from_geojson,
            zones_from_tables,
        )

        if self.leave_probability >= self.enter_probability:
            raise ValueError("leave_probability must be below enter_probability (hysteresis)")
        try:
            if self.floorplan is not None:
                self._plan = load_plan(
                    self.floorplan,
                    self.reference_points,
                    self.metres_per_pixel,
                    self.origin_pixel,
                    self.rotation_deg,
                )
            zones = zones_from_tables(self.zones)
            if self.zones_file is not None:
                zones += zones_from_geojson(self.zones_file)
            self._zones = check_unique(zones)
        except (PlanError, ZoneError) as exc:
            raise ValueError(str(exc)) from None
        return self

    def plan(self) -> Any:
        """The placed ``gateway.site.plan.FloorPlan``, or None."""
        return self._plan

    def zone_list(self) -> list[Any]:
        """The validated ``gateway.site.zones.Zone`` list (configuration order)."""
        return list(self._zones)


class HistoryConfig(_Section):
    """The pose history (``gateway.runtime.history``): mode-3 poses in SQLite in the state
    directory, at most one row per robot per ``min_interval_s``, written every
    ``batch_interval_s``; rows older than ``max_age_h`` or past ``max_bytes`` are deleted."""

    enabled: bool = True
    file: str = Field("history.sqlite", description="relative to the state directory")
    min_interval_s: float = Field(1.0, ge=0, description="per robot; 0 keeps every pose")
    batch_interval_s: float = Field(1.0, gt=0, le=60)
    max_age_h: float = Field(36.0, gt=0)
    max_bytes: int = Field(256 * 1024 * 1024, ge=1024 * 1024)
    max_rows_per_query: int = Field(200_000, ge=1)


class DaemonConfig(_Section):
    serial: SerialConfig = SerialConfig()
    radio: RadioConfig = RadioConfig()
    server: ServerConfig = ServerConfig()
    registry: RegistryConfig = RegistryConfig()
    estimator: EstimatorSettings = EstimatorSettings()
    state: StateConfig = StateConfig()
    log: LogConfig = LogConfig()
    mqtt: MqttConfig | None = None
    metrics: MetricsConfig | None = None
    web: WebConfig | None = None
    map: MapConfig = MapConfig()
    network: NetworkConfig = NetworkConfig()
    foxglove: FoxgloveConfig | None = None
    record: RecordConfig | None = None
    site: SiteConfig = SiteConfig()
    history: HistoryConfig = HistoryConfig()


def _env_overrides(env: dict[str, str]) -> dict[str, Any]:
    """``ZIGLOC_SERIAL__DEVICE=/dev/ttyACM0`` -> {"serial": {"device": ...}}."""
    out: dict[str, Any] = {}
    for key, value in env.items():
        if not key.startswith("ZIGLOC_") or "__" not in key:
            continue
        path = key[len("ZIGLOC_") :].lower().split("__")
        node = out
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = value
    return out


def _read_toml(p: Path) -> dict[str, Any]:
    """The file as TOML; every way it can fail is a ``ConfigError`` naming the file."""
    if not p.exists():
        raise ConfigError(f"{p}: no such file")
    if not p.is_file():  # a directory, or a FIFO that would block start-up forever
        kind = "a directory" if p.is_dir() else "not a regular file"
        raise ConfigError(f"{p}: {kind}")
    try:
        return tomllib.loads(p.read_bytes().decode("utf-8"))
    except PermissionError:
        raise ConfigError(f"{p}: permission denied (the service user must read it)") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


def load_config(
    path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    env: dict[str, str] | None = None,
) -> DaemonConfig:
    """Read the TOML file (missing default file = defaults), environment, then overrides."""
    data: dict[str, Any] = {}
    source = "defaults"
    p = Path(path) if path else DEFAULT_CONFIG_PATH
    if path is not None or p.exists():
        source = str(p)
        data = _read_toml(p)
    _deep_update(data, _env_overrides(dict(os.environ if env is None else env)))
    _deep_update(data, overrides or {})
    survey = data.get("map", {}).get("landmarks") if isinstance(data.get("map"), dict) else None
    if isinstance(survey, str) and source != "defaults" and not Path(survey).is_absolute():
        data["map"]["landmarks"] = str(p.parent / survey)
    site = data.get("site")
    if isinstance(site, dict) and source != "defaults":
        for key in ("floorplan", "zones_file"):  # relative to the config file, like the survey
            if isinstance(site.get(key), str) and not Path(site[key]).is_absolute():
                site[key] = str(p.parent / site[key])
    try:
        return DaemonConfig.model_validate(data)
    except ValidationError as exc:
        msgs = []
        for err in exc.errors():
            key = ".".join(str(x) for x in err["loc"])
            msgs.append(f"{source}: {key}: {err['msg']}")
        raise ConfigError("; ".join(msgs)) from None
