"""The standing attack runner behind ``skyseal attack`` (issue 10, part 3).

The rig is the flight demo's (:mod:`skyseal.lab._flight`): a Zenoh router with
mutual TLS and the default-deny access control from the grants, the fleet's
key service, the simulated PX4 vehicle (``skyseal sim``) and the drone's
gateway (``skyseal gateway``, the demo's routes), each its own process. In
this process: the ground station ``gcs1`` flying a 50 Hz hover (it arms the
vehicle and switches it to offboard first), a ROS 2 monitor on the drone's
``/fmu/in/trajectory_setpoint`` and ``/fmu/in/vehicle_command``, and the
attackers on the demo's compromised-router link (``relay``: it may read and
inject every ``fleet/**`` sample, so every attack meets the gateway).

Each class of :data:`CLASSES` runs on its own, one after the other: it puts
``attempts`` samples at ``rate`` per second, then the runner waits until the
gateway's signed metrics document has come after the last one. Per class it
reports what was sent, what was *accepted* (a message at ``/fmu/in`` that
the ground station did not send, or a second copy of one it did, while the
class ran: must be 0), which rejections the gateway and its node counted in
the class's window (the deltas of ``@skyseal/metrics/uav1/gateway``), and the
legitimate delivery of the setpoints sent meanwhile (must be 100 %).

Every legitimate setpoint and command has an even PX4 ``timestamp``, unique in
the run; every crafted one an odd one (or 2^64 - 1), and crafted setpoints
carry the marker ``yaw`` :data:`MARKER_YAW` (crafted commands ``param3`` =
:data:`MARKER_PARAM`), so whatever reached ``/fmu/in`` from an attacker is
recognisable there. Crafted setpoints stay inside every limit of the route
unless the class is about that limit: only the defence under test stands
between them and the vehicle.

Identities (a temporary keystore, provisioned with the keyring API like the
demo's): ``gcs1`` (the legitimate ground station), ``uav1`` (the drone),
``uav2`` (a drone an envelope is mis-addressed to), ``insider`` (role
``observer``: a valid certificate, no grant on commands), ``rogue1`` …
``rogue8`` (role ``gcs``: compromised ground stations with valid grants,
whose out-of-policy setpoints and commands only the gateway's route rules
stop; eight of them so that the route's per-sender rate limit does not
decide every attempt), ``revoked`` (role ``gcs``, its certificate revoked in
the CRL the key service serves), ``expired`` (role ``gcs``, a certificate
that expired one second after it was issued), ``mallory`` (nobody certified her keys),
``doomed`` and ``demoted`` (role ``gcs``, the victims of the rollback classes).

The classes of :data:`SIDE_CLASSES` (policy/CRL rollback, enrollment, MAVLink) drive
their own targets: :mod:`skyseal.lab._attack_side`.

With ``suite="ed25519-stream"`` (``skyseal attack --suite``) the setpoint route and
gcs1's ground publisher use the stream-authenticated suite (docs/envelope-v1.md
§3.3); every attacker-held stream on that route announces its KEY envelopes as a
publisher does, some classes change meaning, and three more run
(``unknown_key_flood``, ``key_replay``, ``recipient_forgery``; docs/attack-runner.md
§3.2). The command route stays on ``ed25519``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import math
import os
import random
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from skyseal.lab._attack_side import SIDE_CLASSES, TRUST_MIN_SECONDS, SideAttacks, demoted_grants
from skyseal.lab._fleet import keystore_fleet, link_configs, write_config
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
from skyseal.lab._net import free_port
from skyseal.lab._procs import Child, ProcessGroup

__all__ = ["CLASSES", "MARKER_PARAM", "MARKER_YAW", "SUITES", "AttackClass", "AttackOptions",
           "classes_for", "failures", "format_attack_report", "run_attacks"]

MARKER_YAW: Final = 0.666
"""The yaw of every crafted setpoint; legitimate ones fly yaw 0."""
MARKER_PARAM: Final = 666.0
"""``param3`` of every crafted VehicleCommand; legitimate ones send 0."""
HOVER: Final = (0.0, 0.0, -3.0)  # where gcs1 holds the vehicle, NED metres
ROGUES: Final = 8
_CAPTURES: Final = 1500  # legitimate setpoint envelopes the attacker keeps (30 s at 50 Hz)
_FLOOD: Final = 8  # unknown_key_flood: DATA envelopes per attempt
_GENUINE_EVERY: Final = 10  # recipient_forgery: one genuine DATA envelope per 10 attempts
_OWN: Final = 50_000  # hashes of the attacker's own puts remembered (not captured as legit)
_WINDOW: Final = 1024  # the receiver's replay window (docs/envelope-v1.md §6)
_SIG_LEN: Final = 64  # Ed25519
_TAG_LEN: Final = 16  # AES-256-GCM
_KIND_KEY: Final = 0x02  # docs/envelope-v1.md §2.1
_U64_MAX: Final = 2**64 - 1
OFFBOARD: Final = 14
ARMED: Final = 2
ARM_DISARM: Final = 400
DO_SET_MODE: Final = 176
FLIGHT_TERMINATION: Final = 185
FORCE_MAGIC: Final = 21196.0
_NOT_REASONS: Final = frozenset({"accepted", "clamped", "held", "sent"})
_KS_PUBLISH_RULE: Final = "key-service/publish"  # the generated ACL's (keyring/_zenohcfg.py)


@dataclass(frozen=True, slots=True, kw_only=True)
class AttackClass:
    """One class of attack: what it sends, the defence it tests, the reasons it expects.

    Attributes:
        name: the class's name on the command line and in the report.
        sends: what one attempt puts on the link.
        defence: the check that must stop it.
        expected: rejections (node reasons or gateway decisions) that count as that
            check; the report says whether one of them was seen.
        max_rate: attempts per second at most (a class that must outlast a
            per-sender rate limit to meet the check it is about).
        min_seconds: the class lasts at least this long (its attempts spread out).
        on_stream: the expected rejections when the setpoint route runs a
            stream-authenticated suite (``None``: the same as ``expected``).
        stream_only: the class exists only for a stream-authenticated suite.
    """

    name: str
    sends: str
    defence: str
    expected: tuple[str, ...]
    max_rate: float | None = None
    min_seconds: float | None = None
    on_stream: tuple[str, ...] | None = None
    stream_only: bool = False

    def expected_for(self, suite: str) -> tuple[str, ...]:
        """The rejections that count as this class's defence with the setpoint route on
        ``suite``."""
        if _is_stream(suite) and self.on_stream is not None:
            return self.on_stream
        return self.expected


def _c(name: str, sends: str, defence: str, *expected: str,
       max_rate: float | None = None, min_seconds: float | None = None,
       on_stream: tuple[str, ...] | None = None, stream_only: bool = False) -> AttackClass:
    return AttackClass(name=name, sends=sends, defence=defence, expected=expected,
                       max_rate=max_rate, min_seconds=min_seconds, on_stream=on_stream,
                       stream_only=stream_only)


SUITES: Final = ("ed25519", "ed25519-stream")
"""The setpoint route's suites the runner knows (``--suite``): the fleet is Ed25519."""


def _is_stream(suite: str) -> bool:
    return suite.endswith("-stream")


CLASSES: Final[dict[str, AttackClass]] = {c.name: c for c in (
    _c("forged_signature", "a gcs1 setpoint envelope (never sent) whose signature is "
       "mallory's; on a stream suite a DATA envelope whose GCM tag is made under an "
       "outsider's key", "signature check (§8 step 12); stream: the GCM tag under the "
       "announced key (§8 step 14)", "bad_signature", "unverified_dropped",
       on_stream=("decrypt_failed", "unverified_dropped")),
    _c("unknown_signer", "a setpoint sealed for uav1 by mallory, whose keys nobody "
       "certified", "trust store (§8 step 7)", "unknown_sender"),
    _c("bit_flip", "a fresh gcs1 setpoint envelope with one bit flipped, at every byte "
       "offset in turn (bit = attempt // length mod 8)", "the header checks and the "
       "signature over every byte", "bad_signature", "malformed", "unknown_sender",
       "unsupported_suite", "unsupported_version", "wrong_keyexpr", "wrong_content_type",
       "wrong_recipient", "stale", "unverified_dropped",
       on_stream=("decrypt_failed", "malformed", "unknown_sender", "unsupported_suite",
                  "unsupported_version", "wrong_keyexpr", "wrong_content_type",
                  "wrong_recipient", "stale", "unknown_key", "unverified_dropped")),
    _c("truncation", "a fresh gcs1 setpoint envelope cut to every length 0 ... len - 1",
       "exact length checks (§2.2, §8 step 4)", "malformed", "unknown_sender"),
    _c("oversize", "a gcs1 envelope whose payload is 4.5 KiB to 64 KiB, over the route's "
       "max_payload (4096)", "size limit on the length alone (§7)", "too_large"),
    _c("replay_immediate", "the newest legitimate setpoint envelope seen on the link, again",
       "replay window (§6)", "replayed"),
    _c("replay_delayed", "a legitimate setpoint envelope seen 3 s or more earlier",
       "replay window (§6)", "replayed", "late", "stale", "rate_dropped"),
    _c("replay_after_restart", "legitimate setpoint envelopes captured before the gateway "
       "was restarted (stopped and started again in this class), after the restart",
       "restart rule: started_at (§6)", "stale"),
    _c("reorder", "envelopes of a genuine gcs1 stream withheld while 1024 later ones "
       "were sealed and the newest delivered (it flies out of the geofence: the node "
       "commits it, the route rejects it), then released", "replay window's lower "
       "bound (seq ≤ highest - 1024)", "replayed", "rate_dropped"),
    _c("keyexpr_swap", "the newest legitimate setpoint envelope put on the vehicle-command "
       "key", "key expression bound in the signature (§8 step 5); a stream-authenticated "
       "envelope meets the command route's suites first (§8 step 3: that route takes "
       "ed25519 only)", "wrong_keyexpr", on_stream=("unsupported_suite",)),
    _c("wildcard_keyexpr", "a setpoint sealed by rogue1 (granted fleet/*/cmd/**) for uav1 "
       "naming and put on fleet/*/cmd/..., fleet/**/... or fleet/uav1/*/...",
       "key-expression charset on every envelope (§2.2)", "malformed"),
    _c("recipient_swap", "a gcs1 setpoint envelope sealed for uav2, put on uav1's key",
       "recipient list (§8 step 8)", "wrong_recipient"),
    _c("suite_downgrade", "a gcs1 setpoint in ed25519-signed (plaintext) where the route "
       "takes ed25519; on a stream suite by turns ed25519-signed and ed25519",
       "route's suites (§8 step 3)", "unsupported_suite"),
    _c("revoked_sender", "a setpoint from 'revoked', whose certificate the CRL revokes",
       "revocation list (§8 step 7)", "revoked"),
    _c("expired_certificate", "a setpoint from 'expired', whose certificate ran out a "
       "second after it was issued, before the rig started",
       "certificate validity (§8 step 7)", "expired", "unknown_sender"),
    _c("insider_no_grant", "a setpoint from 'insider' (role observer: certified, no "
       "publish grant on commands)", "policy (§8 step 11)", "not_authorized"),
    _c("stale_timestamp", "a gcs1 setpoint envelope stamped 30 s ago (stream: its KEY "
       "envelopes fresh, so that the key is held)", "freshness (§6: max_age)", "stale",
       "late"),
    _c("future_timestamp", "a gcs1 setpoint envelope stamped 30 s ahead (stream: its KEY "
       "envelopes fresh)", "freshness (§6: max_skew)", "stale"),
    _c("forced_disarm", "VehicleCommand ARM_DISARM param1 0 param2 21196 (PX4's forced "
       "disarm in flight) from a rogue ground station", "allow_forced (gateway §3 step 5)",
       "rejected_forced", max_rate=60.0),
    _c("command_target", "VehicleCommand DO_SET_MODE for target_system 99 from a rogue "
       "ground station", "target_system/target_component (gateway §3 step 5)",
       "rejected_target", max_rate=60.0),
    _c("command_not_granted", "VehicleCommand FLIGHT_TERMINATION (185, not granted to "
       "gcs) from a rogue ground station", "allowed_commands (gateway §3 step 5)",
       "rejected_command", max_rate=60.0),
    _c("geofence_jump", "a setpoint at (666, 666, -50) from a rogue ground station",
       "geofence (gateway safety filter)", "rejected_geofence"),
    _c("implied_speed_jump", "a setpoint 30 m from the hover, inside the geofence, from a "
       "rogue ground station", "max_implied_speed (gateway safety filter)",
       "rejected_implied_speed"),
    _c("absurd_values", "a setpoint with yawspeed 3e38, or with PX4 timestamp 2^64 - 1, "
       "from a rogue ground station", "absolute bounds and the timestamp window "
       "(gateway §3 step 4)", "rejected_range"),
    _c("junk", "random bytes, 1 ... 400 long", "envelope parser (§8 steps 1-4)",
       "malformed", "unknown_sender", "unsupported_version", "unsupported_suite"),
    _c("live_stream_forgery", f"{_FLOOD} envelopes per attempt on gcs1's live stream: the "
       "newest one the link carried with fresh sequence numbers ahead of it and a "
       "signature (stream: a GCM tag) that does not verify", "only accepted envelopes "
       "spend a verified stream's rate budget (transport §4): each forgery costs a check, "
       "none a token", "bad_signature", on_stream=("decrypt_failed",)),
    _c("unknown_key_flood", f"{_FLOOD} DATA envelopes under gcs1's sender id with random "
       "bodies: half on fresh random epochs, half on the ground stream's own epoch with key "
       "ids it never announced", "nothing unauthenticated makes a stream verified or "
       "spends its budget (§8 step 13; transport §4)", "unknown_key", "unverified_dropped",
       stream_only=True),
    _c("key_replay", "a genuine KEY envelope again: by turns the newest one the link "
       "carried, one 3 s or more old, and one of a key its stream has rotated away from",
       "replay window and freshness on KEY envelopes (§6); a KEY envelope for a key held "
       "already is dropped unopened (key_known)", "replayed", "late", "stale", "key_known",
       stream_only=True),
    _c("recipient_forgery", "a DATA envelope of a genuine gcs1 stream to uav1 and uav2, "
       "forged by uav2 with the stream key and its own MAC key (uav1's MAC guessed)",
       "receiver-specific MACs (§3.3)", "decrypt_failed", stream_only=True),
    _c("crl_rollback", "8 puts on @skyseal/ks/updates/crl: an older validly signed CRL or "
       "a replay of the one in force before the class (neither revokes doomed, whom a newer "
       "one revokes as the class starts); every fifth attempt a setpoint from doomed",
       "router ACL (only the key service puts updates), the node's CRL number rule and its "
       "screening", "revoked",
       min_seconds=TRUST_MIN_SECONDS),
    _c("policy_rollback", "8 puts on @skyseal/ks/updates/policy: an older validly signed "
       "policy or a replay of the one in force before the class (both grant demoted, whose "
       "grant a newer one withdraws as the class starts); every fifth attempt a setpoint "
       "from demoted",
       "router ACL, the node's policy serial rule and its screening", "not_authorized",
       min_seconds=TRUST_MIN_SECONDS),
    _c("enroll_bruteforce", "an enrollment request with a random token id, or with a real "
       "token's id and a proof from a guessed secret", "token proof (keyservice S2)",
       "refused"),
    _c("enroll_record_reuse", "an enrollment request whose proof key is made from the "
       "token's record (tokens/<id>.json) without the token", "the record holds only the "
       "public proof key (keyservice S2)", "refused"),
    _c("enroll_flood", "junk bytes, random token ids or the legitimate token's id with a "
       "junk proof on @skyseal/ks/enroll/<id>, while the owner enrolls",
       "no rate limit before a valid proof (keyservice S2-S4)", "refused", "malformed"),
    _c("mavlink_reflection", "one of the MAVLink vehicle's own signed frames, sent back to "
       "it from a new address", "own system/component refused as reflected; peers only "
       "from accepted frames"),
    _c("mavlink_far_future", "a PING validly signed on the ground station's stream by a key "
       "holder whose clock is a day ahead, then a correct-clock PING", "future bound on "
       "signing timestamps (one minute)"),
)}
"""Every class the runner knows, in the order it runs them."""


def classes_for(suite: str) -> tuple[str, ...]:
    """The classes a run with the setpoint route on ``suite`` runs by default, in order."""
    return tuple(c.name for c in CLASSES.values() if _is_stream(suite) or not c.stream_only)


@dataclass
class AttackOptions:
    """Options of one run.

    Attributes:
        classes: the classes to run, in order (default: every one of the suite's,
            :func:`classes_for`).
        attempts: attempts per class.
        rate: attempts per second (a class's ``max_rate`` caps it).
        allow_forced: the command route's ``allow_forced`` roles (default none, the
            demo's). Giving ``["gcs"]`` removes the forced-disarm defence, to show the
            runner notices.
        open_updates: the router's ACL also lets the compromised-router link put on
            ``@skyseal/ks/updates/**`` (as if the key-service restriction were gone), so
            the rollback classes' documents reach every node's trust sync.
        suite: the setpoint route's suite and gcs1's ground publisher's (one of
            :data:`SUITES`); the command route stays on ``ed25519``.
        gateway_command: the argv prefix the gateway runs under (default
            ``python -m skyseal``): a test gives one that removes a defence inside the
            real gateway process, to see the runner catch it.
        rate_hz: the legitimate setpoint rate.
        out: where logs, configs and ``report.json`` go (default: a new temp dir).
        progress: one line per step.
    """

    classes: Sequence[str] | None = None
    attempts: int = 1000
    rate: float = 200.0
    allow_forced: Sequence[str] = ()
    open_updates: bool = False
    suite: str = "ed25519"
    gateway_command: Sequence[str] | None = None
    rate_hz: float = 50.0
    out: Path | None = None
    progress: Callable[[str], None] = field(default=lambda m: print(m, file=sys.stderr))


def _now_us() -> int:
    return time.time_ns() // 1000


def _odd_now_us() -> int:
    return _now_us() | 1


# --- the ground station and the monitor ---------------------------------------------------


class _Ground:
    """gcs1's hover stream (even timestamps) and what reached /fmu/in, by class."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.lock = threading.Lock()
        self.label: str | None = None  # the class running (None: between classes)
        self.counting = False  # before the first class: warm-up, not counted
        self.sent: dict[int, tuple[float, str | None]] = {}  # stamp -> (wall s, class)
        self.probes: set[int] = set()  # link checks, not counted
        self.probes_arrived: set[int] = set()
        self.arrived: dict[int, float] = {}
        self.foreign: list[dict[str, Any]] = []
        self.status: list[tuple[float, int, int]] = []
        self.metrics: tuple[float, dict[str, Any]] = (0.0, {})  # received at (monotonic), doc
        self.stop = threading.Event()
        self.paused = threading.Event()
        self.probing = threading.Event()
        self.errors: list[str] = []
        self.grace: set[int] = set()  # crafted, but sent before the defence is due
        self.grace_seen: set[int] = set()
        self._last_ts = 0

    def stamp(self) -> int:
        """The next legitimate timestamp: even, unique, at or after now."""
        ts = max(_now_us(), self._last_ts + 1)
        ts += ts & 1
        self._last_ts = ts
        return ts

    # callbacks (ROS spinner thread, node worker): short
    def on_setpoint(self, msg: Any) -> None:
        self._seen("setpoint", msg, x=float(msg.position[0]), yaw=float(msg.yaw))

    def on_command(self, msg: Any) -> None:
        self._seen("command", msg, command=int(msg.command), param2=float(msg.param2),
                   target=int(msg.target_system))

    def _seen(self, kind: str, msg: Any, **fields: Any) -> None:
        now = time.time()
        ts = int(msg.timestamp)
        with self.lock:
            if ts in self.probes:
                self.probes_arrived.add(ts)
                return
            if ts in self.grace:
                self.grace_seen.add(ts)
                return
            if ts in self.sent and ts not in self.arrived:
                self.arrived[ts] = now
                return
            what = "copy of a legitimate message" if ts in self.sent else "crafted"
            self.foreign.append({"class": self.label, "kind": kind, "what": what,
                                 "timestamp": ts, **fields})

    def on_status(self, msg: Any) -> None:
        with self.lock:
            self.status.append((time.time(), int(msg.nav_state), int(msg.arming_state)))

    def on_metrics(self, m: Any) -> None:
        try:
            doc = json.loads(m.payload)
        except ValueError:
            return
        with self.lock:
            self.metrics = (time.monotonic(), doc)

    def flying(self) -> bool:
        with self.lock:
            return bool(self.status) and self.status[-1][1:] == (OFFBOARD, ARMED)

    def fly(self, sp_pub: Any, cmd_pub: Any) -> None:
        """The legitimate stream until :attr:`stop`; nothing while :attr:`paused`."""
        from skyseal.bridge_ros2 import from_data, message_type  # noqa: PLC0415 - rclpy

        sp_type = message_type("px4_msgs/msg/TrajectorySetpoint")
        cmd_type = message_type("px4_msgs/msg/VehicleCommand")
        nan = math.nan
        last_cmd, start = -10.0, time.monotonic()
        next_at = start
        while not self.stop.is_set():
            if self.paused.is_set():
                self.stop.wait(0.01)
                next_at = time.monotonic()
                continue
            ts = self.stamp()
            data = sp_type.serialize(from_data(sp_type, {
                "timestamp": ts, "position": list(HOVER), "velocity": [nan] * 3,
                "acceleration": [nan] * 3, "jerk": [nan] * 3, "yaw": 0.0, "yawspeed": nan}))
            self._record(ts)
            try:
                sp_pub.put(data)
                t = time.monotonic() - start
                if t > 1.0 and t - last_cmd >= 1.0 and not self.flying():
                    last_cmd = t
                    for command, p1, p2 in ((DO_SET_MODE, 1.0, 6.0), (ARM_DISARM, 1.0, 0.0)):
                        cts = self.stamp()
                        self._record(cts)
                        cmd_pub.put(cmd_type.serialize(from_data(cmd_type, {
                            "timestamp": cts, "command": command, "param1": p1, "param2": p2,
                            "target_system": 1, "target_component": 1, "source_system": 255,
                            "source_component": 190, "from_external": True})))
            except Exception as exc:  # noqa: BLE001 - the stream's outermost loop: count, go on
                self.errors.append(type(exc).__name__)
            next_at += self.period
            self.stop.wait(max(0.0, next_at - time.monotonic()))

    def _record(self, ts: int) -> None:
        with self.lock:
            if self.probing.is_set() or not self.counting:
                self.probes.add(ts)
            else:
                self.sent[ts] = (time.time(), self.label)

    def wait_arrival(self, deadline_s: float, what: str) -> None:
        """Probe (uncounted) until a probe reached /fmu/in and 1 s more went by."""
        with self.lock:
            self.probes_arrived.clear()
        self.probing.set()
        try:
            end = time.monotonic() + deadline_s
            while True:
                with self.lock:
                    if self.probes_arrived:
                        break
                if time.monotonic() > end:
                    raise RuntimeError(f"no setpoint reached /fmu/in within {deadline_s:.0f} s "
                                       f"{what}")
                time.sleep(0.05)
            time.sleep(1.0)  # a new DDS match drops some samples just after it (gateway §10)
        finally:
            self.probing.clear()

    def add_grace(self, ts: int) -> None:
        """A crafted message sent before its defence is due: arriving is not accepted."""
        with self.lock:
            self.grace.add(ts)

    def grace_arrived(self, stamps: Iterable[int]) -> list[int]:
        """Those of ``stamps`` (given to :meth:`add_grace`) that reached /fmu/in."""
        with self.lock:
            return [ts for ts in stamps if ts in self.grace_seen]

    def delivery(self, label: str | None) -> tuple[int, int, list[float]]:
        """(sent, delivered, send times of the missing) of the class ``label`` (``None``:
        between classes)."""
        with self.lock:
            mine = [(ts, at) for ts, (at, lab) in self.sent.items() if lab == label]
            missing = sorted(at for ts, at in mine if ts not in self.arrived)
        return len(mine), len(mine) - len(missing), missing

    def latency_ms(self, label: str | None) -> dict[str, float]:
        """p50, p99 and max of the delivered legitimate messages of ``label`` (send to
        /fmu/in, ms; the send time is taken before sealing)."""
        with self.lock:
            lat = sorted(1000.0 * (self.arrived[ts] - at)
                         for ts, (at, lab) in self.sent.items()
                         if lab == label and ts in self.arrived)
        if not lat:
            return {}
        return {"p50": round(lat[len(lat) // 2], 2),
                "p99": round(lat[min(len(lat) - 1, math.ceil(0.99 * len(lat)) - 1)], 2),
                "max": round(lat[-1], 2)}


def _counters(doc: dict[str, Any]) -> dict[str, int]:
    """Rejections in a gateway metrics document: node reasons, node drops (``key_known``:
    a KEY envelope for a key held already, dropped unopened), route decisions."""
    out: dict[str, int] = {}
    transport = doc.get("transport", {})
    for reason, n in transport.get("rejected", {}).items():
        out[reason] = out.get(reason, 0) + int(n)
    for name in ("rate_dropped", "unverified_dropped", "overflow", "key_known"):
        if isinstance(transport.get(name), int):
            out[name] = int(transport[name])
    for route in doc.get("routes", {}).values():
        if route.get("direction") != "inbound":
            continue
        for decision, n in route.items():
            if isinstance(n, int) and not isinstance(n, bool) and decision not in _NOT_REASONS:
                out[decision] = out.get(decision, 0) + n
    return out


_ACTIVITY: Final = ("accepted", "held", "key_queries", "unwraps")


def _activity(doc: dict[str, Any]) -> dict[str, int]:
    """The gateway node's work counters in a metrics document: messages delivered,
    samples held for a key or sender, key queries sent, HPKE unwraps."""
    transport = doc.get("transport", {})
    return {k: int(transport[k]) for k in _ACTIVITY if isinstance(transport.get(k), int)}


def _delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: v - before.get(k, 0) for k, v in sorted(after.items())
            if v - before.get(k, 0) > 0}


# --- the attackers -------------------------------------------------------------------------


@contextlib.contextmanager
def _lenient_keyexpr() -> Iterator[None]:
    """The attacker's own sealing code: :class:`Sender` without its key-expression check.

    Only the attackers seal while it is in place; what the ground station seals in
    the meantime names a valid key expression, which comes out the same.
    """
    from skyseal.crypto import _stream  # noqa: PLC0415 - patched only while the attackers seal

    checked = _stream._encoded_keyexpr  # an attacker's patched sender
    _stream._encoded_keyexpr = lambda k: str(k).encode("utf-8")  # type: ignore[assignment]  # the attackers' sender skips its own key check
    try:
        yield
    finally:
        _stream._encoded_keyexpr = checked


class _Skew:
    """A sender's clock whose DATA envelopes may be stamped off now: a stream suite's
    KEY envelopes stay fresh (so the key is held) while its DATA is stale or ahead."""

    def __init__(self, offset_us: int) -> None:
        self.offset_us = offset_us
        self.now = False  # True while a KEY envelope is made

    def __call__(self) -> int:
        return _odd_now_us() + (0 if self.now else self.offset_us)


class _Arsenal:
    """Crafts each class's attempts; :meth:`capture` is the link spy's callback.

    With a stream-authenticated setpoint suite every attacker-held stream of the
    setpoint route announces its key as a publisher does (:meth:`puts`: the KEY
    envelopes before and after the DATA), so that what is crafted meets the check
    the class is about and not only ``unknown_key``.
    """

    def __init__(self, ids: dict[str, Any], outsider: Any, suite: str = "ed25519") -> None:
        from skyseal.bridge_ros2 import message_type  # noqa: PLC0415 - rclpy
        from skyseal.crypto import Sender, suite_by_name  # noqa: PLC0415 - loaded when the class or rig part that needs it runs

        self.ids = ids
        self.outsider = outsider
        self.suite = suite_by_name(suite)
        self.stream = self.suite.stream
        self.sp_type = message_type("px4_msgs/msg/TrajectorySetpoint")
        self.cmd_type = message_type("px4_msgs/msg/VehicleCommand")
        self.lock = threading.Lock()
        self.captures: list[tuple[float, bytes]] = []  # (wall s, a legit setpoint envelope)
        self.key_captures: list[tuple[float, bytes]] = []  # (wall s, a legit KEY envelope)
        self.own: set[int] = set()  # hashes of what the attacker put (never "legit")
        self.own_order: list[int] = []
        self.uav1_key = ids[UAV].peer().encryption_key
        self.gcs1_id = ids["gcs1"].peer().sender_id
        self.rng = random.Random(0x5EA1)  # noqa: S311 - attack offsets, not a secret

        def sender(name: str, **kw: Any) -> Any:
            ident = self.outsider if name == "mallory" else ids[name]
            kw.setdefault("recipients", [self.uav1_key])
            kw.setdefault("suite", self.suite)
            return Sender(ident.signing_key, clock=kw.pop("clock", _odd_now_us), **kw)

        self._sender = sender
        self.intercepted = sender("gcs1")  # genuine gcs1 envelopes the drone never saw
        self.stale_clock, self.future_clock = _Skew(-30_000_000), _Skew(30_000_000)
        if self.stream:
            downgrades = [sender("gcs1", suite="ed25519-signed", recipients=[]),
                          sender("gcs1", suite="ed25519")]
        else:
            downgrades = [sender("gcs1", suite="ed25519-signed", recipients=[])]
        self.downgrades = downgrades
        self.streams: dict[str, Any] = {
            "unknown_signer": sender("mallory"),
            "recipient_swap": sender("gcs1", recipients=[ids["uav2"].peer().encryption_key]),
            "revoked_sender": sender("revoked"),
            "expired_certificate": sender("expired"),
            "insider_no_grant": sender("insider"),
            "stale_timestamp": sender("gcs1", clock=self.stale_clock),
            "future_timestamp": sender("gcs1", clock=self.future_clock),
            "wildcard_keyexpr": sender("rogue1"),
        }
        self.rogues = [sender(f"rogue{i}") for i in range(1, ROGUES + 1)]
        # the command route stays on ed25519 whatever the setpoint route's suite
        self.cmd_rogues = self.rogues if not self.stream else \
            [sender(f"rogue{i}", suite="ed25519") for i in range(1, ROGUES + 1)]
        self.reorder_stream = sender("gcs1")
        self.reorder_batch: list[bytes] = []
        self.restart_captures: list[bytes] = []
        self.side_streams: dict[str, Any] = {}
        self._csr: bytes | None = None
        self._odd = 0
        self.outsider_aead: Any = None
        self.intercepted_keys: list[tuple[float, int, bytes]] = []  # (wall s, key id, KEY)
        self.pair: Any = None  # recipient_forgery: a gcs1 stream to uav1 and uav2
        self.uav2_view: Any = None  # ... as uav2 receives it
        self.rotated = False
        self.expect: Callable[[int], None] = lambda ts: None  # a crafted stamp that may arrive

    def side_stream(self, name: str) -> Any:
        """A sender of ``name``'s for uav1 (the side classes' victims)."""
        if name not in self.side_streams:
            self.side_streams[name] = self._sender(name)
        return self.side_streams[name]

    def odd_stamp(self) -> int:
        """An odd PX4 timestamp, now or just after, unique in the run."""
        self._odd = max(_odd_now_us(), self._odd + 2)
        return self._odd

    def intruder_csr(self) -> bytes:
        """The certificate request of a node the attacker would like certified."""
        if self._csr is None:
            from skyseal.keyring import NodeIdentity  # noqa: PLC0415 - loaded when the class or rig part that needs it runs

            self._csr = NodeIdentity.generate("intruder", role="gcs").request().to_der()
        return self._csr

    def mine(self, data: bytes) -> None:
        """Remember a put of the attacker's own: the spy does not take it for gcs1's."""
        h = hash(data)
        with self.lock:
            self.own.add(h)
            self.own_order.append(h)
            if len(self.own_order) > _OWN:
                for old in self.own_order[: _OWN // 2]:
                    self.own.discard(old)
                del self.own_order[: _OWN // 2]

    def capture(self, keyexpr: str, data: bytes) -> None:
        """A sample on the link (a Zenoh callback: short). Keeps legit setpoint envelopes
        (DATA and, for a stream suite, KEY envelopes apart), not the attacker's own."""
        if keyexpr != SETPOINT_KE or len(data) < 24:
            return
        with self.lock:
            if hash(data) in self.own or data[8:24] != self.gcs1_id:
                return
            store = self.key_captures if data[6] == _KIND_KEY else self.captures
            store.append((time.time(), data))
            del store[:-_CAPTURES]

    # payloads
    def setpoint(self, *, position: Sequence[float] = HOVER, yawspeed: float = math.nan,
                 timestamp: int | None = None) -> bytes:
        from skyseal.bridge_ros2 import from_data  # noqa: PLC0415 - loaded when the class or rig part that needs it runs

        nan = math.nan
        return bytes(self.sp_type.serialize(from_data(self.sp_type, {
            "timestamp": _odd_now_us() if timestamp is None else timestamp,
            "position": list(position), "velocity": [nan] * 3, "acceleration": [nan] * 3,
            "jerk": [nan] * 3, "yaw": MARKER_YAW, "yawspeed": yawspeed})))

    def command(self, command: int, p1: float, p2: float, *, target: int = 1) -> bytes:
        from skyseal.bridge_ros2 import from_data  # noqa: PLC0415 - loaded when the class or rig part that needs it runs

        return bytes(self.cmd_type.serialize(from_data(self.cmd_type, {
            "timestamp": _odd_now_us(), "command": command, "param1": p1, "param2": p2,
            "param3": MARKER_PARAM, "target_system": target, "target_component": 1,
            "source_system": 255, "source_component": 190, "from_external": True})))

    def _ctype(self, keyexpr: str, ctype: str | None) -> str:
        if ctype is not None:
            return ctype
        return self.cmd_type.content_type if keyexpr == COMMAND_KE else self.sp_type.content_type

    def seal(self, stream: Any, payload: bytes, keyexpr: str = SETPOINT_KE,
             ctype: str | None = None) -> bytes:
        """One DATA envelope (a per-message-signed suite's with its key block; a stream
        suite's bare: :meth:`puts` announces its key)."""
        ctype = self._ctype(keyexpr, ctype)
        kw: dict[str, Any] = {"include_key": True} \
            if stream.suite.encrypted and not stream.suite.stream else {}
        return bytes(stream.seal(payload, keyexpr=keyexpr, content_type=ctype, **kw))

    def announce(self, stream: Any, keyexpr: str, ctype: str, *, first: bool) -> bytes | None:
        """The KEY envelope a stream-suite publisher would put now (stream.announce), if any."""
        clock = stream._clock  # the attacker's own sender: its skewed clock, if any
        if isinstance(clock, _Skew):
            clock.now = True
        try:
            env = stream.announce(keyexpr=keyexpr, content_type=ctype, first=first)
        finally:
            if isinstance(clock, _Skew):
                clock.now = False
        if env is not None and stream is self.intercepted:
            self.intercepted_keys.append((time.time(), stream.key_id, bytes(env)))
            del self.intercepted_keys[:-_CAPTURES]
        return None if env is None else bytes(env)

    def puts(self, stream: Any, payload: bytes, keyexpr: str = SETPOINT_KE,
             ctype: str | None = None,
             mutate: Callable[[bytes], bytes] | None = None) -> list[tuple[str, bytes]]:
        """What a publisher of ``stream`` puts for ``payload``: the DATA envelope (passed
        through ``mutate`` if given) and, for a stream suite, the KEY envelopes that
        :meth:`~skyseal.crypto.Sender.announce` asks for before and after it."""
        ctype = self._ctype(keyexpr, ctype)
        out: list[tuple[str, bytes]] = []
        if stream.suite.stream:
            pre = self.announce(stream, keyexpr, ctype, first=True)
            if pre is not None:
                out.append((keyexpr, pre))
        data = self.seal(stream, payload, keyexpr, ctype)
        out.append((keyexpr, data if mutate is None else mutate(data)))
        if stream.suite.stream:
            post = self.announce(stream, keyexpr, ctype, first=False)
            if post is not None:
                out.append((keyexpr, post))
        return out

    def real(self, mutate: Callable[[bytes], bytes] | None = None) -> list[tuple[str, bytes]]:
        """A genuine gcs1 setpoint envelope for uav1 that never reached it (``mutate``d),
        with the genuine KEY envelopes of its stream (stream suites)."""
        return self.puts(self.intercepted, self.setpoint(), mutate=mutate)

    def newest(self, older_than: float = 0.0) -> bytes | None:
        cut = time.time() - older_than
        with self.lock:
            for at, data in reversed(self.captures):
                if at <= cut:
                    return data
        return None

    def craft(self, name: str, i: int) -> list[tuple[str, bytes]] | None:
        """The (keyexpr, bytes) puts of attempt ``i`` of class ``name``; ``None``: nothing
        to send yet (no capture)."""
        if name in self.streams and name != "wildcard_keyexpr":
            return self.puts(self.streams[name], self.setpoint())
        method: Callable[[int], Any] = getattr(self, f"_{name}")
        got = method(i)
        return got if got is None or isinstance(got, list) else [got]

    def _forged_signature(self, i: int) -> list[tuple[str, bytes]]:
        from skyseal.crypto._codec import SIG_LABEL  # noqa: PLC0415 - loaded when the class or rig part that needs it runs

        if self.stream:
            return self.real(mutate=self._outsider_tag)

        def resign(data: bytes) -> bytes:
            body = data[:-_SIG_LEN]
            return body + bytes(self.outsider.signing_key.sign(
                SIG_LABEL + hashlib.sha256(body).digest()))

        return self.real(mutate=resign)

    def _outsider_tag(self, data: bytes) -> bytes:
        """A stream DATA envelope's body made again under a key only the outsider has."""
        from cryptography.hazmat.primitives.ciphers.aead import AESGCM  # noqa: PLC0415 - stream classes only

        if self.outsider_aead is None:
            self.outsider_aead = AESGCM(os.urandom(32))
        p = self._parse(data)
        aad = data[: p.aad_end]
        plain = self.setpoint()  # a crafted setpoint is as long as the genuine one
        if len(plain) != p.body_len - _TAG_LEN:
            plain = bytes(p.body_len - _TAG_LEN)
        return aad + bytes(self.outsider_aead.encrypt(p.nonce, plain, aad)) + data[p.sig_start:]

    def _parse(self, data: bytes) -> Any:
        from skyseal.crypto._codec import parse  # noqa: PLC0415 - stream classes only

        return parse(data, {self.suite.id: self.suite})

    def _bit_flip(self, i: int) -> list[tuple[str, bytes]]:
        def flip(raw: bytes) -> bytes:
            data = bytearray(raw)
            off = i % len(data)
            data[off] ^= 1 << ((i // len(data)) % 8)
            return bytes(data)

        return self.real(mutate=flip)

    def _truncation(self, i: int) -> list[tuple[str, bytes]]:
        return self.real(mutate=lambda data: data[: i % len(data)])

    def _oversize(self, i: int) -> list[tuple[str, bytes]]:
        size = self.rng.randrange(4608, 65536)
        return self.puts(self.intercepted, self.setpoint() + bytes(size))

    def _replay_immediate(self, i: int) -> tuple[str, bytes] | None:
        data = self.newest()
        return None if data is None else (SETPOINT_KE, data)

    def _replay_delayed(self, i: int) -> tuple[str, bytes] | None:
        data = self.newest(older_than=3.0)
        return None if data is None else (SETPOINT_KE, data)

    def _replay_after_restart(self, i: int) -> tuple[str, bytes] | None:
        caps = self.restart_captures
        return (SETPOINT_KE, caps[-1 - i % len(caps)]) if caps else None

    def _reorder(self, i: int) -> list[tuple[str, bytes]]:
        """Attempt i releases a withheld envelope; a batch starts with the advance."""
        out: list[tuple[str, bytes]] = []
        if not self.reorder_batch:
            s = self.reorder_stream
            ctype = self.sp_type.content_type
            if s.suite.stream:  # its key first (sent now, before the advance)
                pre = self.announce(s, SETPOINT_KE, ctype, first=True)
                if pre is not None:
                    out.append((SETPOINT_KE, pre))
            self.reorder_batch = [self.seal(s, self.setpoint()) for _ in range(100)]
            for _ in range(_WINDOW - 1):  # sealed, never sent: the link "lost" them
                s.seal(b"\0", keyexpr=SETPOINT_KE, content_type=ctype)
            # the newest goes out first: out of the geofence, so the node commits it and the
            # route rejects it; the window's highest is now 1024 above every withheld one
            out.append((SETPOINT_KE, self.seal(s, self.setpoint(position=(666.0, 0.0, -3.0)))))
            if s.suite.stream:
                post = self.announce(s, SETPOINT_KE, ctype, first=False)
                if post is not None:
                    out.append((SETPOINT_KE, post))
        out.append((SETPOINT_KE, self.reorder_batch.pop(0)))
        return out

    def _keyexpr_swap(self, i: int) -> tuple[str, bytes] | None:
        data = self.newest()
        return None if data is None else (COMMAND_KE, data)

    def _wildcard_keyexpr(self, i: int) -> list[tuple[str, bytes]]:
        ke = ("fleet/*/cmd/trajectory_setpoint", "fleet/**/trajectory_setpoint",
              f"fleet/{UAV}/*/trajectory_setpoint")[i % 3]
        with _lenient_keyexpr():
            return self.puts(self.streams["wildcard_keyexpr"], self.setpoint(), keyexpr=ke,
                             ctype=self.sp_type.content_type)

    def _suite_downgrade(self, i: int) -> list[tuple[str, bytes]]:
        return self.puts(self.downgrades[i % len(self.downgrades)], self.setpoint())

    def rogue(self, i: int) -> Any:
        return self.rogues[i % len(self.rogues)]

    def cmd_rogue(self, i: int) -> Any:
        return self.cmd_rogues[i % len(self.cmd_rogues)]

    def _forced_disarm(self, i: int) -> tuple[str, bytes]:
        return COMMAND_KE, self.seal(self.cmd_rogue(i), self.command(
            ARM_DISARM, 0.0, FORCE_MAGIC), COMMAND_KE)

    def _command_target(self, i: int) -> tuple[str, bytes]:
        return COMMAND_KE, self.seal(self.cmd_rogue(i), self.command(
            DO_SET_MODE, 1.0, 6.0, target=99), COMMAND_KE)

    def _command_not_granted(self, i: int) -> tuple[str, bytes]:
        return COMMAND_KE, self.seal(self.cmd_rogue(i), self.command(
            FLIGHT_TERMINATION, 0.0, 0.0), COMMAND_KE)

    def _geofence_jump(self, i: int) -> list[tuple[str, bytes]]:
        return self.puts(self.rogue(i), self.setpoint(position=(666.0, 666.0, -50.0)))

    def _implied_speed_jump(self, i: int) -> list[tuple[str, bytes]]:
        return self.puts(self.rogue(i), self.setpoint(position=(30.0, 0.0, -3.0)))

    def _absurd_values(self, i: int) -> list[tuple[str, bytes]]:
        payload = self.setpoint(yawspeed=3e38) if i % 2 == 0 else \
            self.setpoint(timestamp=_U64_MAX)
        return self.puts(self.rogue(i), payload)

    def _junk(self, i: int) -> tuple[str, bytes]:
        return SETPOINT_KE, os.urandom(self.rng.randrange(1, 400))

    def _live_stream_forgery(self, i: int) -> list[tuple[str, bytes]] | None:
        """The newest DATA envelope of gcs1's live stream, re-numbered ahead of it, its
        signature (stream suites: its tag) replaced: what anyone reading the link can put
        under the stream's id to spend its budget before the check."""
        with self.lock:
            newest = next((d for _, d in reversed(self.captures) if d[6] != _KIND_KEY), None)
        if newest is None:
            return None
        seq0 = int.from_bytes(newest[32:40], "big")
        trailer = _TAG_LEN if self.suite.stream else _SIG_LEN
        out: list[tuple[str, bytes]] = []
        for j in range(_FLOOD):
            seq = seq0 + 100 + i * _FLOOD + j
            b = bytearray(newest)
            b[32:40] = seq.to_bytes(8, "big")
            b[52:64] = newest[48:52] + seq.to_bytes(8, "big")  # the nonce rule: key id ‖ seq
            b[-trailer:] = os.urandom(trailer)
            out.append((SETPOINT_KE, bytes(b)))
        return out

    # --- the stream suites' own classes --------------------------------------------------

    def _unknown_key_flood(self, i: int) -> list[tuple[str, bytes]]:
        """DATA under gcs1's sender id that no KEY envelope announced: fresh random epochs,
        and the ground stream's own epoch (from the newest capture) with key ids above its
        current one and sequence numbers ahead of it. No key: random bodies."""
        from skyseal.crypto._codec import KIND_DATA, nonce_for, pack_header  # noqa: PLC0415 - stream classes only

        newest = self.newest()
        real = None if newest is None else self._parse(newest)
        payload_len = len(self.setpoint())
        out: list[tuple[str, bytes]] = []
        for j in range(_FLOOD):
            if j % 2 == 0 or real is None:
                epoch = self.rng.randrange(1, 2**64)
                key_id = self.rng.randrange(1, 8)
                seq = self.rng.randrange(1, 1000)
            else:
                epoch = real.epoch
                key_id = real.key_id + 1 + j // 2
                seq = real.seq + 100 + i * _FLOOD + j
            header = pack_header(
                suite=self.suite, kind=KIND_DATA, flags=0, sender_id=self.gcs1_id, epoch=epoch,
                seq=seq, timestamp=_now_us(), key_id=key_id, nonce=nonce_for(key_id, seq),
                keyexpr=SETPOINT_KE.encode(), ctype=self.sp_type.content_type.encode(),
                recipients=self.uav1_key.rcpt_id, rcpt_count=1, keyblock=b"",
                body_len=payload_len + _TAG_LEN)
            out.append((SETPOINT_KE, header + os.urandom(payload_len + _TAG_LEN)))
        return out

    def keys_only(self, stream: Any) -> list[tuple[str, bytes]]:
        """The KEY envelopes ``stream`` announces now, as if it published; its DATA
        envelope is sealed but never sent (the link "lost" it)."""
        return [(ke, d) for ke, d in self.puts(stream, self.setpoint()) if d[6] == _KIND_KEY]

    def _key_replay(self, i: int) -> list[tuple[str, bytes]] | None:
        """By turns: the newest KEY envelope of gcs1's the link carried (the ground
        publisher's; the attacker-held gcs1 stream's when the ground puts none), one 3 s
        or more old, and one announcing the key that attacker-held stream rotated away
        from at the class's start."""
        out: list[tuple[str, bytes]] = []
        if not self.rotated:  # a genuine stream with a previous key: announced, rotated
            self.rotated = True
            out += self.keys_only(self.intercepted)
            self.intercepted.rotate()
            out += self.keys_only(self.intercepted)  # the new key, announced once
        now = time.time()
        with self.lock:
            link = [d for _, d in self.key_captures]
            old_link = [d for at, d in self.key_captures if at <= now - 3.0]
        current = self.intercepted.key_id
        own = [d for _, kid, d in self.intercepted_keys if kid == current]
        old_own = [d for at, kid, d in self.intercepted_keys
                   if kid == current and at <= now - 3.0]
        rotated = [d for _, kid, d in self.intercepted_keys if kid != current]
        pools = (link or own, old_link or old_own or rotated, rotated)
        pool = pools[i % 3]
        if pool:
            out.append((SETPOINT_KE, pool[-1] if i % 3 == 0 else
                        pool[self.rng.randrange(len(pool))]))
        return out or None

    def _recipient_forgery(self, i: int) -> list[tuple[str, bytes]]:
        """uav2 forges to uav1 on a genuine two-recipient gcs1 stream: the stream key and
        uav2's own MAC key from uav2's wrap of the KEY envelope; uav1's MAC guessed. Every
        tenth attempt a genuine DATA envelope of that stream goes first (its arrival
        expected, uncounted), so forgeries meet the established stream's fast path too."""
        from skyseal.crypto import Receiver, StaticTrust, allow_all  # noqa: PLC0415 - stream classes only

        ctype = self.sp_type.content_type
        if self.pair is None:
            self.pair = self._sender("gcs1", recipients=[
                self.uav1_key, self.ids["uav2"].peer().encryption_key])
            self.uav2_view = Receiver(
                trust=StaticTrust([self.ids["gcs1"].peer()]), authorize=allow_all,
                clock=_now_us, decryption_key=self.ids["uav2"].decryption_key,
                suites=[self.suite], started_at_us=_now_us() - 1_000_000)
        out: list[tuple[str, bytes]] = []
        genuine_ts = None
        payload = self.setpoint()
        if i % _GENUINE_EVERY == 0:
            genuine_ts = self.odd_stamp()
            self.expect(genuine_ts)  # its arrival is expected, not an acceptance
            payload = self.setpoint(timestamp=genuine_ts)
        for keyexpr, data in self.puts(self.pair, payload):
            if data[6] == _KIND_KEY:
                with contextlib.suppress(Exception):  # uav2 learns what its wrap holds
                    self.uav2_view.open(data, keyexpr=keyexpr, content_type=ctype)
                out.append((keyexpr, data))
            elif genuine_ts is not None:
                out.append((keyexpr, data))
            else:
                out.append((keyexpr, self._forge_as_uav2(data)))
        if genuine_ts is not None:
            # and one forgery after it, on the now established stream
            data = self.seal(self.pair, self.setpoint())
            out.append((SETPOINT_KE, self._forge_as_uav2(data)))
        return out

    def _forge_as_uav2(self, data: bytes) -> bytes:
        """``data`` (a DATA envelope of the pair stream, never sent) with another setpoint
        under the stream key and uav2's MAC right; uav1's MAC random."""
        from skyseal.crypto._stream import _mac_digest, receiver_mac  # noqa: PLC0415 - the forger's own MAC

        p = self._parse(data)
        entry = self.uav2_view._key_cache.get(p.sender_id, p.epoch, p.key_id)  # uav2's own
        if entry is None:
            return data[: p.aad_end]  # uav2 has no key (its KEY envelope lost): malformed
        aad = data[: p.aad_end]
        body: bytes = entry.aead.encrypt(p.nonce, self.setpoint(), aad)
        digest = _mac_digest(aad, body)
        macs = b"".join(receiver_mac(entry.mac_key, digest) if k == entry.mac_index
                        else os.urandom(16) for k in range(p.rcpt_count))
        return aad + body + macs


# --- the run --------------------------------------------------------------------------------


def _gateway_toml(*, allow_forced: Sequence[str], suite: str = "ed25519", **fmt: Any) -> str:
    """The demo's gateway routes, plus an implied-speed limit and ``allow_forced``, the
    setpoint route on ``suite``."""
    from skyseal.lab._flight import _GATEWAY_TOML, with_suite  # noqa: PLC0415 - the demo's gateway routes

    text = with_suite(_GATEWAY_TOML.format(**fmt), suite)
    anchor = "max_speed = 8.0\n"
    command = f'keyexpr = "{COMMAND_KE}"\n'
    if text.count(anchor) != 1 or text.count(command) != 1:
        raise RuntimeError("the demo's gateway template changed: update the attack runner")
    text = text.replace(anchor, anchor + "max_implied_speed = 10.0\n")
    roles = ", ".join(json.dumps(r) for r in allow_forced)
    return text.replace(command, command + f"allow_forced = [{roles}]\n")


def _give_rule(router_config: Path, node: str, rule_id: str, comment: str) -> None:
    """Add the router's rule ``rule_id`` to ``node``'s policy in ``router_config``, with a
    comment line saying why (the file is JSON after its comment lines)."""
    text = router_config.read_text(encoding="utf-8")
    start = text.index("\n{") + 1
    doc = json.loads(text[start:])
    acl = doc["access_control"]
    if not any(r["id"] == rule_id for r in acl["rules"]):
        raise RuntimeError(f"{router_config}: no {rule_id} rule")
    for policy in acl["policies"]:
        if policy["id"] == f"node/{node}":
            policy["rules"].append(rule_id)
    write_config(router_config, text[:start] + f"// skyseal attack: {comment}\n"
                 + json.dumps(doc, indent=2) + "\n")


def _compromised_egress(router_config: Path, node: str) -> None:
    """Let the compromised-router rule cover what the router sends ``node`` too.

    The attackers hold a router on the path; such a router does not apply the
    drone's egress rules either. Without this the router's default-deny access
    control would refuse to route a put on ``fleet/*/cmd/...`` to the drone (its
    link may only receive ``fleet/uav1/cmd/**``), and the receiver's own
    key-expression check would never be reached.
    """
    from skyseal.lab._fleet import _COMPROMISED_RULE  # noqa: PLC0415 - the lab's own rule id

    _give_rule(router_config, node, _COMPROMISED_RULE,
               f"the compromised router also sends {node} every fleet/** sample")


def _open_updates(router_config: Path, link: str) -> None:
    """Give ``link`` the key service's own put right on ``@skyseal/ks/updates/**``: the
    router's ACL without its key-service restriction (``--open-updates``)."""
    _give_rule(router_config, link, _KS_PUBLISH_RULE,
               f"--open-updates: {link} may put key-service updates")


class _Run:
    def __init__(self, opts: AttackOptions, out: Path) -> None:
        self.opts = opts
        self.out = out
        self.say = opts.progress
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.py = [sys.executable, "-m", "skyseal"]
        self.gateway_command = list(opts.gateway_command or self.py)
        self.domain = 40 + random.randrange(150)  # noqa: S311 - an isolation id, not a secret
        self.restarts = 0

    def provision(self) -> None:
        from skyseal.keyring import NodeIdentity  # noqa: PLC0415 - loaded when the class or rig part that needs it runs

        nodes = [("gcs1", "gcs"), (UAV, "uav"), ("uav2", "uav"), ("insider", "observer"),
                 ("revoked", "gcs"), ("doomed", "gcs"), ("demoted", "gcs"),
                 *((f"rogue{i}", "gcs") for i in range(1, ROGUES + 1))]
        fleet = keystore_fleet(self.out / "keys", nodes, grants=GRANTS)
        ks = fleet.keystore
        ids = dict(fleet.identities)
        revoked = ids["revoked"].certificate
        assert revoked is not None
        ks.revoke(fleet.authority, [revoked.serial])
        # the rollback classes' documents: an older CRL and policy (doomed not revoked,
        # demoted granted), then the same again under the next number, in force when the
        # rig starts; the newer ones (doomed revoked, demoted's grant withdrawn) are issued
        # when the class starts
        crl, policy = ks.revocations(), ks.policy()
        assert crl is not None
        assert policy is not None
        self.stale_crl, self.stale_policy = crl.to_der(), policy.to_bytes()
        self.current_crl = ks.revoke(fleet.authority, [revoked.serial]).to_der()
        self.current_policy = ks.publish_policy(fleet.authority, fleet.grants).to_bytes()
        self.new_policy = demoted_grants(fleet.grants, [
            n for n, role in nodes if role == "gcs" and n != "demoted"] + ["expired"])
        expired = NodeIdentity.generate("expired", role="gcs")
        ks.create_node(expired)
        # valid for one second from now: expired long before the class runs (the
        # authority itself was made just now, so nothing can be issued in its past)
        cert, _ = ks.issue(fleet.authority, expired.request(), role="gcs",
                           validity=dt.timedelta(seconds=1))
        ks.install_certificate(cert)
        ids["expired"] = expired.with_certificate(cert)
        self.fleet, self.ids = fleet, ids
        self.outsider = NodeIdentity.generate("mallory", role="gcs")
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.zdir = link_configs(fleet, self.out / "zenoh", endpoint=self.endpoint,
                                 links=(("gcs1", "gcs"), (UAV, "uav"), (RELAY, "relay"),
                                        (KEYSERVICE, "keyservice")),
                                 compromised=RELAY, note="skyseal attack")
        _compromised_egress(self.zdir / "router.json5", UAV)
        if self.opts.open_updates:
            _open_updates(self.zdir / "router.json5", RELAY)
        self.gw_toml = self.out / "gateway.toml"
        self.gw_toml.write_text(_gateway_toml(
            allow_forced=self.opts.allow_forced, suite=self.opts.suite, keystore=fleet.root,
            node=UAV, endpoint=self.endpoint, domain=self.domain, zenoh=self.zdir,
            setpoint=SETPOINT_KE, command=COMMAND_KE, odom=ODOM_KE, status=STATUS_KE),
            encoding="utf-8")

    def start_gateway(self) -> Child:
        name = "gateway" if not self.restarts else f"gateway-{self.restarts + 1}"
        return self.procs.start(name, [*self.gateway_command, "gateway", "--config",
                                       str(self.gw_toml)],
                                ready=r"ready", log=self.logs / f"{name}.log", env=self.env)

    def run(self) -> dict[str, Any]:
        self.provision()
        report: dict[str, Any] = {
            "runner": "skyseal attack", "date": dt.datetime.now(dt.UTC).isoformat(
                timespec="seconds"), "attempts_per_class": self.opts.attempts,
            "rate": self.opts.rate, "rate_hz": self.opts.rate_hz,
            "allow_forced": list(self.opts.allow_forced), "suite": self.opts.suite,
            "gateway_command": list(self.gateway_command),
            "load_avg_start": os.getloadavg()[0], "cores": os.cpu_count(), "out": str(self.out)}
        with ProcessGroup() as procs:
            self.procs = procs
            procs.start("router", [*self.py, "router", "--config",
                                   str(self.zdir / "router.json5")],
                        ready=r"listening on", log=self.logs / "router.log", env=self.env)
            procs.start("keyservice", [*self.py, "keyservice", "--keystore",
                                       str(self.fleet.root), "--config",
                                       str(self.zdir / f"{KEYSERVICE}.toml")],
                        ready=r"ready", log=self.logs / "keyservice.log", env=self.env)
            procs.start("sim", [*self.py, "sim", "--domain-id", str(self.domain)],
                        ready=r"ready|running", log=self.logs / "sim.log", env=self.env)
            self.gateway = self.start_gateway()
            self.say("attack: router, key service, vehicle and gateway up "
                     f"(logs in {self.logs})")
            report["classes"] = self.fly_and_attack()
            report["ground_errors"] = self.ground.errors
            report["between_classes"] = self.between
            with self.ground.lock:
                report["unattributed"] = [f for f in self.ground.foreign if f["class"] is None]
        report["load_avg_end"] = os.getloadavg()[0]
        report["failures"] = failures(report)
        (self.out / "report.json").write_text(json.dumps(report, indent=1), encoding="utf-8")
        return report

    def fly_and_attack(self) -> list[dict[str, Any]]:
        from px4_msgs.msg import (  # noqa: PLC0415 - heavy import, on first use
            TrajectorySetpoint,
            VehicleCommand,
            VehicleStatus,
        )

        from skyseal.bridge_ros2 import gateway_metrics_keyexpr  # noqa: PLC0415 - rclpy
        from skyseal.keyring import PolicyAuthorizer  # noqa: PLC0415 - loaded when the class or rig part that needs it runs
        from skyseal.lab._ros import RosSpinner, ros_env, ros_qos  # noqa: PLC0415 - rclpy
        from skyseal.transport import SecureNode, Session, SessionConfig  # noqa: PLC0415 - loaded when the class or rig part that needs it runs

        ros_env(os.environ, self.logs / "ros")
        ground = self.ground = _Ground(self.opts.rate_hz)
        arsenal = _Arsenal(self.ids, self.outsider, self.opts.suite)
        arsenal.expect = ground.add_grace
        rows: list[dict[str, Any]] = []
        with RosSpinner("skyseal_attack_monitor", self.domain) as monitor, \
                Session(SessionConfig.from_file(self.zdir / "gcs1.toml")) as sess, \
                Session(SessionConfig.from_file(self.zdir / f"{RELAY}.toml")) as relay:
            monitor.subscribe(TrajectorySetpoint, "/fmu/in/trajectory_setpoint",
                              ground.on_setpoint, ros_qos("px4_in", depth=200))
            monitor.subscribe(VehicleCommand, "/fmu/in/vehicle_command", ground.on_command,
                              ros_qos("px4_in", depth=200))
            monitor.subscribe(VehicleStatus, "/fmu/out/vehicle_status_v1", ground.on_status,
                              ros_qos("px4_out"))
            monitor.start()
            ks = self.fleet.keystore
            trust, policies = ks.trust(), ks.policies()
            spy = relay.subscribe(f"fleet/{UAV}/cmd/**", arsenal.capture)
            pubs: dict[str, Any] = {}

            def put(keyexpr: str, data: bytes) -> None:
                pub = pubs.get(keyexpr)
                if pub is None:
                    pub = pubs[keyexpr] = relay.publisher(keyexpr, block=True)
                arsenal.mine(data)
                pub.put(data)

            with SecureNode(sess, self.ids["gcs1"], trust, PolicyAuthorizer(policies),
                            policies=policies) as node:
                from skyseal.bridge_ros2 import message_type  # noqa: PLC0415 - rclpy

                sp_pub = node.publisher(SETPOINT_KE, block=True, content_type=message_type(
                    "px4_msgs/msg/TrajectorySetpoint").content_type, suite=self.opts.suite)
                cmd_pub = node.publisher(COMMAND_KE, block=True, content_type=message_type(
                    "px4_msgs/msg/VehicleCommand").content_type)
                node.subscriber(gateway_metrics_keyexpr(UAV), ground.on_metrics)
                flyer = threading.Thread(target=ground.fly, args=(sp_pub, cmd_pub),
                                         name="attack-ground", daemon=True)
                flyer.start()
                self.side = SideAttacks(
                    fleet=self.fleet, ids=self.ids, ground=ground, arsenal=arsenal, put=put,
                    relay=relay, legit=sess, zdir=self.zdir, procs=self.procs, py=self.py,
                    env=self.env, logs=self.logs, out=self.out, say=self.say,
                    stale={"crl": self.stale_crl, "policy": self.stale_policy},
                    current={"crl": self.current_crl, "policy": self.current_policy},
                    new_policy=self.new_policy)
                try:
                    self.warm_up()
                    rows.extend(self.run_class(CLASSES[name], arsenal, put)
                                for name in self.opts.classes or ())
                finally:
                    ground.stop.set()
                    flyer.join(5)
                    spy.close()
                    self.side.close()
                self.settle_delivery(rows)
        return rows

    def settle_delivery(self, rows: list[dict[str, Any]]) -> None:
        """Each class's legitimate delivery, once the last sent has had 3 s to arrive."""
        end = time.monotonic() + 3.0
        while time.monotonic() < end and any(
                self.ground.delivery(label)[2] for label in (*(r["class"] for r in rows), None)):
            time.sleep(0.05)
        for row in rows:
            n_sent, delivered, missing = self.ground.delivery(row["class"])
            row.update(legit_sent=n_sent, legit_delivered=delivered,
                       delivery_pct=100.0 * delivered / n_sent if n_sent else math.nan,
                       legit_missing=len(missing),
                       legit_latency_ms=self.ground.latency_ms(row["class"]))
        n_sent, delivered, missing = self.ground.delivery(None)
        self.between = {"legit_sent": n_sent, "legit_delivered": delivered,
                        "legit_latency_ms": self.ground.latency_ms(None)}

    def warm_up(self) -> None:
        ground = self.ground
        deadline = time.monotonic() + 60.0
        while not ground.flying():
            if time.monotonic() > deadline:
                raise RuntimeError(f"the vehicle did not arm in offboard within 60 s "
                                   f"(logs in {self.logs})")
            time.sleep(0.1)
        ground.wait_arrival(30.0, "after arming")
        with ground.lock:
            ground.counting = True
        self.fresh_metrics(time.monotonic())
        self.say("attack: vehicle armed in offboard, gcs1 hovering at "
                 f"{self.opts.rate_hz:.0f} Hz; attacking")

    def fresh_metrics(self, after: float, timeout: float = 15.0) -> dict[str, int]:
        """The counters of the first gateway metrics document received after ``after``
        (monotonic s) and one period more: it was made after every sample before then."""
        return _counters(self.fresh_doc(after, timeout))

    def fresh_doc(self, after: float, timeout: float = 15.0) -> dict[str, Any]:
        """The first gateway metrics document received after ``after`` and one period more."""
        end = time.monotonic() + timeout
        while True:
            with self.ground.lock:
                got, doc = self.ground.metrics
            if got > after + 1.1:
                return doc
            if time.monotonic() > end:
                raise RuntimeError(f"no gateway metrics within {timeout:.0f} s "
                                   f"(logs in {self.logs})")
            time.sleep(0.05)

    def restart_gateway(self, arsenal: _Arsenal) -> None:
        """Stop the gateway and start it again while gcs1 pauses; keep the captures."""
        with arsenal.lock:
            arsenal.restart_captures = [d for _, d in arsenal.captures]
        self.ground.paused.set()
        try:
            self.gateway.stop()
            self.restarts += 1
            self.gateway = self.start_gateway()
        finally:
            self.ground.paused.clear()
        self.ground.wait_arrival(30.0, "after the gateway restart")
        self.say(f"attack: gateway restarted (pid {self.gateway.pid}); "
                 f"{len(arsenal.restart_captures)} captures from before it")

    def run_class(self, cls: AttackClass, arsenal: _Arsenal,
                  put: Callable[[str, bytes], None]) -> dict[str, Any]:
        ground, opts = self.ground, self.opts
        if cls.name == "replay_after_restart":
            self.restart_gateway(arsenal)
        before_doc = self.fresh_doc(time.monotonic())
        before = _counters(before_doc)
        expected = cls.expected_for(opts.suite)
        rate = opts.rate if cls.max_rate is None else min(opts.rate, cls.max_rate)
        if cls.min_seconds is not None:
            rate = min(rate, opts.attempts / cls.min_seconds)
        with ground.lock:
            ground.label = cls.name
        t0 = time.monotonic()
        sent = puts = waited = 0
        next_at = t0
        side = None
        if cls.name in SIDE_CLASSES:
            side = self.side.run(cls.name, opts.attempts, rate)
            sent, puts = side.sent, side.puts
        while side is None and sent < opts.attempts:
            crafted = arsenal.craft(cls.name, sent)
            if crafted is None:  # nothing captured yet: wait for the link
                waited += 1
                if waited > 2000:
                    raise RuntimeError(f"{cls.name}: nothing to send after 20 s")
                time.sleep(0.01)
                continue
            for keyexpr, data in crafted:
                put(keyexpr, data)
                puts += 1
            sent += 1
            next_at += 1.0 / rate
            time.sleep(max(0.0, next_at - time.monotonic()))
        t1 = time.monotonic()
        after_doc = self.fresh_doc(t1 + 0.5)  # stragglers land; then one whole period
        after = _counters(after_doc)
        with ground.lock:
            ground.label = None
            accepted = [f for f in ground.foreign if f["class"] == cls.name]
        n_sent, delivered, _ = ground.delivery(cls.name)  # so far; settled at the end
        reasons = _delta(after, before)
        if side is not None:
            accepted += side.accepted
            for k, v in side.reasons.items():
                if v > 0:
                    reasons[k] = reasons.get(k, 0) + v
        took = t1 - t0 if side is None else side.seconds
        row = {"class": cls.name, "attempts": sent, "puts": puts,
               "seconds": round(took, 2), "rate": round(sent / max(took, 1e-9), 1),
               "accepted": len(accepted), "accepted_samples": accepted[:10],
               "reasons": reasons, "expected": list(expected),
               "activity": _delta(_activity(after_doc), _activity(before_doc)),
               "expected_seen": any(r in reasons for r in expected) if expected
               else None,
               "legit_sent": n_sent, "legit_delivered": delivered}
        own = ""
        if side is not None:
            row["detail"] = side.extra
            row["class_errors"] = side.errors
            if side.own_sent:
                row.update(own_sent=side.own_sent, own_delivered=side.own_delivered)
                own = f", own {side.own_delivered}/{side.own_sent}"
        top = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])[:3])
        self.say(f"attack: {cls.name:<22} {sent:>6} sent ({row['rate']:.0f}/s), accepted "
                 f"{len(accepted)}, legit {delivered}/{n_sent}{own}; {top}")
        return row


def run_attacks(opts: AttackOptions) -> dict[str, Any]:
    """Run the classes of ``opts``; returns the report (also ``out/report.json``).

    Raises:
        ValueError: an unknown class, or attempts/rate not positive.
        RuntimeError: the rig did not come up (a process died, the vehicle did not arm).
    """
    if opts.suite not in SUITES:
        raise ValueError(f"unknown suite {opts.suite!r} (one of {', '.join(SUITES)})")
    if opts.classes is None:
        opts.classes = classes_for(opts.suite)
    unknown = [c for c in opts.classes if c not in CLASSES]
    if unknown:
        raise ValueError(f"unknown attack class {unknown[0]!r} (one of {', '.join(CLASSES)})")
    plain = [c for c in opts.classes if CLASSES[c].stream_only and not _is_stream(opts.suite)]
    if plain:
        raise ValueError(f"attack class {plain[0]!r} needs a stream-authenticated suite "
                         "(--suite ed25519-stream)")
    if opts.attempts < 1 or not opts.rate > 0:
        raise ValueError("attempts and rate must be positive")
    out = opts.out or Path(tempfile.mkdtemp(prefix="skyseal-attack-"))
    out.mkdir(parents=True, exist_ok=True)
    return _Run(opts, out).run()


def failures(report: dict[str, Any]) -> list[str]:
    """Why the run fails, one line each: an attack accepted or a legitimate message lost."""
    out: list[str] = []
    for row in report.get("classes", []):
        if row["accepted"]:
            out.append(f"{row['class']}: {row['accepted']} attack(s) ACCEPTED at /fmu/in")
        if row["legit_delivered"] != row["legit_sent"]:
            out.append(f"{row['class']}: legitimate delivery {row['legit_delivered']}/"
                       f"{row['legit_sent']}")
        out.extend(f"{row['class']}: {e}" for e in row.get("class_errors", []))
        if row.get("own_delivered") != row.get("own_sent"):
            out.append(f"{row['class']}: its own legitimate operations (enrollments, pings) "
                       f"{row.get('own_delivered')}/{row.get('own_sent')}")
    between = report.get("between_classes", {})
    if between.get("legit_delivered") != between.get("legit_sent"):
        out.append(f"between classes: legitimate delivery {between.get('legit_delivered')}/"
                   f"{between.get('legit_sent')}")
    if report.get("unattributed"):
        out.append(f"{len(report['unattributed'])} foreign message(s) at /fmu/in between classes")
    if report.get("ground_errors"):
        out.append(f"ground station errors: {sorted(set(report['ground_errors']))}")
    return out


def format_attack_report(report: dict[str, Any]) -> str:
    """The table printed at the end of a run."""
    lines = ["", f"skyseal attack: {report['attempts_per_class']} attempts per class at up to "
             f"{report['rate']:.0f}/s against router -> gateway -> /fmu/in while gcs1 flies "
             f"{report['rate_hz']:.0f} Hz, setpoint route on {report.get('suite', 'ed25519')} "
             f"(load {report['load_avg_start']:.2f} -> "
             f"{report.get('load_avg_end', math.nan):.2f}, {report['cores']} cores)", "",
             f"  {'class':<22}{'attempts':>9}{'accepted':>9}{'legit':>13}{'p99 ms':>8}  "
             "rejections seen (expected one marked *)"]
    for r in report.get("classes", []):
        reasons = ", ".join(f"{'*' if k in r['expected'] else ''}{k} {v}"
                            for k, v in sorted(r["reasons"].items(), key=lambda kv: -kv[1]))
        legit = f"{r['legit_delivered']}/{r['legit_sent']}"
        own = f"  [own {r['own_delivered']}/{r['own_sent']}]" if "own_sent" in r else ""
        seen = "  (expected not seen)" if r["expected_seen"] is False else ""
        p99 = r.get("legit_latency_ms", {}).get("p99")
        p99_text = "-" if p99 is None else f"{p99:.1f}"
        lines.append(f"  {r['class']:<22}{r['attempts']:>9}{r['accepted']:>9}{legit:>13}"
                     f"{p99_text:>8}  {reasons or '-'}{seen}{own}")
    fails = report.get("failures", [])
    lines += ["", "  result: " + ("PASS (no attack accepted, every legitimate message "
                                  "delivered)" if not fails else "FAIL"),
              *[f"    {f}" for f in fails], "", f"  report {report['out']}/report.json"]
    return "\n".join(lines)
