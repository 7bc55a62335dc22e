"""``skyseal bench flood``: a 50 Hz setpoint stream that a flooded link must not lose.

Topology (every process its own, on loopback): a Zenoh router with mutual TLS
and the default-deny access control from the grants, the fleet's key service,
the drone's gateway (``skyseal gateway``) and the simulated PX4 vehicle
(``skyseal sim``). In this process: the ground station ``gcs1`` flying a
hover at ``rate_hz`` (it arms the vehicle and switches it to offboard first,
through sealed VehicleCommands), and a ROS 2 monitor on the drone's
``/fmu/in/trajectory_setpoint`` and ``/fmu/out/vehicle_status_v1``.

The attacker holds the strongest position the threat model gives it: a
compromised router's link (:func:`skyseal.lab.link_configs`), so every junk
sample reaches the gateway. For each kind of :data:`skyseal.lab._junk.KINDS`,
one attacker process (``python -m skyseal.lab._flooder``) puts as fast as it
can on the setpoint key expression for ``seconds``, one kind after the other
with a quiet gap between them. ``seq_jump`` comes from an insider, ``gcs2``:
a ground station with a valid grant whose setpoints jump their sequence
number by 2^40 each and fly outside the geofence (the safety filter stops
them; what must not happen is that they cost the gateway more than any
other verified sample, or crowd out gcs1's).

Per kind, the same run: the attack rate reached, legitimate delivery (of the
setpoints sent in the window, the share that reached ``/fmu/in`` by the end of
the gap), one-way latency p50/p99 (the setpoint's send time to its arrival at
the monitor, one wall clock), whether the vehicle left offboard, the
gateway's CPU (share of one core) and RSS before, at peak and after, and the
gateway's rejections per reason. Goals (issue 9): delivery ≥ 99 %, p99 ≤
20 ms, the vehicle never leaves offboard, RSS back within 10 MB of its value
before the attack.
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from skyseal.lab._fleet import keystore_fleet, link_configs, write_config

# the demo's fleet, key expressions and grants: one definition, in skyseal.lab._flight
from skyseal.lab._flight import (
    COMMAND_KE,
    GRANTS,
    KEYSERVICE,
    ODOM_KE,
    RELAY,
    SETPOINT_KE,
    STATUS_KE,
    UAV,
)
from skyseal.lab._junk import KINDS
from skyseal.lab._net import free_port
from skyseal.lab._procs import Child, ProcessGroup, cpu_seconds
from skyseal.lab._stats import nan_to_none, pct

__all__ = ["GOALS", "KINDS", "FloodOptions", "format_flood", "goals_missed", "run_flood"]

OFFBOARD: Final = 14  # VehicleStatus.NAVIGATION_STATE_OFFBOARD
ARMED: Final = 2  # VehicleStatus.ARMING_STATE_ARMED

GOALS: Final = {"delivery_pct": 99.0, "p99_ms": 20.0, "rss_back_mb": 10.0}


@dataclass
class FloodOptions:
    """Options of one flood bench run.

    Attributes:
        kinds: the attack kinds, in order (default: every one).
        seconds: how long each kind floods.
        gap: quiet seconds after each kind (stragglers land, RSS settles).
        baseline: seconds of the legitimate stream alone, measured first.
        rate_hz: the legitimate setpoint rate.
        attack_rate: attack samples/s per process; 0: as fast as it can.
        out: where logs, configs and ``report.json`` go (default: a new temp dir).
        progress: one line per step.
    """

    kinds: Sequence[str] = KINDS
    seconds: float = 10.0
    gap: float = 2.0
    baseline: float = 4.0
    rate_hz: float = 50.0
    attack_rate: float = 0.0
    out: Path | None = None
    progress: Callable[[str], None] = field(default=lambda m: print(m, file=sys.stderr))


def _now_us() -> int:
    return time.time_ns() // 1000


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return math.nan


class _Ground:
    """gcs1: a hover setpoint stream, arming and offboard; what reached the vehicle."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.lock = threading.Lock()
        self.sent: dict[int, float] = {}  # setpoint stamp -> sent at (wall s)
        self.arrived: dict[int, float] = {}  # stamp -> arrival at /fmu/in (wall s)
        self.foreign = 0  # setpoints at /fmu/in that gcs1 did not send
        self.status: list[tuple[float, int, int]] = []  # wall s, nav_state, arming_state
        self.metrics: dict[str, Any] = {}
        self.stop = threading.Event()
        self.errors: list[str] = []

    # callbacks (ROS spinner thread, node worker): short
    def on_setpoint(self, msg: Any) -> None:
        now = time.time()
        ts = int(msg.timestamp)
        with self.lock:
            if ts in self.sent:
                self.arrived.setdefault(ts, now)
            else:
                self.foreign += 1

    def on_status(self, msg: Any) -> None:
        with self.lock:
            self.status.append((time.time(), int(msg.nav_state), int(msg.arming_state)))

    def on_metrics(self, m: Any) -> None:
        try:
            doc = json.loads(m.payload)
        except ValueError:
            return
        with self.lock:
            self.metrics = doc

    def flying(self) -> bool:
        with self.lock:
            return bool(self.status) and self.status[-1][1:] == (OFFBOARD, ARMED)

    def fly(self, sp_pub: Any, cmd_pub: Any) -> None:
        from skyseal.bridge_ros2 import from_data, message_type  # noqa: PLC0415 - heavy import, on first use

        sp_type = message_type("px4_msgs/msg/TrajectorySetpoint")
        cmd_type = message_type("px4_msgs/msg/VehicleCommand")
        nan = math.nan
        last_ts, last_cmd, start = 0, -10.0, time.monotonic()
        next_at = start
        while not self.stop.is_set():
            ts = last_ts = max(_now_us(), last_ts + 1)
            msg = from_data(sp_type, {"timestamp": ts, "position": [0.0, 0.0, -3.0],
                                      "velocity": [nan] * 3, "acceleration": [nan] * 3,
                                      "jerk": [nan] * 3, "yaw": 0.0, "yawspeed": nan})
            data = sp_type.serialize(msg)
            with self.lock:
                self.sent[ts] = time.time()
            try:
                sp_pub.put(data)
                t = time.monotonic() - start
                if t > 1.0 and t - last_cmd >= 1.0 and not self.flying():
                    last_cmd = t
                    for command, p1, p2 in ((176, 1.0, 6.0), (400, 1.0, 0.0)):
                        cts = last_ts = max(_now_us(), last_ts + 1)
                        cmd_pub.put(cmd_type.serialize(from_data(cmd_type, {
                            "timestamp": cts, "command": command, "param1": p1, "param2": p2,
                            "target_system": 1, "target_component": 1, "source_system": 255,
                            "source_component": 190, "from_external": True})))
            except Exception as exc:  # noqa: BLE001 - the stream's outermost loop: count, go on
                self.errors.append(type(exc).__name__)
            next_at += self.period
            self.stop.wait(max(0.0, next_at - time.monotonic()))

    def window(self, t0: float, t1: float) -> dict[str, Any]:
        """Delivery and latency of the setpoints sent in [t0, t1) (wall s)."""
        with self.lock:
            sent = [(ts, at) for ts, at in self.sent.items() if t0 <= at < t1]
            lat = [(self.arrived[ts] - at) * 1000 for ts, at in sent if ts in self.arrived]
            missing = sorted(round(at - t0, 3) for ts, at in sent if ts not in self.arrived)
            status = [s for s in self.status if t0 <= s[0] < t1]
        left = any(s[1:] != (OFFBOARD, ARMED) for s in status)
        return {"sent": len(sent), "delivered": len(lat),
                "delivery_pct": 100.0 * len(lat) / len(sent) if sent else math.nan,
                "p50_ms": pct(lat, 50), "p99_ms": pct(lat, 99),
                "max_ms": max(lat) if lat else math.nan,
                "left_offboard": left, "status_samples": len(status),
                "missing_at_s": missing[:20]}

    def rejected(self) -> dict[str, int]:
        with self.lock:
            transport = self.metrics.get("transport", {})
            out = {k: int(v) for k, v in transport.get("rejected", {}).items()}
            for k in ("filtered", "overflow"):
                if k in transport:
                    out[k] = int(transport[k])
            route = self.metrics.get("routes", {}).get("setpoint", {})
            for k, v in route.items():
                if isinstance(v, int) and k not in ("accepted",):
                    out[f"route:{k}"] = v
            return out


def _delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: v - before.get(k, 0) for k, v in after.items() if v - before.get(k, 0) > 0}


def run_flood(opts: FloodOptions) -> dict[str, Any]:
    """Run the bench; returns the JSON report (also written to ``out/report.json``)."""
    unknown = [k for k in opts.kinds if k not in KINDS]
    if unknown:
        raise ValueError(f"unknown attack kind {unknown[0]!r} (one of {', '.join(KINDS)})")
    out = opts.out or Path(tempfile.mkdtemp(prefix="skyseal-flood-"))
    out.mkdir(parents=True, exist_ok=True)
    say = opts.progress
    fleet = keystore_fleet(out / "keys", (("gcs1", "gcs"), ("gcs2", "gcs"), (UAV, "uav")),
                           grants=GRANTS)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    zdir = link_configs(fleet, out / "zenoh", endpoint=endpoint,
                        links=(("gcs1", "gcs"), (UAV, "uav"), (RELAY, "relay"),
                               (KEYSERVICE, "keyservice")),
                        compromised=RELAY, note="skyseal bench flood")
    domain = 40 + random.randrange(150)  # noqa: S311 - an isolation id, not a secret
    from skyseal.lab._flight import _GATEWAY_TOML  # noqa: PLC0415 - the demo's gateway routes

    gw_toml = out / "gateway.toml"
    write_config(gw_toml, _GATEWAY_TOML.format(
        keystore=fleet.root, node=UAV, endpoint=endpoint, domain=domain, zenoh=zdir,
        setpoint=SETPOINT_KE, command=COMMAND_KE, odom=ODOM_KE, status=STATUS_KE))
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    py = [sys.executable, "-m", "skyseal"]
    report: dict[str, Any] = {"bench": "flood", "rate_hz": opts.rate_hz,
                              "seconds_per_kind": opts.seconds, "goals": GOALS,
                              "load_avg_start": os.getloadavg()[0], "out": str(out)}
    with ProcessGroup() as procs:
        procs.start("router", [*py, "router", "--config", str(zdir / "router.json5")],
                    ready=r"listening on", log=logs / "router.log", env=env)
        procs.start("keyservice", [*py, "keyservice", "--keystore", str(fleet.root),
                                   "--config", str(zdir / f"{KEYSERVICE}.toml")],
                    ready=r"ready", log=logs / "keyservice.log", env=env)
        procs.start("sim", [*py, "sim", "--domain-id", str(domain)], ready=r"ready|running",
                    log=logs / "sim.log", env=env)
        trace = out / "gateway-trace.csv"
        gateway = procs.start("gateway", [*py, "gateway", "--config", str(gw_toml),
                                          "--trace", str(trace)],
                              ready=r"ready", log=logs / "gateway.log", env=env)
        say(f"flood: router, key service, vehicle and gateway up (gateway pid {gateway.pid})")
        ground, report["kinds"] = _fly_and_flood(
            opts, fleet=fleet, zdir=zdir, domain=domain, gateway=gateway, procs=procs,
            logs=logs, env=env, say=say, report=report)
    # the gateway has stopped (and flushed its trace): where each setpoint's time went
    _add_stages(report["kinds"], ground, trace)
    report["load_avg_end"] = os.getloadavg()[0]
    (out / "report.json").write_text(json.dumps(report, indent=1, default=nan_to_none),
                                     encoding="utf-8")
    return report


def _fly_and_flood(opts: FloodOptions, *, fleet: Any, zdir: Path, domain: int, gateway: Child,
                   procs: ProcessGroup, logs: Path, env: dict[str, str],
                   say: Callable[[str], None], report: dict[str, Any]
                   ) -> tuple[_Ground, list[dict[str, Any]]]:
    from px4_msgs.msg import TrajectorySetpoint, VehicleStatus  # noqa: PLC0415 - heavy import, on first use

    from skyseal.bridge_ros2 import gateway_metrics_keyexpr, message_type  # noqa: PLC0415 - heavy import, on first use
    from skyseal.keyring import PolicyAuthorizer  # noqa: PLC0415 - heavy import, on first use
    from skyseal.lab._ros import RosSpinner, ros_env, ros_qos  # noqa: PLC0415 - heavy import, on first use
    from skyseal.transport import SecureNode, Session, SessionConfig  # noqa: PLC0415 - heavy import, on first use

    ros_env(os.environ, logs / "ros")
    ground = _Ground(opts.rate_hz)
    rows: list[dict[str, Any]] = []
    with RosSpinner("skyseal_flood_monitor", domain) as monitor, \
            Session(SessionConfig.from_file(zdir / "gcs1.toml")) as sess:
        monitor.subscribe(TrajectorySetpoint, "/fmu/in/trajectory_setpoint",
                          ground.on_setpoint, ros_qos("px4_in", depth=100))
        monitor.subscribe(VehicleStatus, "/fmu/out/vehicle_status_v1", ground.on_status,
                          ros_qos("px4_out"))
        monitor.start()
        ks = fleet.keystore
        trust, policies = ks.trust(), ks.policies()
        with SecureNode(sess, fleet.identities["gcs1"], trust, PolicyAuthorizer(policies),
                        policies=policies) as node:
            sp_type = message_type("px4_msgs/msg/TrajectorySetpoint")
            cmd_type = message_type("px4_msgs/msg/VehicleCommand")
            sp_pub = node.publisher(SETPOINT_KE, content_type=sp_type.content_type, block=True)
            cmd_pub = node.publisher(COMMAND_KE, content_type=cmd_type.content_type, block=True)
            node.subscriber(gateway_metrics_keyexpr(UAV), ground.on_metrics)
            flyer = threading.Thread(target=ground.fly, args=(sp_pub, cmd_pub),
                                     name="flood-ground", daemon=True)
            flyer.start()
            try:
                deadline = time.monotonic() + 45.0
                while not ground.flying():
                    if time.monotonic() > deadline:
                        raise RuntimeError("the vehicle did not arm in offboard within 45 s "
                                           f"(logs in {logs})")
                    time.sleep(0.1)
                say("flood: vehicle armed in offboard; measuring the stream alone")
                time.sleep(1.0)
                rows.append(_measure(ground, gateway, "none", opts.baseline, None, procs=procs))
                for kind in opts.kinds:
                    argv = [sys.executable, "-m", "skyseal.lab._flooder", "--kind", kind,
                            "--session", str(zdir / f"{RELAY}.toml"), "--keystore",
                            str(fleet.root), "--keyexpr", SETPOINT_KE, "--target", UAV,
                            "--forge-as", "gcs1", "--insider", "gcs2",
                            "--seconds", str(opts.seconds), "--rate", str(opts.attack_rate)]
                    attacker = procs.start(f"flood-{kind}", argv, ready=r"^ready$",
                                           log=logs / f"flood-{kind}.log", env=env, stdin=True)
                    row = _measure(ground, gateway, kind, opts.seconds, attacker, gap=opts.gap,
                                   procs=procs)
                    rows.append(row)
                    say(f"flood: {kind:<14} {row['attack_rate']:>8.0f}/s  delivery "
                        f"{row['delivery_pct']:6.2f} %  p99 {row['p99_ms']:7.2f} ms  "
                        f"offboard {'LEFT' if row['left_offboard'] else 'kept'}  gateway "
                        f"CPU {row['gateway_cpu_pct']:5.1f} %  RSS {row['rss_mb']['after']:.0f} "
                        "MB")
            finally:
                ground.stop.set()
                flyer.join(5)
    report["ground_errors"] = ground.errors
    report["foreign_at_fmu_in"] = ground.foreign
    return ground, rows


def _cpu_all(procs: ProcessGroup) -> dict[str, float]:
    """CPU seconds so far of every child and of this process (ground station + monitor)."""
    out = {c.name: cpu_seconds(c.pid) for c in procs.children}
    out["bench (ground, monitor)"] = cpu_seconds(os.getpid())
    return out


def _measure(ground: _Ground, gateway: Child, kind: str, seconds: float,
             attacker: Child | None, *, procs: ProcessGroup,
             gap: float = 0.0) -> dict[str, Any]:
    rss_before = _rss_mb(gateway.pid)
    rej_before = ground.rejected()
    cpu0 = cpu_seconds(gateway.pid)
    all0 = _cpu_all(procs)
    t0 = time.time()
    if attacker is not None:
        attacker.send("go")
    peak = rss_before
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        peak = max(peak, _rss_mb(gateway.pid))
        time.sleep(0.2)
    t1 = time.time()
    cpu1 = cpu_seconds(gateway.pid)
    all1 = _cpu_all(procs)
    summary: dict[str, Any] = {}
    if attacker is not None:
        line = attacker.wait_line(lambda tagged, s: not tagged and s.startswith("{"),
                                  seconds + 30.0, "summary line")
        summary = json.loads(line)
        attacker.stop()
    settle = time.monotonic() + gap
    while time.monotonic() < settle:
        peak = max(peak, _rss_mb(gateway.pid))
        time.sleep(0.2)
    time.sleep(1.2)  # the gateway's metrics document comes every second
    row = {"kind": kind, "window": [t0, t1], "attack_sent": summary.get("sent", 0),
           "attack_rate": float(summary.get("rate", 0.0)),
           "gateway_cpu_pct": 100.0 * (cpu1 - cpu0) / (t1 - t0),
           # every process's share of one core in the window: on a small machine the
           # attacker's own process competes for the same cores
           "cpu_pct": {n: round(100.0 * (all1[n] - all0[n]) / (t1 - t0), 1)
                       for n in all1 if n in all0 and not math.isnan(all1[n] - all0[n])},
           "rss_mb": {"before": rss_before, "peak": peak, "after": _rss_mb(gateway.pid)},
           "rejected": _delta(ground.rejected(), rej_before), **ground.window(t0, t1)}
    return row


STAGES: Final = (
    # (name, from, to): one-way times on one host's clock, per setpoint
    ("seal", "sent", "sealed"),  # gcs1 signs and encrypts (the envelope's timestamp)
    ("to router", "sealed", "source"),  # gcs1's Zenoh put, TLS, the router's ingress stamp
    ("router to gateway", "source", "received"),  # router egress, link, Zenoh rx + callback
    ("queue", "received", "taken"),  # the gateway's stream queue (0 on the inline path)
    ("open", "taken", "handed"),  # ingress filter, signature, unwrap, decrypt, window
    ("to ROS", "handed", "published"),  # the route: sender rule, safety filter, publish
    ("DDS", "published", "arrived"),  # rclpy/Fast DDS to the monitor's callback
)
"""The stages of ``report.kinds[].stages``, in path order."""


def _add_stages(rows: list[dict[str, Any]], ground: _Ground, trace: Path) -> None:
    """Per kind window: p50/p99 of each of :data:`STAGES` (ms), from the gateway's trace
    joined to gcs1's send and the monitor's arrival times on the setpoint's timestamp."""
    from skyseal.bridge_ros2 import read_trace  # noqa: PLC0415 - heavy import, on first use

    try:
        traced = {int(r["stamp_us"]): r for r in read_trace(trace)
                  if r["route"] == "setpoint" and r["sender"] == "gcs1"}
    except (OSError, ValueError) as exc:
        for row in rows:
            row["stages"] = {"error": str(exc)}
        return
    with ground.lock:
        sent, arrived = dict(ground.sent), dict(ground.arrived)
    for row in rows:
        t0, t1 = row["window"]
        times: dict[str, list[float]] = {name: [] for name, _, _ in STAGES}
        n = 0
        for ts, at in sent.items():
            r = traced.get(ts)
            if not t0 <= at < t1 or r is None:
                continue
            n += 1
            point = {**r, "sent": at, "arrived": arrived.get(ts, math.nan)}
            for name, a, b in STAGES:
                d = (float(point[b]) - float(point[a])) * 1000
                if not math.isnan(d):
                    times[name].append(d)
        row["stages"] = {"traced": n, **{name: {"p50_ms": pct(v, 50), "p99_ms": pct(v, 99)}
                                          for name, v in times.items()}}


def goals_missed(report: dict[str, Any]) -> list[str]:
    """The goals (module docstring) each kind misses, one line each."""
    missed: list[str] = []
    rows = report.get("kinds", [])
    for row in rows:
        k = row["kind"]
        if not row["delivery_pct"] >= GOALS["delivery_pct"]:
            missed.append(f"{k}: delivery {row['delivery_pct']:.2f} % < {GOALS['delivery_pct']} %")
        if not row["p99_ms"] <= GOALS["p99_ms"]:
            missed.append(f"{k}: p99 {row['p99_ms']:.2f} ms > {GOALS['p99_ms']} ms")
        if row["left_offboard"]:
            missed.append(f"{k}: the vehicle left offboard")
        rss = row["rss_mb"]
        if not rss["after"] - rss["before"] <= GOALS["rss_back_mb"]:
            missed.append(f"{k}: RSS {rss['after'] - rss['before']:.1f} MB above its value "
                          "before")
    if report.get("foreign_at_fmu_in"):
        missed.append(f"{report['foreign_at_fmu_in']} attacker setpoints reached /fmu/in")
    return missed


def format_flood(report: dict[str, Any]) -> str:
    """The table printed at the end of the bench."""
    def num(v: object, fmt: str) -> str:
        return format(v, fmt) if isinstance(v, int | float) and not (
            isinstance(v, float) and math.isnan(v)) else "n/a"

    lines = ["", f"skyseal bench flood: {report['rate_hz']:.0f} Hz setpoints via router -> "
             f"gateway -> /fmu/in, {report['seconds_per_kind']:.0f} s per kind "
             f"(load {report['load_avg_start']:.2f} -> {report.get('load_avg_end', math.nan):.2f})",
             "", f"  {'kind':<14}{'attack/s':>9}{'delivery':>10}{'p50 ms':>8}{'p99 ms':>8}"
             f"{'offboard':>9}{'gw CPU':>8}{'RSS MB before/peak/after':>27}  top rejections"]
    for r in report.get("kinds", []):
        rss = r["rss_mb"]
        top = ", ".join(f"{k} {v}" for k, v in sorted(r["rejected"].items(),
                                                       key=lambda kv: -kv[1])[:3])
        lines.append(
            f"  {r['kind']:<14}{num(r['attack_rate'], '.0f'):>9}"
            f"{num(r['delivery_pct'], '.2f'):>9}%{num(r['p50_ms'], '.2f'):>8}"
            f"{num(r['p99_ms'], '.2f'):>8}{'LEFT' if r['left_offboard'] else 'kept':>9}"
            f"{num(r['gateway_cpu_pct'], '.0f'):>7}%"
            f"{num(rss['before'], '.0f'):>11}/{num(rss['peak'], '.0f')}/{num(rss['after'], '.0f')}"
            f"  {top}")
    names: list[str] = []
    for r in report.get("kinds", []):
        names += [n for n in r.get("cpu_pct", {}) if n not in names]
    if names:
        lines += ["", "  CPU by process in each window (% of one core; the machine has "
                  f"{os.cpu_count()} cores):",
                  "  " + f"{'kind':<14}" + "".join(f"{n[:12]:>13}" for n in names)
                  + f"{'total':>9}"]
        for r in report.get("kinds", []):
            cpu = r.get("cpu_pct", {})
            lines.append("  " + f"{r['kind']:<14}"
                         + "".join(f"{num(cpu.get(n), '.0f'):>13}" for n in names)
                         + f"{num(sum(cpu.values()), '.0f'):>9}")
    staged = [r for r in report.get("kinds", []) if "traced" in r.get("stages", {})]
    if staged:
        lines += ["", "  where a setpoint's time went, per stage (p50/p99 ms; one-way, one clock; "
                  "the gateway's trace):",
                  "  " + f"{'kind':<14}" + "".join(f"{n:>19}" for n, _, _ in STAGES)]
        for r in staged:
            st = r["stages"]
            lines.append("  " + f"{r['kind']:<14}" + "".join(
                f"{num(st[n]['p50_ms'], '.2f') + '/' + num(st[n]['p99_ms'], '.2f'):>19}"
                for n, _, _ in STAGES))
    missed = goals_missed(report)
    lines += ["", "  goals (>= 99 % delivery, p99 <= 20 ms, offboard kept, RSS back within "
              "10 MB): " + ("met" if not missed else "MISSED"), *[f"    {m}" for m in missed],
              "", f"  report {report['out']}/report.json"]
    return "\n".join(lines)
