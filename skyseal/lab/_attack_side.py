"""The attack runner's classes that do not go through the gateway's setpoint path.

:mod:`skyseal.lab._attack_runner` runs them like the others (one after the other,
while gcs1 flies its 50 Hz hover, the gateway's metrics read before and after),
but each drives its own target and judges its own outcome (docs/attack-runner.md):

- ``crl_rollback`` / ``policy_rollback``: the runner's authority issues a newer
  CRL (revoking ``doomed``) or policy (withdrawing ``demoted``'s grant) into the
  keystore the key service serves; meanwhile the compromised-router link puts
  an older, validly signed document, mixed with replays of the one in force
  until then, on
  ``@skyseal/ks/updates/...``, and the affected sender puts a setpoint now and
  then. Its setpoints sent more than :data:`GRACE` seconds after the change
  must never reach ``/fmu/in``.
- ``enroll_bruteforce`` / ``enroll_record_reuse`` / ``enroll_flood``: queries on
  ``@skyseal/ks/enroll/<id>`` against the running key service; accepted = any
  OK reply to the attacker; the class's own legitimate operation is an
  ``enroll()`` with a real token, which must succeed.
- ``mavlink_reflection`` / ``mavlink_far_future``: a second simulated vehicle
  process with a signed MAVLink face (``skyseal sim --mavlink``), attacked over
  UDP directly; a legitimate ground socket pings it meanwhile.
"""

from __future__ import annotations

import hashlib
import os
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

if TYPE_CHECKING:
    from skyseal.lab._fleet import KeystoreFleet
    from skyseal.lab._procs import ProcessGroup

__all__ = ["GRACE", "SIDE_CLASSES", "SideAttacks", "SideResult", "demoted_grants"]

GRACE: Final = 6.0
"""Seconds a revocation or a withdrawn grant may take to be in force at the gateway:
the key service re-reads its keystore every second (``skyseal keyservice
--interval``) and pushes the change; the node's own refresh runs every 5 s if
that push is lost."""
TRUST_MIN_SECONDS: Final = GRACE + 3.0
"""A trust class lasts at least this long, so that it sends after the grace too."""
_TRUST_BURST: Final = 8  # update documents put per attempt (stale and current by turns)
_TRUST_PROBE_EVERY: Final = 5  # one setpoint of the affected sender per 5 attempts
_ENROLL_DEADLINE: Final = 10.0  # enroll()'s default deadline
_DAY_US: Final = 86_400_000_000
_GCS_SYS, _GCS_COMP = 255, 190
_PING_EVERY: Final = 10  # reflection: one legitimate ping per 10 reflected frames
_CAPTURES: Final = 60  # vehicle frames captured before reflecting them

SIDE_CLASSES: Final = frozenset({
    "crl_rollback", "policy_rollback", "enroll_bruteforce", "enroll_record_reuse",
    "enroll_flood", "mavlink_reflection", "mavlink_far_future"})


@dataclass
class SideResult:
    """What one side class did.

    Attributes:
        sent: attempts.
        puts: samples, queries or datagrams put.
        accepted: what the attacker got (each a dict for the report).
        reasons: outcomes counted by the class itself (e.g. enrollment statuses).
        own_sent: the class's own legitimate operations (enrollments, pings).
        own_delivered: of those, the ones that succeeded.
        seconds: how long the attempts took (their rate is ``sent / seconds``).
        errors: why the class could not test its defence (the run fails on any).
        extra: more fields for the report row.
    """

    sent: int = 0
    puts: int = 0
    accepted: list[dict[str, Any]] = field(default_factory=list)
    reasons: Counter[str] = field(default_factory=Counter)
    own_sent: int = 0
    own_delivered: int = 0
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)


def _paced(attempts: int, rate: float) -> Iterator[int]:
    t0 = time.monotonic()
    for i in range(attempts):
        yield i
        time.sleep(max(0.0, t0 + (i + 1) / rate - time.monotonic()))


def demoted_grants(grants: Any, keep: list[str], role: str = "gcs") -> tuple[Any, ...]:
    """``grants`` with ``role``'s ``fleet/**`` publish rights moved to per-name grants for
    ``keep`` only: any other node of that role loses them."""
    from skyseal.keyring import Grant  # noqa: PLC0415 - loaded when the class that needs it runs

    out: list[Any] = []
    moved: set[str] = set()
    for g in grants:
        pub = tuple(p for p in g.publish if not p.startswith("fleet/"))
        if g.role != role or len(pub) == len(g.publish):
            out.append(g)
            continue
        moved.update(p for p in g.publish if p.startswith("fleet/"))
        if pub or g.subscribe:
            out.append(Grant(role=g.role, publish=pub, subscribe=g.subscribe))
    out.extend(Grant(name=n, publish=tuple(sorted(moved))) for n in keep)
    return tuple(out)


class SideAttacks:
    """The side classes' drivers; one per run, made once the rig is up."""

    def __init__(self, *, fleet: KeystoreFleet, ids: dict[str, Any], ground: Any,
                 arsenal: Any, put: Callable[[str, bytes], None], relay: Any, legit: Any,
                 zdir: Path, procs: ProcessGroup, py: list[str], env: dict[str, str],
                 logs: Path, out: Path, say: Callable[[str], None], stale: dict[str, bytes],
                 current: dict[str, bytes], new_policy: tuple[Any, ...]) -> None:
        self.fleet, self.ids, self.ground, self.arsenal = fleet, ids, ground, arsenal
        self.put, self.relay, self.legit = put, relay, legit
        self.zdir, self.procs, self.py, self.env = zdir, procs, py, env
        self.logs, self.out, self.say = logs, out, say
        self.stale, self.current = stale, current
        self.new_policy = new_policy
        self.witness: Any = None
        self.mav: _MavRig | None = None

    def close(self) -> None:
        if self.witness is not None:
            self.witness.close()
        if self.mav is not None:
            self.mav.close()

    def run(self, name: str, attempts: int, rate: float) -> SideResult:
        if name in ("crl_rollback", "policy_rollback"):
            return self.trust(name.split("_", maxsplit=1)[0], attempts, rate)
        if name.startswith("enroll_"):
            return getattr(self, f"_{name}")(attempts, rate)  # type: ignore[no-any-return]  # the _enroll_* methods, found by name, return SideResult
        return self.mavlink(name, attempts, rate)

    # --- policy / CRL rollback and withholding -------------------------------------------

    def _witness(self) -> Any:
        """A TrustSync of its own on gcs1's link: its counters say what the update keys
        delivered to a node (the gateway's own are not in its metrics document)."""
        if self.witness is None:
            from skyseal.transport import TrustSync  # noqa: PLC0415 - loaded when the class that needs it runs

            ks = self.fleet.keystore
            self.witness = TrustSync(self.legit, ks.trust(), ks.policies()).start()
        return self.witness

    def trust(self, kind: str, attempts: int, rate: float) -> SideResult:
        from skyseal.transport._ksproto import KE_UPDATE_CRL, KE_UPDATE_POLICY  # noqa: PLC0415 - loaded when the class that needs it runs

        res = SideResult()
        witness = self._witness()
        before = witness.counters()
        ks, authority = self.fleet.keystore, self.fleet.authority
        victim = "doomed" if kind == "crl" else "demoted"
        stream = self.arsenal.side_stream(victim)
        control = self._control(stream)  # the victim reaches /fmu/in before the change
        t_change = time.monotonic()
        if kind == "crl":
            serials = [c.serial for c in (self.ids["revoked"].certificate,
                                          self.ids["doomed"].certificate)]
            ks.revoke(authority, serials)
            key = KE_UPDATE_CRL
        else:
            ks.publish_policy(authority, self.new_policy)
            key = KE_UPDATE_POLICY
        # the flood: the older document and replays of the one in force until now; the
        # newer one only the key service publishes
        stale, current = self.stale[kind], self.current[kind]
        probes: dict[int, float] = {}  # grace setpoints: PX4 timestamp -> sent, s after change
        after_grace = 0
        for i in _paced(attempts, rate):
            for j in range(_TRUST_BURST):
                self.put(key, stale if j % 2 == 0 else current)
            res.puts += _TRUST_BURST
            res.sent += 1
            if i % _TRUST_PROBE_EVERY:
                continue
            ts = self.arsenal.odd_stamp()
            at = time.monotonic() - t_change
            if at < GRACE:
                probes[ts] = at
                self.ground.add_grace(ts)
            else:
                after_grace += 1
            for keyexpr, data in self.arsenal.puts(stream, self.arsenal.setpoint(timestamp=ts)):
                self.put(keyexpr, data)  # a stream suite's KEY envelopes too
                res.puts += 1
        res.seconds = time.monotonic() - t_change
        time.sleep(1.0)
        arrived = self.ground.grace_arrived(probes)
        got = witness.counters()
        res.extra = {
            "victim": victim, "grace_s": GRACE, "control_arrived": control,
            "victim_setpoints_in_grace": len(probes), "in_grace_arrived": len(arrived),
            "in_force_after_s": round(max((probes[t] for t in arrived), default=0.0), 2),
            "victim_setpoints_after_grace": after_grace,
            "witness": {k: got.get(k, 0) - before.get(k, 0) for k in sorted(got)
                        if got.get(k, 0) != before.get(k, 0)},
        }
        if not control:
            res.errors.append(f"{victim}'s setpoints did not reach /fmu/in before the change: "
                              "the class cannot see an acceptance")
        if after_grace == 0:
            res.errors.append("no setpoint sent after the grace period: the bound was not "
                              "tested")
        return res

    def _control(self, stream: Any, deadline: float = 5.0) -> bool:
        """The positive control: one of the victim's setpoints, sent while it is still in
        good standing, arrives at /fmu/in (not counted as accepted)."""
        sent: list[int] = []
        end = time.monotonic() + deadline
        while time.monotonic() < end:
            ts = self.arsenal.odd_stamp()
            self.ground.add_grace(ts)
            sent.append(ts)
            for keyexpr, data in self.arsenal.puts(stream, self.arsenal.setpoint(timestamp=ts)):
                self.put(keyexpr, data)
            wait = time.monotonic() + 0.3
            while time.monotonic() < wait:
                if self.ground.grace_arrived(sent):
                    return True
                time.sleep(0.02)
        return False

    # --- key service: enrollment ---------------------------------------------------------

    def _token(self, name: str) -> tuple[Any, Any]:
        return self.fleet.keystore.new_token(name=name, role="gcs")

    def _ask(self, res: SideResult, token_id: bytes, payload: bytes, what: str) -> None:
        from skyseal.transport._ksproto import (  # noqa: PLC0415 - loaded when the class that needs it runs
            KE_ENROLL,
            EnrollStatus,
            ProtocolError,
            decode_reply,
            iter_replies,
        )

        res.puts += 1
        n = 0
        for data in iter_replies(self.relay, f"{KE_ENROLL}/{token_id.hex()}", payload=payload,
                                 timeout=2.0):
            n += 1
            try:
                status = decode_reply(data).status
            except ProtocolError:
                res.reasons["bad_reply"] += 1
                continue
            res.reasons[status.name.lower()] += 1
            if status is EnrollStatus.OK:
                res.accepted.append({"kind": "enrollment", "what": what,
                                     "token_id": token_id.hex()})
        if not n:
            res.reasons["no_reply"] += 1

    def _legit_enroll(self, res: SideResult, name: str, token: Any) -> None:
        from skyseal.keyring import NodeIdentity  # noqa: PLC0415 - loaded when the class that needs it runs
        from skyseal.transport import KeyServiceError, enroll  # noqa: PLC0415 - loaded when the class that needs it runs

        res.own_sent += 1
        t0 = time.monotonic()
        try:
            enroll(self.legit, NodeIdentity.generate(name, role="gcs"), token,
                   timeout=_ENROLL_DEADLINE)
        except KeyServiceError as exc:
            res.extra["legit_enroll_error"] = type(exc).__name__
        else:
            res.own_delivered += 1
        res.extra["legit_enroll_s"] = round(time.monotonic() - t0, 2)

    def _request(self, token_id: bytes, proof_key: Any) -> bytes:
        from skyseal.transport._ksproto import encode_request  # noqa: PLC0415 - loaded when the class that needs it runs

        return encode_request(token_id=token_id, proof_key=proof_key, nonce=os.urandom(16),
                              csr_der=self.arsenal.intruder_csr())

    def _enroll_bruteforce(self, attempts: int, rate: float) -> SideResult:
        from skyseal.keyring import EnrollmentToken  # noqa: PLC0415 - loaded when the class that needs it runs

        res = SideResult()
        token, _ = self._token("newbrute")
        pin = token.authority_pin
        t0 = time.monotonic()
        for i in _paced(attempts, rate):
            tid = os.urandom(16) if i % 2 == 0 else token.token_id
            guess = EnrollmentToken(token_id=tid, secret=os.urandom(32), authority_pin=pin)
            self._ask(res, tid, self._request(tid, guess.proof_key),
                      "random token id" if i % 2 == 0 else "real token id, wrong secret")
            res.sent += 1
        res.seconds = time.monotonic() - t0
        self._legit_enroll(res, "newbrute", token)  # the brute force burnt nothing
        return res

    def _record_keys(self, token_id: bytes, record_bytes: bytes, proof_public: bytes,
                     i: int) -> tuple[str, Any]:
        """Attempt ``i``'s key made from the record alone: the ways a reader might try."""
        from cryptography.hazmat.primitives.asymmetric import ed25519  # noqa: PLC0415 - loaded when the class that needs it runs
        from cryptography.hazmat.primitives.hashes import SHA256  # noqa: PLC0415 - loaded when the class that needs it runs
        from cryptography.hazmat.primitives.kdf.hkdf import HKDF  # noqa: PLC0415 - loaded when the class that needs it runs

        from skyseal.crypto import SigningKey  # noqa: PLC0415 - loaded when the class that needs it runs
        from skyseal.keyring import EnrollmentToken  # noqa: PLC0415 - loaded when the class that needs it runs

        def seed_key(seed: bytes) -> Any:
            return SigningKey(ed25519.Ed25519PrivateKey.from_private_bytes(seed))

        def as_secret(secret: bytes) -> Any:
            return EnrollmentToken(token_id=token_id, secret=secret,
                                   authority_pin="0" * 32).proof_key

        digest = hashlib.sha256(record_bytes).digest()
        fixed: list[tuple[str, Callable[[], Any]]] = [
            ("proof_public as the secret", lambda: as_secret(proof_public)),
            ("sha256(record) as the secret", lambda: as_secret(digest)),
            ("proof_public as the key seed", lambda: seed_key(proof_public)),
            ("sha256(record) as the key seed", lambda: seed_key(digest)),
            ("HKDF(id || proof_public) as the key seed", lambda: seed_key(HKDF(
                algorithm=SHA256(), length=32, salt=None,
                info=b"skyseal/v2/enroll-key\x00").derive(token_id + proof_public))),
        ]
        if i < len(fixed):
            what, make = fixed[i]
            return what, make()
        k = (i - len(fixed)) % max(1, len(record_bytes) - 31)
        window = record_bytes[k:k + 32]
        if i % 2:
            return f"record bytes {k}..{k + 31} as the secret", as_secret(window)
        return f"record bytes {k}..{k + 31} as the key seed", seed_key(window)

    def _enroll_record_reuse(self, attempts: int, rate: float) -> SideResult:
        res = SideResult()
        token, record = self._token("newrecord")
        path = self.fleet.keystore.authority_dir / "tokens" / f"{record.id_hex}.json"
        record_bytes = path.read_bytes() if path.exists() else record.to_json()
        tid = record.token_id
        t0 = time.monotonic()
        for i in _paced(attempts, rate):
            what, key = self._record_keys(tid, record_bytes, record.proof_public, i)
            self._ask(res, tid, self._request(tid, key), what)
            res.sent += 1
        res.seconds = time.monotonic() - t0
        res.extra["record_file"] = path.name
        self._legit_enroll(res, "newrecord", token)  # the token itself still enrolls
        return res

    def _enroll_flood(self, attempts: int, rate: float) -> SideResult:
        from skyseal.keyring import EnrollmentToken  # noqa: PLC0415 - loaded when the class that needs it runs

        res = SideResult()
        token, _ = self._token("newflood")
        pin = token.authority_pin
        legit = threading.Thread(target=self._legit_enroll, args=(res, "newflood", token),
                                 name="attack-enroll", daemon=True)
        i = 0
        rng = os.urandom
        t0 = time.monotonic()
        while i < attempts or legit.is_alive():  # the flood outlasts the legitimate enrollment
            if i == attempts // 4:
                legit.start()
            kind = i % 3
            tid = token.token_id if kind == 2 else rng(16)
            if kind == 0:
                payload = rng(1 + int.from_bytes(rng(2), "big") % 400)
            else:
                guess = EnrollmentToken(token_id=tid, secret=rng(32), authority_pin=pin)
                payload = self._request(tid, guess.proof_key)
            self._ask(res, tid, payload, ("junk bytes", "random token id",
                                          "the legitimate token's id, junk proof")[kind])
            i += 1
            res.sent += 1
            time.sleep(max(0.0, t0 + i / rate - time.monotonic()))
        res.seconds = time.monotonic() - t0
        legit.join()
        return res

    # --- MAVLink ------------------------------------------------------------------------

    def mavlink(self, name: str, attempts: int, rate: float) -> SideResult:
        if self.mav is None:
            self.mav = _MavRig(self)
            self.mav.start()
        return self.mav.attack(name, attempts, rate)


class _Socket:
    """A UDP socket on loopback and a thread that keeps every datagram it receives."""

    def __init__(self, name: str) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.lock = threading.Lock()
        self.got: list[tuple[float, bytes]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._rx, name=f"attack-mav-{name}", daemon=True)
        self.thread.start()

    def _rx(self) -> None:
        while not self.stop.is_set():
            try:
                data, _ = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self.lock:
                self.got.append((time.monotonic(), data))

    def count(self) -> int:
        with self.lock:
            return len(self.got)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.sock.close()


class _MavRig:
    """The second vehicle (``skyseal sim --mavlink``, signed), a legitimate ground socket
    and an attacker's socket."""

    def __init__(self, side: SideAttacks) -> None:
        self.side = side
        self.key = os.urandom(32)
        self.ground: _Socket | None = None
        self.attacker: _Socket | None = None
        self.answered: set[int] = set()
        self._stamp = 0

    def start(self) -> None:
        from skyseal.flight._mavlink_common import Channel, LinkSigning  # noqa: PLC0415 - loaded when the class that needs it runs
        from skyseal.lab._net import free_port  # noqa: PLC0415 - loaded when the class that needs it runs

        side = self.side
        key_file = side.out / "mavlink.key"
        fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(self.key.hex() + "\n")
        port = free_port(udp=True)
        self.addr = ("127.0.0.1", port)
        side.procs.start("sim-mavlink", [*side.py, "sim", "--mavlink", f"udpin:127.0.0.1:{port}",
                                         "--mavlink-key-file", str(key_file)],
                         ready=r"running MAVLink face", log=side.logs / "sim-mavlink.log",
                         env=side.env)
        self.ground = _Socket("ground")
        self.attacker = _Socket("attacker")
        self.channel = Channel(system_id=_GCS_SYS, component_id=_GCS_COMP,
                               signing=LinkSigning(self.key, link_id=0))
        # the ground's own view of the vehicle's frames (signature and replay checked)
        self.rx = Channel(system_id=_GCS_SYS, component_id=_GCS_COMP,
                          signing=LinkSigning(self.key, link_id=1))
        self.seen = 0
        deadline = time.monotonic() + 20.0
        while self.ground.count() < _CAPTURES:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the MAVLink vehicle sent no telemetry within 20 s "
                                   f"(logs in {side.logs})")
            self.heartbeat()
            time.sleep(0.2)
        side.say(f"attack: MAVLink vehicle up on udp {port} (signed); "
                 f"{self.ground.count()} of its frames captured")

    def close(self) -> None:
        for s in (self.ground, self.attacker):
            if s is not None:
                s.close()

    def heartbeat(self) -> None:
        from skyseal.flight._mavlink_common import mavlink  # noqa: PLC0415 - loaded when the class that needs it runs

        assert self.ground is not None
        self.ground.sock.sendto(self.channel.encode(mavlink.MAVLink_heartbeat_message(
            6, 8, 0, 0, 0, 3)), self.addr)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID

    def ping(self) -> int:
        """A legitimate PING request; returns its unique ``time_usec``."""
        from skyseal.flight._mavlink_common import mavlink  # noqa: PLC0415 - loaded when the class that needs it runs

        assert self.ground is not None
        self._stamp = max(time.time_ns() // 1000, self._stamp + 1)
        self.ground.sock.sendto(self.channel.encode(mavlink.MAVLink_ping_message(
            self._stamp, 0, 0, 0)), self.addr)
        return self._stamp

    def _collect(self) -> None:
        """The PING replies that reached the ground socket (each verified)."""
        from skyseal.flight._mavlink_common import Verdict  # noqa: PLC0415 - loaded when the class that needs it runs

        assert self.ground is not None
        with self.ground.lock:
            new = self.ground.got[self.seen:]
            self.seen = len(self.ground.got)
        for _, data in new:
            for msg, verdict in self.rx.decode(data):
                if (verdict is Verdict.ACCEPTED
                        and msg.get_type() == "PING" and msg.target_system == _GCS_SYS):
                    self.answered.add(int(msg.time_usec))

    def attack(self, name: str, attempts: int, rate: float) -> SideResult:
        from skyseal.flight._mavlink_common import (  # noqa: PLC0415 - loaded when the class that needs it runs
            Channel,
            LinkSigning,
            mavlink,
            wall_clock_us,
        )

        assert self.ground is not None
        assert self.attacker is not None
        res = SideResult()
        with self.ground.lock:
            captured = [d for _, d in self.ground.got[-400:]]
        ahead = Channel(system_id=_GCS_SYS, component_id=_GCS_COMP,  # a key holder a day ahead
                        signing=LinkSigning(self.key, link_id=0,
                                            clock=lambda: wall_clock_us() + _DAY_US))
        rx_before = self.attacker.count()
        pings: list[int] = []
        t0 = last_hb = time.monotonic()
        for i in _paced(attempts, rate):
            if name == "mavlink_reflection":
                self.attacker.sock.sendto(captured[i % len(captured)], self.addr)
                res.puts += 1
                if i % _PING_EVERY == 0:
                    pings.append(self.ping())
            else:
                self.attacker.sock.sendto(ahead.encode(mavlink.MAVLink_ping_message(
                    wall_clock_us() + _DAY_US, 0, 0, 0)), self.addr)
                res.puts += 1
                pings.append(self.ping())
            res.sent += 1
            if time.monotonic() - last_hb > 0.5:  # stay the vehicle's peer
                last_hb = time.monotonic()
                self.heartbeat()
        res.seconds = time.monotonic() - t0
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            self._collect()
            if all(p in self.answered for p in pings):
                break
            time.sleep(0.05)
        res.puts += len(pings)
        res.own_sent = len(pings)
        answered = [p in self.answered for p in pings]
        res.own_delivered = sum(answered)
        rx = self.attacker.count() - rx_before
        if rx:
            res.accepted.append({"kind": "mavlink", "what": "the attacker's socket became a "
                                 "peer", "datagrams": rx})
        tail = answered[-20:]
        if name == "mavlink_far_future" and tail and not any(tail):
            res.accepted.append({"kind": "mavlink", "what": "lockout: the correct-clock "
                                 "sender's last pings were all refused",
                                 "unanswered": len(pings) - res.own_delivered})
        res.extra = {"captured_frames": len(captured), "pings": len(pings),
                     "pings_answered": res.own_delivered, "attacker_received": rx}
        return res
