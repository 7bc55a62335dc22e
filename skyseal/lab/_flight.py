"""The flight demo behind ``skyseal demo``: a sealed flight under attack, in separate
processes.

Provisioned in a temporary keystore: an authority; the ground station
``gcs1``; the drone ``uav1`` (and ``uav2``, to whom a mis-addressed capture
belongs); an ``insider`` with a valid certificate but no grant on the command
key expressions; and an outsider whose keys nobody certified.

Processes: a Zenoh router (``skyseal router``), the fleet's key service
(``skyseal keyservice``: certificates, policy and revocations, which every
node follows), the drone's gateway (``skyseal gateway``) and the simulated
PX4 vehicle (``skyseal sim``), each its own OS process, and the two baselines
of the added latency (:mod:`skyseal.lab._baseline`, a plain rclpy publisher,
and :mod:`skyseal.lab._plain_relay`, a plain Zenoh → rclpy relay behind the
router as the gateway is; the headline difference is over the relay); the ground station,
the attackers (:mod:`skyseal.lab._attacks`) and a ROS 2 monitor of the drone's
``/fmu/in`` topics run in this one. The report's evaluation and the plot are
:mod:`skyseal.lab._flight_report`.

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
samples. Half a period after each sealed setpoint it puts the same setpoint
unsealed, stamped just before the put, on ``demo/plain/uav1/...`` over a link
of its own to the same router (mutual TLS; the router's access control lets
that link put and read ``demo/plain/**`` only), which the plain relay turns
into ROS 2 on a ``/fmu/in``-like topic the monitor also watches. Every
setpoint the ground station sends carries a unique timestamp,
so the monitor can tell each message that reached ``/fmu/in`` as legitimate
or not: an attack *accepted* is any message there that the ground station did
not send.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skyseal.flight._mavlink_sink import time_boot_ms
from skyseal.flight._record import read_flight_record
from skyseal.lab._attacks import ATTACKS, Attackers, expected_reason
from skyseal.lab._baseline import RELAY_KEYEXPR
from skyseal.lab._baseline import RELAY_TOPIC as PLAIN_RELAY_TOPIC
from skyseal.lab._baseline import TOPIC as BASELINE_TOPIC
from skyseal.lab._fleet import keystore_fleet, link_configs, write_config
from skyseal.lab._flight_report import (
    FlightPicture,
    failsafe,
    flew_offboard,
    per_second,
    plot,
    rejections,
    tracking,
)
from skyseal.lab._net import free_port
from skyseal.lab._procs import ProcessGroup
from skyseal.lab._stats import nan_to_none, pct

__all__ = ["DEMO_ENTRIES", "FlightDemo", "commanded", "earlier_run", "run_flight_demo",
           "with_suite"]

UAV = "uav1"
CMD = f"fleet/{UAV}/cmd"
TEL = f"fleet/{UAV}/telemetry"
SETPOINT_KE = f"{CMD}/trajectory_setpoint"
COMMAND_KE = f"{CMD}/vehicle_command"
ODOM_KE = f"{TEL}/vehicle_odometry"
STATUS_KE = f"{TEL}/vehicle_status"
RELAY = "relay"  # the attackers' foothold: a compromised router's link (module docstring)
KEYSERVICE = "keyservice"  # the key service's link: certificates, policy and CRL to every node
PLAIN = "plainrelay"  # the plain relay's link (its source and the relay share it)
SUITE = "ed25519"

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

PLAIN_GRANT = f"""
[[grant]]
role = "{PLAIN}"
publish = ["demo/plain/**"]
subscribe = ["demo/plain/**"]
"""
"""The plain relay's link: the router's access control lets it put and read its unsealed
key (and nothing else), as zenoh-bridge-ros2dds would be given its topics."""


def _now_us() -> int:
    return time.time_ns() // 1000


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
    suite: str = SUITE
    """The setpoint route's suite and the ground publisher's (``ed25519-stream`` too)."""
    progress: Callable[[str], None] = field(default=lambda m: print(m, file=sys.stderr))


DEMO_ENTRIES = ("keys", "zenoh", "logs", "gateway.toml", "report.json", "flight.png")
"""What a demo run writes into its ``out`` directory."""


def earlier_run(out: Path) -> list[str]:
    """The entries of :data:`DEMO_ENTRIES` that ``out`` already holds (an earlier run's)."""
    return [name for name in DEMO_ENTRIES if (out / name).exists()]


def run_flight_demo(opts: FlightDemo) -> dict[str, Any]:
    """Run the demo; returns the JSON report (also written to ``out/report.json``).

    The report has ``"interrupted": true`` when Ctrl-C stopped the run: it holds
    what was measured until then.

    Raises:
        FileExistsError: ``opts.out`` holds an earlier run (:func:`earlier_run`); a
            run never mixes its keys, logs and report with another's.
        NotADirectoryError: ``opts.out`` exists and is not a directory.
    """
    out = opts.out or Path(tempfile.mkdtemp(prefix="skyseal-demo-"))
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} is not a directory")
    if found := earlier_run(out):
        raise FileExistsError(f"{out} holds an earlier demo run ({', '.join(found)})")
    out.mkdir(parents=True, exist_ok=True)
    return _Flight(opts, out).run()


class _Flight:
    """One run of the flight demo (state shared by the ground, attackers and monitor)."""

    def __init__(self, opts: FlightDemo, out: Path) -> None:
        self.opts = opts
        self.out = out
        self.say = opts.progress
        self.domain = 40 + random.randrange(150)  # noqa: S311 - an isolation id, not a secret
        self.zport = free_port()
        self.endpoint = f"tls/127.0.0.1:{self.zport}"
        self.link_refused = 0  # connection attempts without a link certificate, refused
        self.lock = threading.Lock()
        self.legit_sent: dict[int, float] = {}  # setpoint timestamp -> sent at (wall s)
        self.legit_cmds: set[int] = set()
        self.arrived: dict[int, float] = {}  # legit timestamp -> arrival at /fmu/in (wall s)
        # (arrival wall s, ms stamp -> monitor) of the baselines' setpoints
        self.baseline_ms: list[tuple[float, float]] = []  # plain rclpy
        self.relay_ms: list[tuple[float, float]] = []  # plain Zenoh -> rclpy relay
        self.probes: set[int] = set()  # the link check's setpoint stamps (not counted)
        self.plain_put: Callable[[bytes], None] | None = None  # the plain relay's source
        self.flying_window = (math.inf, -math.inf)  # wall s: the mission's setpoint stream
        self.foreign: list[dict[str, Any]] = []  # messages at /fmu/in nobody legit sent
        self.attempts: dict[str, int] = dict.fromkeys(ATTACKS, 0)
        self.attack_times: list[tuple[float, str]] = []
        self.flown: list[tuple[float, float, float, float]] = []  # wall time, x, y, z
        self.cmd_path: list[tuple[float, float, float, float]] = []
        # wall time, nav_state, arming_state, failsafe
        self.status: list[tuple[float, int, int, bool]] = []
        self.stopped_at: float | None = None  # wall s: the mission's last setpoint
        self.sim_log = out / "logs" / "sim.log"
        # the MAVLink face's flight record: each setpoint's arrival, the vehicle's state
        self.record_path = out / "logs" / "vehicle-record.jsonl"
        self.stage = "provisioning"  # where an interrupted run stopped
        self.interrupted = False
        self.gateway_metrics: dict[str, Any] = {}
        self.t0 = 0.0
        self.record_unreadable = 0  # lines of the MAVLink face's flight record not read

    # --- provisioning -------------------------------------------------------------

    def provision(self) -> None:
        from skyseal.keyring import NodeIdentity  # noqa: PLC0415

        fleet = keystore_fleet(self.out / "keys", (("gcs1", "gcs"), (UAV, "uav"),
                                                   ("uav2", "uav"), ("insider", "observer")),
                               grants=GRANTS + PLAIN_GRANT)
        self.ks_dir = fleet.root
        self.identities = dict(fleet.identities)
        self.outsider = NodeIdentity.generate("mallory", role="gcs")  # certified by nobody
        self.keystore = fleet.keystore
        # mTLS links as `keys zenoh-config` makes them, plus the attackers' compromised-router
        # link (module docstring)
        self.zenoh_dir = link_configs(
            fleet, self.out / "zenoh", endpoint=self.endpoint,
            links=(("gcs1", "gcs"), (UAV, "uav"), (RELAY, "relay"), (KEYSERVICE, "keyservice"),
                   (PLAIN, PLAIN)),
            compromised=RELAY, note="skyseal demo")
        self.say(f"demo: fleet provisioned in {self.ks_dir} (authority, gcs1, uav1, uav2, "
                 "insider; outsider uncertified); mTLS link certificates and the router's "
                 f"default-deny access control in {self.zenoh_dir}")

    def gateway_toml(self) -> Path:
        from skyseal.bridge_ros2 import message_type  # noqa: PLC0415

        del message_type
        path = self.out / "gateway.toml"
        template = _GATEWAY_MAVLINK_TOML if self.opts.mavlink else _GATEWAY_TOML
        write_config(path, with_suite(template.format(
            keystore=self.ks_dir, node=UAV, endpoint=self.endpoint, domain=self.domain,
            zenoh=self.zenoh_dir,
            setpoint=SETPOINT_KE, command=COMMAND_KE, odom=ODOM_KE, status=STATUS_KE,
            url=f"udpout:127.0.0.1:{getattr(self, 'mav_port', 0)}",
            key=getattr(self, "mav_key", ""),
        ), self.opts.suite))
        return path

    # --- run ----------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Provision, start the processes, fly, report. Ctrl-C (KeyboardInterrupt) at any
        point stops every process and still writes the report of what was measured so
        far, marked ``"interrupted": true`` (a second Ctrl-C while it is written ends
        the demo without one)."""
        try:
            self.provision()
            self.stage = "starting processes"
            self.start_and_fly()
        except KeyboardInterrupt:
            self.interrupted = True
            self.say(f"demo: interrupted while {self.stage}; writing the partial report")
        return self.report()

    def start_and_fly(self) -> None:
        env = dict(os.environ)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env["PYTHONUNBUFFERED"] = "1"
        py = [sys.executable, "-m", "skyseal"]
        logs = self.out / "logs"
        logs.mkdir(exist_ok=True)
        with ProcessGroup() as procs:
            procs.start("router", [*py, "router", "--config", str(self.zenoh_dir / "router.json5")],
                        ready=r"listening on", log=logs / "router.log", env=env)
            self.say(f"demo: router on {self.endpoint} (mutual TLS, default-deny access "
                     "control)")
            procs.start("keyservice", [
                *py, "keyservice", "--keystore", str(self.ks_dir), "--config",
                str(self.zenoh_dir / f"{KEYSERVICE}.toml")], ready=r"ready",
                log=logs / "keyservice.log", env=env)
            self.say("demo: key service up (certificates, policy and revocations for every "
                     "node)")
            if self.opts.mavlink:
                self.mav_port = free_port(udp=True)
                # as `skyseal keys mavlink-key uav1` makes it (gateway and vehicle share it)
                self.mav_key = self.keystore.create_mavlink_key(UAV)
                # the vehicle records each setpoint's arrival: the MAVLink face's /fmu/in
                sim_argv = ["--mavlink", f"udpin:127.0.0.1:{self.mav_port}",
                            "--mavlink-key-file", str(self.mav_key),
                            "--record", str(self.record_path)]
                where = f"MAVLink face on udp 127.0.0.1:{self.mav_port}, signing required"
            else:
                sim_argv = _SIM_ARGS(self.domain)
                where = f"ROS 2 domain {self.domain}"
            procs.start("sim", [*py, "sim", *sim_argv], ready=_SIM_READY, log=self.sim_log,
                        env=env)
            self.say(f"demo: simulated PX4 vehicle ({where})")
            procs.start("gateway", [*py, "gateway", "--config", str(self.gateway_toml())],
                        ready=r"ready", log=logs / "gateway.log", env=env)
            # both faces: the added latency is over the same baselines (module docstring)
            plain = str(self.zenoh_dir / f"{PLAIN}.toml")
            procs.start("relay", [
                sys.executable, "-m", "skyseal.lab._plain_relay",
                "--domain-id", str(self.domain), "--keyexpr", RELAY_KEYEXPR,
                "--topic", PLAIN_RELAY_TOPIC, "--session", plain],
                ready=r"^ready$", log=logs / "relay.log", env=env)
            procs.start("baseline", [
                sys.executable, "-m", "skyseal.lab._baseline",
                "--domain-id", str(self.domain), "--rate-hz", str(self.opts.rate_hz)],
                ready=r"ready", log=logs / "baseline.log", env=env)
            self.say("demo: baselines up (for the added latency): a plain Zenoh -> rclpy "
                     "relay through the same router, and a plain rclpy publisher")
            self.say("demo: gateway up (Zenoh -> verify -> "
                     + ("signed MAVLink 2)" if self.opts.mavlink else "ROS 2 /fmu/in)"))
            self.stage = "checking the link"
            self.fly()
            self.stage = "stopping the processes"
        self.stage = "done"

    def fly(self) -> None:
        from skyseal.transport import SecureNode, Session, SessionConfig  # noqa: PLC0415

        monitor = _Monitor(self)  # /fmu/in (ROS face) and the baselines (both faces)
        self.try_outsider_link()
        ground_link = SessionConfig.from_file(self.zenoh_dir / "gcs1.toml")
        self.relay_link = SessionConfig.from_file(self.zenoh_dir / f"{RELAY}.toml")
        with contextlib.ExitStack() as stack:
            stack.enter_context(monitor)
            sess = stack.enter_context(Session(ground_link))
            relay = stack.enter_context(Session(self.relay_link))
            # the plain relay's source: this process, its own link of the same router
            self.plain_put = stack.enter_context(Session(
                SessionConfig.from_file(self.zenoh_dir / f"{PLAIN}.toml"))).publisher(
                    RELAY_KEYEXPR, block=True, priority="real_time").put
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
        sp_pub = ground.publisher(SETPOINT_KE, content_type=sp_type.content_type, block=True,
                                  suite=self.opts.suite)
        cmd_pub = ground.publisher(COMMAND_KE, content_type=cmd_type.content_type, block=True)
        ground.subscriber(ODOM_KE, self.on_odometry)
        ground.subscriber(STATUS_KE, self.on_status)
        ground.subscriber("@skyseal/metrics/uav1/**", self.on_metrics)
        # the attackers, on the compromised router's link (module docstring)
        attackers = Attackers(link=self.relay_link, identities=self.identities,
                              outsider=self.outsider, setpoint_ke=SETPOINT_KE,
                              command_ke=COMMAND_KE, on_attempt=self.on_attempt,
                              suite=self.opts.suite)
        spy = relay.subscribe(f"{CMD}/**", attackers.capture)  # the attacker's capture
        period = 1.0 / self.opts.rate_hz
        last_ts = self.link_check(sp_pub, sp_type, from_data)
        self.stage = "flying"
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
                    self.legit_sent[ts] = self.stopped_at = time.time()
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
                if self.plain_put is not None:
                    # half a period later, the same setpoint unsealed to the plain relay (the
                    # same process, put and router as the sealed one; module docstring)
                    time.sleep(max(0.0, next_at + period / 2 - time.monotonic()))
                    self.plain_put(sp_type.serialize(from_data(sp_type, {
                        "timestamp": _now_us(), "position": [x, y, z],
                        "velocity": [math.nan] * 3, "acceleration": [math.nan] * 3,
                        "jerk": [math.nan] * 3, "yaw": 0.0, "yawspeed": math.nan})))
                next_at += period
                time.sleep(max(0.0, next_at - time.monotonic()))
        self.stage = "watching the failsafe"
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
            self.probes = probes
            for p in probes:
                self.legit_sent.pop(p, None)
                self.arrived.pop(p, None)
        self.say(f"demo: link up after {len(probes)} probe setpoint(s)")
        return ts

    def gateway_sent(self, route: str = "setpoint") -> int:
        """What the gateway accepted and handed on on ``route`` (from its signed metrics).
        Lock held."""
        doc = self.gateway_metrics.get(f"@skyseal/metrics/{UAV}/gateway", {})
        counts = doc.get("routes", {}).get(route, {})
        return int(counts.get("accepted", 0)) + int(counts.get("clamped", 0))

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
            attacks = sum(self.attempts.values())
            if self.opts.mavlink:
                # the vehicle's record is read after the flight; meanwhile the gateway's
                # signed metrics say what it handed on (about a second old)
                return (f"demo: t={t:5.1f}s legit {sent} sent, {self.gateway_sent()} "
                        f"setpoints handed on to MAVLink by the gateway, attacks {attacks}")
            got = len(self.arrived)
            bad = len(self.foreign)
            pos = self.flown[-1][1:] if self.flown else (math.nan, math.nan, math.nan)
        return (f"demo: t={t:5.1f}s legit {got}/{sent} delivered, attacks {attacks} "
                f"(accepted {bad}), vehicle at ({pos[0]:.1f}, {pos[1]:.1f}, {pos[2]:.1f})")

    # --- callbacks (SecureNode worker / Zenoh threads: short, no blocking) ---------

    def on_attempt(self, kind: str) -> None:
        with self.lock:
            self.attempts[kind] += 1
            self.attack_times.append((time.time() - self.t0, kind))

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
            self.status.append((time.time(), int(st.nav_state), int(st.arming_state),
                                bool(st.failsafe)))

    def on_metrics(self, m: Any) -> None:
        try:
            doc = json.loads(m.payload)
        except ValueError:
            return
        with self.lock:
            self.gateway_metrics[m.keyexpr] = doc

    # --- report -------------------------------------------------------------------

    def read_vehicle_record(self) -> None:
        """Over MAVLink the vehicle's flight record plays the ROS monitor's part: each
        setpoint that reached the face, by its stamp (``time_boot_ms`` is the setpoint's
        PX4 timestamp // 1000), with the moment its datagram arrived, and the vehicle's
        state (track and status). A stamp the ground station did not send, or one that
        arrived twice, is a message that reached the vehicle and is not legitimate."""
        rec = read_flight_record(self.record_path)
        with self.lock:
            by_ms = {time_boot_ms(ts): ts for ts in self.legit_sent if ts not in self.legit_cmds}
            probes = {time_boot_ms(ts) for ts in self.probes}
            for ms, at_us in rec.setpoints:
                ts = by_ms.get(ms)
                if ts is not None and ts not in self.arrived:
                    self.arrived[ts] = at_us / 1e6
                elif ms not in probes:
                    self.foreign.append({"kind": "setpoint", "time_boot_ms": ms, "x": math.nan,
                                         "t": round(at_us / 1e6 - self.t0, 3)})
            self.flown = [(st.at_us / 1e6, *st.position) for st in rec.states]
            self.status = [(st.at_us / 1e6, st.nav_state, st.arming_state, st.failsafe)
                           for st in rec.states]
        self.record_unreadable = rec.unreadable

    def report(self) -> dict[str, Any]:
        """The JSON report (also ``out/report.json``) and the picture (``out/flight.png``)."""
        with self.lock:
            if not self.t0:  # interrupted before the mission: only link-check probes so far
                self.legit_sent.clear()
                self.arrived.clear()
                self.t0 = time.time()
        if self.opts.mavlink:
            self.read_vehicle_record()
        with self.lock:
            sp_sent = [ts for ts in self.legit_sent if ts not in self.legit_cmds]
            sent = len(self.legit_sent)
            delivered = len(self.arrived)
            lat = sorted((self.arrived[ts] - self.legit_sent[ts]) * 1000 for ts in self.arrived)
            # added latency: setpoints only, like the baseline (commands are few and late)
            # (mission time it was sent, ms): the per-second latency is by sending second
            sp_rows = sorted((self.legit_sent[ts] - self.t0,
                              (self.arrived[ts] - self.legit_sent[ts]) * 1000)
                             for ts in self.arrived if ts not in self.legit_cmds)
            sp_lat = sorted(ms for _, ms in sp_rows)
            base = sorted(ms for _, ms in self.baseline_ms)
            relay = sorted(ms for _, ms in self.relay_ms)
            per_s = {"skyseal": per_second(sp_rows),
                     "relay": per_second([(at - ms / 1000 - self.t0, ms)
                                          for at, ms in self.relay_ms]),
                     "rclpy": per_second([(at - ms / 1000 - self.t0, ms)
                                          for at, ms in self.baseline_ms])}
            gateway_doc = self.gateway_metrics.get(f"@skyseal/metrics/{UAV}/gateway", {})
            # the gateway's document (every second) carries its node's counters too; the
            # node's own metrics document comes only every 5 s
            rejected = rejections(gateway_doc.get("transport")
                                  or self.gateway_metrics.get(f"@skyseal/metrics/{UAV}", {}))
            flown = self.mission_time(self.flown)
            status = self.mission_time(self.status)
            errors = tracking(self.cmd_path, flown)
            stopped = (self.stopped_at - self.t0 if self.stopped_at is not None
                       else self.opts.duration)

        def q(p: float, xs: list[float] = lat) -> float | None:
            """The report's percentile rule: a sample, never interpolated; None for none."""
            return nan_to_none(pct(xs, p, rule="floor"))

        def minus(a: float | None, b: float | None) -> float | None:
            return None if a is None or b is None else a - b

        with self.lock:
            # over MAVLink commands are counted by the gateway, not by arrival
            missing = sorted(round(at - self.t0, 3) for ts, at in self.legit_sent.items()
                             if ts not in self.arrived
                             and not (self.opts.mavlink and ts in self.legit_cmds))
            attempts = dict(self.attempts)
            accepted_attacks = len(self.foreign)
            foreign = list(self.foreign)
            attack_times = list(self.attack_times)
        expected: dict[str, int] = {}
        for kind, n in attempts.items():
            reason = expected_reason(kind, self.opts.suite)
            expected[reason] = expected.get(reason, 0) + n
        unexpected = {r: n - expected.get(r, 0) for r, n in rejected.items()
                      if n > expected.get(r, 0)}
        face = "ros2"
        source = "vehicle_status_v1 over the gateway's status route"
        if self.opts.mavlink:
            face = "mavlink"
            source = f"the vehicle's flight record ({self.record_path.name})"
            # setpoints are counted at the vehicle (its record); the commands by the
            # gateway's command route (MAVLink commands carry no stamp of ours): more
            # handed on than sent would be an attack that got through
            with self.lock:
                handed = self.gateway_sent("command")
            cmds_sent = len(self.legit_cmds)
            delivered += min(handed, cmds_sent)
            accepted_attacks += max(0, handed - cmds_sent)
        flew, flew_by = flew_offboard(status, source)
        fs = failsafe(status, stopped)
        report: dict[str, Any] = {
            "face": face,
            "duration_s": self.opts.duration,
            "interrupted": self.interrupted,
            "stage": self.stage,
            "link_check_setpoints": len(self.probes),
            "legit_sent": sent,
            "legit_setpoints_sent": len(sp_sent),
            "legit_delivered": delivered,
            "legit_rejected": sent - delivered,
            "legit_missing_at_s": missing[:20],
            "rejections_beyond_attacks": unexpected,
            "attack_attempts": attempts,
            "attacks_total": sum(attempts.values()),
            "attacks_accepted": accepted_attacks,
            # an outsider without a link certificate, refused by mutual TLS (of 3 tries)
            "outsider_links_refused": self.link_refused,
            "vehicle_flew_offboard": flew,
            "vehicle_flew_offboard_by": flew_by,
            "accepted_attack_samples": [nan_free(f) for f in foreign[:10]],
            "rejected_at_gateway": rejected,
            "gateway_decisions": gateway_doc,
            # ground station's stamp -> arrival at /fmu/in (ROS face: the monitor) or at the
            # vehicle's MAVLink face (its flight record): commands included on ROS, setpoints
            # only over MAVLink
            "latency_ms": {"p50": q(50), "p99": q(99), "max": lat[-1] if lat else None,
                           "samples": len(lat)},
            "latency_per_s": per_s,
            "suite": self.opts.suite,
            # the same Zenoh topology (a router link in, a client out to ROS 2) into the same
            # monitor, unsealed and unchecked: a plain Zenoh -> rclpy relay, same run
            "relay_latency_ms": {"p50": q(50, relay), "p99": q(99, relay),
                                 "samples": len(relay)},
            # the last DDS hop alone into the same monitor: a plain rclpy publisher, same run
            "baseline_latency_ms": {"p50": q(50, base), "p99": q(99, base),
                                    "samples": len(base)},
            # what skyseal adds, over the plain relay; a difference of percentiles (not a
            # percentile of differences): noisy at p99
            "added_latency_ms": {"over": "plain Zenoh -> rclpy relay",
                                 "p50": minus(q(50, sp_lat), q(50, relay)),
                                 "p99": minus(q(99, sp_lat), q(99, relay)),
                                 "setpoint_p50": q(50, sp_lat),
                                 "setpoint_p99": q(99, sp_lat)},
            # information: over plain rclpy, which has no Zenoh hop (router and link)
            "added_over_rclpy_ms": {"p50": minus(q(50, sp_lat), q(50, base)),
                                    "p99": minus(q(99, sp_lat), q(99, base))},
            "tracking_error_m": errors,
            "failsafe": fs,
            "vehicle_log": str(self.sim_log),
            "out": str(self.out),
        }
        if self.opts.mavlink:
            report["vehicle_record"] = str(self.record_path)
            report["vehicle_record_unreadable_lines"] = self.record_unreadable
        with self.lock:
            cmd_path = list(self.cmd_path)
            flown_plot = [f for f in flown if f[0] >= 0]
        pic = FlightPicture(
            cmd=cmd_path, flown=flown_plot, attacks=attack_times,
            reasons={k: expected_reason(k, self.opts.suite) for k in attempts},
            rejected=rejected, accepted=[(f["t"], str(f["kind"])) for f in foreign],
            latency=per_s, stopped_at=fs["setpoints_stopped_at_s"] if self.stopped_at else None,
            failsafe_at=fs["failsafe_at_s"],
            to="the vehicle's MAVLink face" if self.opts.mavlink else "/fmu/in")
        plot(self.out / "flight.png", pic)
        report["plot"] = str(self.out / "flight.png")
        (self.out / "report.json").write_text(json.dumps(report, indent=1), encoding="utf-8")
        return report


def nan_free(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` with float NaN values as ``None`` (strict JSON has no NaN)."""
    return {k: nan_to_none(v) for k, v in doc.items()}


# --- the monitor: what reaches the vehicle's /fmu/in topics --------------------------


class _Monitor:
    """A ROS 2 node on the drone's domain watching /fmu/in; classifies every message."""

    def __init__(self, flight: _Flight) -> None:
        self.f = flight
        self._ros: Any = None

    def __enter__(self) -> _Monitor:
        from px4_msgs.msg import TrajectorySetpoint, VehicleCommand  # noqa: PLC0415

        from skyseal.lab._ros import RosSpinner, ros_qos  # noqa: PLC0415 - loads rclpy

        # the drone's DDS stays on this host, the monitor's participant too
        ros = RosSpinner("skyseal_demo_monitor", self.f.domain)
        try:
            profile = ros_qos("px4_in", depth=50)
            ros.subscribe(TrajectorySetpoint, "/fmu/in/trajectory_setpoint",
                          lambda m: self._seen("setpoint", m), profile)
            ros.subscribe(VehicleCommand, "/fmu/in/vehicle_command",
                          lambda m: self._seen("command", m), profile)
            ros.subscribe(TrajectorySetpoint, BASELINE_TOPIC,
                          lambda m: self._baseline(self.f.baseline_ms, m), profile)
            ros.subscribe(TrajectorySetpoint, PLAIN_RELAY_TOPIC,
                          lambda m: self._baseline(self.f.relay_ms, m), profile)
            ros.start()
        except BaseException:
            ros.close()
            raise
        self._ros = ros
        return self

    def __exit__(self, *exc: object) -> None:
        if self._ros is not None:
            self._ros.close()

    def _baseline(self, into: list[tuple[float, float]], msg: Any) -> None:
        """A baseline's setpoint (plain rclpy, or the plain relay): its one-way latency,
        while the mission flies."""
        now = time.time()
        start, end = self.f.flying_window
        if start <= now <= end:
            with self.f.lock:
                into.append((now, (now - int(msg.timestamp) / 1e6) * 1000))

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


def with_suite(text: str, suite: str) -> str:
    """A demo gateway TOML with its setpoint route on ``suite`` (the templates say ed25519).

    Raises:
        RuntimeError: the template does not have exactly one ``suites`` line.
    """
    line = 'suites = ["ed25519"]\n'
    if text.count(line) != 1:
        raise RuntimeError("the demo's gateway template changed: update with_suite")
    return text.replace(line, f"suites = [{json.dumps(suite)}]\n")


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

# the setpoint route's safety filter and the command route's allowlist, on both faces
_SETPOINT_SAFETY = """
[route.safety]
geofence_min = [-50.0, -50.0, -30.0]
geofence_max = [50.0, 50.0, 0.5]
max_speed = 8.0
max_age_ms = 1000
action = "reject"
"""

_ALLOWED_COMMANDS = """
[route.allowed_commands]
gcs = ["VEHICLE_CMD_COMPONENT_ARM_DISARM", "VEHICLE_CMD_DO_SET_MODE", "VEHICLE_CMD_NAV_LAND"]
"""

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
""" + _SETPOINT_SAFETY + """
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
""" + _ALLOWED_COMMANDS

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
""" + _SETPOINT_SAFETY + """
[[route]]
name = "command"
direction = "inbound"
keyexpr = "{command}"
topic = "/fmu/in/vehicle_command"
type = "px4_msgs/msg/VehicleCommand"
roles = ["gcs"]
rate_limit_hz = 10
""" + _ALLOWED_COMMANDS + """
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
