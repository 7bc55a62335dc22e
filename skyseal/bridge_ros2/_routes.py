"""Gateway configuration: identity, Zenoh session, ROS domain, heartbeat and routes.

An explicit object (:class:`GatewayConfig`) read from TOML with
:meth:`GatewayConfig.from_file`; the format is in docs/gateway.md and
``examples/gateway.toml``. Reading is strict: an unknown key anywhere is an
error that names the key and its line (``tomllib`` gives no positions, so the
text is scanned for them here), and every error is one line,
``<file>:<line>: <where>: <what>``.

Nothing here opens a session, a keystore or a ROS context; message types are
resolved (:func:`~skyseal.bridge_ros2.message_type`) so that a misspelt type
fails when the file is read.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Final, Literal, TypeVar

from skyseal.bridge_ros2._messages import MessageError, message_type
from skyseal.bridge_ros2.errors import GatewayConfigError
from skyseal.keyring import (
    NAME_PLACEHOLDER,
    KeyringValueError,
    KeystoreError,
    KeystoreNotFoundError,
    validate_key,
    validate_keyexpr,
)
from skyseal.keyring._files import read_public
from skyseal.transport import (
    PRIORITIES,
    NodeOptions,
    SessionConfig,
    TlsConfig,
    TransportConfigError,
    endpoint_host,
    is_loopback,
)

__all__ = [
    "COMMAND_TYPE",
    "QOS_PROFILES",
    "SETPOINT_TYPE",
    "GatewayConfig",
    "GatewayConfigError",
    "HeartbeatConfig",
    "NodeConfig",
    "RosConfig",
    "Route",
    "SafetyConfig",
]

SETPOINT_TYPE: Final = "px4_msgs/msg/TrajectorySetpoint"
COMMAND_TYPE: Final = "px4_msgs/msg/VehicleCommand"

QOS_PROFILES: Final = ("default", "px4_in", "px4_out", "sensor_data")
"""QoS profile names a route may use (docs/gateway.md, "QoS")."""

Direction = Literal["inbound", "outbound"]
Kind = Literal["ros", "mavlink"]
Action = Literal["reject", "clamp"]
Vec3 = tuple[float, float, float]
_T = TypeVar("_T")

_TOPIC: Final = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")
_ROS_NODE_NAME: Final = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_ROUTE_NAME: Final = re.compile(r"^[A-Za-z0-9_*][A-Za-z0-9_./:*-]{0,255}$")
_MAX_DOMAIN_ID: Final = 232  # Fast DDS accepts 0..232
_ARM_DISARM: Final = 400  # VehicleCommand.VEHICLE_CMD_COMPONENT_ARM_DISARM
_UINT32: Final = 2**32 - 1


FIXED_MESSAGE_CAP: Final = 4096
"""Default ``max_payload`` of an inbound route whose message has only fixed-size fields."""
VARIABLE_MESSAGE_CAP: Final = 1 << 20
"""Default ``max_payload`` of an inbound route whose message has strings or sequences."""
_FIXED_FIELD: Final = re.compile(
    r"(boolean|bool|byte|char|octet|u?int(8|16|32|64)|float(32|64)?|double)(\[\d+\])?")


# --- rules ----------------------------------------------------------------------------
#
# Each rule is checked in one place: the value object's ``__post_init__`` (a route's
# set in GatewayConfig's). The parser checks only what TOML types a key takes and
# reports a rule's error at the line of the key the error names (``field``).


def _value_error(field: str, detail: str) -> GatewayConfigError:
    """The value of ``field`` alone is outside what the key takes."""
    return GatewayConfigError(f"{field} {detail}", field=field, detail=detail)


def _positive(value: float | None, field: str) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise _value_error(field, "must be a positive number")


def _one_of(value: object, choices: tuple[str, ...], field: str) -> None:
    if value not in choices:
        allowed = (f"{choices[0]!r} or {choices[1]!r}" if len(choices) == 2
                   else f"one of {', '.join(choices)}")
        raise _value_error(field, f"must be {allowed}, not {value!r}")


def _int_in(value: object, lo: int, hi: int) -> bool:
    return not isinstance(value, bool) and isinstance(value, int) and lo <= value <= hi


# --- value objects ------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class SafetyConfig:
    """The safety filter of an inbound route (docs/gateway.md, "Safety filter").

    Attributes:
        geofence_min: lowest NED position (x north, y east, z down), metres.
        geofence_max: highest NED position, metres.
        max_speed: limit on the norm of the controlled velocity components, m/s.
        max_acceleration: limit on the norm of the controlled acceleration components, m/s².
        max_implied_speed: limit on the distance between consecutive position
            setpoints over the time between their arrivals, m/s (the senders'
            timestamps may add at most 50 ms to that time).
        max_yawspeed: limit on the magnitude of the yaw rate, rad/s.
        max_age_ms: oldest envelope timestamp forwarded (any message type).
        action: ``reject`` a setpoint that breaks a limit, or ``clamp`` it into the limit.
            Stale and malformed setpoints are rejected either way.
    """

    geofence_min: Vec3 | None = None
    geofence_max: Vec3 | None = None
    max_speed: float | None = None
    max_acceleration: float | None = None
    max_implied_speed: float | None = None
    max_yawspeed: float | None = None
    max_age_ms: float | None = None
    action: Action = "reject"

    def __post_init__(self) -> None:
        if (self.geofence_min is None) != (self.geofence_max is None):
            raise GatewayConfigError("geofence_min and geofence_max go together",
                                     field="geofence_min")
        if self.geofence_min is not None and self.geofence_max is not None:
            for lo, hi in zip(self.geofence_min, self.geofence_max, strict=True):
                if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                    raise GatewayConfigError(
                        "geofence_min must be below geofence_max on every axis (finite numbers)",
                        field="geofence_min")
        for name in ("max_speed", "max_acceleration", "max_implied_speed", "max_yawspeed",
                     "max_age_ms"):
            _positive(getattr(self, name), name)
        _one_of(self.action, ("reject", "clamp"), "action")

    @property
    def limits_setpoints(self) -> bool:
        """Whether any setpoint limit (beyond staleness) is set."""
        return any(v is not None for v in (self.geofence_min, self.max_speed,
                                           self.max_acceleration, self.max_implied_speed,
                                           self.max_yawspeed))


@dataclass(frozen=True, slots=True, kw_only=True)
class Route:
    """One route between a key expression and a ROS topic (or a MAVLink link).

    Attributes:
        name: unique label in metrics and alerts (default: the key expression).
        direction: ``inbound`` (Zenoh command → ROS / MAVLink) or ``outbound``
            (ROS telemetry → Zenoh).
        kind: ``ros``, or ``mavlink`` (inbound setpoints or commands to a MAVLink link).
        keyexpr: the key expression; ``${name}`` is the gateway node's name.
            Outbound keys are exact (no wildcards).
        type: the ROS message type, ``pkg/msg/Type``.
        topic: the absolute ROS topic (``ros`` routes).
        qos: one of :data:`QOS_PROFILES`.
        senders: inbound: accepted sender names (empty: any the ``roles`` admit).
        roles: inbound: accepted sender roles (empty: any the ``senders`` admit).
        suites: inbound: accepted suites (default: the node's encrypting suite).
        suite: outbound: the sealing suite (default: the node's encrypting suite).
        rate_limit_hz: messages per second forwarded at most (token bucket).
        rate_limit_burst: bucket size (default: a quarter second's worth inbound, 1 outbound).
        safety: inbound safety filter.
        allowed_commands: VehicleCommand routes: role → command ids allowed.
        target_system: VehicleCommand routes: the vehicle's MAVLink system id; a
            command with another ``target_system`` is ``rejected_target``.
        target_component: VehicleCommand routes: the autopilot's component id; a
            command for another (0 included) is ``rejected_target``.
        allow_forced: VehicleCommand routes: the roles whose ARM_DISARM may be PX4's
            forced arm/disarm (param2 = 21196: disarms in flight); for every other
            role (by default all) it is ``rejected_forced``.
        url: MAVLink routes: the link (e.g. ``udpout:127.0.0.1:14540``).
        signing_key_file: MAVLink routes: the MAVLink 2 signing key (0600);
            required unless ``insecure``.
        insecure: MAVLink routes: send unsigned (an autopilot without MAVLink
            signing); must be set explicitly, excludes ``signing_key_file``.
        max_payload: inbound: the largest payload accepted (bytes); a longer
            sample is rejected ``too_large`` before it is copied or hashed.
            Default (:attr:`payload_cap`) sized for the message type.
        priority: outbound: the Zenoh priority of the route's samples (one of
            ``skyseal.transport.PRIORITIES``); default the node's rule
            (``real_time`` on ``fleet/*/cmd/**``, else ``data``).
        express: outbound: send each sample at once rather than batched (default true).
        match_settle_ms: inbound ROS routes: publish only once the topic's writer
            has had a matched reader this long (after a restart PX4 needs a moment
            to discover the gateway; until then nothing reaches it); 0 with
            ``match_hold_ms`` 0 turns the wait off.
        match_hold_ms: inbound ROS routes: what arrives meanwhile is held (counted
            ``held``) and published in order once the reader has settled, unless
            it waited longer than this (``not_matched``).
        match_readers: inbound ROS routes: how many matched readers the writer
            waits for (default 1, PX4's; more when other processes must get every
            message too).
    """

    name: str
    direction: Direction
    kind: Kind = "ros"
    keyexpr: str
    type: str
    topic: str | None = None
    qos: str = "default"
    senders: tuple[str, ...] = ()
    roles: tuple[str, ...] = ()
    suites: tuple[str, ...] | None = None
    suite: str | None = None
    rate_limit_hz: float | None = None
    rate_limit_burst: int | None = None
    safety: SafetyConfig | None = None
    allowed_commands: Mapping[str, frozenset[int]] = field(default_factory=dict)
    target_system: int = 1
    target_component: int = 1
    allow_forced: tuple[str, ...] = ()
    url: str | None = None
    signing_key_file: Path | None = None
    insecure: bool = False
    max_payload: int | None = None
    priority: str | None = None
    express: bool = True
    match_settle_ms: float = 500.0
    match_hold_ms: float = 500.0
    match_readers: int = 1

    def __post_init__(self) -> None:
        _one_of(self.direction, ("inbound", "outbound"), "direction")
        _one_of(self.kind, ("ros", "mavlink"), "kind")
        if not _int_in(self.target_system, 1, 255):
            raise GatewayConfigError("target_system must be a MAVLink system id, 1 to 255",
                                     field="target_system")
        if not _int_in(self.target_component, 1, 255):
            raise GatewayConfigError(
                "target_component must be a MAVLink component id, 1 to 255",
                field="target_component")
        _one_of(self.qos, QOS_PROFILES, "qos")
        probe = self.keyexpr.replace(NAME_PLACEHOLDER, "x")
        try:
            (validate_key if self.direction == "outbound" else validate_keyexpr)(probe)
        except KeyringValueError as exc:
            raise GatewayConfigError(f"keyexpr: {exc}", field="keyexpr") from None
        _positive(self.rate_limit_hz, "rate_limit_hz")
        if self.rate_limit_burst is not None:
            if self.rate_limit_hz is None:
                raise GatewayConfigError("rate_limit_burst needs rate_limit_hz",
                                         field="rate_limit_burst")
            if self.rate_limit_burst < 1:
                raise GatewayConfigError("rate_limit_burst must be at least 1",
                                         field="rate_limit_burst")
        if self.kind == "ros":
            self._check_ros_rules()
        else:
            self._check_mavlink_rules()
        if self.max_payload is not None and not 1 <= self.max_payload <= 2**30:
            raise GatewayConfigError("max_payload must be an integer in 1..2**30",
                                     field="max_payload")
        if self.priority is not None and self.priority not in PRIORITIES:
            raise GatewayConfigError(
                f"priority must be one of {', '.join(PRIORITIES)}, not {self.priority!r}",
                field="priority")
        for what, ms in (("match_settle_ms", self.match_settle_ms),
                         ("match_hold_ms", self.match_hold_ms)):
            if not (math.isfinite(ms) and 0 <= ms <= 60_000):
                raise GatewayConfigError(f"{what} must be between 0 and 60000", field=what)
        if not _int_in(self.match_readers, 1, 1000):
            raise GatewayConfigError("match_readers must be an integer in 1..1000",
                                     field="match_readers")
        if self.direction == "outbound":
            self._check_outbound_rules()
        else:
            self._check_inbound_rules()
        self._check_type_rules()

    def _check_ros_rules(self) -> None:
        if self.topic is None or not _TOPIC.match(self.topic):
            raise GatewayConfigError(
                f"topic must be an absolute ROS topic name, not {self.topic!r}", field="topic")
        if self.url is not None or self.signing_key_file is not None or self.insecure:
            raise GatewayConfigError(
                "url, signing_key_file and insecure are for kind = 'mavlink'")

    def _check_mavlink_rules(self) -> None:
        if self.direction != "inbound":
            raise GatewayConfigError("kind = 'mavlink' routes are inbound", field="kind")
        if self.topic is not None:
            raise GatewayConfigError("a MAVLink route has no topic")
        if self.type not in (SETPOINT_TYPE, COMMAND_TYPE):
            raise GatewayConfigError(
                f"a MAVLink route carries {SETPOINT_TYPE} or {COMMAND_TYPE}")
        if not self.url:
            raise GatewayConfigError("a MAVLink route needs url")
        if self.signing_key_file is None and not self.insecure:
            raise GatewayConfigError(
                "a MAVLink route needs signing_key_file (make one with `skyseal keys "
                "mavlink-key NAME`), or insecure = true to send unsigned")
        if self.signing_key_file is not None and self.insecure:
            raise GatewayConfigError("signing_key_file and insecure = true exclude each other",
                                     field="signing_key_file")

    def _check_outbound_rules(self) -> None:
        for key, value in (("senders", self.senders), ("roles", self.roles),
                           ("suites", self.suites), ("safety", self.safety),
                           ("max_payload", self.max_payload),
                           ("allowed_commands", self.allowed_commands or None)):
            if value:
                raise GatewayConfigError(f"{key} is for inbound routes", field=key)

    def _check_inbound_rules(self) -> None:
        if self.suite is not None:
            raise GatewayConfigError("suite is for outbound routes (inbound: suites)",
                                     field="suite")
        if self.priority is not None or not self.express:
            raise GatewayConfigError("priority and express are for outbound routes (an "
                                     "inbound route's are its publisher's)", field="priority")
        if not self.senders and not self.roles:
            raise GatewayConfigError("an inbound route names its senders and/or roles")
        if self.suites is not None and not self.suites:
            raise GatewayConfigError("suites must name at least one suite", field="suites")

    @property
    def payload_cap(self) -> int:
        """``max_payload``, else a default for the message type: a few KiB when every
        field has a fixed size (every px4_msgs message), 1 MiB with strings or sequences."""
        if self.max_payload is not None:
            return self.max_payload
        try:
            types = message_type(self.type).cls.get_fields_and_field_types().values()
        except MessageError:
            return VARIABLE_MESSAGE_CAP
        return FIXED_MESSAGE_CAP if all(_FIXED_FIELD.fullmatch(t) for t in types) \
            else VARIABLE_MESSAGE_CAP

    def _check_type_rules(self) -> None:
        inbound = self.direction == "inbound"
        if self.type == SETPOINT_TYPE and inbound:
            s = self.safety
            if s is None or s.geofence_min is None or s.max_speed is None:
                raise GatewayConfigError(
                    "a setpoint route needs [route.safety] with geofence_min, geofence_max "
                    "and max_speed")
        elif self.safety is not None and (self.safety.limits_setpoints
                                          or self.safety.action != "reject"):
            raise GatewayConfigError(
                f"safety limits other than max_age_ms apply to {SETPOINT_TYPE} routes only",
                field="safety")
        if self.type == COMMAND_TYPE and inbound:
            if not self.allowed_commands:
                raise GatewayConfigError(
                    "a VehicleCommand route needs [route.allowed_commands] (role = [ids])",
                    field="allowed_commands")
            if self.roles:
                extra = sorted(set(self.allowed_commands) - set(self.roles))
                if extra:
                    raise GatewayConfigError(
                        f"allowed_commands names role {extra[0]!r}, which the route's roles "
                        "do not accept", field="allowed_commands")
            unarmed = sorted(r for r in self.allow_forced
                             if _ARM_DISARM not in self.allowed_commands.get(r, ()))
            if unarmed:
                raise GatewayConfigError(
                    f"allow_forced names role {unarmed[0]!r}, which allowed_commands does "
                    "not grant VEHICLE_CMD_COMPONENT_ARM_DISARM", field="allow_forced")
        elif self.allowed_commands:
            raise GatewayConfigError(f"allowed_commands apply to {COMMAND_TYPE} routes only",
                                     field="allowed_commands")
        if self.allow_forced and not (self.type == COMMAND_TYPE and inbound):
            raise GatewayConfigError(f"allow_forced applies to inbound {COMMAND_TYPE} routes only",
                                     field="allow_forced")

    def bind(self, node_name: str) -> Route:
        """This route with ``${name}`` in its key expression replaced by ``node_name``."""
        if NAME_PLACEHOLDER not in self.keyexpr:
            return self
        key = self.keyexpr.replace(NAME_PLACEHOLDER, node_name)
        name = self.name.replace(NAME_PLACEHOLDER, node_name)
        return Route(**{**{f.name: getattr(self, f.name) for f in fields(self)},
                        "keyexpr": key, "name": name})

    @property
    def burst(self) -> int:
        """The rate limiter's bucket size."""
        if self.rate_limit_burst is not None:
            return self.rate_limit_burst
        if self.rate_limit_hz is None or self.direction == "outbound":
            return 1
        return max(1, math.ceil(self.rate_limit_hz / 4))


@dataclass(frozen=True, slots=True, kw_only=True)
class NodeConfig:
    """The gateway's fleet identity in a keystore.

    Attributes:
        keystore: the keystore directory.
        name: the node identity in it.
        passphrase_file: file holding the node keys' passphrase (0600), if encrypted.
        options: the secure node's tunables.
    """

    keystore: Path
    name: str
    passphrase_file: Path | None = None
    options: NodeOptions = field(default_factory=NodeOptions)


@dataclass(frozen=True, slots=True, kw_only=True)
class RosConfig:
    """The gateway's ROS 2 side (DDS discovery is always confined to localhost).

    Attributes:
        domain_id: the DDS domain (PX4's uXRCE-DDS agent's).
        node_name: the ROS node name.
    """

    domain_id: int = 0
    node_name: str = "skyseal_gateway"

    def __post_init__(self) -> None:
        if not _int_in(self.domain_id, 0, _MAX_DOMAIN_ID):
            raise GatewayConfigError(f"domain_id must be an integer 0..{_MAX_DOMAIN_ID}",
                                     field="domain_id")
        if not _ROS_NODE_NAME.match(self.node_name):
            raise GatewayConfigError(f"node_name {self.node_name!r} is not a ROS node name",
                                     field="node_name")


@dataclass(frozen=True, slots=True, kw_only=True)
class HeartbeatConfig:
    """The offboard heartbeat (``OffboardControlMode`` while setpoints arrive).

    Attributes:
        enabled: publish it (for routes of TrajectorySetpoint to ROS).
        topic: PX4's topic.
        rate_hz: heartbeats per second while active (at least 10).
        timeout_ms: stop this long after the last forwarded setpoint.
    """

    enabled: bool = True
    topic: str = "/fmu/in/offboard_control_mode"
    rate_hz: float = 20.0
    timeout_ms: float = 100.0

    def __post_init__(self) -> None:
        if not _TOPIC.match(self.topic):
            raise GatewayConfigError(f"topic must be an absolute ROS topic name: {self.topic!r}",
                                     field="topic")
        if not (math.isfinite(self.rate_hz) and 10 <= self.rate_hz <= 1000):
            raise GatewayConfigError("rate_hz must be between 10 and 1000", field="rate_hz")
        if not (math.isfinite(self.timeout_ms) and 0 < self.timeout_ms <= 1000):
            raise GatewayConfigError("timeout_ms must be above 0 and at most 1000",
                                     field="timeout_ms")
        if self.timeout_ms < 1000 / self.rate_hz:
            raise GatewayConfigError("timeout_ms must be at least one heartbeat period",
                                     field="timeout_ms")


@dataclass(frozen=True, slots=True, kw_only=True)
class GatewayConfig:
    """Everything a gateway needs; :meth:`from_file` reads it from TOML.

    Attributes:
        node: the identity (required by :meth:`Gateway.open`).
        session: the Zenoh session (required by :meth:`Gateway.open`).
        ros: the ROS 2 side.
        heartbeat: the offboard heartbeat.
        metrics_period_s: seconds between gateway metrics documents; 0 disables.
        alerts: publish gateway alerts (safety rejections, wrong senders, rate limits).
        alert_rate: gateway alerts per second at most.
        routes: the routes, at least one.
    """

    node: NodeConfig | None = None
    session: SessionConfig | None = None
    ros: RosConfig = field(default_factory=RosConfig)
    heartbeat: HeartbeatConfig = field(default_factory=HeartbeatConfig)
    metrics_period_s: float = 5.0
    alerts: bool = True
    alert_rate: float = 5.0
    routes: tuple[Route, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.metrics_period_s) and self.metrics_period_s >= 0):
            raise GatewayConfigError("metrics_period_s must be >= 0 (0 disables)",
                                     field="metrics_period_s")
        _positive(self.alert_rate, "alert_rate")
        if not self.routes:
            raise GatewayConfigError("no [[route]]: a gateway needs at least one route")
        problem = _route_set_problem(self.routes, self.heartbeat)
        if problem is not None:
            i, detail = problem
            raise GatewayConfigError(f"route #{i + 1}: {detail}", field="routes", index=i,
                                     detail=detail)
        exposed = self.exposed_listeners()
        if exposed and not (self.session is not None and self.session.allow_insecure):
            raise GatewayConfigError(
                f"session: the gateway listens on {exposed[0]}, which takes links around the "
                "router's access control; make it a client of the drone's router (mode = "
                '"client") or listen on loopback only, or set allow_insecure = true',
                field="session")

    def exposed_listeners(self) -> tuple[str, ...]:
        """Listen endpoints of a peer or router gateway on an address other than loopback."""
        if self.session is None or self.session.mode == "client":
            return ()
        return tuple(ep for ep in self.session.listen
                     if not is_loopback(endpoint_host(ep)[1]))

    def warnings(self) -> tuple[str, ...]:
        """What the gateway prints at start-up, one line each (nothing if hardened)."""
        if self.session is None:
            return ()
        out = list(self.session.warnings())
        out.extend(f"listening on {ep} takes links around the router's access control"
                   for ep in self.exposed_listeners())
        return tuple(out)

    @classmethod
    def from_file(cls, path: str | Path) -> GatewayConfig:
        """Read a TOML file (relative paths in it are relative to its folder).

        Raises:
            GatewayConfigError: unreadable file, bad TOML, unknown key or bad value;
                the message is one line naming the file and the line.
        """
        p = Path(path)
        try:  # the keystore's rule for public files: regular, no symlink, not g/o writable
            text = read_public(p, what="gateway configuration").decode("utf-8")
        except KeystoreNotFoundError:
            raise GatewayConfigError(f"{p}: cannot read: no such file") from None
        except KeystoreError as exc:
            raise GatewayConfigError(str(exc)) from None
        except UnicodeDecodeError:
            raise GatewayConfigError(f"{p}: not UTF-8 text") from None
        return cls.from_text(text, source=str(p), base=p.parent)

    @classmethod
    def from_text(cls, text: str, *, source: str = "<gateway config>",
                  base: Path | None = None) -> GatewayConfig:
        """Parse TOML text (see :meth:`from_file`)."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise GatewayConfigError(f"{source}: {' '.join(str(exc).split())}") from None
        return _Parser(doc, _Lines(text), source, base or Path()).config()


def _route_set_problem(  # noqa: PLR0911 - one return per rule
        routes: tuple[Route, ...], heartbeat: HeartbeatConfig) -> tuple[int, str] | None:
    """The first inconsistency between routes: (index of the route, message)."""
    names: set[str] = set()
    in_topics: dict[str, Route] = {}
    out_topics: set[str] = set()
    out_keys: set[str] = set()
    for i, r in enumerate(routes):
        if r.name in names:
            return i, f"two routes are named {r.name!r} (set name = ...)"
        names.add(r.name)
        if r.kind != "ros":
            continue
        assert r.topic is not None
        if heartbeat.enabled and r.topic == heartbeat.topic:
            return i, f"topic {r.topic} belongs to the heartbeat"
        if r.direction == "inbound":
            other = in_topics.setdefault(r.topic, r)
            if (other.type, other.qos) != (r.type, r.qos):
                return i, (f"routes {other.name!r} and {r.name!r} publish {r.topic} with "
                           "different types or QoS")
            if r.topic in out_topics:
                return i, f"topic {r.topic} is both inbound and outbound (a loop)"
        else:
            if r.keyexpr in out_keys:
                return i, f"two outbound routes publish on {r.keyexpr!r}"
            out_keys.add(r.keyexpr)
            if r.topic in in_topics:
                return i, f"topic {r.topic} is both inbound and outbound (a loop)"
            out_topics.add(r.topic)
    return None


# --- line numbers -------------------------------------------------------------------

_BARE: Final = r"[A-Za-z0-9_-]+"
_QUOTED: Final = r"\"(?:[^\"\\]|\\.)*\"|'[^']*'"
_PART: Final = rf"(?:{_BARE}|{_QUOTED})"
_DOTTED: Final = rf"{_PART}(?:\s*\.\s*{_PART})*"
_HEADER_RE: Final = re.compile(rf"^\s*(\[\[?)\s*({_DOTTED})\s*\]\]?\s*(?:#.*)?$")
_KEY_RE: Final = re.compile(rf"^\s*({_DOTTED})\s*=(.*)$")
_INLINE_KEY_RE: Final = re.compile(rf"[{{,]\s*({_PART})\s*=")
_STRINGS_RE: Final = re.compile(r"\"\"\"|'''|" + _QUOTED)

PathKey = tuple[str | int, ...]


def _parts(dotted: str) -> list[str]:
    out = []
    for m in re.finditer(_PART, dotted):
        s = m.group(0)
        out.append(s[1:-1] if s[:1] in "\"'" else s)
    return out


def _brackets(value: str) -> int:
    """Net ``[`` minus ``]`` in a value, strings and comments left out."""
    plain = _STRINGS_RE.sub("", value).split("#", 1)[0]
    return plain.count("[") + plain.count("{") - plain.count("]") - plain.count("}")


class _Lines:
    """Where each table and key of a TOML text is (1-based lines), by document path.

    A path is the sequence of keys, with the 0-based index after the name of an
    array of tables: ``("route", 1, "safety", "max_speed")``. A scan good
    enough for error messages: headers, ``key =`` lines (dotted keys too),
    inline tables on one line; multi-line strings and arrays are skipped.
    """

    def __init__(self, text: str) -> None:
        self._at: dict[PathKey, int] = {}
        arrays: dict[tuple[str, ...], int] = {}
        current: PathKey = ()
        depth = 0
        fence: str | None = None
        for n, line in enumerate(text.splitlines(), 1):
            if fence is not None:
                if line.count(fence) % 2 == 1:
                    fence = None
                continue
            if depth > 0:
                depth = max(0, depth + _brackets(line))
                continue
            m = _HEADER_RE.match(line)
            if m:
                names = _parts(m.group(2))
                if m.group(1) == "[[":
                    arrays[tuple(names)] = arrays.get(tuple(names), 0) + 1
                path: list[str | int] = []
                for i, name in enumerate(names):
                    path.append(name)
                    count = arrays.get(tuple(names[: i + 1]))
                    if count:
                        path.append(count - 1)
                current = tuple(path)
                self._at.setdefault(current, n)
                continue
            k = _KEY_RE.match(line)
            if not k:
                continue
            parts = _parts(k.group(1))
            for i in range(1, len(parts) + 1):
                self._at.setdefault((*current, *parts[:i]), n)
            value = k.group(2)
            for fence_mark in ('"""', "'''"):
                if value.count(fence_mark) % 2 == 1:
                    fence = fence_mark
            if value.lstrip().startswith("{"):
                for inner in _INLINE_KEY_RE.finditer(value):
                    self._at.setdefault((*current, *parts, *_parts(inner.group(1))), n)
            depth = max(0, _brackets(value))

    def line(self, path: PathKey) -> int:
        """The line of ``path``, else of its nearest ancestor found, else 1."""
        for i in range(len(path), 0, -1):
            if path[:i] in self._at:
                return self._at[path[:i]]
        return 1


# --- parsing ------------------------------------------------------------------------

_TOP: Final = ("node", "session", "ros", "heartbeat", "gateway", "route")
_NODE: Final = ("keystore", "name", "passphrase_file", "options")
_ROS: Final = tuple(f.name for f in fields(RosConfig))
_HEARTBEAT: Final = tuple(f.name for f in fields(HeartbeatConfig))
_GATEWAY: Final = ("metrics_period_s", "alerts", "alert_rate")
_SAFETY: Final = tuple(f.name for f in fields(SafetyConfig))
_ROUTE: Final = ("name", "direction", "kind", "keyexpr", "type", "topic", "qos", "senders",
                 "roles", "suites", "suite", "rate_limit_hz", "rate_limit_burst", "safety",
                 "allowed_commands", "url", "signing_key_file", "insecure", "max_payload",
                 "priority", "express", "target_system", "target_component", "allow_forced",
                 "match_settle_ms", "match_hold_ms", "match_readers")
_SESSION: Final = tuple(f.name for f in fields(SessionConfig))
_TLS: Final = tuple(f.name for f in fields(TlsConfig))
_NODE_OPTIONS: Final = tuple(f.name for f in fields(NodeOptions))


def _where(path: PathKey) -> str:
    out: list[str] = []
    for p in path:
        if isinstance(p, int):
            out[-1] = f"{out[-1]} #{p + 1}"
        else:
            out.append(p)
    return " ".join(out) if out else "top level"


_CONFIG_TABLES: Final = ("node", "session", "ros", "heartbeat")


def _config_key(exc: GatewayConfigError) -> PathKey:
    """Where the key a :class:`GatewayConfig` error names is in the TOML document."""
    assert exc.field is not None
    if exc.field == "routes":
        return ("route",) if exc.index is None else ("route", exc.index)
    if exc.field in _CONFIG_TABLES:
        return (exc.field,)
    return ("gateway", exc.field)  # metrics_period_s, alerts, alert_rate


class _Parser:
    def __init__(self, doc: dict[str, Any], lines: _Lines, source: str, base: Path) -> None:
        self._doc = doc
        self._lines = lines
        self._source = source
        self._base = base

    # errors

    def _error(self, path: PathKey, message: str) -> GatewayConfigError:
        line = self._lines.line(path)
        return GatewayConfigError(f"{self._source}:{line}: {_where(path)}: {message}")

    def _known(self, table: Mapping[str, Any], path: PathKey, known: tuple[str, ...]) -> None:
        unknown = [k for k in table if k not in known]
        if unknown:
            first = min(unknown, key=lambda k: self._lines.line((*path, k)))
            line = self._lines.line((*path, first))
            raise GatewayConfigError(
                f"{self._source}:{line}: unknown key {first!r} in {_where(path)} "
                f"(known: {', '.join(known)})")

    def _table(self, parent: Mapping[str, Any], key: str, path: PathKey) -> dict[str, Any]:
        value = parent.get(key, {})
        if not isinstance(value, dict):
            raise self._error((*path, key), "must be a table")
        return value

    # typed values

    def _str(self, table: Mapping[str, Any], key: str, path: PathKey, *,
             default: str | None = None, required: bool = False) -> str | None:
        if key not in table:
            if required:
                raise self._error(path, f"{key} is required")
            return default
        value = table[key]
        if not isinstance(value, str) or not value:
            raise self._error((*path, key), "must be a non-empty string")
        return value

    def _number(self, table: Mapping[str, Any], key: str, path: PathKey) -> float | None:
        if key not in table:
            return None
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self._error((*path, key), f"must be a number, not {value!r}")
        return float(value)

    def _int(self, table: Mapping[str, Any], key: str, path: PathKey) -> int | None:
        if key not in table:
            return None
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise self._error((*path, key), f"must be an integer, not {value!r}")
        return value

    def _bool(self, table: Mapping[str, Any], key: str, path: PathKey, default: bool) -> bool:
        value = table.get(key, default)
        if not isinstance(value, bool):
            raise self._error((*path, key), "must be true or false")
        return value

    def _strings(self, table: Mapping[str, Any], key: str, path: PathKey
                 ) -> tuple[str, ...] | None:
        if key not in table:
            return None
        value = table[key]
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise self._error((*path, key), "must be a list of non-empty strings")
        return tuple(value)

    def _path(self, table: Mapping[str, Any], key: str, path: PathKey) -> Path | None:
        value = self._str(table, key, path)
        if value is None:
            return None
        p = Path(value).expanduser()
        return p if p.is_absolute() else self._base / p

    def _vec3(self, table: Mapping[str, Any], key: str, path: PathKey) -> Vec3 | None:
        if key not in table:
            return None
        value = table[key]
        if not (isinstance(value, list) and len(value) == 3
                and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
            raise self._error((*path, key), "must be a list of 3 numbers [north, east, down]")
        x, y, z = (float(v) for v in value)
        return (x, y, z)

    def _build(self, path: PathKey, make: Callable[..., _T],
               key_of: Callable[[GatewayConfigError], PathKey] | None = None, /,
               **kwargs: Any) -> _T:
        """``make(**kwargs)``, the value object at ``path``; a rule's error is reported at
        the line of the key its ``field`` names (``key_of(error)``, by default ``path``
        and the field), else at ``path``'s line. Nothing is read from the message."""
        try:
            return make(**kwargs)
        except GatewayConfigError as exc:
            key = path if exc.field is None else (
                key_of(exc) if key_of is not None else (*path, exc.field))
            line = self._lines.line(key)
            text = (f"{_where(key)}: {exc.detail}" if exc.detail is not None
                    else f"{_where(path)}: {exc}")
            raise GatewayConfigError(f"{self._source}:{line}: {text}", field=exc.field,
                                     index=exc.index, detail=exc.detail) from None
        except TransportConfigError as exc:  # NodeOptions: per key first (see _node)
            raise self._error(path, str(exc)) from None

    # sections

    def config(self) -> GatewayConfig:
        doc = self._doc
        self._known(doc, (), _TOP)
        node = self._node(self._table(doc, "node", ()), ("node",)) if "node" in doc else None
        session = self._session(doc) if "session" in doc else None
        ros = self._ros(self._table(doc, "ros", ()), ("ros",))
        heartbeat = self._heartbeat(self._table(doc, "heartbeat", ()), ("heartbeat",))
        gw = self._table(doc, "gateway", ())
        self._known(gw, ("gateway",), _GATEWAY)
        raw_routes = doc.get("route", [])
        if not isinstance(raw_routes, list) or not all(isinstance(r, dict) for r in raw_routes):
            raise self._error(("route",), "routes are [[route]] tables")
        routes = tuple(self._route(r, ("route", i)) for i, r in enumerate(raw_routes))
        period = self._number(gw, "metrics_period_s", ("gateway",))
        rate = self._number(gw, "alert_rate", ("gateway",))
        return self._build(
            ("gateway",) if "gateway" in doc else (), GatewayConfig, _config_key,
            node=node, session=session, ros=ros, heartbeat=heartbeat,
            metrics_period_s=5.0 if period is None else period,
            alerts=self._bool(gw, "alerts", ("gateway",), True),
            alert_rate=5.0 if rate is None else rate, routes=routes)

    def _node(self, t: dict[str, Any], path: PathKey) -> NodeConfig:
        self._known(t, path, _NODE)
        keystore = self._path(t, "keystore", path)
        if keystore is None:
            raise self._error(path, "keystore is required")
        name = self._str(t, "name", path, required=True)
        assert name is not None
        opts_t = self._table(t, "options", path)
        opts_path = (*path, "options")
        self._known(opts_t, opts_path, _NODE_OPTIONS)
        for key, value in opts_t.items():  # each value alone first: the error names its line
            self._build((*opts_path, key), NodeOptions, **{key: value})
        options = self._build(opts_path, NodeOptions, **opts_t)
        return NodeConfig(keystore=keystore, name=name,
                          passphrase_file=self._path(t, "passphrase_file", path),
                          options=options)

    def _session(self, doc: dict[str, Any]) -> SessionConfig:
        path: PathKey = ("session",)
        t = self._table(doc, "session", ())
        self._known(t, path, _SESSION)
        if "tls" in t:
            tls = self._table(t, "tls", path)
            self._known(tls, (*path, "tls"), _TLS)
        try:
            return SessionConfig.from_dict(t, base=self._base)
        except TransportConfigError as exc:
            raise self._error(path, str(exc)) from None

    def _ros(self, t: dict[str, Any], path: PathKey) -> RosConfig:
        self._known(t, path, _ROS)
        domain = self._int(t, "domain_id", path)
        name = self._str(t, "node_name", path, default="skyseal_gateway")
        return self._build(path, RosConfig, domain_id=0 if domain is None else domain,
                           node_name=name)

    def _heartbeat(self, t: dict[str, Any], path: PathKey) -> HeartbeatConfig:
        self._known(t, path, _HEARTBEAT)
        defaults = HeartbeatConfig()
        rate = self._number(t, "rate_hz", path)
        timeout = self._number(t, "timeout_ms", path)
        return self._build(
            path, HeartbeatConfig, enabled=self._bool(t, "enabled", path, True),
            topic=self._str(t, "topic", path, default=defaults.topic),
            rate_hz=defaults.rate_hz if rate is None else rate,
            timeout_ms=defaults.timeout_ms if timeout is None else timeout)

    def _safety(self, t: dict[str, Any], path: PathKey) -> SafetyConfig:
        self._known(t, path, _SAFETY)
        kwargs: dict[str, Any] = {"action": self._str(t, "action", path, default="reject")}
        for key in ("geofence_min", "geofence_max"):
            kwargs[key] = self._vec3(t, key, path)
        for key in ("max_speed", "max_acceleration", "max_implied_speed", "max_yawspeed",
                    "max_age_ms"):
            kwargs[key] = self._number(t, key, path)
        return self._build(path, SafetyConfig, **kwargs)

    def _commands(self, t: dict[str, Any], path: PathKey, type_name: str
                  ) -> dict[str, frozenset[int]]:
        constants: dict[str, int] = {}
        if type_name == COMMAND_TYPE:
            cls = message_type(COMMAND_TYPE).cls
            constants = {n: int(getattr(cls, n)) for n in dir(cls)
                         if n.startswith("VEHICLE_CMD_") and isinstance(getattr(cls, n), int)}
        out: dict[str, frozenset[int]] = {}
        for role, ids in t.items():
            where = (*path, role)
            if not isinstance(ids, list):
                raise self._error(where, "must be a list of command ids or VEHICLE_CMD_ names")
            got: set[int] = set()
            for item in ids:
                if isinstance(item, int) and not isinstance(item, bool) \
                        and 0 <= item <= _UINT32:
                    got.add(item)
                elif isinstance(item, str) and (item in constants
                                                or f"VEHICLE_CMD_{item}" in constants):
                    got.add(constants.get(item, constants.get(f"VEHICLE_CMD_{item}", 0)))
                else:
                    raise self._error(where, f"{item!r} is not a command id or a "
                                             "VehicleCommand VEHICLE_CMD_ constant")
            out[role] = frozenset(got)
        return out

    def _route(self, t: dict[str, Any], path: PathKey) -> Route:
        self._known(t, path, _ROUTE)
        direction = self._str(t, "direction", path, required=True)
        kind = self._str(t, "kind", path, default="ros")
        keyexpr = self._str(t, "keyexpr", path, required=True)
        assert keyexpr is not None
        type_name = self._str(t, "type", path, required=True)
        assert type_name is not None
        try:
            message_type(type_name)
        except MessageError as exc:
            raise self._error((*path, "type"), str(exc)) from None
        topic = self._str(t, "topic", path)
        default_qos = "default"
        if topic is not None and topic.startswith("/fmu/in/"):
            default_qos = "px4_in"
        elif topic is not None and topic.startswith("/fmu/out/"):
            default_qos = "px4_out"
        qos = self._str(t, "qos", path, default=default_qos)
        name = self._str(t, "name", path, default=keyexpr)
        assert name is not None
        if not _ROUTE_NAME.match(name.replace(NAME_PLACEHOLDER, "x")):
            raise self._error((*path, "name"), f"{name!r} is not a usable route name")
        burst = self._int(t, "rate_limit_burst", path)
        safety = None
        if "safety" in t:
            safety = self._safety(self._table(t, "safety", path), (*path, "safety"))
        commands: dict[str, frozenset[int]] = {}
        if "allowed_commands" in t:
            commands = self._commands(self._table(t, "allowed_commands", path),
                                      (*path, "allowed_commands"), type_name)
        return self._build(
            path, Route, name=name, direction=direction, kind=kind, keyexpr=keyexpr,
            type=type_name, topic=topic, qos=qos, senders=self._strings(t, "senders", path) or (),
            roles=self._strings(t, "roles", path) or (), suites=self._strings(t, "suites", path),
            suite=self._str(t, "suite", path),
            rate_limit_hz=self._number(t, "rate_limit_hz", path), rate_limit_burst=burst,
            safety=safety, allowed_commands=commands, url=self._str(t, "url", path),
            signing_key_file=self._path(t, "signing_key_file", path),
            insecure=self._bool(t, "insecure", path, False),
            max_payload=self._int(t, "max_payload", path),
            priority=self._str(t, "priority", path), express=self._bool(t, "express", path, True),
            allow_forced=self._strings(t, "allow_forced", path) or (),
            **{k: ts for k in ("target_system", "target_component")
               if (ts := self._int(t, k, path)) is not None},
            **{k: v for k in ("match_settle_ms", "match_hold_ms")
               if (v := self._number(t, k, path)) is not None},
            **{k: v for k in ("match_readers",) if (v := self._int(t, k, path)) is not None})
