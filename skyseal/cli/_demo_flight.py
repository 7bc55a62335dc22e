"""The full ``skyseal demo``: a sealed flight under attack, in separate processes.

Provisioned in a temporary keystore: an authority; the ground station
``gcs1``; the drone ``uav1`` (and ``uav2``, to whom a mis-addressed capture
belongs); an ``insider`` with a valid certificate but no grant on the command
key expressions; and an outsider whose keys nobody certified.

Processes: a Zenoh router (``skyseal router``), the fleet's key service
(``skyseal keyservice``: certificates, policy and revocations, which every
node follows), the drone's gateway (``skyseal gateway``) and the simulated
PX4 vehicle (``skyseal sim``), each its own OS process; the ground station,
the attackers and a ROS 2 monitor of the drone's ``/fmu/in`` topics run in
this one.

The links are hardened as ``skyseal keys zenoh-config`` makes them: mutual TLS
with link certificates of the fleet authority and the router's default-deny
access control generated from the grants. An outsider without a link
certificate is refused at the handshake (the demo tries, and counts it). The
attackers then take the strongest position the threat model gives them: they
control a router on the path (here a link called ``relay`` whose access rule
lets it read and inject every ``fleet/**`` sample, as a compromised router
can), so every attack reaches the gateway and meets the envelope's checks.

The ground station arms the vehicle, switches it to offboard and flies a
square at 50 Hz while the attackers inject forged, replayed (at once and 3 s
late), tampered, re-addressed, mis-addressed, unauthorized and malformed
samples. Every setpoint the ground station sends carries a unique timestamp,
so the monitor can tell each message that reached ``/fmu/in`` as legitimate
or not: an attack *accepted* is any message there that the ground station did
not send.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skyseal.cli._demo_baseline import TOPIC as BASELINE_TOPIC

__all__ = ["FlightDemo", "run_flight_demo"]

UAV = "uav1"
CMD = f"fleet/{UAV}/cmd"
TEL = f"fleet/{UAV}/telemetry"
SETPOINT_KE = f"{CMD}/trajectory_setpoint"
COMMAND_KE = f"{CMD}/vehicle_command"
ODOM_KE = f"{TEL}/vehicle_odometry"
STATUS_KE = f"{TEL}/vehicle_status"
MARKER_X = 666.0  # attackers' setpoints fly here; legit ones never do
RELAY = "relay"  # the attackers' foothold: a compromised router's link (module docstring)
KEYSERVICE = "keyservice"  # the key service's link: certificates, policy and CRL to every node

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**", "@skyseal/alerts/${name}/**", "@skyseal/metrics/${name}/**"]
subscribe = ["fleet/*/telemetry/**", "@skyseal/alerts/**", "@skyseal/metrics/**"]

[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]
publish = ["fleet/${name}/telemetry/**", "@skyseal/alerts/${name}/**",
           "@skyseal/metrics/${name}/**"]

[[grant]]
role = "observer"
subscribe = ["fleet/*/telemetry/**"]
"""

ATTACKS: dict[str, str] = {
    # kind -> the rejection reason the gateway must give it
    "replay_immediate": "replayed",
    "replay_delayed": "stale",
    "tampered": "bad_signature",
    "forged_signature": "bad_signature",
    "keyexpr_swap": "wrong_keyexpr",
    "wrong_recipient": "wrong_recipient",
    "insider_unauthorized": "not_authorized",
    "outsider": "unknown_sender",
    "junk": "malformed",
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _now_us() -> int:
    return time.time_ns() // 1000


@dataclass
class _Proc:
    name: str
    popen: subprocess.Popen[str]
    log: Path

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        return self.popen.returncode


def _start(name: str, argv: list[str], ready: str, log: Path, env: dict[str, str], *,
           timeout: float = 60.0) -> _Proc:
    """Start a process, wait for a stdout line matching ``ready``."""
    logf = log.open("w", encoding="utf-8")
    # argv is this interpreter running skyseal itself, built here: no untrusted input
    popen = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=logf, text=True,  # noqa: S603
                             env=env)
    proc = _Proc(name, popen, log)
    assert popen.stdout is not None
    deadline = time.monotonic() + timeout
    pattern = re.compile(ready)
    lines: list[str] = []
    ready_event = threading.Event()

    def pump() -> None:
        assert popen.stdout is not None
        for line in popen.stdout:
            logf.write(line)
            logf.flush()
            if not ready_event.is_set():
                lines.append(line)
                if pattern.search(line):
                    ready_event.set()
        logf.close()

    threading.Thread(target=pump, name=f"demo-log-{name}", daemon=True).start()
    while not ready_event.wait(0.1):
        if popen.poll() is not None or time.monotonic() > deadline:
            proc.stop()
            tail = log.read_text(encoding="utf-8", errors="replace")[-800:]
            raise RuntimeError(f"{name} did not start (see {log}):\n{tail}")
    return proc


def commanded(t: float) -> tuple[float, float, float]:
    """The mission: climb to 5 m, then fly an 8 m square at 2 m/s, NED metres."""
    alt = -5.0
    if t < 4.0:
        return (0.0, 0.0, alt)
    side, speed = 8.0, 2.0
    leg = side / speed
    s = (t - 4.0) % (4 * leg)
    i, f = int(s // leg), (s % leg) / leg
    corners = [(0.0, 0.0), (side, 0.0), (side, side), (0.0, side), (0.0, 0.0)]
    (x0, y0), (x1, y1) = corners[i], corners[i + 1]
    return (x0 + (x1 - x0) * f, y0 + (y1 - y0) * f, alt)


@dataclass
class FlightDemo:
    """Options of one flight demo."""

    duration: float = 30.0
    out: Path | None = None
    mavlink: bool = False
    rate_hz: float = 50.0
    progress: Callable[[str], None] = field(default=lambda m: print(m, file=sys.stderr))


@contextlib.contextmanager
def _processes(procs: list[_Proc]) -> Iterator[list[_Proc]]:
    try:
        yield procs
    finally:
        for p in reversed(procs):
            p.stop()


def run_flight_demo(opts: FlightDemo) -> dict[str, Any]:
    """Run the demo; returns the JSON report (also written to ``out/report.json``)."""
    out = opts.out or Path(tempfile.mkdtemp(prefix="skyseal-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    return _Flight(opts, out).run()


class _Flight:
    """One run of the flight demo (state shared by the ground, attackers and monitor)."""

    def __init__(self, opts: FlightDemo, out: Path) -> None:
        self.opts = opts
        self.out = out
        self.say = opts.progress
        self.domain = 40 + random.randrange(150)  # noqa: S311 - an isolation id, not a secret
        self.zport = _free_port()
        self.endpoint = f"tls/127.0.0.1:{self.zport}"
        self.link_refused = 0  # connection attempts without a link certificate, refused
        self.lock = threading.Lock()
        self.legit_sent: dict[int, float] = {}  # setpoint timestamp -> sent at (wall s)
        self.legit_cmds: set[int] = set()
        self.arrived: dict[int, float] = {}  # legit timestamp -> arrival at /fmu/in (wall s)
        self.baseline_ms: list[float] = []  # plain rclpy setpoints: stamp -> monitor, ms
        self.flying_window = (math.inf, -math.inf)  # wall s: the mission's setpoint stream
        self.foreign: list[dict[str, Any]] = []  # messages at /fmu/in nobody legit sent
        self.captures: list[tuple[float, str, bytes]] = []  # (time, keyexpr, bytes)
        self.attempts: dict[str, int] = dict.fromkeys(ATTACKS, 0)
        self.attack_times: list[tuple[float, str]] = []
        self.flown: list[tuple[float, float, float, float]] = []  # wall time, x, y, z
        self.cmd_path: list[tuple[float, float, float, float]] = []
        self.status: list[tuple[float, int, int]] = []  # wall time, nav_state, arming_state
        self.gateway_metrics: dict[str, Any] = {}
        self.stop_attacks = threading.Event()
        self.t0 = 0.0
        self.warmup = 0

    # --- provisioning -------------------------------------------------------------

    def provision(self) -> None:
        from skyseal.keyring import (  # noqa: PLC0415
            Authority,
            Keystore,
            NodeIdentity,
            parse_grants,
        )

        self.ks_dir = self.out / "keys"
        ks = Keystore(self.ks_dir)
        authority = Authority.create()
        # Opted out on purpose: a throwaway authority for this one run, in the run's own
        # directory next to the (equally unprotected) demo node keys; the key service process
        # loads it with nobody there to type a passphrase. A real fleet's authority is
        # passphrase-protected (skyseal keys init-authority).
        ks.create_authority(authority, unprotected=True)
        self.identities = {}
        for name, role in (("gcs1", "gcs"), (UAV, "uav"), ("uav2", "uav"),
                           ("insider", "observer")):
            ident = NodeIdentity.generate(name, role=role)
            ks.create_node(ident)
            cert, _ = ks.issue(authority, ident.request(), role=role)
            ks.install_certificate(cert)
            self.identities[name] = ident.with_certificate(cert)
        grants = parse_grants(GRANTS)
        ks.publish_policy(authority, grants)
        self.outsider = NodeIdentity.generate("mallory", role="gcs")  # certified by nobody
        self.keystore = ks
        self.zenoh_dir = _link_configs(authority, grants, self.out / "zenoh", self.endpoint)
        self.say(f"demo: fleet provisioned in {self.ks_dir} (authority, gcs1, uav1, uav2, "
                 "insider; outsider uncertified); mTLS link certificates and the router's "
                 f"default-deny access control in {self.zenoh_dir}")

    def gateway_toml(self) -> Path:
        from skyseal.bridge_ros2 import message_type  # noqa: PLC0415

        del message_type
        path = self.out / "gateway.toml"
        template = _GATEWAY_MAVLINK_TOML if self.opts.mavlink else _GATEWAY_TOML
        path.write_text(template.format(
            keystore=self.ks_dir, node=UAV, endpoint=self.endpoint, domain=self.domain,
            zenoh=self.zenoh_dir,
            setpoint=SETPOINT_KE, command=COMMAND_KE, odom=ODOM_KE, status=STATUS_KE,
            url=f"udpout:127.0.0.1:{getattr(self, 'mav_port', 0)}",
            key=getattr(self, "mav_key", ""),
        ), encoding="utf-8")
        return path

    # --- run ----------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        self.provision()
        env = dict(os.environ)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env["PYTHONUNBUFFERED"] = "1"
        py = [sys.executable, "-m", "skyseal"]
        logs = self.out / "logs"
        logs.mkdir(exist_ok=True)
        procs: list[_Proc] = []
        with _processes(procs):
            procs.append(_start("router", [*py, "router", "--config",
                                           str(self.zenoh_dir / "router.json5")],
                                r"listening on", logs / "router.log", env))
            self.say(f"demo: router on {self.endpoint} (mutual TLS, default-deny access "
                     "control)")
            procs.append(_start("keyservice", [
                *py, "keyservice", "--keystore", str(self.ks_dir), "--config",
                str(self.zenoh_dir / f"{KEYSERVICE}.toml")], r"ready", logs / "keyservice.log",
                env))
            self.say("demo: key service up (certificates, policy and revocations for every "
                     "node)")
            if self.opts.mavlink:
                self.mav_port = _free_udp_port()
                # as `skyseal keys mavlink-key uav1` makes it (gateway and vehicle share it)
                self.mav_key = self.keystore.create_mavlink_key(UAV)
                sim_argv = ["--mavlink", f"udpin:127.0.0.1:{self.mav_port}",
                            "--mavlink-key-file", str(self.mav_key)]
                where = f"MAVLink face on udp 127.0.0.1:{self.mav_port}, signing required"
            else:
                sim_argv = _SIM_ARGS(self.domain)
                where = f"ROS 2 domain {self.domain}"
            self.sim_log = logs / "sim.log"
            procs.append(_start("sim", [*py, "sim", *sim_argv], _SIM_READY, self.sim_log, env))
            self.say(f"demo: simulated PX4 vehicle ({where})")
            procs.append(_start("gateway", [*py, "gateway", "--config", str(self.gateway_toml())],
                                r"ready", logs / "gateway.log", env))
            if not self.opts.mavlink:
                procs.append(_start("baseline", [
                    sys.executable, "-m", "skyseal.cli._demo_baseline",
                    "--domain-id", str(self.domain), "--rate-hz", str(self.opts.rate_hz)],
                    r"ready", logs / "baseline.log", env))
                self.say("demo: plain rclpy baseline publisher up (for the added latency)")
            self.say("demo: gateway up (Zenoh -> verify -> "
                     + ("signed MAVLink 2)" if self.opts.mavlink else "ROS 2 /fmu/in)"))
            self.fly()
        return self.report()

    def fly(self) -> None:
        from skyseal.transport import SecureNode, Session, SessionConfig  # noqa: PLC0415

        monitor: Any = contextlib.nullcontext() if self.opts.mavlink else _Monitor(self)
        self.try_outsider_link()
        ground_link = SessionConfig.from_file(self.zenoh_dir / "gcs1.toml")
        relay_link = SessionConfig.from_file(self.zenoh_dir / f"{RELAY}.toml")
        with monitor, Session(ground_link) as sess, Session(relay_link) as relay:
            trust, policies = self.keystore.trust(), self.keystore.policies()
            from skyseal.keyring import PolicyAuthorizer  # noqa: PLC0415

            with SecureNode(sess, self.identities["gcs1"], trust, PolicyAuthorizer(policies),
                            policies=policies) as ground:
                self.ground_loop(ground, relay)

    def try_outsider_link(self) -> None:
        """An outsider without a link certificate tries the router: mutual TLS refuses it."""
        from skyseal.transport import (  # noqa: PLC0415
            ConnectError,
            Session,
            SessionConfig,
            TlsConfig,
        )

        tls = TlsConfig(root_ca=self.zenoh_dir / "authority.pem", mtls=False)
        for _ in range(3):
            try:
                with Session(SessionConfig(mode="client", connect=(self.endpoint,), tls=tls)):
                    pass
            except ConnectError:
                self.link_refused += 1
        self.say(f"demo: an outsider without a link certificate tried the router "
                 f"{3} times: refused {self.link_refused}")

    def ground_loop(self, ground: Any, relay: Any) -> None:
        from skyseal.bridge_ros2 import from_data, message_type  # noqa: PLC0415

        sp_type = message_type("px4_msgs/msg/TrajectorySetpoint")
        cmd_type = message_type("px4_msgs/msg/VehicleCommand")
        sp_pub = ground.publisher(SETPOINT_KE, content_type=sp_type.content_type, block=True)
        cmd_pub = ground.publisher(COMMAND_KE, content_type=cmd_type.content_type, block=True)
        ground.subscriber(ODOM_KE, self.on_odometry)
        ground.subscriber(STATUS_KE, self.on_status)
        ground.subscriber("@skyseal/metrics/uav1/**", self.on_metrics)
        spy = relay.subscribe(f"{CMD}/**", self.on_capture)  # the attacker's capture
        attackers = _Attackers(self)
        period = 1.0 / self.opts.rate_hz
        last_ts = self.link_check(sp_pub, sp_type, from_data)
        self.t0 = time.time()
        self.flying_window = (self.t0, self.t0 + self.opts.duration)
        next_at = time.monotonic()
        last_cmd = -10.0
        end = self.opts.duration
        self.say(f"demo: flying {end:.0f} s at {self.opts.rate_hz:.0f} Hz, attackers active")
        last_progress = -10.0
        with attackers:
            while (t := time.time() - self.t0) < end:
                x, y, z = commanded(t)
                ts = max(_now_us(), last_ts + 1)
                last_ts = ts
                msg = from_data(sp_type, {"timestamp": ts, "position": [x, y, z],
                                          "velocity": [math.nan] * 3,
                                          "acceleration": [math.nan] * 3,
                                          "jerk": [math.nan] * 3, "yaw": 0.0,
                                          "yawspeed": math.nan})
                with self.lock:
                    self.legit_sent[ts] = time.time()
                    self.cmd_path.append((t, x, y, z))
                sp_pub.put(sp_type.serialize(msg))
                # a setpoint stream first, then offboard + arm, re-sent each second (like a
                # ground station waiting for its acknowledgement) until the vehicle reports both
                if t > 1.0 and t - last_cmd >= 1.0 and not self.flying():
                    last_cmd = t
                    for command, p1, p2 in ((176, 1.0, 6.0), (400, 1.0, 0.0)):
                        cts = max(_now_us(), last_ts + 1)
                        last_ts = cts
                        vc = from_data(cmd_type, {
                            "timestamp": cts, "command": command, "param1": p1, "param2": p2,
                            "target_system": 1, "target_component": 1, "source_system": 255,
                            "source_component": 190, "from_external": True})
                        with self.lock:
                            self.legit_cmds.add(cts)
                            self.legit_sent[cts] = time.time()
                        cmd_pub.put(cmd_type.serialize(vc))
                if t - last_progress >= 5.0:
                    last_progress = t
                    self.say(self.progress_line(t))
                next_at += period
                time.sleep(max(0.0, next_at - time.monotonic()))
        self.say("demo: setpoints stopped; the vehicle's offboard-loss failsafe takes over")
        time.sleep(2.5)  # let in-flight samples land, the failsafe show and metrics arrive
        spy.close()

    def link_check(self, sp_pub: Any, sp_type: Any, from_data: Any) -> int:
        """Send ground-level setpoints until one reaches /fmu/in (routes and DDS discovery
        formed), as a ground station checks its link before a mission. Not counted."""
        deadline = time.monotonic() + 30.0
        ts = 0
        probes: set[int] = set()
        while time.monotonic() < deadline:
            ts = max(_now_us(), ts + 1)
            msg = from_data(sp_type, {"timestamp": ts, "position": [0.0, 0.0, 0.0],
                                      "velocity": [math.nan] * 3, "yaw": 0.0})
            probes.add(ts)
            with self.lock:
                self.legit_sent[ts] = time.time()
            sp_pub.put(sp_type.serialize(msg))
            time.sleep(0.1)
            with self.lock:
                if probes & self.arrived.keys() or (self.opts.mavlink and self.gateway_sent()):
                    break
        else:
            raise RuntimeError("no setpoint reached the vehicle's /fmu/in within 30 s")
        time.sleep(0.3)  # stragglers of the check land before counting starts
        with self.lock:
            self.warmup = len(probes)
            if not self.opts.mavlink:  # over MAVLink the gateway's counters include them
                for p in probes:
                    self.legit_sent.pop(p, None)
                    self.arrived.pop(p, None)
        self.say(f"demo: link up after {len(probes)} probe setpoint(s)")
        return ts

    def gateway_sent(self) -> int:
        """Setpoints the gateway accepted and handed on (from its signed metrics). Lock held."""
        doc = self.gateway_metrics.get(f"@skyseal/metrics/{UAV}/gateway", {})
        route = doc.get("routes", {}).get("setpoint", {})
        return int(route.get("accepted", 0)) + int(route.get("clamped", 0))

    def mission_time(self, rows: list[Any]) -> list[Any]:
        """Rows with wall time turned into seconds since the mission started."""
        return [(r[0] - self.t0, *r[1:]) for r in rows]

    def flying(self) -> bool:
        """The vehicle reported itself armed (arming_state 2) in offboard (nav_state 14)."""
        if self.opts.mavlink:  # no ROS telemetry: the vehicle's status lines say it
            text = self.sim_log.read_text(encoding="utf-8", errors="replace")
            return " armed OFFBOARD" in text
        with self.lock:
            return bool(self.status) and self.status[-1][1] == 14 and self.status[-1][2] == 2

    def progress_line(self, t: float) -> str:
        with self.lock:
            sent = len(self.legit_sent)
            got = len(self.arrived)
            attacks = sum(self.attempts.values())
            bad = len(self.foreign)
            pos = self.flown[-1][1:] if self.flown else (math.nan, math.nan, math.nan)
        return (f"demo: t={t:5.1f}s legit {got}/{sent} delivered, attacks {attacks} "
                f"(accepted {bad}), vehicle at ({pos[0]:.1f}, {pos[1]:.1f}, {pos[2]:.1f})")

    # --- callbacks (SecureNode worker / Zenoh threads: short, no blocking) ---------

    def on_capture(self, keyexpr: str, data: bytes) -> None:
        with self.lock:
            self.captures.append((time.time(), keyexpr, data))
            del self.captures[:-400]

    def on_odometry(self, m: Any) -> None:
        from skyseal.bridge_ros2 import message_type  # noqa: PLC0415

        odo = message_type("px4_msgs/msg/VehicleOdometry").deserialize(m.payload)
        with self.lock:
            self.flown.append((time.time(), float(odo.position[0]),
                               float(odo.position[1]), float(odo.position[2])))

    def on_status(self, m: Any) -> None:
        from skyseal.bridge_ros2 import message_type  # noqa: PLC0415

        st = message_type("px4_msgs/msg/VehicleStatus").deserialize(m.payload)
        with self.lock:
            self.status.append((time.time(), int(st.nav_state), int(st.arming_state)))

    def on_metrics(self, m: Any) -> None:
        try:
            doc = json.loads(m.payload)
        except ValueError:
            return
        with self.lock:
            self.gateway_metrics[m.keyexpr] = doc

    # --- report -------------------------------------------------------------------

    def report(self) -> dict[str, Any]:
        with self.lock:
            sent = len(self.legit_sent)
            delivered = len(self.arrived)
            lat = sorted((self.arrived[ts] - self.legit_sent[ts]) * 1000 for ts in self.arrived)
            # added latency: setpoints only, like the baseline (commands are few and late)
            sp_lat = sorted((self.arrived[ts] - self.legit_sent[ts]) * 1000
                            for ts in self.arrived if ts not in self.legit_cmds)
            base = sorted(self.baseline_ms)
            gateway_doc = self.gateway_metrics.get(f"@skyseal/metrics/{UAV}/gateway", {})
            # the gateway's document (every second) carries its node's counters too; the
            # node's own metrics document comes only every 5 s
            rejected = _rejections(gateway_doc.get("transport")
                                   or self.gateway_metrics.get(f"@skyseal/metrics/{UAV}", {}))
            flown = self.mission_time(self.flown)
            status = self.mission_time(self.status)
            errors = _tracking(self.cmd_path, flown)

        def pct(q: float, xs: list[float] = lat) -> float | None:
            return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else None

        def minus(a: float | None, b: float | None) -> float | None:
            return None if a is None or b is None else a - b

        with self.lock:
            missing = sorted(round(at - self.t0, 3) for ts, at in self.legit_sent.items()
                             if ts not in self.arrived)
            attempts = dict(self.attempts)
        expected: dict[str, int] = {}
        for kind, n in attempts.items():
            expected[ATTACKS[kind]] = expected.get(ATTACKS[kind], 0) + n
        unexpected = {r: n - expected.get(r, 0) for r, n in rejected.items()
                      if n > expected.get(r, 0)}
        face = "ros2"
        accepted_attacks = len(self.foreign)
        flew: bool | None = None
        if self.opts.mavlink:
            face = "mavlink"
            with self.lock:
                routes = gateway_doc.get("routes", {})
                handed = sum(int(routes.get(n, {}).get(k, 0)) for n in ("setpoint", "command")
                             for k in ("accepted", "clamped"))
                # every envelope the gateway let through to MAVLink; more than we sent
                # would be an attack that got through
                delivered = min(handed, sent)
                accepted_attacks = max(0, handed - sent)
                missing = []
            text = self.sim_log.read_text(encoding="utf-8", errors="replace")
            flew = " armed OFFBOARD" in text
            errors = {"mean": None, "max": None, "samples": 0}
            status = []
        report: dict[str, Any] = {
            "face": face,
            "duration_s": self.opts.duration,
            "link_check_setpoints": self.warmup,
            "legit_sent": sent,
            "legit_delivered": delivered,
            "legit_rejected": sent - delivered,
            "legit_missing_at_s": missing[:20],
            "rejections_beyond_attacks": unexpected,
            "attack_attempts": dict(self.attempts),
            "attacks_total": sum(self.attempts.values()),
            "attacks_accepted": accepted_attacks,
            # an outsider without a link certificate, refused by mutual TLS (of 3 tries)
            "outsider_links_refused": self.link_refused,
            "vehicle_flew_offboard": flew,
            "accepted_attack_samples": self.foreign[:10],
            "rejected_at_gateway": rejected,
            "gateway_decisions": gateway_doc,
            "latency_ms": {"p50": pct(0.5), "p99": pct(0.99), "max": lat[-1] if lat else None},
            # the same hop into the same monitor from a plain rclpy publisher, same run
            "baseline_latency_ms": {"p50": pct(0.5, base), "p99": pct(0.99, base),
                                    "samples": len(base)},
            # a difference of percentiles (not a percentile of differences): noisy at p99
            "added_latency_ms": {"p50": minus(pct(0.5, sp_lat), pct(0.5, base)),
                                 "p99": minus(pct(0.99, sp_lat), pct(0.99, base)),
                                 "setpoint_p50": pct(0.5, sp_lat),
                                 "setpoint_p99": pct(0.99, sp_lat)},
            "tracking_error_m": errors,
            "failsafe": _failsafe(status, self.opts.duration),
            "vehicle_log": str(getattr(self, "sim_log", "")),
            "out": str(self.out),
        }
        _plot(self, self.out / "flight.png")
        report["plot"] = str(self.out / "flight.png")
        (self.out / "report.json").write_text(json.dumps(report, indent=1), encoding="utf-8")
        return report


def _link_configs(authority: Any, grants: Any, out: Path, endpoint: str) -> Path:
    """mTLS link material and the router's default-deny ACL, as ``keys zenoh-config`` makes
    them, plus the attackers' compromised-router link (module docstring)."""
    from skyseal.keyring import LinkNode, write_zenoh_configs  # noqa: PLC0415

    nodes = [LinkNode("gcs1", "gcs"), LinkNode(UAV, "uav"), LinkNode(RELAY, "relay"),
             LinkNode(KEYSERVICE, "keyservice")]
    written = write_zenoh_configs(authority, out=out, router_listen=[endpoint], nodes=nodes,
                                  grants=grants)
    path = written.router_config
    header, _, body = path.read_text(encoding="utf-8").partition("\n")
    doc = json.loads(body)
    acl = doc["access_control"]
    acl["rules"].append({"id": "compromised-router", "messages": ["put", "declare_subscriber"],
                         "flows": ["ingress", "egress"], "permission": "allow",
                         "key_exprs": ["fleet/**"]})
    for policy in acl["policies"]:
        if policy["id"] == f"node/{RELAY}":
            policy["rules"].append("compromised-router")
    path.write_text(header + "\n// skyseal demo: + the attackers' compromised-router rule\n"
                    + json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return written.directory


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:12]



# --- the monitor: what reaches the vehicle's /fmu/in topics --------------------------


class _Monitor:
    """A ROS 2 node on the drone's domain watching /fmu/in; classifies every message."""

    def __init__(self, flight: _Flight) -> None:
        self.f = flight
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()

    def __enter__(self) -> _Monitor:
        self._thread = threading.Thread(target=self._spin, name="demo-monitor", daemon=True)
        self._thread.start()
        if not self._ready.wait(30):
            raise RuntimeError("the ROS 2 monitor did not start")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)

    def _spin(self) -> None:
        import importlib  # noqa: PLC0415

        from px4_msgs.msg import TrajectorySetpoint, VehicleCommand  # noqa: PLC0415

        # rclpy's stubs are partial: keep it Any-typed inside this adapter
        rclpy: Any = importlib.import_module("rclpy")
        qos_mod: Any = importlib.import_module("rclpy.qos")
        executors: Any = importlib.import_module("rclpy.executors")
        DurabilityPolicy, HistoryPolicy = qos_mod.DurabilityPolicy, qos_mod.HistoryPolicy  # noqa: N806
        QoSProfile, ReliabilityPolicy = qos_mod.QoSProfile, qos_mod.ReliabilityPolicy  # noqa: N806
        SingleThreadedExecutor = executors.SingleThreadedExecutor  # noqa: N806

        from skyseal.flight import confine_dds, confinement_check  # noqa: PLC0415

        confine_dds()  # the drone's DDS stays on this host, the monitor's participant too
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=self.f.domain)
        with confinement_check("the demo's ROS 2 monitor"):
            node = rclpy.create_node("skyseal_demo_monitor", context=ctx)
        try:
            qos = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE,
                             history=HistoryPolicy.KEEP_LAST, depth=50)
            node.create_subscription(TrajectorySetpoint, "/fmu/in/trajectory_setpoint",
                                     lambda m: self._seen("setpoint", m), qos)
            node.create_subscription(VehicleCommand, "/fmu/in/vehicle_command",
                                     lambda m: self._seen("command", m), qos)
            node.create_subscription(TrajectorySetpoint, BASELINE_TOPIC, self._baseline, qos)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            self._ready.set()
            while not self._stop.is_set():
                ex.spin_once(timeout_sec=0.05)
        finally:
            node.destroy_node()
            rclpy.shutdown(context=ctx)

    def _baseline(self, msg: Any) -> None:
        """A plain rclpy setpoint: its one-way latency, while the mission flies."""
        now = time.time()
        start, end = self.f.flying_window
        if start <= now <= end:
            with self.f.lock:
                self.f.baseline_ms.append((now - int(msg.timestamp) / 1e6) * 1000)

    def _seen(self, kind: str, msg: Any) -> None:
        ts = int(msg.timestamp)
        now = time.time()
        with self.f.lock:
            if ts in self.f.legit_sent:
                self.f.arrived.setdefault(ts, now)
            else:
                x = float(msg.position[0]) if kind == "setpoint" else math.nan
                self.f.foreign.append({"kind": kind, "timestamp": ts, "x": x,
                                       "t": round(now - self.f.t0, 3)})


# --- the attackers --------------------------------------------------------------------


class _Attackers:
    """Radio-link attackers, an insider and an outsider, cycling through every attack."""

    def __init__(self, flight: _Flight) -> None:
        self.f = flight
        self._thread = threading.Thread(target=self._run, name="demo-attackers", daemon=True)

    def __enter__(self) -> _Attackers:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.f.stop_attacks.set()
        self._thread.join(10)

    def _run(self) -> None:
        from skyseal.bridge_ros2 import from_data, message_type  # noqa: PLC0415
        from skyseal.crypto import Sender  # noqa: PLC0415
        from skyseal.transport import Session, SessionConfig  # noqa: PLC0415

        f = self.f
        sp_type = message_type("px4_msgs/msg/TrajectorySetpoint")
        uav1_key = f.identities[UAV].peer().encryption_key
        uav2_key = f.identities["uav2"].peer().encryption_key
        assert uav1_key is not None
        assert uav2_key is not None
        self.ct = sp_type.content_type

        def evil() -> bytes:
            msg = from_data(sp_type, {"timestamp": _now_us() + 7, "position":
                                      [MARKER_X, MARKER_X, -50.0], "yaw": 0.0})
            return sp_type.serialize(msg)

        self.evil = evil
        clock = _now_us
        self.senders = {
            "insider_unauthorized": Sender(f.identities["insider"].signing_key, clock=clock,
                                           recipients=[uav1_key]),
            "outsider": Sender(f.outsider.signing_key, clock=clock, recipients=[uav1_key]),
            # gcs1's genuine envelope, but sealed for uav2: a capture from another drone's link
            "wrong_recipient": Sender(f.identities["gcs1"].signing_key, clock=clock,
                                      recipients=[uav2_key]),
        }
        # Genuine gcs1 envelopes for uav1 that the attacker intercepted on the radio link
        # before they arrived (a man in the middle): the drone has not seen them, so a
        # modified copy meets the signature check rather than the replay window.
        self.intercepted = Sender(f.identities["gcs1"].signing_key, clock=clock,
                                  recipients=[uav1_key])
        # the attackers' own link: a compromised router on the path (module docstring)
        with Session(SessionConfig.from_file(f.zenoh_dir / f"{RELAY}.toml")) as radio:
            pubs = {"sp": radio.publisher(SETPOINT_KE, block=True),
                    "cmd": radio.publisher(COMMAND_KE, block=True)}
            kinds = list(ATTACKS)
            i = 0
            f.stop_attacks.wait(2.0)  # let the legit stream start
            while not f.stop_attacks.wait(0.12):
                kind = kinds[i % len(kinds)]
                i += 1
                data, target = self._craft(kind)
                if data is None:
                    continue
                pubs[target].put(data)
                with f.lock:
                    f.attempts[kind] += 1
                    f.attack_times.append((time.time() - f.t0, kind))

    def intercept(self) -> bytes:
        """A genuine gcs1 setpoint envelope that never reached the drone."""
        return bytes(self.intercepted.seal(self.evil(), keyexpr=SETPOINT_KE,
                                           content_type=self.ct))

    def _craft(self, kind: str) -> tuple[bytes | None, str]:
        """The bytes of one attack of ``kind`` and which key expression they go to."""
        from skyseal.crypto._codec import SIG_LABEL  # noqa: PLC0415

        f = self.f
        now = time.time()
        with f.lock:
            caps = [c for c in f.captures if c[1] == SETPOINT_KE]
        fresh = caps[-1][2] if caps else None
        data: bytes | None = None
        target = "sp"
        if kind in self.senders:
            data = self.senders[kind].seal(self.evil(), keyexpr=SETPOINT_KE, content_type=self.ct)
        elif kind == "junk":
            data = os.urandom(random.randrange(1, 400))  # noqa: S311 - junk, not a secret
        elif fresh is None:
            data = None
        elif kind == "replay_immediate":
            data = fresh
        elif kind == "replay_delayed":
            old = [c for c in caps if now - c[0] > 3.0]
            data = old[-1][2] if old else None
        elif kind == "tampered":
            caught = self.intercept()
            i = len(caught) - 64 - 20
            data = caught[:i] + bytes([caught[i] ^ 0x10]) + caught[i + 1:]
        elif kind == "forged_signature":
            body = self.intercept()[:-64]
            data = body + f.outsider.signing_key.sign(SIG_LABEL + hashlib.sha256(body).digest())
        elif kind == "keyexpr_swap":
            data, target = fresh, "cmd"  # a setpoint capture replayed as a vehicle command
        return data, target


# --- evaluation -------------------------------------------------------------------------


def _rejections(metrics: dict[str, Any]) -> dict[str, int]:
    rejected = metrics.get("rejected") or metrics.get("node", {}).get("rejected") or {}
    return {str(k): int(v) for k, v in rejected.items() if int(v)}


def _tracking(cmd: list[tuple[float, float, float, float]],
              flown: list[tuple[float, float, float, float]]) -> dict[str, float | None]:
    """Distance between flown and commanded position after the climb (t > 8 s)."""
    if not cmd or not flown:
        return {"mean": None, "max": None, "samples": 0}
    errs = []
    j = 0
    for t, x, y, z in flown:
        if t < 8.0 or t > cmd[-1][0]:
            continue
        while j + 1 < len(cmd) and cmd[j + 1][0] <= t:
            j += 1
        _, cx, cy, cz = cmd[j]
        errs.append(math.dist((x, y, z), (cx, cy, cz)))
    if not errs:
        return {"mean": None, "max": None, "samples": 0}
    return {"mean": sum(errs) / len(errs), "max": max(errs), "samples": len(errs)}


def _failsafe(status: list[tuple[float, int, int]], end: float) -> dict[str, Any]:
    offboard = [t for t, nav, _ in status if nav == 14 and t >= 0]
    after = [(t, nav) for t, nav, _ in status if t > end and nav != 14]
    return {"offboard_from_s": offboard[0] if offboard else None,
            "left_offboard_after_stop_s": (after[0][0] - end) if after else None,
            "nav_state_after_stop": after[0][1] if after else None}


def _plot(flight: _Flight, path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    with flight.lock:
        cmd = list(flight.cmd_path)
        flown = [f for f in flight.mission_time(flight.flown) if f[0] >= 0]
        attacks = list(flight.attack_times)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    if cmd:
        ax1.plot([c[2] for c in cmd], [c[1] for c in cmd], "--", label="commanded")
    if flown:
        ax1.plot([p[2] for p in flown], [p[1] for p in flown], label="flown")
    ax1.set_xlabel("east (m)")
    ax1.set_ylabel("north (m)")
    ax1.set_title("path (attacker setpoints aimed at (666, 666): never flown)")
    ax1.axis("equal")
    ax1.legend()
    if flown:
        ax2.plot([p[0] for p in flown], [-p[3] for p in flown], label="altitude flown (m)")
    if cmd:
        ax2.plot([c[0] for c in cmd], [-c[3] for c in cmd], "--", label="altitude commanded")
    kinds = sorted({k for _, k in attacks})
    for n, kind in enumerate(kinds):
        ts = [t for t, k in attacks if k == kind]
        ax2.plot(ts, [-1.0 - 0.4 * n] * len(ts), "x", markersize=3, label=f"attack: {kind}")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("altitude (m); attack attempts plotted below 0")
    ax2.set_title("altitude and attack attempts (all rejected)")
    ax2.legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _SIM_ARGS(domain: int) -> list[str]:  # noqa: N802 - a constant-like argv builder
    return ["--domain-id", str(domain)]


_GATEWAY_HEAD = """\
# written by skyseal demo (format: docs/gateway.md)
[node]
keystore = "{keystore}"
name = "{node}"

[session]
mode = "client"
connect = ["{endpoint}"]

[session.tls]                        # from skyseal keys zenoh-config
root_ca = "{zenoh}/authority.pem"
certificate = "{zenoh}/{node}.pem"
private_key = "{zenoh}/{node}.key"

[ros]
domain_id = {domain}

[gateway]
metrics_period_s = 1.0
alerts = true
"""

_SIM_READY = r"ready|running"

_GATEWAY_MAVLINK_TOML = _GATEWAY_HEAD + """
[heartbeat]
enabled = false          # over MAVLink the setpoint stream itself is PX4's proof of life

[[route]]
name = "setpoint"
kind = "mavlink"
direction = "inbound"
keyexpr = "{setpoint}"
type = "px4_msgs/msg/TrajectorySetpoint"
url = "{url}"
signing_key_file = "{key}"
roles = ["gcs"]
suites = ["ed25519"]
rate_limit_hz = 100
rate_limit_burst = 50

[route.safety]
geofence_min = [-50.0, -50.0, -30.0]
geofence_max = [50.0, 50.0, 0.5]
max_speed = 8.0
max_age_ms = 1000
action = "reject"

[[route]]
name = "command"
kind = "mavlink"
direction = "inbound"
keyexpr = "{command}"
type = "px4_msgs/msg/VehicleCommand"
url = "{url}"
signing_key_file = "{key}"
roles = ["gcs"]
rate_limit_hz = 10

[route.allowed_commands]
gcs = ["VEHICLE_CMD_COMPONENT_ARM_DISARM", "VEHICLE_CMD_DO_SET_MODE", "VEHICLE_CMD_NAV_LAND"]
"""

_GATEWAY_TOML = _GATEWAY_HEAD + """
[heartbeat]
rate_hz = 20
timeout_ms = 100

[[route]]
name = "setpoint"
direction = "inbound"
keyexpr = "{setpoint}"
topic = "/fmu/in/trajectory_setpoint"
type = "px4_msgs/msg/TrajectorySetpoint"
roles = ["gcs"]
suites = ["ed25519"]
qos = "px4_in"
# A burst allowance and a 1 s age bound: the demo runs router, gateway, vehicle,
# ground station and attackers on one small machine, where a stalled process
# delivers a burst of late samples; a drone's gateway would use tighter values.
rate_limit_hz = 100
rate_limit_burst = 50

[route.safety]
geofence_min = [-50.0, -50.0, -30.0]
geofence_max = [50.0, 50.0, 0.5]
max_speed = 8.0
max_age_ms = 1000
action = "reject"

[[route]]
name = "command"
direction = "inbound"
keyexpr = "{command}"
topic = "/fmu/in/vehicle_command"
type = "px4_msgs/msg/VehicleCommand"
roles = ["gcs"]
rate_limit_hz = 10

[route.allowed_commands]
gcs = ["VEHICLE_CMD_COMPONENT_ARM_DISARM", "VEHICLE_CMD_DO_SET_MODE", "VEHICLE_CMD_NAV_LAND"]

[[route]]
name = "odometry"
direction = "outbound"
topic = "/fmu/out/vehicle_odometry"
keyexpr = "{odom}"
type = "px4_msgs/msg/VehicleOdometry"
qos = "px4_out"
rate_limit_hz = 20

[[route]]
name = "status"
direction = "outbound"
topic = "/fmu/out/vehicle_status_v1"
keyexpr = "{status}"
type = "px4_msgs/msg/VehicleStatus"
qos = "px4_out"
rate_limit_hz = 5
"""


def format_report(r: dict[str, Any]) -> str:
    """The table printed at the end of the demo."""
    lat, trk, fs = r["latency_ms"], r["tracking_error_m"], r["failsafe"]
    added, base = r["added_latency_ms"], r["baseline_latency_ms"]

    def num(v: object, fmt: str) -> str:
        return format(v, fmt) if isinstance(v, int | float) else "n/a"

    to = "/fmu/in" if r.get("face") != "mavlink" else "MAVLink"
    lines = [
        "",
        "skyseal demo: a sealed flight under attack"
        + (" (MAVLink face, signed MAVLink 2)" if to == "MAVLink" else " (ROS 2 / px4_msgs)"),
        "",
        f"  legitimate commands sent        {r['legit_sent']}",
        f"  delivered to {to:<19}{r['legit_delivered']}",
        f"  not delivered                   {r['legit_rejected']}",
        f"  attack attempts                 {r['attacks_total']}",
        f"  attacks that reached {to:<11}{r['attacks_accepted']}",
        f"  outsider links without a certificate refused by mTLS   "
        f"{r.get('outsider_links_refused', 0)} of 3",
        f"  end-to-end latency (ground -> {to})   p50 {num(lat['p50'], '.2f')} ms   "
        f"p99 {num(lat['p99'], '.2f')} ms",
        f"  added over plain ROS 2 (setpoints; difference of percentiles)   p50 "
        f"{num(added['p50'], '.2f')} ms   p99 {num(added['p99'], '.2f')} ms",
        f"    (skyseal setpoints p50 {num(added['setpoint_p50'], '.2f')} ms, p99 "
        f"{num(added['setpoint_p99'], '.2f')} ms; plain rclpy publisher p50 "
        f"{num(base['p50'], '.2f')} ms, p99 {num(base['p99'], '.2f')} ms)",
        f"  tracking error after the climb  mean {num(trk['mean'], '.2f')} m   "
        f"max {num(trk['max'], '.2f')} m",
        f"  offboard from t = {num(fs['offboard_from_s'], '.1f')} s; after the setpoints "
        f"stopped, left offboard in {num(fs['left_offboard_after_stop_s'], '.2f')} s"
        if to != "MAVLink" else
        f"  vehicle flew offboard: {'yes' if r.get('vehicle_flew_offboard') else 'NO'} "
        f"(its status lines: {r.get('vehicle_log')})",
        "",
        f"  {'attack':<22}{'attempts':>9}   expected reason",
    ]
    for kind, n in r["attack_attempts"].items():
        lines.append(f"  {kind:<22}{n:>9}   {ATTACKS[kind]}")
    lines.append("")
    lines.append("  rejected at the gateway, by reason:")
    for reason, n in sorted(r["rejected_at_gateway"].items()):
        lines.append(f"    {reason:<20}{n:>7}")
    lines.append("")
    lines.append(f"  report {r['out']}/report.json" + (f", plot {r['plot']}" if r.get("plot")
                                                         else ""))
    return "\n".join(lines)
