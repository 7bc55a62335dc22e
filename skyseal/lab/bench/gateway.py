"""The gateway bench (``skyseal bench gateway``): Zenoh in → ROS 2 out through the gateway,
beside the same bytes through a plain Zenoh → ROS 2 relay and a plain rclpy publisher.

Four processes on this host; the bench ends every child by pid (SIGTERM to
the gateway and the relay, B's stdin closed; SIGKILL by pid for any still
running 10 s later):

- **A**, the bench process itself (the *driver*): every sender. An rclpy
  publisher on ``/skyseal_bench/baseline/trajectory_setpoint``; a ground
  :class:`~skyseal.transport.SecureNode` (``gcs1``) sealing onto
  ``fleet/uav1/cmd/trajectory_setpoint`` (one publisher per ``--suite``) over a
  Zenoh peer session that connects to C; and a plain Zenoh peer session that
  connects to R and puts the same CDR bytes unsealed on
  ``bench/relay/uav1/trajectory_setpoint`` (express, congestion drop,
  ``real_time`` priority: the ground publisher's options). Every Zenoh session
  is ``tcp/127.0.0.1`` on a free port, multicast scouting and gossip off,
  **shared memory off**.
- **C**, the drone gateway exactly as deployed: ``skyseal gateway --config``
  on a temporary keystore and TOML (the setpoint route with its safety filter
  on the first suite, one more route per further suite, the offboard heartbeat
  on, metrics every 0.5 s); it verifies, filters and publishes on
  ``/fmu/in/trajectory_setpoint`` (further suites: a ``/fmu/in``-like topic of
  their own).
- **R**, the plain relay (``python -m skyseal.lab._plain_relay``): a Zenoh
  peer listening like C, whose subscriber callback publishes each payload as
  it came on ``/skyseal_bench/relay/fmu/in/trajectory_setpoint`` with PX4's
  ``/fmu/in`` QoS; it stands in for ``zenoh-bridge-ros2dds``: no envelope, no
  check. Same topology as the secured path (driver peer → one Zenoh link →
  the process that publishes on ROS 2 from the Zenoh thread), so the relay
  minus nothing is the Zenoh hop plus the DDS hop, and gateway minus relay
  is what skyseal adds.
- **B**, the PX4 stand-in (``python -m skyseal.lab.bench.gateway``): one
  rclpy node, one ``SingleThreadedExecutor``, one subscription per candidate's
  topic, PX4's ``/fmu/in`` reader QoS (best effort, volatile, depth 1). It
  records, first thing in each callback, ``time.time_ns()``.

Every path carries the same message, a ``px4_msgs/TrajectorySetpoint``
published with the same QoS (best effort, volatile, depth 1): ``timestamp`` is
the sender's ``time.time_ns()`` in µs taken just before it serialises (one
clock for every process of the host, so arrival minus timestamp is a one-way
latency; the gateway forwards only timestamps near its own clock, so it has
to be the wall clock), ``jerk`` carries a per-run marker and the sequence
number (x: marker, y and z: the sequence number's high and low 13 bits; PX4
ignores jerk in offboard position control and the gateway bounds it at 1e4),
and B ignores anything else on the topics. The gateway keeps a non-zero
``timestamp`` as sent. DDS is whatever rmw the
environment selects (Jazzy: Fast DDS), discovery confined to localhost, on a
random domain id; every path ends with the same DDS hop.

The candidates (:func:`candidates`): ``baseline`` (plain rclpy, no Zenoh
hop: information), ``relay`` (plain Zenoh → rclpy), ``skyseal`` (the first
suite) and ``skyseal:<suite>`` for each further suite. The headline
(:meth:`Report.headline`) is the first candidate on a stream-authenticated
suite, else ``skyseal``; its added latency is stated over the relay.

Measurements, every candidate in every round, the order rotating by one each
round:

- **latency**: 50 Hz for ``latency_seconds`` per candidate in
  ``latency_rounds`` rounds; p50/p90/p99/max pooled over the rounds; added =
  a secured candidate minus the relay at p50 and at p99 (same run), and
  minus plain rclpy for information.
- **sustained rate**: steps of ``rates``; at each, every candidate sends for
  ``rate_seconds`` at the step's rate (absolute schedule, catching up in
  bursts when late), ``rate_rounds`` times; after a ``drain_s`` drain B's
  count of distinct sequence numbers is compared with what was sent. A
  candidate passes a step when no round lost anything and the sender reached
  95 % of the rate; its zero-loss rate is the highest step passed with every
  lower one passed. It keeps stepping up while it loses at most 1 % (to show
  the trend) and the sender keeps up. For the secured candidates the gateway's
  metrics document tells where the missing ones went (node rejections and
  queue overflow, the route's decisions), and each process's CPU is read
  from ``/proc/<pid>/stat``.
- **per-step CPU** (after the children are stopped, in process A, no
  network): thread CPU of each per-message step of the paths (the headline's
  suite), back to back and one call every 20 ms, to tell how much of the
  added latency is the extra work on a CPU that idled between setpoints
  (:func:`_pacing`).

Targets (:func:`targets`, issue 11): the headline over the relay ≤ +250 µs
at p50 and ≤ +500 µs at p99, zero loss at every step the relay held without
loss; then the first gateway issue's p99 ≤ 1 ms over plain rclpy.

The gateway's routes have ``rate_limit_hz`` = 100000 and ``rate_limit_burst`` =
25000, so that their token buckets never decide at any step.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import os
import platform
import random
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

from skyseal.lab._fleet import keystore_fleet, write_config
from skyseal.lab._net import free_port
from skyseal.lab._procs import Child, ProcessGroup, cpu_seconds
from skyseal.lab._ros import RosSpinner, ros_context, ros_env, ros_node, ros_qos
from skyseal.lab._stats import nan_to_none, pct

__all__ = [
    "CANDIDATES",
    "RATES",
    "SUITE",
    "LatencyRow",
    "RateStep",
    "Report",
    "Secured",
    "candidates",
    "format_report",
    "gateway_toml",
    "run",
    "secured",
    "targets",
    "topics",
]

SUITE: Final = "ed25519"
"""The secured path's default suite (``--suite``)."""
CANDIDATES: Final = ("baseline", "relay", "skyseal")
"""The candidates of a run with one suite (:func:`candidates` for several)."""
RATES: Final = (50, 100, 200, 500, 1000, 2000, 5000, 10000)
TARGET_P99_ADDED_US: Final = 1000.0
"""The first gateway issue's target: p99 added over plain rclpy (kept, as information)."""
TARGET_P50_OVER_RELAY_US: Final = 250.0
TARGET_P99_OVER_RELAY_US: Final = 500.0
"""Issue 11's goals: the gateway (stream-authenticated suite) over the plain relay."""
STOP_LOSS: Final = 0.01
"""A candidate keeps stepping up while it loses at most this fraction (or nothing)."""

UAV: Final = "uav1"
GCS: Final = "gcs1"
SETPOINT: Final = "px4_msgs/msg/TrajectorySetpoint"
SETPOINT_KE: Final = f"fleet/{UAV}/cmd/trajectory_setpoint"
GATEWAY_TOPIC: Final = "/fmu/in/trajectory_setpoint"
BASELINE_TOPIC: Final = "/skyseal_bench/baseline/trajectory_setpoint"
RELAY_KE: Final = f"bench/relay/{UAV}/trajectory_setpoint"
RELAY_TOPIC: Final = "/skyseal_bench/relay/fmu/in/trajectory_setpoint"
ROUTE_RATE_HZ: Final = 100_000
ROUTE_BURST: Final = 25_000
METRICS_PERIOD_S: Final = 0.5


@dataclass(frozen=True, slots=True, kw_only=True)
class Secured:
    """One secured candidate: a suite, its gateway route, key expression and topic."""

    candidate: str
    suite: str
    route: str
    keyexpr: str
    topic: str

    @property
    def stream(self) -> bool:
        """Whether its suite is stream-authenticated (signed KEY, unsigned DATA)."""
        from skyseal.crypto import suite_by_name  # noqa: PLC0415 - pure, but only when asked

        return suite_by_name(self.suite).stream


def suite_names(text: str | None) -> tuple[str, ...]:
    """``--suite``: one suite name or several, comma-separated (default :data:`SUITE`).

    Raises:
        ValueError: none named, an unknown one, or one that does not encrypt (a
            gateway route's setpoints are sealed).
    """
    from skyseal.crypto import EnvelopeValueError, suite_by_name  # noqa: PLC0415 - the bench module loads without the crypto stack

    names = tuple(dict.fromkeys(n.strip() for n in (text or SUITE).split(",") if n.strip()))
    if not names:
        raise ValueError("name a suite")
    for name in names:
        try:
            suite = suite_by_name(name)
        except EnvelopeValueError:
            raise ValueError(f"unknown suite {name!r}") from None
        if not suite.encrypted:
            raise ValueError(f"{name} does not encrypt (a gateway route's setpoints are sealed)")
    return names


def secured(suites: Sequence[str]) -> tuple[Secured, ...]:
    """The secured candidates of ``suites``: the first is ``skyseal`` on the deployed route
    (``/fmu/in/trajectory_setpoint``), each further one ``skyseal:<suite>`` on a route,
    key and ``/fmu/in``-like topic of its own, through the same gateway process."""
    out = []
    for i, suite in enumerate(dict.fromkeys(suites)):
        if i == 0:
            out.append(Secured(candidate="skyseal", suite=suite, route="setpoint",
                               keyexpr=SETPOINT_KE, topic=GATEWAY_TOPIC))
            continue
        tag = suite.replace("-", "_")
        out.append(Secured(candidate=f"skyseal:{suite}", suite=suite, route=f"setpoint-{suite}",
                           keyexpr=f"{SETPOINT_KE}_{tag}",
                           topic=f"/skyseal_bench/{tag}/fmu/in/trajectory_setpoint"))
    return tuple(out)


def candidates(suites: Sequence[str] = (SUITE,)) -> tuple[str, ...]:
    """Every candidate of a run with ``suites``: plain rclpy, the plain relay, the secured."""
    return ("baseline", "relay", *(s.candidate for s in secured(suites)))


def topics(suites: Sequence[str] = (SUITE,)) -> dict[str, str]:
    """The ROS 2 topic each candidate ends on (the PX4 stand-in subscribes to each)."""
    return {"baseline": BASELINE_TOPIC, "relay": RELAY_TOPIC,
            **{s.candidate: s.topic for s in secured(suites)}}


_TAG: Final = "@@skyseal-bench-gateway "
_READY_S: Final = 60.0
_REPLY_S: Final = 20.0
_WARM_S: Final = 30.0
_ZENOH: Final = {"transport/shared_memory/enabled": False, "scouting/delay": 0}

_GRANTS: Final = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["@skyseal/metrics/**", "@skyseal/alerts/**"]

[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]
publish = ["@skyseal/alerts/${name}/**", "@skyseal/metrics/${name}/**",
           "@skyseal/alerts/${name}", "@skyseal/metrics/${name}"]
"""

_GATEWAY_HEAD: Final = """\
# written by skyseal bench gateway (format: docs/gateway.md)
[node]
keystore = "{keystore}"
name = "{uav}"

[node.options]
static_trust = true      # the bench runs no key service (one more process would skew it)

[session]
mode = "peer"
listen = ["{endpoint}"]
gossip = false

[session.zenoh]
"transport/shared_memory/enabled" = false
"scouting/delay" = 0

[ros]
domain_id = {domain}
node_name = "skyseal_bench_gateway"

[heartbeat]
rate_hz = 20
timeout_ms = 100

[gateway]
metrics_period_s = {metrics_period}
"""

_GATEWAY_ROUTE: Final = """
[[route]]
name = "{name}"
direction = "inbound"
keyexpr = "{keyexpr}"
topic = "{topic}"
type = "{setpoint}"
senders = ["{gcs}"]
roles = ["gcs"]
suites = ["{suite}"]
qos = "px4_in"
# far above every step of the bench, so that the token bucket never decides
rate_limit_hz = {rate}
rate_limit_burst = {burst}
{gate}
[route.safety]
geofence_min = [-50.0, -50.0, -30.0]
geofence_max = [50.0, 50.0, 0.5]
max_speed = 8.0
max_age_ms = 500
action = "reject"
"""


def gateway_toml(*, keystore: str | Path, endpoint: str, domain: int, metrics_period: float,
                 suites: Sequence[str] = (SUITE,), at_once: bool = False) -> str:
    """The gateway's TOML: the deployed setpoint route, one more route per further suite.

    ``at_once``: the routes publish whoever listens (no wait for PX4's reader to match:
    the per-step table's gateway, which has no reader, then times the publish itself
    rather than the match gate holding the message)."""
    gate = "match_settle_ms = 0\nmatch_hold_ms = 0\n" if at_once else ""
    text = _GATEWAY_HEAD.format(keystore=keystore, uav=UAV, endpoint=endpoint, domain=domain,
                                metrics_period=metrics_period)
    for sec in secured(suites):
        # the key expression as the node binds it: ${name} is the node's own name
        keyexpr = sec.keyexpr.replace(f"/{UAV}/", "/${name}/", 1)
        text += _GATEWAY_ROUTE.format(name=sec.route, keyexpr=keyexpr, topic=sec.topic,
                                      setpoint=SETPOINT, gcs=GCS, suite=sec.suite,
                                      rate=ROUTE_RATE_HZ, burst=ROUTE_BURST, gate=gate)
    return text


# --- helpers ------------------------------------------------------------------------------


# --- process B: the PX4 stand-in ------------------------------------------------------------


def _receiver() -> int:
    """``python -m skyseal.lab.bench.gateway``: set up from stdin, answer until stdin closes.

    Commands, one a line: ``count`` → ``{candidate: n}``; ``take <candidate>`` →
    ``[[recv_ns, sent_ns, seq], ...]`` recorded since the last take (then dropped).
    """
    from skyseal.bridge_ros2 import message_type  # noqa: PLC0415

    doc = json.loads(sys.stdin.readline())
    marker = float(doc["marker"])
    cls = message_type(SETPOINT).cls
    ros = RosSpinner("skyseal_bench_px4", int(doc["domain"]), spin_timeout=0.1)
    where: dict[str, str] = {str(c): str(t) for c, t in doc["topics"].items()}
    records: dict[str, list[tuple[int, int, int]]] = {c: [] for c in where}
    counts = dict.fromkeys(where, 0)

    def callback(cand: str) -> Callable[[Any], None]:
        append = records[cand].append

        def on_msg(msg: Any) -> None:
            now = time.time_ns()
            jerk = msg.jerk
            if jerk[0] == marker:
                append((now, int(msg.timestamp) * 1000, int(jerk[1]) * 8192 + int(jerk[2])))
                counts[cand] += 1
        return on_msg

    for cand, topic in where.items():
        ros.subscribe(cls, topic, callback(cand), ros_qos("px4_in"))
    ros.start()
    out = sys.stdout

    def reply(obj: object) -> None:
        out.write(_TAG + json.dumps(obj, separators=(",", ":")) + "\n")
        out.flush()

    try:
        reply("ready")
        for line in sys.stdin:
            cmd = line.split()
            if not cmd:
                continue
            if cmd[0] == "count":
                reply(dict(counts))
            elif cmd[0] == "take" and len(cmd) == 2 and cmd[1] in records:
                lst = records[cmd[1]]
                got = lst[:]          # the spinner only appends: both steps are atomic
                del lst[:len(got)]
                reply(got)
            else:
                reply({"error": f"unknown command {line.strip()!r}"})
    finally:
        ros.close()
    return 0


# --- results ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class LatencyRow:
    """One candidate's one-way latency at 50 Hz (µs), pooled over the rounds."""

    candidate: str
    sent: int
    received: int
    p50_us: float
    p90_us: float
    p99_us: float
    max_us: float
    round_p50_us: tuple[float, ...]

    @property
    def lost(self) -> int:
        return self.sent - self.received

    def as_dict(self) -> dict[str, Any]:
        d = {k: nan_to_none(v) for k, v in asdict(self).items()}
        d["lost"] = self.lost
        d["round_p50_us"] = [nan_to_none(v) for v in self.round_p50_us]
        return d


@dataclass(slots=True, kw_only=True)
class RateStep:
    """One candidate at one rate step, summed over its rounds."""

    candidate: str
    rate_hz: int
    rounds: int = 0
    sent: int = 0
    received: int = 0
    seconds: float = 0.0
    cpu_wall_s: float = 0.0
    lost_per_round: list[int] = field(default_factory=list)
    latencies_us: list[float] = field(default_factory=list)
    cpu_s: dict[str, float] = field(default_factory=dict)
    gateway: dict[str, int] | None = None

    @property
    def lost(self) -> int:
        return self.sent - self.received

    @property
    def achieved_hz(self) -> float:
        return self.sent / self.seconds if self.seconds > 0 else 0.0

    @property
    def sender_limited(self) -> bool:
        return self.achieved_hz < 0.95 * self.rate_hz

    @property
    def passed(self) -> bool:
        return self.rounds > 0 and self.lost == 0 and not self.sender_limited

    def cpupct(self, who: str) -> float:
        """CPU of process ``who`` (A, B, C) over the rounds and their drains, % of one core."""
        if not self.cpu_wall_s:
            return math.nan
        return 100.0 * self.cpu_s.get(who, math.nan) / self.cpu_wall_s

    def as_dict(self) -> dict[str, Any]:
        return {
            "candidate": self.candidate, "rate_hz": self.rate_hz, "rounds": self.rounds,
            "sent": self.sent, "received": self.received, "lost": self.lost,
            "lost_per_round": self.lost_per_round, "seconds": round(self.seconds, 4),
            "achieved_hz": round(self.achieved_hz, 1), "sender_limited": self.sender_limited,
            "passed": self.passed,
            "p50_us": nan_to_none(pct(self.latencies_us, 50)),
            "p99_us": nan_to_none(pct(self.latencies_us, 99)),
            "cpu_pct_of_one_core": {k: nan_to_none(round(self.cpupct(k), 1)) for k in self.cpu_s},
            "gateway": self.gateway,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class PacingRow:
    """One step of a path in process A, no network: thread CPU µs per call (median)."""

    item: str
    warm_us: float
    paced_us: float

    @property
    def factor(self) -> float:
        return self.paced_us / self.warm_us if self.warm_us > 0 else math.nan

    def as_dict(self) -> dict[str, Any]:
        return {"item": self.item, "warm_us": nan_to_none(self.warm_us),
                "paced_us": nan_to_none(self.paced_us), "factor": nan_to_none(self.factor)}


@dataclass(slots=True, kw_only=True)
class Report:
    """Everything one run measured.

    ``config["candidates"]`` lists the secured candidates (``candidate``, ``suite``,
    ``stream``); a report without it has one, ``skyseal``, on ``config["suite"]``.
    """

    config: dict[str, Any]
    latency: list[LatencyRow]
    steps: list[RateStep]
    pacing: list[PacingRow] = field(default_factory=list)

    def row(self, cand: str) -> LatencyRow | None:
        return next((r for r in self.latency if r.candidate == cand), None)

    def names(self) -> list[str]:
        """Every candidate measured, in the order of the latency table (then the steps')."""
        seen = [r.candidate for r in self.latency]
        return seen + [c for c in dict.fromkeys(s.candidate for s in self.steps)
                       if c not in seen]

    def secured(self) -> list[dict[str, Any]]:
        """The secured candidates: ``{"candidate", "suite", "stream"}`` each."""
        listed = self.config.get("candidates")
        if listed:
            return [dict(c) for c in listed]
        suite = str(self.config.get("suite", SUITE))
        return [{"candidate": c, "suite": suite, "stream": suite.endswith("-stream")}
                for c in self.names() if c.startswith("skyseal")]

    def headline(self) -> str | None:
        """The candidate the goals are stated for: the first on a stream-authenticated
        suite, else the first secured one (``None``: none measured)."""
        sec = self.secured()
        pick = next((c for c in sec if c.get("stream")), sec[0] if sec else None)
        return None if pick is None else str(pick["candidate"])

    def suite_of(self, cand: str) -> str:
        return next((str(c["suite"]) for c in self.secured() if c["candidate"] == cand), "?")

    def added_us(self, cand: str | None = None, *, over: str = "relay") -> tuple[float, float]:
        """``cand`` (default :meth:`headline`) minus ``over`` at (p50, p99), µs, same run."""
        cand = cand or self.headline()
        b, s = self.row(over), self.row(cand) if cand else None
        if b is None or s is None:
            return math.nan, math.nan
        return s.p50_us - b.p50_us, s.p99_us - b.p99_us

    def sustained_hz(self, cand: str) -> tuple[int | None, RateStep | None]:
        """(highest step passed with every lower step passed, the first failed step)."""
        best: int | None = None
        for st in sorted((s for s in self.steps if s.candidate == cand),
                         key=lambda s: s.rate_hz):
            if not st.passed:
                return best, st
            best = st.rate_hz
        return best, None

    def as_dict(self) -> dict[str, Any]:
        def pair(v: tuple[float, float]) -> dict[str, float | None]:
            return {"p50": nan_to_none(v[0]), "p99": nan_to_none(v[1])}

        sustained = {}
        for c in self.names():
            hz, fail = self.sustained_hz(c)
            sustained[c] = {"rate_hz": hz, "first_failed_hz": fail.rate_hz if fail else None,
                            "untested_above": fail is None}
        return {"config": self.config, "latency": [r.as_dict() for r in self.latency],
                # the headline: the gateway over the plain Zenoh -> rclpy relay
                "headline_candidate": self.headline(),
                "added_us": pair(self.added_us()),
                # information: over a plain rclpy publisher, which has no Zenoh hop
                "added_us_over_rclpy": pair(self.added_us(over="baseline")),
                "added_by_candidate": {
                    c["candidate"]: {"suite": c["suite"],
                                     "over_relay": pair(self.added_us(c["candidate"])),
                                     "over_rclpy": pair(self.added_us(c["candidate"],
                                                                      over="baseline"))}
                    for c in self.secured()},
                "steps": [s.as_dict() for s in self.steps], "sustained": sustained,
                "pacing": [p.as_dict() for p in self.pacing]}


# --- the driver -----------------------------------------------------------------------------


class _Metrics:
    """The gateway's metrics documents as they arrive (Zenoh thread → driver)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.doc: dict[str, Any] | None = None
        self.at = 0.0

    def __call__(self, m: Any) -> None:
        try:
            doc = json.loads(m.payload)
        except ValueError:
            return
        with self.cond:
            self.doc, self.at = doc, time.monotonic()
            self.cond.notify_all()

    def after(self, t: float, timeout: float) -> dict[str, Any] | None:
        """The first document that arrived after monotonic time ``t``."""
        with self.cond:
            self.cond.wait_for(lambda: self.at > t, timeout=timeout)
            return self.doc if self.at > t else None


def _gateway_counters(doc: dict[str, Any] | None, route_name: str = "setpoint"
                      ) -> dict[str, int]:
    """The counters of the gateway's route ``route_name`` and its node (all routes')."""
    if doc is None:
        return {}
    route = doc.get("routes", {}).get(route_name, {})
    tr = doc.get("transport", {})
    return {
        "node_delivered": int(tr.get("accepted", 0)),
        "node_overflow": int(tr.get("overflow", 0)),
        "node_rejected": sum(int(v) for v in tr.get("rejected", {}).values()),
        "node_held": int(tr.get("held", 0)),
        "published": int(route.get("accepted", 0)) + int(route.get("clamped", 0)),
        "rate_limited": int(route.get("rate_limited", 0)),
        "filtered": sum(int(v) for k, v in route.items()
                        if k.startswith("rejected_") or k in ("wrong_sender", "error")),
    }


class _Driver:
    """Process A: every sender, the children, the measurements."""

    def __init__(self, tmp: Path, say: Callable[[str], None],
                 suites: Sequence[str] = (SUITE,)) -> None:
        self.tmp = tmp
        self.say = say
        self.suites = tuple(dict.fromkeys(suites))
        self.secured = secured(self.suites)
        self.candidates = candidates(self.suites)
        self.domain = random.SystemRandom().randint(1, 232)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.relay_endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.marker = float(random.SystemRandom().randint(1, 9999))  # within the jerk bound
        self.seq = 0
        self.stack = contextlib.ExitStack()
        self.children: dict[str, Child] = {}
        self.metrics = _Metrics()
        self.msg: Any = None
        self.mtype: Any = None
        self.ros_pub: Any = None
        self.zpubs: dict[str, Any] = {}
        self.relay_pub: Any = None

    # --- set-up ---------------------------------------------------------------------

    def provision(self) -> Path:
        fleet = keystore_fleet(self.tmp / "keys", ((GCS, "gcs"), (UAV, "uav")), grants=_GRANTS)
        ks_dir = fleet.root
        self.identities = dict(fleet.identities)
        self.keystore = fleet.keystore
        toml = self.tmp / "gateway.toml"
        write_config(toml, gateway_toml(keystore=ks_dir, endpoint=self.endpoint,
                                        domain=self.domain, metrics_period=METRICS_PERIOD_S,
                                        suites=self.suites))
        return toml

    def start(self) -> None:
        toml = self.provision()
        log_dir = self.tmp / "logs"
        log_dir.mkdir()
        ros_env(os.environ, log_dir)  # for this process's own rclpy context too
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "error")
        env["PYTHONUNBUFFERED"] = "1"
        py = [sys.executable, "-m"]
        self.say(f"bench gateway: ROS 2 domain {self.domain}, Zenoh {self.endpoint} (gateway) "
                 f"and {self.relay_endpoint} (plain relay); starting the gateway (C), the "
                 "plain relay (R) and the PX4 stand-in (B)")
        # ended by pid when the driver closes: SIGTERM to the gateway and the relay, B's
        # stdin closed
        procs = self.stack.enter_context(ProcessGroup())
        c = procs.start("gateway", [*py, "skyseal", "gateway", "--config", str(toml)], env=env,
                        log=log_dir / "gateway.log", tag=_TAG)
        self.children["gateway"] = c
        r = procs.start("relay", [*py, "skyseal.lab._plain_relay", "--domain-id",
                                  str(self.domain), "--keyexpr", RELAY_KE, "--topic",
                                  RELAY_TOPIC, "--listen", self.relay_endpoint],
                        env=env, log=log_dir / "relay.log")
        self.children["relay"] = r
        b = procs.start("px4-standin", [*py, "skyseal.lab.bench.gateway"], env=env,
                        log=log_dir / "px4-standin.log", stdin=True, tag=_TAG, stop_signal=None)
        self.children["px4"] = b
        b.send(json.dumps({"domain": self.domain, "marker": self.marker,
                           "topics": topics(self.suites)}))
        self._open_senders()
        c.wait_line(lambda _t, s: s.startswith("skyseal gateway:") and "ready" in s, _READY_S,
                    "ready line")
        r.wait_ready(r"^ready$", _READY_S)
        b.wait_line(lambda t, s: t and s == '"ready"', _READY_S, "ready line")
        self._open_ground()

    def _open_senders(self) -> None:
        from skyseal.bridge_ros2 import message_type  # noqa: PLC0415

        self.mtype = message_type(SETPOINT)
        msg = self.mtype.cls()
        nan = math.nan
        msg.position = [1.0, 2.0, -5.0]
        msg.velocity = [nan] * 3
        msg.acceleration = [nan] * 3
        msg.jerk = [self.marker, 0.0, 0.0]
        msg.yaw = 0.0
        msg.yawspeed = nan
        self.msg = msg
        ctx = ros_context(self.domain)
        self.stack.callback(ctx.try_shutdown)
        node = ros_node("skyseal_bench_baseline", ctx)
        self.stack.callback(node.destroy_node)
        self.ros_pub = node.create_publisher(self.mtype.cls, BASELINE_TOPIC, ros_qos("px4_in"))

    def _open_ground(self) -> None:
        from skyseal.bridge_ros2 import gateway_metrics_keyexpr  # noqa: PLC0415
        from skyseal.keyring import PolicyAuthorizer  # noqa: PLC0415
        from skyseal.transport import (  # noqa: PLC0415
            NodeOptions,
            SecureNode,
            Session,
            SessionConfig,
        )

        sess = self.stack.enter_context(Session(SessionConfig(
            mode="peer", connect=(self.endpoint,), gossip=False, zenoh=dict(_ZENOH))))
        trust, policies = self.keystore.trust(), self.keystore.policies()
        ground = self.stack.enter_context(SecureNode(
            sess, self.identities[GCS], trust, PolicyAuthorizer(policies), policies=policies,
            options=NodeOptions(alerts=False, metrics_period=0, static_trust=True)))
        ground.subscriber(gateway_metrics_keyexpr(UAV), self.metrics)
        # the default publisher (congestion: drop), as a ground station streams setpoints
        for sec in self.secured:
            self.zpubs[sec.candidate] = ground.publisher(
                sec.keyexpr, content_type=self.mtype.content_type, suite=sec.suite)
        # the plain relay's sender: the same kind of session (a peer connecting to the
        # process that turns Zenoh into ROS 2), the ground publisher's options
        # (express, congestion drop, real_time priority: what the node gives fleet/*/cmd/**)
        plain = self.stack.enter_context(Session(SessionConfig(
            mode="peer", connect=(self.relay_endpoint,), gossip=False, zenoh=dict(_ZENOH))))
        self.relay_pub = plain.publisher(RELAY_KE, priority="real_time")

    # --- sending --------------------------------------------------------------------

    def _sender(self, cand: str) -> Callable[[], None]:
        msg, wall = self.msg, time.time_ns
        if cand == "baseline":
            publish = self.ros_pub.publish

            def send_ros() -> None:
                msg.timestamp = wall() // 1000
                publish(msg)
            return send_ros
        serialize = self.mtype.serialize
        put = self.relay_pub.put if cand == "relay" else self.zpubs[cand].put

        def send_zenoh() -> None:  # sealed by the SecurePublisher, or plain for the relay
            msg.timestamp = wall() // 1000
            put(serialize(msg))
        return send_zenoh

    def stream(self, cand: str, rate: float, seconds: float) -> tuple[int, int, float]:
        """Send at ``rate`` for ``seconds``: (first seq, count, seconds from first to last)."""
        send = self._sender(cand)
        msg = self.msg
        n = max(1, round(rate * seconds))
        period = 1.0 / rate
        first = self.seq
        t0 = time.monotonic()
        i = 0
        while i < n:
            due = t0 + i * period
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            msg.jerk = [self.marker, float(self.seq >> 13), float(self.seq & 8191)]
            send()
            self.seq += 1
            i += 1
        elapsed = time.monotonic() - t0
        return first, n, elapsed + period  # n periods: the last one's interval included

    def take(self, cand: str, first: int, n: int) -> list[tuple[int, int, int]]:
        for child in self.children.values():
            if child.proc.poll() is not None:
                raise RuntimeError(f"{child.name} exited (status {child.proc.returncode}; "
                                   f"log {child.log}):\n{child.tail()}")
        got = self.children["px4"].ask(f"take {cand}", _REPLY_S)
        return [(r, s, q) for r, s, q in got if first <= q < first + n]

    def cpu(self) -> dict[str, float]:
        return {"A": time.process_time(),
                "B": cpu_seconds(self.children["px4"].pid),
                "C": cpu_seconds(self.children["gateway"].pid),
                "R": cpu_seconds(self.children["relay"].pid)}

    def warm_up(self) -> None:
        """Stream at 50 Hz until B has heard every path (DDS matching, Zenoh routes, keys)."""
        b = self.children["px4"]
        deadline = time.monotonic() + _WARM_S
        for cand in self.candidates:
            while b.ask("count", _REPLY_S)[cand] < 10:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{cand}: nothing reached the PX4 stand-in within "
                                       f"{_WARM_S:.0f} s (logs in {self.tmp / 'logs'})")
                self.stream(cand, 50, 0.2)
            self.stream(cand, 50, 1.0)   # settle, discarded
            time.sleep(0.2)
            b.ask(f"take {cand}", _REPLY_S)

    def turn(self, r: int) -> tuple[str, ...]:
        """Round ``r``'s order of the candidates: rotated by one each round, so that each
        candidate takes each place (and follows each other one) as often as the others."""
        k = r % len(self.candidates)
        return self.candidates[k:] + self.candidates[:k]

    def close(self) -> None:
        self.stack.close()


def _latency_us(records: Sequence[tuple[int, int, int]]) -> list[float]:
    return [(r - s) / 1000.0 for r, s, _ in records]


def run(
    *,
    latency_seconds: float = 2.0,
    latency_rounds: int = 10,
    rate_seconds: float = 1.0,
    rate_rounds: int = 2,
    rates: Sequence[int] = RATES,
    drain_s: float = 0.3,
    pacing_samples: int = 150,
    suites: Sequence[str] = (SUITE,),
    progress: Callable[[str], None] | None = None,
) -> Report:
    """Run the whole bench; every child process is killed by pid before returning.

    Args:
        latency_seconds: length of one 50 Hz latency round of one candidate.
        latency_rounds: latency rounds (the order of the candidates rotates).
        rate_seconds: length of one round of one candidate at one rate step.
        rate_rounds: rounds per rate step.
        rates: the rate steps, ascending (Hz).
        drain_s: wait after the last message of a round before counting.
        pacing_samples: paced calls per step of the per-step CPU table (0: skip it).
        suites: the secured path's suites, one candidate each (:func:`secured`).
        progress: called with each progress line.

    Raises:
        RuntimeError: a child process failed to start or answer; nothing got through.
        ValueError: no suite, or an unknown one.
    """
    from skyseal.crypto import suite_by_name  # noqa: PLC0415 - the bench module loads without the crypto stack

    if not suites:
        raise ValueError("at least one suite")
    for name in suites:
        suite_by_name(name)  # EnvelopeValueError is a ValueError
    say = progress or (lambda _m: None)
    started = time.monotonic()
    load_before = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="skyseal-bench-gw-"))
    driver = _Driver(tmp, say, suites)
    ok = False
    try:
        try:
            driver.start()
            say(f"bench gateway: all up; warming up every path ({', '.join(driver.candidates)})")
            driver.warm_up()
            latency = _latency(driver, seconds=latency_seconds, rounds=latency_rounds,
                               drain_s=drain_s, say=say)
            steps = _rate_steps(driver, rates=rates, seconds=rate_seconds, rounds=rate_rounds,
                                drain_s=drain_s, say=say)
        finally:
            driver.close()  # the children first: the per-step table runs on a quiet host
        headline = next((c for c in driver.secured if c.stream), driver.secured[0])
        pacing = (_pacing(driver.keystore, driver.identities, driver.domain,
                          samples=pacing_samples, say=say, suite=headline.suite)
                  if pacing_samples > 0 else [])
        ok = True
    finally:
        if ok:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            say(f"bench gateway: logs kept in {tmp / 'logs'}")
    config = {
        "cpus": os.cpu_count(), "python": platform.python_version(),
        "machine": platform.machine(), "rmw": os.environ.get("RMW_IMPLEMENTATION",
                                                             "rmw_fastrtps_cpp (default)"),
        "load_before": list(load_before), "load_after": list(os.getloadavg()),
        "elapsed_s": round(time.monotonic() - started, 1),
        "latency_rate_hz": 50, "latency_seconds": latency_seconds,
        "latency_rounds": latency_rounds, "rate_seconds": rate_seconds,
        "rate_rounds": rate_rounds, "rates_hz": list(rates), "drain_s": drain_s,
        "pacing_samples": pacing_samples,
        "route_rate_limit_hz": ROUTE_RATE_HZ, "route_rate_limit_burst": ROUTE_BURST,
        "qos": "best effort, volatile, keep last 1 (writers and readers)",
        "zenoh": "tcp/127.0.0.1, peer, scouting and gossip off, shared memory off",
        "suite": driver.suites[0], "suites": list(driver.suites),
        "candidates": [{"candidate": c.candidate, "suite": c.suite, "stream": c.stream,
                        "route": c.route, "keyexpr": c.keyexpr, "topic": c.topic}
                       for c in driver.secured],
        "pacing_suite": headline.suite,
        "relay": {"keyexpr": RELAY_KE, "topic": RELAY_TOPIC,
                  "what": "plain Zenoh peer -> python -m skyseal.lab._plain_relay (a Zenoh "
                          "subscriber publishing the raw CDR on ROS 2; no checks)"},
        "processes": "A: senders (this process); B: PX4 stand-in (rclpy subscriber); "
                     "C: skyseal gateway; R: plain Zenoh -> rclpy relay",
    }
    return Report(config=config, latency=latency, steps=steps, pacing=pacing)


def _latency(driver: _Driver, *, seconds: float, rounds: int, drain_s: float,
             say: Callable[[str], None]) -> list[LatencyRow]:
    cands = driver.candidates
    lat: dict[str, list[float]] = {c: [] for c in cands}
    sent = dict.fromkeys(cands, 0)
    round_p50: dict[str, list[float]] = {c: [] for c in cands}
    say(f"bench gateway: latency, 50 Hz, {rounds} rounds × {seconds:g} s per candidate")
    for r in range(rounds):
        for cand in driver.turn(r):
            first, n, _ = driver.stream(cand, 50, seconds)
            time.sleep(drain_s)
            got = _latency_us(driver.take(cand, first, n))
            lat[cand].extend(got)
            sent[cand] += n
            round_p50[cand].append(pct(got, 50))
    return [LatencyRow(candidate=c, sent=sent[c], received=len(lat[c]),
                       p50_us=pct(lat[c], 50), p90_us=pct(lat[c], 90),
                       p99_us=pct(lat[c], 99), max_us=max(lat[c], default=math.nan),
                       round_p50_us=tuple(round_p50[c])) for c in cands]


def _rate_steps(driver: _Driver, *, rates: Sequence[int], seconds: float, rounds: int,
                drain_s: float, say: Callable[[str], None]) -> list[RateStep]:
    steps: list[RateStep] = []
    active = list(driver.candidates)
    doc = driver.metrics.after(time.monotonic(), timeout=2 * METRICS_PERIOD_S + 1)
    before = {sec.candidate: _gateway_counters(doc, sec.route) for sec in driver.secured}
    for rate in rates:
        if not active:
            break
        say(f"bench gateway: {rate} Hz, {rounds} × {seconds:g} s per candidate "
            f"({', '.join(active)})")
        now = {c: RateStep(candidate=c, rate_hz=rate) for c in active}
        for r in range(rounds):
            for cand in driver.turn(r):
                if cand not in now:
                    continue
                st = now[cand]
                cpu0, w0 = driver.cpu(), time.monotonic()
                first, n, elapsed = driver.stream(cand, rate, seconds)
                time.sleep(drain_s)
                cpu1 = driver.cpu()
                st.cpu_wall_s += time.monotonic() - w0
                got = driver.take(cand, first, n)
                received = len({q for _, _, q in got})
                st.rounds += 1
                st.sent += n
                st.received += received
                st.seconds += elapsed
                st.lost_per_round.append(n - received)
                st.latencies_us.extend(_latency_us(got))
                for k in cpu1:
                    st.cpu_s[k] = st.cpu_s.get(k, 0.0) + cpu1[k] - cpu0[k]
        if any(sec.candidate in now for sec in driver.secured):
            doc = driver.metrics.after(time.monotonic(), timeout=2 * METRICS_PERIOD_S + 1)
            for sec in driver.secured:
                after = _gateway_counters(doc, sec.route)
                was = before.get(sec.candidate, {})
                if sec.candidate in now and was and after:
                    now[sec.candidate].gateway = {k: after[k] - was.get(k, 0) for k in after}
                before[sec.candidate] = after or was
        for cand, st in now.items():
            steps.append(st)
            if st.sender_limited or st.lost > STOP_LOSS * st.sent:
                active.remove(cand)  # beyond this, a higher rate tells nothing more
    return steps


# --- pacing: each step's CPU, warm vs one every 20 ms ---------------------------------------


PACING_ITEMS: Final = ("baseline publish", "relay publish", "skyseal seal", "skyseal open",
                        "skyseal gateway")


def _pacing(keystore: Any, identities: dict[str, Any], domain: int, *, samples: int,
            say: Callable[[str], None], suite: str = SUITE) -> list[PacingRow]:
    """Each per-message step of the paths, in this process, without network.

    ``baseline publish`` is the rclpy publish of process A (no reader matched);
    ``relay publish`` the relay's rclpy publish of the raw CDR bytes (its whole work
    per message besides Zenoh's); ``skyseal seal`` the CDR serialisation and seal of
    process A on ``suite`` (with a stream-authenticated suite, the publisher's two
    announcement checks around it); ``skyseal open``
    what the gateway's node does to an envelope (:class:`~skyseal.crypto.Receiver`);
    ``skyseal gateway`` the gateway's handler on the verified message (route
    checks, the setpoint's fields read from its CDR, safety filter, rclpy publish
    of the CDR, heartbeat feed) in a
    :class:`~skyseal.bridge_ros2.Gateway` built on the same TOML route. Warm:
    back to back; paced: one call every 20 ms (the 50 Hz stream), the items
    taking turns so that none warms the caches for another.
    """
    from skyseal.bridge_ros2 import Gateway, GatewayConfig, message_type  # noqa: PLC0415
    from skyseal.crypto import (  # noqa: PLC0415
        Peer,
        Receiver,
        Sender,
        StaticTrust,
        allow_all,
        suite_by_name,
    )
    from skyseal.keyring import PolicyAuthorizer  # noqa: PLC0415
    from skyseal.transport import (  # noqa: PLC0415
        Message,
        NodeOptions,
        SecureNode,
        Session,
        SessionConfig,
    )

    say(f"bench gateway: per-step CPU in this process, warm vs every 20 ms ({samples} each)")
    gcs, uav = identities[GCS], identities[UAV]
    mtype = message_type(SETPOINT)
    nan = math.nan
    msg = mtype.cls(position=[1.0, 2.0, -5.0], velocity=[nan] * 3, acceleration=[nan] * 3,
                    jerk=[nan] * 3, yaw=0.0, yawspeed=1.0, timestamp=0)  # stamped by the gateway
    payload = mtype.serialize(msg)
    chosen = suite_by_name(suite)
    ctype = mtype.content_type

    def clock() -> int:
        return time.time_ns() // 1000

    sender = Sender(gcs.signing_key, clock=clock, suite=chosen,
                    recipients=[uav.decryption_key.public()])
    feed = Sender(gcs.signing_key, clock=clock, suite=chosen,
                  recipients=[uav.decryption_key.public()])
    receiver = Receiver(trust=StaticTrust([Peer(name=GCS, role="gcs",
                                                verify_key=gcs.signing_key.public())]),
                        authorize=allow_all, clock=clock, decryption_key=uav.decryption_key,
                        suites=[chosen], max_age_seconds=600,
                        started_at_us=clock())  # one process, one clock: no start guard
    # the key: a stream suite's KEY envelope, or the first envelope's key block
    announced = feed.announce(keyexpr=SETPOINT_KE, content_type=ctype, first=True)
    receiver.open(announced or feed.seal(payload, keyexpr=SETPOINT_KE, content_type=ctype),
                  keyexpr=SETPOINT_KE)
    text = gateway_toml(keystore="unused", endpoint="tcp/127.0.0.1:1", domain=domain,
                        metrics_period=0, suites=(suite,), at_once=True)
    config = GatewayConfig.from_text(text, source="bench")
    with contextlib.ExitStack() as stack:
        ctx = ros_context(domain)
        stack.callback(ctx.try_shutdown)
        node = ros_node("skyseal_bench_pacing", ctx)
        stack.callback(node.destroy_node)
        ros_pub = node.create_publisher(mtype.cls, "/skyseal_bench/pacing/trajectory_setpoint",
                                        ros_qos("px4_in"))
        relay_pub = node.create_publisher(mtype.cls, "/skyseal_bench/pacing/relay",
                                          ros_qos("px4_in"))
        sess = stack.enter_context(Session(SessionConfig(mode="peer", zenoh=dict(_ZENOH))))
        policies = keystore.policies()
        gw_node = stack.enter_context(SecureNode(  # the suites as `skyseal gateway` has them
            sess, uav, keystore.trust(), PolicyAuthorizer(policies), policies=policies,
            options=NodeOptions(alerts=False, metrics_period=0, static_trust=True)))
        gw = stack.enter_context(Gateway(gw_node, config, context=ctx))
        # the handler the gateway's node calls with each verified message (private API:
        # this is the gateway's own per-message work, without the network around it)
        route = gw._inbound[0]
        handle = gw._on_message

        def verified() -> Any:
            return Message(payload=payload, keyexpr=SETPOINT_KE, sender=GCS, role="gcs",
                           sender_id=b"\0" * 16, seq=1, epoch=1, timestamp_us=clock(),
                           content_type=ctype, suite=suite)

        announce = sender.announce

        def seal() -> bytes:  # what a SecurePublisher's put does to the bytes, no Zenoh
            announce(keyexpr=SETPOINT_KE, content_type=ctype, first=True)
            env = sender.seal(mtype.serialize(msg), keyexpr=SETPOINT_KE, content_type=ctype)
            announce(keyexpr=SETPOINT_KE, content_type=ctype, first=False)
            return env

        def sealed(n: int) -> list[bytes]:
            return [feed.seal(payload, keyexpr=SETPOINT_KE, content_type=ctype)
                    for _ in range(n)]

        envelopes: collections.deque[bytes] = collections.deque()
        calls: dict[str, Callable[[], object]] = {
            "baseline publish": lambda: ros_pub.publish(msg),
            "relay publish": lambda: relay_pub.publish(payload),
            "skyseal seal": seal,
            "skyseal open": lambda: receiver.open(envelopes.popleft(), keyexpr=SETPOINT_KE),
            "skyseal gateway": lambda: handle(route, verified()),
        }
        warm: dict[str, list[float]] = {k: [] for k in calls}
        paced: dict[str, list[float]] = {k: [] for k in calls}
        batch = 200
        for _ in range(3):
            for item, fn in calls.items():
                envelopes.extend(sealed(batch))
                t = time.thread_time_ns()
                for _ in range(batch):
                    fn()
                warm[item].append((time.thread_time_ns() - t) / batch / 1000)
        envelopes.extend(sealed(samples))
        next_at = time.monotonic()
        for i in range(samples * len(calls)):
            item = PACING_ITEMS[i % len(calls)]
            next_at += 0.02
            time.sleep(max(0.0, next_at - time.monotonic()))
            t = time.thread_time_ns()
            calls[item]()
            paced[item].append((time.thread_time_ns() - t) / 1000)
    return [PacingRow(item=k, warm_us=pct(warm[k], 50), paced_us=pct(paced[k], 50))
            for k in PACING_ITEMS]


# --- report -------------------------------------------------------------------------------------


def _f(v: float, spec: str = ".0f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def format_report(rep: Report) -> str:
    """The human tables printed by ``skyseal bench gateway``."""
    cfg = rep.config
    names = rep.names()
    width = max(10, *(len(c) + 2 for c in names))
    lines = [f"latency at 50 Hz, one-way publish → PX4 stand-in callback, µs "
             f"({cfg['latency_rounds']} interleaved rounds × {cfg['latency_seconds']:g} s "
             "per candidate)"]
    head = (f"{'candidate':<{width}}{'sent':>7}{'recv':>7}{'lost':>6}{'p50':>9}{'p90':>9}"
            f"{'p99':>9}{'max':>9}")
    lines += [head, "-" * len(head)]
    lines += [f"{r.candidate:<{width}}{r.sent:>7}{r.received:>7}{r.lost:>6}{_f(r.p50_us):>9}"
              f"{_f(r.p90_us):>9}{_f(r.p99_us):>9}{_f(r.max_us):>9}" for r in rep.latency]
    lines.append("baseline: plain rclpy publisher (no Zenoh hop); relay: plain Zenoh → "
                 "rclpy relay process (same Zenoh topology as the gateway, no checks)")
    head_cand = rep.headline()
    for sec in rep.secured():
        cand = sec["candidate"]
        p50, p99 = rep.added_us(cand)
        b50, b99 = rep.added_us(cand, over="baseline")
        mark = " (headline)" if cand == head_cand and len(rep.secured()) > 1 else ""
        lines.append(f"added by the gateway, {cand} ({sec['suite']}) over the relay{mark}: "
                     f"p50 {_f(p50, '+.0f')} µs, p99 {_f(p99, '+.0f')} µs; over plain rclpy "
                     f"(information): p50 {_f(b50, '+.0f')} µs, p99 {_f(b99, '+.0f')} µs")
    lines.append("")
    lines.append(f"sustained rate: {cfg['rate_rounds']} rounds × {cfg['rate_seconds']:g} s per "
                 f"candidate and step, counted after a {cfg['drain_s']:g} s drain; a candidate "
                 f"steps up while it loses ≤ {STOP_LOSS:.0%}; CPU in % of one core (A senders, "
                 "B PX4 stand-in, C gateway, R relay)")
    head = (f"{'rate Hz':>8} {'candidate':<{width}}{'sent/s':>9}{'lost':>7}{'p50 µs':>9}"
            f"{'p99 µs':>9}{'A %':>6}{'B %':>6}{'C %':>6}{'R %':>6}  result")
    lines += [head, "-" * (len(head) + 20)]
    for st in rep.steps:
        why = "ok" if st.passed else ("sender short of the rate" if st.sender_limited
                                      and st.lost == 0 else
                                      f"LOSS {100 * st.lost / max(1, st.sent):.2f} %")
        if st.gateway and (st.lost or not st.passed):
            g = st.gateway
            node = "gateway" if len(rep.secured()) < 2 else "gateway node, every route"
            why += (f" ({node}: {g['node_delivered']} verified, {g['node_overflow']} queue "
                    f"overflow, {g['node_rejected']} rejected; route: {g['published']} "
                    "published)")
        lines.append(f"{st.rate_hz:>8} {st.candidate:<{width}}{st.achieved_hz:>9.0f}"
                     f"{st.lost:>7}{_f(pct(st.latencies_us, 50)):>9}"
                     f"{_f(pct(st.latencies_us, 99)):>9}{_f(st.cpupct('A')):>6}"
                     f"{_f(st.cpupct('B')):>6}{_f(st.cpupct('C')):>6}"
                     f"{_f(st.cpupct('R')):>6}  {why}")
    lines.append("")
    for c in names:
        hz, fail = rep.sustained_hz(c)
        top = "none" if hz is None else f"{hz} Hz"
        tail = (f" (first loss at {fail.rate_hz} Hz)" if fail is not None and not
                fail.sender_limited else f" (the sender fell short at {fail.rate_hz} Hz)"
                if fail is not None else " (the highest step tried)")
        lines.append(f"highest rate with zero loss, {c}: {top}{tail}")
    lines.append(f"gateway route rate_limit_hz = {cfg['route_rate_limit_hz']}, rate_limit_burst "
                 f"= {cfg['route_rate_limit_burst']} (never the limit here)")
    if rep.pacing:
        lines.append("")
        lines.append("per-message CPU of each step, in one process without network (µs of "
                     f"thread CPU, median; suite {cfg.get('pacing_suite', SUITE)}): back to "
                     "back vs one every 20 ms")
        head = f"{'step':<18}{'warm':>9}{'50 Hz':>9}{'×':>7}"
        lines += [head, "-" * len(head)]
        lines += [f"{p.item:<18}{p.warm_us:>9.1f}{p.paced_us:>9.1f}{p.factor:>7.1f}"
                  for p in rep.pacing]
        sky = [p for p in rep.pacing if p.item.startswith("skyseal")]
        for other in ("relay", "baseline"):
            base = [p for p in rep.pacing if p.item.startswith(other)]
            if not base:
                continue
            lines.append(f"{'skyseal − ' + other:<18}"
                         f"{sum(p.warm_us for p in sky) - sum(p.warm_us for p in base):>9.1f}"
                         f"{sum(p.paced_us for p in sky) - sum(p.paced_us for p in base):>9.1f}")
    return "\n".join(lines)


def targets(rep: Report) -> list[tuple[str, bool, str]]:
    """Issue 11's goals on this run, for :meth:`Report.headline` (the stream-authenticated
    suite when one was measured), then the first gateway issue's target (over plain rclpy).

    Over the plain relay: p50 ≤ +250 µs, p99 ≤ +500 µs at 50 Hz, and zero loss at
    every rate step the relay held without loss. Missing rows give no target.
    """
    cand = rep.headline()
    if cand is None:
        return []
    suite = rep.suite_of(cand)
    out: list[tuple[str, bool, str]] = []
    p50, p99 = rep.added_us(cand)
    if not math.isnan(p50):
        out.append((f"gateway ({suite}) p50 added over the plain relay ≤ "
                    f"+{TARGET_P50_OVER_RELAY_US:g} µs at 50 Hz",
                    p50 <= TARGET_P50_OVER_RELAY_US, f"{p50:+.0f} µs"))
        out.append((f"gateway ({suite}) p99 added over the plain relay ≤ "
                    f"+{TARGET_P99_OVER_RELAY_US:g} µs at 50 Hz",
                    p99 <= TARGET_P99_OVER_RELAY_US, f"{p99:+.0f} µs"))
    if any(s.candidate == "relay" for s in rep.steps):
        relay_hz, _ = rep.sustained_hz("relay")
        gw_hz, _ = rep.sustained_hz(cand)
        out.append((f"gateway ({suite}) zero loss up to the relay's highest zero-loss rate",
                    (gw_hz or 0) >= (relay_hz or 0),
                    f"{gw_hz or 0} Hz (relay {relay_hz or 0} Hz)"))
    _, b99 = rep.added_us(cand, over="baseline")
    if not math.isnan(b99):
        out.append((f"p99 added latency over plain rclpy ≤ {TARGET_P99_ADDED_US / 1000:g} ms "
                    f"at 50 Hz ({suite}; the gateway's first target, no Zenoh hop in the baseline)",
                    b99 <= TARGET_P99_ADDED_US, f"{b99 / 1000:.3f} ms"))
    return out


if __name__ == "__main__":
    sys.exit(_receiver())
