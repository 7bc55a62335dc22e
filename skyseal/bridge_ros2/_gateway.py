"""The drone gateway: verified Zenoh envelopes → ROS 2 (PX4) or MAVLink; ROS telemetry → Zenoh.

Threads (besides the secure node's own, docs/transport.md §2):

* the node's **worker** runs the inbound handlers: sender/role check, staleness,
  rate limit, CDR decode, safety filter or command allowlist, PX4 timestamp,
  ROS ``publish`` (or the MAVLink sink), heartbeat feed. Short, never waits on
  the network.
* ``skyseal-gw-heartbeat-<name>``: ``OffboardControlMode`` while setpoints arrive
  (:mod:`skyseal.bridge_ros2._heartbeat`).
* ``skyseal-gw-ros-<name>``: spins the gateway's ROS node for the outbound
  subscriptions (raw CDR), seals and puts each sample (rate-limited).
* ``skyseal-gw-ticker-<name>``: the gateway's metrics document and alerts.
* ``skyseal-gw-cmd-<n>``: one per MAVLink link that carries commands: hands the
  sink its commands from a bounded queue (``send_command`` waits for the ack).

Each inbound message is decided (:meth:`Gateway._decide`: a :class:`Decision`
that refuses it, or an :class:`_Emit` of what to forward) and then acted on in
one place (:meth:`Gateway._emit`: publish, sink or command worker, heartbeat).

Everything rclpy hands back is ``Any`` and stays in this module; rclpy and
px4_msgs are imported when a gateway is built, not when the package is.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import importlib
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator, MutableMapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Final, NamedTuple, Protocol

from skyseal.bridge_ros2 import _setpoint_cdr as setpoint_cdr
from skyseal.bridge_ros2._heartbeat import ControlFlags, OffboardHeartbeat
from skyseal.bridge_ros2._matchgate import MatchGate
from skyseal.bridge_ros2._messages import MessageError, MessageType, message_type
from skyseal.bridge_ros2._reach import Flow, unreached
from skyseal.bridge_ros2._routes import (
    COMMAND_TYPE,
    SETPOINT_TYPE,
    GatewayConfig,
    Route,
    Vec3,
)
from skyseal.bridge_ros2._safety import (
    CommandFilter,
    Decision,
    SenderBuckets,
    Setpoint,
    SetpointFilter,
    TokenBucket,
    is_stale,
    timestamp_ok,
)
from skyseal.bridge_ros2._trace import StageTrace
from skyseal.bridge_ros2.errors import GatewayConfigError, GatewayError
from skyseal.keyring import FleetTrust, KeystoreError, PolicyStore
from skyseal.keyring._files import read_passphrase, read_private
from skyseal.transport import (
    ClosedError,
    Message,
    NoRecipientsError,
    SecureNode,
    SecurePublisher,
    SecureSubscriber,
    TransportError,
    alerts_keyexpr,
    metrics_keyexpr,
)
from skyseal.transport._metrics import AlertBuffer  # the node's own: same rules, one copy

__all__ = [
    "GATEWAY_SUFFIX",
    "Gateway",
    "GatewayError",
    "SetpointSink",
    "SinkFactory",
    "confine_discovery",
    "gateway_alerts_keyexpr",
    "gateway_metrics_keyexpr",
    "mavlink_sink",
    "qos_profile",
    "ros_context",
]

_log = logging.getLogger("skyseal.bridge_ros2")

GATEWAY_SUFFIX: Final = "gateway"
_JSON: Final = "application/json"
_TICK_S: Final = 0.2
_JOIN_S: Final = 2.0
_SPIN_S: Final = 0.5
_INBOUND_COUNTERS: Final = tuple(d for d in Decision
                                  if d not in (Decision.SENT, Decision.NO_RECIPIENTS))
_OUTBOUND_COUNTERS: Final = (Decision.SENT, Decision.RATE_LIMITED, Decision.NO_RECIPIENTS,
                             Decision.ERROR)
_ALERTED: Final = frozenset(d for d in Decision if d.rejected) | {
    Decision.WRONG_SENDER, Decision.RATE_LIMITED}
_MAX_PENDING_ALERTS: Final = 256
_CLAMPED: Final = Decision.CLAMPED  # bound once: a member lookup costs ~0.2 µs on 3.11
_ACCEPTED: Final = Decision.ACCEPTED
# an open match gate of a setpoint route reads its writer's reader count (rclpy, ~2 µs
# warm, ~10x that on a CPU that idled 20 ms) at most this often: a reader that goes away
# closes it within this, unless another has matched by then (docs/gateway.md §10); other
# routes (commands: rare, and each one counts) ask on every message
_MATCH_RECHECK_S: Final = 0.1
# what a setpoint controls (position, velocity, acceleration) -> the heartbeat's flags,
# built once: the per-setpoint fast path feeds one of these eight
_FLAGS: Final = {(p, v, a): ControlFlags(position=p, velocity=v, acceleration=a)
                 for p in (False, True) for v in (False, True) for a in (False, True)}
COMMAND_QUEUE: Final = 16
"""Commands a MAVLink sink's worker holds while it waits for an acknowledgement; one
more is dropped (``queue_full``)."""


def gateway_alerts_keyexpr(name: str) -> str:
    """Where the gateway of node ``name`` publishes its alerts (JSON, sealed for its readers)."""
    return f"{alerts_keyexpr(name)}/{GATEWAY_SUFFIX}"


def gateway_metrics_keyexpr(name: str) -> str:
    """Where the gateway of node ``name`` publishes its metrics (JSON, sealed for its readers)."""
    return f"{metrics_keyexpr(name)}/{GATEWAY_SUFFIX}"


def confine_discovery(environ: MutableMapping[str, str]) -> None:
    """Make the DDS participants created from now on stay on this host.

    :func:`skyseal.flight.confine_dds`: the skyseal Fast DDS profile (loopback UDP
    and shared memory only, no multicast, initial peers 127.0.0.1), named by
    ``FASTRTPS_DEFAULT_PROFILES_FILE``; ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``
    (``LOCALHOST`` would make rmw_fastrtps add an unrestricted UDP transport on top);
    ``ROS_STATIC_PEERS``, ``ROS_LOCALHOST_ONLY`` and discovery-server variables
    removed. Call it with ``os.environ`` before the process's first rclpy context
    (it changes the process environment), or with a child process's environment.

    Raises:
        DdsConfinementError: another RMW is selected, or this process already has a
            participant that was not confined.
    """
    from skyseal.flight._dds import confine_dds  # noqa: PLC0415 - pure, no rclpy

    confine_dds(environ)


# --- MAVLink sinks -------------------------------------------------------------------


class SetpointSink(Protocol):
    """Where a ``kind = "mavlink"`` route sends the setpoints it lets through.

    ``skyseal.flight``'s ``MavlinkSetpointSink`` is one (SET_POSITION_TARGET_LOCAL_NED,
    MAVLink 2 signing).
    """

    def send_setpoint(self, *, position: Vec3, velocity: Vec3, acceleration: Vec3,
                      yaw: float, yawspeed: float, timestamp_us: int | None) -> bool:
        """Send one setpoint (NED, NaN: not controlled; ``timestamp_us`` ``None``: the
        sink's own clock); ``False`` if it could not be sent."""

    def send_command(self, command: int, params: Sequence[float] = ()) -> object:
        """Send a COMMAND_LONG and wait for its acknowledgement (VehicleCommand routes)."""

    def close(self) -> None:
        """Release the link."""


SinkFactory = Callable[[Route], SetpointSink]
"""Makes the sink of a MAVLink route (default :func:`mavlink_sink`)."""


def _read_secret(path: Path, what: str) -> bytes:
    """A small secret file's bytes, under the keystore's private-file rule.

    Regular, not a symlink, no group or other bit (checked on the open descriptor);
    the messages are the keystore's (docs/keystore.md §3).
    """
    try:
        return read_private(path, what=what)
    except KeystoreError as exc:
        raise GatewayError(str(exc)) from None


def _signing_key(path: Path) -> bytes:
    """A MAVLink 2 signing key: 32 raw bytes, or 64 hex digits."""
    data = _read_secret(path, "MAVLink signing key")
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32:
        return data
    raise GatewayError(f"{path}: a MAVLink signing key is 32 bytes or 64 hex digits")


def mavlink_sink(route: Route) -> SetpointSink:
    """The MAVLink sink of ``route``: ``skyseal.flight``'s ``MavlinkSetpointSink``.

    Raises:
        GatewayError: the sink is not available, or the signing key file is unusable.
    """
    assert route.url is not None
    assert route.signing_key_file is not None or route.insecure
    key = None if route.signing_key_file is None else _signing_key(route.signing_key_file)
    cls = None
    for module in ("skyseal.flight", "skyseal.flight._mavlink_sink"):
        try:
            cls = getattr(importlib.import_module(module), "MavlinkSetpointSink", None)
        except ImportError:
            continue
        if cls is not None:
            break
    if cls is None:
        raise GatewayError(f"route {route.name!r}: no MAVLink sink "
                           "(skyseal.flight.MavlinkSetpointSink is not installed)")
    sink: SetpointSink = cls(route.url, signing_key=key, insecure=key is None)
    return sink


# --- ROS adapters ---------------------------------------------------------------------


def qos_profile(name: str) -> Any:
    """The rclpy QoS profile a route's ``qos`` names (docs/gateway.md, "QoS").

    Args:
        name: one of :data:`~skyseal.bridge_ros2.QOS_PROFILES`; ``px4_in`` is what
            PX4's ``/fmu/in/*`` readers use, ``px4_out`` what its ``/fmu/out/*``
            writers use.

    Returns:
        A new ``rclpy.qos.QoSProfile`` (keep last).

    Raises:
        KeyError: ``name`` is not a profile.
    """
    from rclpy.qos import (  # noqa: PLC0415 - rclpy is imported when a gateway is built
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    best, reliable = ReliabilityPolicy.BEST_EFFORT, ReliabilityPolicy.RELIABLE
    volatile, latched = DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL
    reliability, durability, depth = {
        "px4_in": (best, volatile, 1),        # PX4's /fmu/in readers: best effort, volatile
        "px4_out": (best, latched, 1),        # PX4's /fmu/out writers: best effort, transient local
        "sensor_data": (best, volatile, 5),   # matches any writer
        "default": (reliable, volatile, 10),
    }[name]
    make: Any = QoSProfile
    return make(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                durability=durability)


@contextlib.contextmanager
def _ros_errors(what: str) -> Iterator[None]:
    """rclpy's exceptions (RCLError is a RuntimeError) → :class:`GatewayError`."""
    try:
        yield
    except (RuntimeError, ValueError, TypeError) as exc:
        raise GatewayError(f"ROS 2: {what} failed ({type(exc).__name__}: {exc})") from exc


def _nothing() -> None:
    """The guard condition's callback: waking the executor is all it is for."""


def _vec(values: Any) -> Vec3:
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def _setpoint_of(msg: Any) -> Setpoint:
    return Setpoint(position=_vec(msg.position), velocity=_vec(msg.velocity),
                    acceleration=_vec(msg.acceleration), jerk=_vec(msg.jerk),
                    yaw=float(msg.yaw), yawspeed=float(msg.yawspeed))


def _flags_of(sp: Setpoint) -> ControlFlags:
    """What a forwarded setpoint controls: the offboard heartbeat announces the same."""
    return _FLAGS[sp.controls_position, sp.controls_velocity, sp.controls_acceleration]


def _store_setpoint(msg: Any, sp: Setpoint) -> None:
    msg.position = list(sp.position)
    msg.velocity = list(sp.velocity)
    msg.acceleration = list(sp.acceleration)
    msg.yawspeed = sp.yawspeed


# --- counters, alerts, command workers -------------------------------------------------


class _Counters:
    """Decision counts of every route and in total; thread-safe.

    Not :class:`skyseal.transport.Metrics`: that one counts a fixed set of node
    counters and a reject reason each, where these are per route, keyed by
    :class:`Decision` (the metrics document's ``routes`` and ``totals``).
    """

    __slots__ = ("_lock", "_routes", "_totals")

    def __init__(self, routes: tuple[Route, ...]) -> None:
        self._lock = threading.Lock()
        self._routes = {r.name: dict.fromkeys(_INBOUND_COUNTERS if r.direction == "inbound"
                                              else _OUTBOUND_COUNTERS, 0) for r in routes}
        self._totals = dict.fromkeys(Decision, 0)

    def add(self, route: str, decision: Decision) -> None:
        with self._lock:
            self._routes[route][decision] += 1
            self._totals[decision] += 1

    def get(self, route: str, decision: str) -> int:
        try:
            d = Decision(decision)
        except ValueError:
            return 0
        with self._lock:
            return self._routes[route].get(d, 0)

    def snapshot(self) -> tuple[dict[str, dict[str, int]], dict[str, int]]:
        with self._lock:
            return ({k: {d.value: n for d, n in v.items()} for k, v in self._routes.items()},
                    {d.value: n for d, n in self._totals.items()})


@dataclass(frozen=True, slots=True)
class _Command:
    route: str
    command: int
    params: tuple[float, ...]


class _CommandWorker:
    """The one thread that hands a MAVLink sink its commands, in order, from a bounded queue.

    ``send_command`` waits for the autopilot's acknowledgement (retransmitting), so
    it does not run on the node's receive worker; a command that finds the queue
    full is dropped and counted (``queue_full``): a flood of allowed commands
    cannot grow threads or memory. A failed send is counted ``not_sent`` on its
    route through ``count``.

    Args:
        sink: the link.
        name: the thread's name.
        count: ``count(route, decision)``, the gateway's counters.
        capacity: commands queued at most (the one being sent not included).
    """

    __slots__ = ("_capacity", "_closed", "_cond", "_count", "_queue", "_sink", "_thread",
                 "dropped")

    def __init__(self, sink: SetpointSink, *, name: str,
                 count: Callable[[str, Decision], None], capacity: int = COMMAND_QUEUE) -> None:
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self._sink = sink
        self._count = count
        self._capacity = capacity
        self._cond = threading.Condition(threading.Lock())
        self._queue: collections.deque[_Command] = collections.deque()
        self._closed = False
        self.dropped = 0
        """Commands refused because the queue was full."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, cmd: _Command) -> bool:
        """Queue ``cmd``; ``False`` (and counted in :attr:`dropped`) if the queue is full
        or the worker is closed."""
        with self._cond:
            if self._closed or len(self._queue) >= self._capacity:
                self.dropped += 1
                return False
            self._queue.append(cmd)
            self._cond.notify()
            return True

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                cmd = self._queue.popleft()
            try:
                result = self._sink.send_command(cmd.command, cmd.params)
            except Exception as exc:  # noqa: BLE001 - outermost boundary of this thread
                self._count(cmd.route, Decision.NOT_SENT)
                _log.warning("route %r: command %d not acknowledged: %s", cmd.route,
                             cmd.command, type(exc).__name__)
                continue
            _log.info("route %r: command %d acknowledged: %s", cmd.route, cmd.command, result)

    def close(self, timeout: float) -> None:
        """Stop taking commands, drop the queued ones, wait ``timeout`` for the one in
        flight (its acknowledgement wait is the sink's)."""
        with self._cond:
            self._closed = True
            self._queue.clear()
            self._cond.notify_all()
        self._thread.join(timeout)
        if self._thread.is_alive():
            _log.warning("gateway thread %s did not stop in %.0f s", self._thread.name, timeout)


def _canonical(doc: object) -> bytes:
    return json.dumps(doc, sort_keys=True, separators=(",", ":")).encode("ascii")


# --- routes at run time ---------------------------------------------------------------


@dataclass(slots=True)
class _Inbound:
    route: Route
    mtype: MessageType
    stamp: bool                          # a px4_msgs type with a µs ``timestamp`` field
    bucket: SenderBuckets | None         # the route's rate limit, per verified sender
    setpoints: SetpointFilter | None
    commands: CommandFilter | None
    publisher: Any = None                # rclpy publisher (kind ros)
    sink: SetpointSink | None = None     # kind mavlink
    worker: _CommandWorker | None = None  # kind mavlink, VehicleCommand: the sink's one thread
    subscriber: SecureSubscriber | None = None
    gate: MatchGate | None = None        # kind ros: publish once PX4's reader has matched
    heartbeat: OffboardHeartbeat | None = None  # kind ros, setpoints: what the emit step feeds
    hot: bool = False  # kind ros, TrajectorySetpoint with a safety filter: Gateway._hot_setpoint

    def admits(self, m: Message) -> bool:
        r = self.route
        return (not r.senders or m.sender in r.senders) and (not r.roles or m.role in r.roles)


class _Emit(NamedTuple):
    """What :meth:`Gateway._decide` lets through, for :meth:`Gateway._emit` to act on.

    ROS routes publish ``out``, or ``make()`` when the message is made as it is
    published (its timestamp filled in, or a clamped setpoint encoded); MAVLink
    routes send ``setpoint`` or queue ``command``. ``setpoint`` also feeds the
    offboard heartbeat (what it controls); ``stamp`` is the message's PX4
    ``timestamp`` as received (the trace; the sink's timestamp, 0: its clock).
    """

    decision: Decision                   # accepted or clamped
    out: Any = None
    setpoint: Setpoint | None = None
    stamp: int = 0
    make: Callable[[], Any] | None = None
    command: _Command | None = None


@dataclass(slots=True)
class _Outbound:
    route: Route
    bucket: TokenBucket | None
    publisher: SecurePublisher
    subscription: Any = None


class Gateway:
    """Routes between a secure node and ROS 2 (and MAVLink), per a :class:`GatewayConfig`.

    Use :meth:`open` to run one from a configuration file's keystore and session;
    the constructor takes a node and an rclpy context the caller owns (tests,
    embedding). A context manager; :meth:`close` stops the heartbeat at once.

    Args:
        node: the gateway's secure node (its session and threads belong to the caller).
        config: routes, heartbeat, ROS and metrics settings (``node``/``session``
            are not used here).
        context: an initialised ``rclpy.context.Context``, whose DDS discovery
            the caller confined (:func:`confine_discovery`).
        sink_factory: makes the sink of each MAVLink route (default :func:`mavlink_sink`).
        trust, policies: the node's trust store and policy store, which the start-up
            check reads (:attr:`unreached`); default the node's :class:`TrustSync`'s;
            with neither (a static node) there is no check.

    At start-up every outbound route, the gateway's alerts and metrics, the node's
    own, and every inbound route's subscription are checked against the current
    policy: what reaches no one, or may not be sent, is logged as one warning line
    each (``skyseal gateway: warning: ...``) and kept in :attr:`unreached`.

    Raises:
        GatewayError: ROS 2 refused a node, publisher or subscription; a sink failed.
        DdsConfinementError: the node's DDS participant binds off loopback.
        TransportConfigError: a route's suites are not the node's.
        TransportError: Zenoh refused a subscription or publisher.
    """

    def __init__(self, node: SecureNode, config: GatewayConfig, *, context: Any,
                 sink_factory: SinkFactory | None = None, trace: Path | None = None,
                 trust: FleetTrust | None = None, policies: PolicyStore | None = None) -> None:
        self._node = node
        sync = node.trust_sync
        if sync is not None:  # what the node follows, unless told otherwise
            trust = sync.trust if trust is None else trust
            policies = sync.policies if policies is None else policies
        self._policy_source = (trust, policies)
        self._unreached: tuple[str, ...] = ()
        self._trace = None if trace is None else StageTrace(trace)
        self._config = config
        self._context = context
        self._sink_factory = sink_factory or mavlink_sink
        self._sinks: dict[tuple[str | None, str], SetpointSink] = {}
        self._clock = node.clock
        self._routes = tuple(r.bind(node.name) for r in config.routes)
        self._counters = _Counters(self._routes)
        self._alerts = AlertBuffer(rate=config.alert_rate, burst=max(1, int(config.alert_rate)),
                                   max_keys=_MAX_PENDING_ALERTS) if config.alerts else None
        self._workers: dict[tuple[str | None, str], _CommandWorker] = {}
        self._lock = threading.Lock()
        self._closing = False
        self._closed = False
        self._started = time.monotonic()
        self._stop = threading.Event()
        self._inbound: list[_Inbound] = []
        self._outbound: list[_Outbound] = []
        self._ros_node: Any = None
        self._system_time = False  # the ROS clock is the system clock (no simulated time)
        self._executor: Any = None
        self._wake: Any = None
        self._heartbeat: OffboardHeartbeat | None = None
        self._hb_publisher: Any = None
        self._hb_type: Any = None
        self._threads: list[threading.Thread] = []
        self._gw_pubs: dict[str, SecurePublisher] = {}
        self._owned: contextlib.ExitStack | None = None
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    # --- construction -------------------------------------------------------------

    @classmethod
    def open(cls, config: GatewayConfig, *, passphrase: bytes | None = None,
             sink_factory: SinkFactory | None = None, trace: Path | None = None) -> Gateway:
        """Run a gateway from its configuration: keystore identity, session, ROS context.

        Everything opened here is closed by :meth:`close`. The node's trust
        store, policy and revocations stay current through
        :class:`~skyseal.transport.TrustSync`; unknown senders' certificates
        are fetched from the key service on demand. Without a key service the
        gateway does not start, unless ``[node.options] static_trust = true``.

        Args:
            config: with ``node`` and ``session``.
            passphrase: the node keys' passphrase when ``node.passphrase_file`` is not set.
            sink_factory: see the constructor.
            trace: write one line per message published to ROS to this file, with
                where it was when (:class:`StageTrace`); turns on the node's
                ``stage_stamps``.

        Raises:
            GatewayConfigError: no ``[node]`` or ``[session]``.
            GatewayError: unusable passphrase file, no certificate, ROS 2 refused.
            DdsConfinementError: DDS could not be kept on this host.
            KeyringError: keystore problems (``skyseal.keyring.errors``).
            TransportError: Zenoh refused the session.
            NoTrustSourceError: no key service answered (a ``TransportConfigError``).
        """
        from skyseal.keyring import Keystore, PolicyAuthorizer  # noqa: PLC0415
        from skyseal.transport import Session, TrustSync  # noqa: PLC0415

        if config.node is None or config.session is None:
            raise GatewayConfigError("the gateway configuration needs [node] and [session]")
        nc = config.node
        if nc.passphrase_file is not None:
            passphrase = read_passphrase(nc.passphrase_file)  # the one reader of every command
        with contextlib.ExitStack() as stack:
            ks = Keystore(nc.keystore)
            identity = ks.load_node(nc.name, passphrase=passphrase)
            if identity.certificate is None:
                raise GatewayError(f"node {nc.name!r} has no certificate yet "
                                   "(skyseal keys issue, or enroll)")
            trust, policies = ks.trust(), ks.policies()
            session = stack.enter_context(Session(config.session))
            # the node follows this TrustSync, which also records updates in the keystore;
            # with no key service answering it refuses to start (NoTrustSourceError),
            # unless [node.options] static_trust = true says so
            sync = None if nc.options.static_trust else stack.enter_context(
                TrustSync(session, trust, policies, keystore=ks))
            options = nc.options if trace is None else dataclasses.replace(
                nc.options, stage_stamps=True)
            node = stack.enter_context(SecureNode(
                session, identity, trust, PolicyAuthorizer(policies), policies=policies,
                trust_sync=sync, options=options))
            context = ros_context(config.ros.domain_id)
            stack.callback(context.try_shutdown)
            gateway = cls(node, config, context=context, sink_factory=sink_factory,
                          trace=trace, trust=trust, policies=policies)
            gateway._owned = stack.pop_all()
            return gateway

    def _start(self) -> None:
        from rclpy.node import Node  # noqa: PLC0415

        from skyseal.flight._dds import confinement_check  # noqa: PLC0415 - pure

        config = self._config
        # a context's first node brings its DDS participant: it must bind loopback only
        with _ros_errors("creating the gateway node"), confinement_check("the gateway"):
            self._ros_node = Node(config.ros.node_name, context=self._context,
                                  use_global_arguments=False, start_parameter_services=False,
                                  enable_rosout=False)
            # without simulated time the node's ROS clock reads the system clock: read it
            # directly (4 µs less per setpoint than building rclpy Time objects); nothing
            # can switch it on later (no global arguments, no parameter services)
            self._system_time = not self._ros_node.get_parameter("use_sim_time").value
        inbound = [r for r in self._routes if r.direction == "inbound"]
        outbound = [r for r in self._routes if r.direction == "outbound"]
        if config.heartbeat.enabled and any(r.kind == "ros" and r.type == SETPOINT_TYPE
                                            for r in inbound):
            self._start_heartbeat()
        ros_pubs: dict[str, Any] = {}
        for r in inbound:
            self._inbound.append(self._make_inbound(r, ros_pubs))
        for r in outbound:
            self._outbound.append(self._make_outbound(r))
        keys = []
        if config.alerts:
            keys.append(gateway_alerts_keyexpr(self._node.name))
        if config.metrics_period_s > 0:
            keys.append(gateway_metrics_keyexpr(self._node.name))
        for key in keys:  # sealed for the peers the policy lets read them, like any stream
            self._gw_pubs[key] = self._node.publisher(key, content_type=_JSON, block=True)
        self._check_reach()
        name = self._node.name
        if self._outbound:
            self._start_spinner(name)
        if keys or any(ib.gate is not None for ib in self._inbound):
            t = threading.Thread(target=self._tick, name=f"skyseal-gw-ticker-{name}",
                                 daemon=True)
            self._threads.append(t)
            t.start()
        # subscribe last: nothing is delivered before every route is ready
        for ib in self._inbound:
            # A ROS route's handler never blocks (best-effort or keep-last publish), so
            # its verified samples go to ROS from the Zenoh thread they came on; a
            # MAVLink route writes to a link that may, so it keeps the worker.
            ib.subscriber = self._node.subscriber(
                ib.route.keyexpr, functools.partial(self._on_message, ib),
                content_type=ib.mtype.content_type, suites=ib.route.suites,
                inline=ib.sink is None, max_payload=ib.route.payload_cap,
                # per stream, twice what the route forwards: what its rate limit would
                # refuse after the signature check goes before it (an insider's flood)
                max_rate=None if ib.route.rate_limit_hz is None else 2 * ib.route.rate_limit_hz,
                max_burst=None if ib.route.rate_limit_hz is None else 2 * ib.route.burst)

    def _check_reach(self) -> None:
        """Warn, once, about every flow that reaches no one under the current policy."""
        trust, policies = self._policy_source
        if trust is None or policies is None:
            return
        node = self._node
        family = node.identity.family
        flows = [Flow(label=f"route {ob.route.name!r}", keyexpr=ob.route.keyexpr, outbound=True,
                      encrypted=ob.publisher.suite.encrypted, family=family)
                 for ob in self._outbound]
        flows += [Flow(label=f"gateway {key.split('/')[1]}", keyexpr=key, outbound=True,
                       encrypted=pub.suite.encrypted, family=family)
                  for key, pub in self._gw_pubs.items()]
        if node.options.alerts:
            flows.append(Flow(label="node alerts", keyexpr=alerts_keyexpr(node.name),
                              outbound=True, family=family))
        if node.options.metrics_period > 0:
            flows.append(Flow(label="node metrics", keyexpr=metrics_keyexpr(node.name),
                              outbound=True, family=family))
        flows += [Flow(label=f"route {ib.route.name!r}", keyexpr=ib.route.keyexpr,
                       outbound=False) for ib in self._inbound]
        self._unreached = unreached(flows, policy=policies.current, peers=trust.peers(),
                                    me=node.identity.peer(), now_us=node.clock())
        for line in self._unreached:
            _log.warning("skyseal gateway: warning: %s", line)

    def _start_heartbeat(self) -> None:
        hb = self._config.heartbeat
        self._hb_type = message_type("px4_msgs/msg/OffboardControlMode").cls
        with _ros_errors(f"creating the publisher of {hb.topic}"):
            self._hb_publisher = self._ros_node.create_publisher(self._hb_type, hb.topic,
                                                                 qos_profile("px4_in"))
        self._heartbeat = OffboardHeartbeat(self._publish_heartbeat, rate_hz=hb.rate_hz,
                                            timeout_s=hb.timeout_ms / 1000.0,
                                            name=self._node.name)

    def _make_inbound(self, r: Route, ros_pubs: dict[str, Any]) -> _Inbound:
        try:
            mtype = message_type(r.type)
        except MessageError as exc:
            raise GatewayConfigError(f"route {r.name!r}: {exc}") from None
        fields = mtype.cls.get_fields_and_field_types()
        ib = _Inbound(
            route=r, mtype=mtype,
            stamp=r.type.startswith("px4_msgs/") and fields.get("timestamp") == "uint64",
            bucket=SenderBuckets(r.rate_limit_hz, r.burst) if r.rate_limit_hz else None,
            setpoints=(SetpointFilter(r.safety)
                       if r.type == SETPOINT_TYPE and r.safety is not None else None),
            commands=CommandFilter(r.allowed_commands, target_system=r.target_system,
                                   target_component=r.target_component,
                                   forced_roles=r.allow_forced)
            if r.type == COMMAND_TYPE else None)
        if r.kind == "mavlink":
            # One sink per link: two sinks with one key and one link id would look like
            # replays of each other to a signing autopilot.
            link = (r.url, str(r.signing_key_file))
            sink = self._sinks.get(link)
            if sink is None:
                if r.insecure:
                    _log.warning("skyseal gateway: warning: route %r sends MAVLink to %s "
                                 "unsigned (insecure = true): anyone on that link can command "
                                 "the autopilot", r.name, r.url)
                sink = self._sinks[link] = self._sink_factory(r)
            ib.sink = sink
            if r.type == COMMAND_TYPE:  # one worker per link, whatever its command routes
                worker = self._workers.get(link)
                if worker is None:
                    worker = self._workers[link] = _CommandWorker(
                        sink, name=f"skyseal-gw-cmd-{len(self._workers)}",
                        count=self._counters.add)
                ib.worker = worker
        else:
            assert r.topic is not None
            pub = ros_pubs.get(r.topic)
            if pub is None:
                with _ros_errors(f"creating the publisher of {r.topic}"):
                    pub = ros_pubs[r.topic] = self._ros_node.create_publisher(
                        mtype.cls, r.topic, qos_profile(r.qos))
            ib.publisher = pub
            if r.type == SETPOINT_TYPE:
                ib.heartbeat = self._heartbeat
                ib.hot = ib.setpoints is not None
            if r.match_settle_ms > 0 or r.match_hold_ms > 0:
                # PX4 reads /fmu/in with KEEP_LAST 1: of a burst released at once it keeps
                # the last, so a setpoint route holds only its newest setpoint (the others
                # are superseded: not_matched); other routes release every message in order
                readers = r.match_readers
                ib.gate = MatchGate(lambda: bool(pub.get_subscription_count() >= readers),
                                    hold_s=r.match_hold_ms / 1000.0,
                                    settle_s=r.match_settle_ms / 1000.0,
                                    latest_only=r.type == SETPOINT_TYPE,
                                    recheck_s=_MATCH_RECHECK_S if r.type == SETPOINT_TYPE
                                    else 0.0)
        return ib

    def _make_outbound(self, r: Route) -> _Outbound:
        mtype = message_type(r.type)
        pub = self._node.publisher(r.keyexpr, content_type=mtype.content_type, suite=r.suite,
                                   priority=r.priority, express=r.express)
        ob = _Outbound(route=r, publisher=pub,
                       bucket=TokenBucket(r.rate_limit_hz, r.burst) if r.rate_limit_hz else None)
        assert r.topic is not None
        with _ros_errors(f"subscribing to {r.topic}"):
            ob.subscription = self._ros_node.create_subscription(
                mtype.cls, r.topic, functools.partial(self._on_ros, ob), qos_profile(r.qos),
                raw=True)
        return ob

    def _start_spinner(self, name: str) -> None:
        from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415

        with _ros_errors("creating the executor"):
            self._executor = SingleThreadedExecutor(context=self._context)
            self._executor.add_node(self._ros_node)
            self._wake = self._ros_node.create_guard_condition(_nothing)
        t = threading.Thread(target=self._spin, name=f"skyseal-gw-ros-{name}", daemon=True)
        self._threads.append(t)
        t.start()

    # --- properties -----------------------------------------------------------------

    @property
    def name(self) -> str:
        """The gateway node's name."""
        return self._node.name

    @property
    def unreached(self) -> tuple[str, ...]:
        """The start-up check's findings: one line per flow that reached no one then
        (``"route 'odometry' (fleet/uav1/telemetry/vehicle_odometry): ..."``); empty
        when everything had a reader, or with no policy source to check against."""
        return self._unreached

    @property
    def node(self) -> SecureNode:
        """The gateway's secure node."""
        return self._node

    @property
    def routes(self) -> tuple[Route, ...]:
        """The routes, ``${name}`` bound to the node's name."""
        return self._routes

    @property
    def heartbeat_active(self) -> bool:
        """Whether the offboard heartbeat is being published."""
        return self._heartbeat is not None and self._heartbeat.active

    def count(self, route: str, decision: str) -> int:
        """How many messages of route ``route`` ended in ``decision``."""
        return self._counters.get(route, decision)

    def snapshot(self) -> dict[str, Any]:
        """The gateway metrics document (docs/gateway.md, "Metrics")."""
        routes, totals = self._counters.snapshot()
        described: dict[str, Any] = {}
        for r in self._routes:
            described[r.name] = {"direction": r.direction, "kind": r.kind,
                                 "keyexpr": r.keyexpr, "topic": r.topic or r.url, "type": r.type,
                                 **routes[r.name]}
        hb = self._heartbeat
        return {
            "node": self.name,
            "uptime_s": round(time.monotonic() - self._started, 3),
            "routes": described,
            "totals": totals,
            "heartbeat": {"enabled": hb is not None, "active": bool(hb and hb.active),
                          "sent": hb.sent if hb else 0, "errors": hb.errors if hb else 0},
            "transport": self._node.metrics.snapshot(),
        }

    # --- inbound: decide, then emit -------------------------------------------------

    def _on_message(self, ib: _Inbound, m: Message) -> None:
        """The node's handler for one verified message of an inbound route (Zenoh's thread
        for a ROS route, the node's worker for a MAVLink one or a sample it had to hold):
        :meth:`_decide`, then :meth:`_emit` what it let through, then count."""
        try:
            if ib.hot and self._hot_setpoint(ib, m):
                return
            verdict = self._decide(ib, m)
            decision = verdict if isinstance(verdict, Decision) else self._emit(ib, verdict, m)
        except Exception as exc:  # noqa: BLE001 - outermost boundary of the handler
            decision = Decision.ERROR
            _log.error("route %r: %s while forwarding", ib.route.name, type(exc).__name__)
        if decision is not None:
            self._count(ib, m, decision)

    def _count(self, ib: _Inbound, m: Message, decision: Decision) -> None:
        self._counters.add(ib.route.name, decision)
        if decision in _ALERTED:
            _log.debug("route %r: %s from %s", ib.route.name, decision, m.sender)
            if self._alerts is not None:
                self._alerts.add(decision, m.keyexpr, fold=ib.route.keyexpr)

    def _hot_setpoint(self, ib: _Inbound, m: Message) -> bool:  # noqa: PLR0911 - one per condition
        """The common setpoint in one frame: what :meth:`_decide`, :meth:`_emit` and the
        count would do with a TrajectorySetpoint of rclpy's CDR layout that its route
        admits, fresh, with a timestamp in range (or 0) and that the safety filter
        accepts unchanged (:meth:`SetpointFilter.passes`). ``False`` (nothing done,
        nothing changed) for anything else: the general path then decides it.

        Read-only until every such condition held; then the general path's steps
        with their outcomes, in its order: the sender's rate bucket, the filter's
        record, the publish (through the match gate, when the route has one) with
        the timestamp filled in when it is 0, the heartbeat, the count."""
        r = ib.route
        if (r.senders and m.sender not in r.senders) or (r.roles and m.role not in r.roles):
            return False
        payload = m.payload
        if len(payload) != setpoint_cdr.SIZE:
            return False
        header, stamp, *f = setpoint_cdr.LAYOUT.unpack(payload)
        if header != setpoint_cdr.HEADER:
            return False
        sent = m.timestamp_us
        assert r.safety is not None  # a setpoint filter has its safety config
        max_age = r.safety.max_age_ms
        if max_age is not None and self._clock() - sent > max_age * 1000.0:
            return False
        if stamp and ib.stamp and not timestamp_ok(stamp, self._ros_now_us()):
            return False
        filt = ib.setpoints
        assert filt is not None  # ib.hot
        arrived = time.monotonic_ns() // 1000
        if not filt.passes(f, sent, arrived):
            return False
        if ib.bucket is not None and not ib.bucket.allow(m.sender_id):
            self._count(ib, m, Decision.RATE_LIMITED)
            return True
        px, py, pz, vx, vy, vz, ax, ay, az = f[:9]
        filt.accept((px, py, pz), sent, arrived)
        fin = math.isfinite
        flags = _FLAGS[fin(px) or fin(py) or fin(pz), fin(vx) or fin(vy) or fin(vz),
                       fin(ax) or fin(ay) or fin(az)]
        if ib.gate is None:
            decision = self._hot_publish(ib, m, f, stamp, flags)
        else:
            *ended, decision = ib.gate.submit(functools.partial(
                self._hot_publish, ib, m, f, stamp, flags))
            self._count_ended(ib, ended)
        if decision is not None:
            self._count(ib, m, decision)
        return True

    def _hot_publish(self, ib: _Inbound, m: Message, f: list[float], stamp: int,
                     flags: ControlFlags) -> Decision | None:
        """:meth:`_publish` of a setpoint :meth:`_hot_setpoint` let through: its own
        bytes, or with the timestamp filled in when it is 0 (as it is published)."""
        data = setpoint_cdr.LAYOUT.pack(setpoint_cdr.HEADER, self._ros_now_us(), *f) \
            if ib.stamp and stamp == 0 else m.payload
        return self._to_ros(ib, m, data, stamp, flags, decision=_ACCEPTED)

    def _decide(  # noqa: PLR0911 - one return per decision, in check order
            self, ib: _Inbound, m: Message) -> Decision | _Emit:
        """What to do with ``m``: a refusal (:class:`Decision`), or what to emit. Changes
        nothing but the route's rate limiter and safety filter state."""
        r = ib.route
        if not ib.admits(m):
            return Decision.WRONG_SENDER
        if r.safety is not None and is_stale(m.timestamp_us, self._clock(),
                                             r.safety.max_age_ms):
            return Decision.REJECTED_STALE
        if ib.bucket is not None and not ib.bucket.allow(m.sender_id):
            return Decision.RATE_LIMITED
        if ib.setpoints is not None and ib.sink is None:
            fast = setpoint_cdr.decode(m.payload)
            if fast is not None:  # rclpy's own CDR layout: checked without rclpy's decoder
                return self._decide_setpoint(ib, m, *fast)
        try:
            msg = ib.mtype.deserialize(m.payload)
        except MessageError:
            return Decision.REJECTED_MALFORMED
        stamp = int(msg.timestamp) if ib.stamp else 0
        if stamp and not timestamp_ok(stamp, self._ros_now_us()):
            return Decision.REJECTED_RANGE
        decision = Decision.ACCEPTED
        sp: Setpoint | None = None
        if ib.setpoints is not None:
            verdict = ib.setpoints.check(_setpoint_of(msg), sent_us=m.timestamp_us,
                                         arrived_us=time.monotonic_ns() // 1000)
            if verdict.setpoint is None:
                return verdict.decision
            decision, sp = verdict.decision, verdict.setpoint
            if decision is Decision.CLAMPED:
                _store_setpoint(msg, sp)
        elif ib.commands is not None:
            refused = ib.commands.check(
                int(msg.command), m.role, target_system=int(msg.target_system),
                target_component=int(msg.target_component),
                params=(float(msg.param1), float(msg.param2), float(msg.param3),
                        float(msg.param4), float(msg.param5), float(msg.param6),
                        float(msg.param7)))
            if refused is not Decision.ACCEPTED:
                return refused
            msg.from_external = True  # it came from off the vehicle, whatever it claims
            if ib.sink is not None:
                return _Emit(decision, command=_Command(
                    r.name, int(msg.command),
                    tuple(float(getattr(msg, f"param{i}")) for i in range(1, 8))))
        if ib.sink is not None:  # a MAVLink setpoint
            return _Emit(decision, setpoint=_setpoint_of(msg), stamp=stamp)
        if ib.stamp and stamp == 0:
            def stamped() -> Any:  # stamped when it is published (it may be held)
                msg.timestamp = self._ros_now_us()
                return msg
            return _Emit(decision, make=stamped, setpoint=sp)
        changed = sp is not None or ib.commands is not None  # the decoded message is sent
        return _Emit(decision, out=msg if changed else m.payload, setpoint=sp,
                     stamp=int(getattr(msg, "timestamp", 0)))

    def _decide_setpoint(self, ib: _Inbound, m: Message, stamp: int,
                         sp: Setpoint) -> Decision | _Emit:
        """The fast path's decision on a setpoint read from its CDR: the verified bytes
        themselves are emitted, unless the filter changed a field or the timestamp has
        to be filled in (then it is encoded when published)."""
        assert ib.setpoints is not None
        if ib.stamp and stamp and not timestamp_ok(stamp, self._ros_now_us()):
            return Decision.REJECTED_RANGE
        verdict = ib.setpoints.check(sp, sent_us=m.timestamp_us,
                                     arrived_us=time.monotonic_ns() // 1000)
        out = verdict.setpoint
        if out is None:
            return verdict.decision
        if verdict.decision is _CLAMPED or (ib.stamp and stamp == 0):
            return _Emit(verdict.decision, setpoint=out, stamp=stamp,
                         make=functools.partial(self._encode, stamp, out))
        return _Emit(verdict.decision, m.payload, out, stamp)  # positional: the fast path

    def _encode(self, stamp: int, sp: Setpoint) -> bytes:
        return setpoint_cdr.encode(stamp or self._ros_now_us(), sp)

    def _emit(self, ib: _Inbound, e: _Emit, m: Message) -> Decision | None:
        """Act on a decision that lets ``m`` through: the one place that publishes to ROS
        (now, or through the route's :class:`MatchGate`), calls the MAVLink sink or its
        command worker, and feeds the offboard heartbeat. Returns the decision to
        count (``held`` while the gate holds it; ``None``: the gateway is closing);
        those of held messages that ended now are counted here."""
        if ib.sink is not None:
            return self._to_sink(ib, e)
        if ib.gate is None:
            return self._publish(ib, e, m)
        *ended, current = ib.gate.submit(functools.partial(self._publish, ib, e, m))
        self._count_ended(ib, ended)
        return current

    def _publish(self, ib: _Inbound, e: _Emit, m: Message) -> Decision | None:
        data = e.out if e.make is None else e.make()
        return self._to_ros(ib, m, data, e.stamp,
                            None if e.setpoint is None else _flags_of(e.setpoint),
                            decision=e.decision)

    def _to_ros(self, ib: _Inbound, m: Message, data: Any, stamp: int,
                flags: ControlFlags | None, *, decision: Decision) -> Decision | None:
        """Publish ``data`` on the route's topic (``None``: the gateway is closing), trace
        it, and feed the heartbeat with what the setpoint controls (``flags``)."""
        with self._lock:
            if self._closing:
                return None
            ib.publisher.publish(data)
        if self._trace is not None:
            self._trace.row(ib.route.name, stamp, m, time.time())
        if ib.heartbeat is not None and flags is not None:
            ib.heartbeat.feed(flags)
        return decision

    def _to_sink(self, ib: _Inbound, e: _Emit) -> Decision | None:
        sink = ib.sink
        assert sink is not None
        with self._lock:
            if self._closing:
                return None
            if e.command is not None:
                assert ib.worker is not None
                return e.decision if ib.worker.submit(e.command) else Decision.QUEUE_FULL
            sp = e.setpoint
            assert sp is not None
            if not sink.send_setpoint(position=sp.position, velocity=sp.velocity,
                                      acceleration=sp.acceleration, yaw=sp.yaw,
                                      yawspeed=sp.yawspeed, timestamp_us=e.stamp or None):
                return Decision.NOT_SENT
        return e.decision

    def _count_ended(self, ib: _Inbound, decisions: Sequence[Decision | None]) -> None:
        for d in decisions:
            if d is not None:
                self._counters.add(ib.route.name, d)

    def _ros_now_us(self) -> int:
        if self._system_time:
            return time.time_ns() // 1000
        return int(self._ros_node.get_clock().now().nanoseconds) // 1000

    def _publish_heartbeat(self, flags: ControlFlags) -> None:
        msg = self._hb_type(timestamp=self._ros_now_us(), position=flags.position,
                            velocity=flags.velocity, acceleration=flags.acceleration)
        self._hb_publisher.publish(msg)

    # --- outbound -------------------------------------------------------------------

    def _on_ros(self, ob: _Outbound, data: bytes) -> None:
        """A raw CDR sample of an outbound route's topic (ROS spinner thread)."""
        try:
            if ob.bucket is not None and not ob.bucket.allow():
                decision = Decision.RATE_LIMITED
            else:
                ob.publisher.put(bytes(data))
                decision = Decision.SENT
        except NoRecipientsError:
            decision = Decision.NO_RECIPIENTS
        except ClosedError:
            return
        except Exception as exc:  # noqa: BLE001 - outermost boundary of an rclpy callback
            decision = Decision.ERROR
            _log.error("route %r: %s while publishing", ob.route.name, type(exc).__name__)
        self._counters.add(ob.route.name, decision)

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self._executor.spin_once(timeout_sec=_SPIN_S)
            except Exception as exc:  # noqa: BLE001 - the context was shut down under us
                if not self._stop.is_set():
                    _log.error("ROS spinner stopped: %s", type(exc).__name__)
                return

    # --- metrics and alerts ----------------------------------------------------------

    def _tick(self) -> None:
        period = self._config.metrics_period_s
        next_metrics = time.monotonic() + period
        alerts_pub = self._gw_pubs.get(gateway_alerts_keyexpr(self.name))
        metrics_pub = self._gw_pubs.get(gateway_metrics_keyexpr(self.name))
        while not self._stop.wait(_TICK_S):
            try:
                self._poll_gates()
                if alerts_pub is not None and self._alerts is not None:
                    for alert in self._alerts.take():
                        _put_unless_unread(alerts_pub, _canonical(alert.to_json_dict()))
                if metrics_pub is not None and time.monotonic() >= next_metrics:
                    next_metrics = time.monotonic() + period
                    _put_unless_unread(metrics_pub, _canonical(self.snapshot()))
            except ClosedError:
                return
            except TransportError as exc:
                _log.warning("gateway metrics/alerts publish failed: %s", type(exc).__name__)
            except Exception as exc:  # noqa: BLE001 - outermost boundary of the ticker
                _log.error("gateway ticker error: %s", type(exc).__name__)

    def _poll_gates(self) -> None:
        """Release held messages whose reader has settled, drop the ones too old (a
        stream that stopped while its route waited for a reader is not held forever)."""
        for ib in self._inbound:
            if ib.gate is not None:
                try:
                    self._count_ended(ib, ib.gate.poll())
                except Exception as exc:  # noqa: BLE001 - a held publish failed: count it
                    self._counters.add(ib.route.name, Decision.ERROR)
                    _log.error("route %r: %s while releasing", ib.route.name,
                               type(exc).__name__)

    # --- closing ----------------------------------------------------------------------

    def close(self) -> None:
        """Stop forwarding and heartbeating, release ROS and sinks (idempotent).

        What :meth:`open` opened (node, session, ROS context) is closed too.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = self._closing = True
        for ib in self._inbound:
            if ib.subscriber is not None:
                ib.subscriber.close()
            if ib.gate is not None:
                ib.gate.drop_all()
        if self._heartbeat is not None:
            self._heartbeat.close()
        self._stop.set()
        if self._wake is not None:
            with contextlib.suppress(Exception):
                self._wake.trigger()
        for t in self._threads:
            t.join(_JOIN_S)
            if t.is_alive():
                _log.warning("gateway thread %s did not stop in %.0f s", t.name, _JOIN_S)
        if self._executor is not None:
            with contextlib.suppress(Exception):
                self._executor.shutdown(timeout_sec=_JOIN_S)
        for worker in self._workers.values():
            worker.close(_JOIN_S)
        for ob in self._outbound:
            ob.publisher.close()
        for pub in self._gw_pubs.values():
            pub.close()
        for link, sink in self._sinks.items():
            try:
                sink.close()
            except Exception as exc:  # noqa: BLE001 - a sink's failure must not stop close
                _log.warning("MAVLink link %s: sink close failed: %s", link[0],
                             type(exc).__name__)
        if self._ros_node is not None:
            with contextlib.suppress(Exception):
                self._ros_node.destroy_node()
        if self._owned is not None:
            self._owned.close()
        if self._trace is not None:
            self._trace.close()

    def __enter__(self) -> Gateway:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Gateway({self.name!r}, routes={len(self._routes)})"


def _put_unless_unread(pub: SecurePublisher, body: bytes) -> None:
    """Publish a gateway document; dropped if the policy lets nobody read it."""
    with contextlib.suppress(NoRecipientsError):
        pub.put(body)


def ros_context(domain_id: int) -> Any:
    """An rclpy context on ``domain_id`` whose participant stays on this host.

    :func:`confine_discovery` on ``os.environ`` first; no ROS arguments, no rcl
    logging. The caller shuts it down (``context.try_shutdown()``).

    Raises:
        GatewayError: rclpy refused to initialise the context.
    """
    from rclpy.context import Context  # noqa: PLC0415

    confine_discovery(os.environ)
    context = Context()
    with _ros_errors("initialising the context"):
        context.init(args=[], initialize_logging=False, domain_id=domain_id)
    return context

