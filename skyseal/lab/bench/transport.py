"""The transport bench (``skyseal bench transport``): Zenoh vs Zenoh+mTLS vs SecureNode, side
by side, two processes.

The bench process (the *driver*) starts one *responder* process
(``python -m skyseal.lab.bench.transport``, this module) and opens, for every
candidate, one Zenoh peer session in each process, connected over
``tcp/127.0.0.1`` (``tls/127.0.0.1`` for mTLS) on a free port, multicast
scouting and gossip off, **shared memory off** (so every byte takes the
network path). Candidates:

- ``zenoh``: raw bytes, :meth:`Session.publisher` / :meth:`Session.subscribe`;
- ``zenoh-mtls``: the same over ``tls/`` with mutual TLS, link certificates
  from :func:`skyseal.keyring.write_zenoh_configs` in a temporary directory;
- one per suite: :class:`~skyseal.transport.SecureNode` publishers and
  subscribers (handler callbacks) over plain ``tcp/``;
- ``<suite>+inline``: the same with ``inline`` subscriptions at both ends
  (opened and handled on Zenoh's callback thread, no hand-off to the node's
  worker), as the drone gateway's ROS routes use them.

Every publisher is ``express`` (what ``SecurePublisher`` uses). Measurements,
every candidate in every round (round-robin), so a load change hits all of them:

- **latency**: the driver puts a ping at 50 Hz and waits for the echo; the
  responder answers each ping with the same bytes (raw candidates: from the
  Zenoh callback, as Zenoh's ``z_pong``) or, for SecureNode, opens the envelope
  and publishes the payload back in a sealed reply (from its handler). Both
  timestamps are ``perf_counter_ns`` in the driver: RTT; one-way ≈ RTT/2 (it
  holds one seal and one open); added latency = one-way(candidate) minus
  one-way(zenoh) at p50 and at p99, same payload, same run.
- **throughput**: the driver puts as fast as it can on a ``BLOCK`` publisher,
  with at most ``window`` samples not yet acknowledged (below the SecureNode
  per-subscription queue of 256, so the receiver never has to drop); the
  responder acknowledges every ``window/4``-th sample with its count of
  delivered (for SecureNode: verified) samples and its process CPU time.
  Throughput = samples / (first put → acknowledgement of the last one); loss =
  samples put minus samples delivered (must be 0); receiver CPU = responder
  process CPU time (every thread, Zenoh's included) per sample.
- **recipients**: the throughput measurement on the default suite with 1, 4
  and 16 recipients in the envelope (the responder is the last one).
- **pacing**: a seal, an open, a bare Ed25519 signature and a bare
  verification in the driver process, no network, each timed first thing
  after a 20 ms sleep vs back to back: what the 50 Hz path pays for a CPU that
  idled between messages, down to the primitives every envelope needs.

Pings and samples carry a sequence number in bytes 4..12 (the CDR
``timestamp`` of the TrajectorySetpoint) and an acknowledge flag in byte 12.
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import os
import platform
import resource
import shutil
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final, TypeVar

from skyseal.lab._net import free_port
from skyseal.lab._procs import Child
from skyseal.lab._stats import median, pct

__all__ = ["CANDIDATES", "PAYLOADS", "Report", "format_report", "run", "targets"]

PAYLOADS: Final = ("setpoint", "text-3888B", "64KiB", "1MiB")
"""Payload names, as in ``skyseal bench crypto``."""
SUITES: Final = ("ed25519", "p256", "pq", "ed25519-signed", "ed25519-stream")
INLINE: Final = "+inline"
"""Candidate suffix: the SecureNode subscriptions at both ends are ``inline``."""
BASELINE: Final = "zenoh"
DEFAULT_SUITE: Final = "ed25519"
CANDIDATES: Final = ("zenoh", "zenoh-mtls", *SUITES, DEFAULT_SUITE + INLINE)
RECIPIENTS: Final = (1, 4, 16)
RATE_HZ: Final = 50.0

_T = TypeVar("_T")

_ZENOH: Final = {"transport/shared_memory/enabled": False, "scouting/delay": 0}
_ACK: Final = struct.Struct("<QQQQQ")  # flagged seq, delivered, CPU ns, bad, switches
_TAG: Final = "@@bench "             # responder protocol lines (Zenoh logs go to stdout too)
_WAIT_S: Final = 10.0               # longest wait for one acknowledgement or echo
_READY_S: Final = 60.0
_WINDOW_BYTES: Final = 8 * 1024 * 1024
_MAX_WINDOW: Final = 192            # < NodeOptions.queue_size (256): no drop at the receiver
_OW: Final = struct.Struct("<QQQQQ")  # one-way report: seq, deliver, callback, taken, opened
_SIGNED_LEN: Final = 53             # the bare-signature floor signs this many bytes
FLOORS: Final = ("zenoh+sign", "zenoh+aead", "zenoh+lean")
"""One-way floors on the baseline's sessions: a bare Ed25519 signature (driver) and
verification (responder callback) of 53 bytes; AES-256-GCM with a key set once; and
the leanest Python AEAD envelope this bench could write (:func:`_lean_pair`): the
checks a stream-authenticated DATA envelope cannot do without, in one function at
each end, with no trust store, grant, key cache, node or object around them."""
_LEAN_HEAD: Final = b"SKLEAN\x01\x00"   # the lean floor's fixed header bytes
_LEAN_SEQ_TS: Final = struct.Struct(">QQ")
_LEAN_WINDOW: Final = 64
STAGES: Final = ("seal", "put", "callback", "taken", "open", "deliver")
"""One-way stages, ns after the driver's stamp just before ``put()``: sealed, Zenoh's
put returned (driver); the node's callback entered, its opening began (after any
queue), it was opened, the handler entered (responder)."""


def _ke(cand: str, leaf: str) -> str:
    return f"bench/{cand}/{leaf}"


def _stamp(base: bytes, seq: int, flag: int) -> bytes:
    """``base`` with ``seq`` in bytes 4..12 (the CDR ``timestamp`` of the setpoint) and a flag."""
    b = bytearray(base)
    b[4:12] = seq.to_bytes(8, "little")
    b[12] = flag
    return bytes(b)


def _seq_of(data: bytes) -> int:
    return int.from_bytes(data[4:12], "little")


def _window(size: int) -> tuple[int, int]:
    """(samples in flight at most, acknowledge every k-th)."""
    w = max(4, min(_MAX_WINDOW, _WINDOW_BYTES // max(1, size)))
    return w, max(1, w // 4)


# --- the key material both processes share ------------------------------------------------


def suite_of(cand: str) -> str | None:
    """The suite a SecureNode candidate runs (``ed25519+inline`` → ``ed25519``), else ``None``."""
    name = cand.removesuffix(INLINE)
    return name if name in SUITES else None


def known(cand: str) -> bool:
    """A candidate name this bench can run: a baseline, a suite, or a suite ``+inline``."""
    return cand in (BASELINE, "zenoh-mtls") or suite_of(cand) is not None


def _suite(cand: str) -> str:
    suite = suite_of(cand)
    if suite is None:
        raise ValueError(f"{cand!r} is not a SecureNode candidate")
    return suite


def _family(cand: str) -> str | None:
    suite = suite_of(cand)
    if suite is not None:
        from skyseal.crypto import suite_by_name  # noqa: PLC0415

        return suite_by_name(suite).family.value
    return None


_GRANTS: Final = """
[[grant]]
role = "bench-a"
publish = ["bench/*/ping", "bench/*/d/*", "bench/*/ow"]
subscribe = ["bench/*/pong"]
[[grant]]
role = "bench-b"
publish = ["bench/*/pong"]
subscribe = ["bench/*/ping", "bench/*/d/*", "bench/*/ow"]
"""


def _material(candidates: Sequence[str], tls_dir: Path, tls_ports: dict[str, int]
              ) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """A throwaway fleet: (fleet, driver identities by family, responder setup document)."""
    from skyseal.keyring import Fleet, LinkNode, write_zenoh_configs  # noqa: PLC0415

    fleet = Fleet.create()
    policy = fleet.set_policy(_GRANTS)
    mine: dict[str, Any] = {}
    theirs: dict[str, Any] = {}
    for fam in sorted({f for c in candidates if (f := _family(c)) is not None}):
        mine[fam] = fleet.enroll(f"a-{fam}", role="bench-a", family=fam)
        b = fleet.enroll(f"b-{fam}", role="bench-b", family=fam)
        assert b.certificate is not None
        theirs[fam] = {"name": b.name, "role": b.role,
                       "sk": b.signing_key.to_pem().decode(),
                       "dk": b.decryption_key.to_pem().decode(),
                       "cert": b.certificate.to_pem().decode()}
    certs = []
    for peer in fleet.trust.peers():
        cert = fleet.trust.certificate(peer.sender_id)
        assert cert is not None
        certs.append(cert.to_pem().decode())
    doc: dict[str, Any] = {
        "authority": fleet.authority.certificate.to_pem().decode(),
        "certs": certs,
        "policy": base64.b64encode(policy.to_bytes()).decode(),
        "identities": theirs,
        "tls": None,
    }
    if "zenoh-mtls" in candidates:
        port = tls_ports["zenoh-mtls"]
        write_zenoh_configs(fleet.authority, out=tls_dir,
                            router_listen=[f"tls/127.0.0.1:{port}"], router_name="bench-b",
                            nodes=[LinkNode("bench-a", "bench-a")], grants=[])
        doc["tls"] = {"root_ca": str(tls_dir / "authority.pem"),
                      "certificate": str(tls_dir / "bench-b.pem"),
                      "private_key": str(tls_dir / "bench-b.key")}
    return fleet, mine, doc


def _session_config(endpoint: str, *, listen: bool, tls: dict[str, str] | None) -> Any:
    from skyseal.transport import SessionConfig, TlsConfig  # noqa: PLC0415

    t = None
    if tls is not None:
        t = TlsConfig(root_ca=Path(tls["root_ca"]), certificate=Path(tls["certificate"]),
                      private_key=Path(tls["private_key"]))
    return SessionConfig(mode="peer", listen=(endpoint,) if listen else (),
                         connect=() if listen else (endpoint,), gossip=False, tls=t,
                         zenoh=dict(_ZENOH))


# --- the responder process ----------------------------------------------------------------


class _Sink:
    """Counts delivered samples; acknowledges the flagged ones (one thread calls it)."""

    def __init__(self, ack: Any, bad: Callable[[], int]) -> None:
        self._ack = ack
        self._bad = bad
        self.count = 0

    def __call__(self, data: bytes) -> None:
        self.count += 1
        if data[12] == 1:
            ru = resource.getrusage(resource.RUSAGE_SELF)
            self._ack.put(_ACK.pack(_seq_of(data), self.count, time.process_time_ns(),
                                    self._bad(), ru.ru_nvcsw + ru.ru_nivcsw))


def _responder_node(cand: str, session: Any, ident: Any, *, trust: Any, store: Any,
                    authorizer: Any) -> Any:
    from skyseal.transport import NodeOptions, SecureNode  # noqa: PLC0415

    # a throwaway in-memory fleet and no key service: trust is static, said so explicitly
    node = SecureNode(session, ident, trust, authorizer, policies=store,
                      options=NodeOptions(static_trust=True, stage_stamps=True))
    ack = session.publisher(_ke(cand, "ack"), block=True)

    def bad() -> int:
        snap = node.metrics.snapshot()
        rejected = snap.get("rejected", {})
        return int(snap.get("overflow", 0)) + sum(int(v) for v in rejected.values())

    sink = _Sink(ack, bad)
    suite, inline = _suite(cand), cand.endswith(INLINE)
    pong = node.publisher(_ke(cand, "pong"), suite=suite)

    def echo(m: Any) -> None:
        pong.put(m.payload)

    node.subscriber(_ke(cand, "ping"), echo, suites=[suite], inline=inline)
    node.subscriber(_ke(cand, "d/*"), lambda m: sink(m.payload), suites=[suite], inline=inline)
    report = session.publisher(_ke(cand, "owr"), block=True)

    def arrived(m: Any) -> None:
        t = time.monotonic_ns()  # the handler's entry: "deliver"
        st = m.stamps
        report.put(_OW.pack(_seq_of(m.payload), t, st.received_ns, st.taken_ns, st.handed_ns))

    node.subscriber(_ke(cand, "ow"), arrived, suites=[suite], inline=inline)
    return node


def _lean_pair(key: bytes, keyexpr: str, clock_us: Callable[[], int]
               ) -> tuple[Callable[[bytes], bytes], Callable[[bytes], bytes | None]]:
    """The lean floor's sealer and opener (``zenoh+lean``), each one Python function.

    The envelope: 8 fixed header bytes, the sequence number and the sender's
    timestamp (µs), the AES-256-GCM ciphertext; the associated data is the header
    and the key expression (so an envelope moved to another key fails), the nonce
    the sequence number and the timestamp's high bytes. The opener checks the fixed
    bytes, freshness (1 s ahead, 2 s old), a 64-wide replay window, then decrypts
    and commits the window: what a stream-authenticated DATA envelope's receiver
    cannot skip, and nothing else (no sender look-up, revocation, grant, key
    cache, route or node). ``None`` for anything refused.
    """
    from cryptography.exceptions import InvalidTag  # noqa: PLC0415 - only the processes measuring the floors load it
    from cryptography.hazmat.primitives.ciphers.aead import AESGCM  # noqa: PLC0415 - only the processes measuring the floors load it

    aead = AESGCM(key)
    raw_ke = keyexpr.encode()
    head, pack, unpack = _LEAN_HEAD, _LEAN_SEQ_TS.pack, _LEAN_SEQ_TS.unpack_from
    mask_all = (1 << _LEAN_WINDOW) - 1
    sent = [0]
    window = [0, 0]  # highest sequence number accepted, bit i: top - i accepted

    def seal(data: bytes) -> bytes:
        sent[0] = seq = sent[0] + 1
        header = head + pack(seq, clock_us())
        return header + aead.encrypt(header[8:20], data, header + raw_ke)

    def open_(env: bytes) -> bytes | None:
        if env[:8] != head:
            return None
        seq, ts = unpack(env, 8)
        now = clock_us()
        if ts > now + 1_000_000 or ts < now - 2_000_000:
            return None
        top, mask = window
        if seq <= top and (top - seq >= _LEAN_WINDOW or mask >> (top - seq) & 1):
            return None
        try:
            body = aead.decrypt(env[8:20], env[24:], env[:24] + raw_ke)
        except InvalidTag:
            return None
        if seq > top:
            window[0], window[1] = seq, (mask << (seq - top) | 1) & mask_all
        else:
            window[1] = mask | 1 << (top - seq)
        return body

    return seal, open_


def _lean_clock() -> int:
    return time.monotonic_ns() // 1000  # one CLOCK_MONOTONIC for both processes


def _raw_oneway(session: Any, oneway: dict[str, str]) -> None:
    """The one-way floors on the baseline session: plain, bare verify, AES-GCM open, the
    lean envelope's open.

    Each callback stamps the arrival once its work is done (the sample is then
    what a handler could use) and reports it on ``bench/zenoh/owr``.
    """
    from cryptography.hazmat.primitives.ciphers.aead import AESGCM  # noqa: PLC0415 - the responder process loads only what its candidates use

    from skyseal.crypto import SigningKey  # noqa: PLC0415 - the responder process loads only what its candidates use

    report = session.publisher(_ke(BASELINE, "owr"), block=True)
    vk = SigningKey.from_pem(oneway["sk"].encode()).public()
    aead = AESGCM(bytes.fromhex(oneway["aead"]))

    def plain(_k: str, data: bytes) -> None:
        t = time.monotonic_ns()
        report.put(_OW.pack(_seq_of(data), t, t, t, t))

    def signed(_k: str, data: bytes) -> None:
        t0 = time.monotonic_ns()
        body, sig = data[:-64], data[-64:]
        if vk.verify(sig, body[:_SIGNED_LEN]):
            t = time.monotonic_ns()
            report.put(_OW.pack(_seq_of(body), t, t0, t0, t))

    def sealed(_k: str, data: bytes) -> None:
        t0 = time.monotonic_ns()
        body = aead.decrypt(data[:12], data[12:], None)
        t = time.monotonic_ns()
        report.put(_OW.pack(_seq_of(body), t, t0, t0, t))

    _, lean_open = _lean_pair(bytes.fromhex(oneway["lean"]), _ke(BASELINE, "ow-lean"),
                              _lean_clock)

    def lean(_k: str, data: bytes) -> None:
        t0 = time.monotonic_ns()
        body = lean_open(data)
        if body is not None:
            t = time.monotonic_ns()
            report.put(_OW.pack(_seq_of(body), t, t0, t0, t))

    session.subscribe(_ke(BASELINE, "ow"), plain)
    session.subscribe(_ke(BASELINE, "ow-sign"), signed)
    session.subscribe(_ke(BASELINE, "ow-aead"), sealed)
    session.subscribe(_ke(BASELINE, "ow-lean"), lean)


def _raw_echo(pong: Any) -> Callable[[str, bytes], None]:
    def echo(_keyexpr: str, data: bytes) -> None:
        pong.put(data)  # from the Zenoh callback thread, as Zenoh's own z_pong does
    return echo


def _raw_sink(sink: _Sink) -> Callable[[str, bytes], None]:
    def count(_keyexpr: str, data: bytes) -> None:
        sink(data)
    return count


def _responder() -> int:
    """``python -m skyseal.lab.bench.transport``: set up from stdin, serve until stdin closes."""
    from skyseal.crypto import DecryptionKey, SigningKey  # noqa: PLC0415
    from skyseal.keyring import (  # noqa: PLC0415
        AuthorityCertificate,
        FleetTrust,
        NodeCertificate,
        NodeIdentity,
        Policy,
        PolicyAuthorizer,
        PolicyStore,
    )
    from skyseal.transport import Session  # noqa: PLC0415

    doc = json.loads(sys.stdin.readline())
    authority = AuthorityCertificate.from_pem(doc["authority"].encode())
    trust = FleetTrust(authority)
    for pem in doc["certs"]:
        trust.add(NodeCertificate.from_pem(pem.encode()))
    store = PolicyStore(authority)
    store.update(Policy.load(base64.b64decode(doc["policy"]), authority=authority))
    authorizer = PolicyAuthorizer(store)
    idents = {
        fam: NodeIdentity(name=d["name"], role=d["role"],
                          signing_key=SigningKey.from_pem(d["sk"].encode()),
                          decryption_key=DecryptionKey.from_pem(d["dk"].encode()),
                          certificate=NodeCertificate.from_pem(d["cert"].encode()))
        for fam, d in doc["identities"].items()
    }
    sessions: list[Any] = []
    nodes: list[Any] = []
    try:
        for cand, port in doc["ports"].items():
            tls = doc["tls"] if cand == "zenoh-mtls" else None
            proto = "tls" if tls is not None else "tcp"
            session = Session(_session_config(f"{proto}/127.0.0.1:{port}", listen=True, tls=tls))
            sessions.append(session)
            fam = _family(cand)
            if fam is None:
                pong = session.publisher(_ke(cand, "pong"))
                ack = session.publisher(_ke(cand, "ack"), block=True)
                sink = _Sink(ack, lambda: 0)
                session.subscribe(_ke(cand, "ping"), _raw_echo(pong))
                session.subscribe(_ke(cand, "d/*"), _raw_sink(sink))
                if cand == BASELINE:
                    _raw_oneway(session, doc["oneway"])
            else:
                nodes.append(_responder_node(cand, session, idents[fam], trust=trust,
                                             store=store, authorizer=authorizer))
        sys.stdout.write(_TAG + "ready\n")
        sys.stdout.flush()
        for _line in sys.stdin:  # the driver closes stdin when it is done
            pass
    finally:
        for node in nodes:
            node.close()
        for session in sessions:
            session.close()
    return 0


# --- the driver ---------------------------------------------------------------------------


class _Acks:
    """The latest acknowledgement of one candidate (Zenoh callback thread → driver)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.seq = 0
        self.count = 0
        self.cpu_ns = 0
        self.bad = 0
        self.switches = 0
        self.t_ns = 0

    def on_ack(self, data: bytes) -> None:
        t = time.perf_counter_ns()
        seq, count, cpu, bad, switches = _ACK.unpack(data)
        with self.cond:
            if seq >= self.seq:
                self.seq, self.count, self.cpu_ns, self.bad = seq, count, cpu, bad
                self.switches, self.t_ns = switches, t
            self.cond.notify_all()

    def wait_for(self, seq: int, timeout: float = _WAIT_S) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.seq >= seq, timeout)


class _Pongs:
    """The latest echo of one candidate, with its arrival time."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.seq = -1
        self.t_ns = 0

    def on_pong(self, data: bytes) -> None:
        t = time.perf_counter_ns()
        with self.cond:
            self.seq, self.t_ns = _seq_of(data), t
            self.cond.notify_all()

    def wait_for(self, seq: int, timeout: float) -> int | None:
        with self.cond:
            if self.cond.wait_for(lambda: self.seq == seq, timeout):
                return self.t_ns
            return None


class _Reports:
    """The latest one-way report of one candidate's responder (seq → its stamps)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.last: tuple[int, ...] = (-1, 0, 0, 0, 0)

    def on_report(self, data: bytes) -> None:
        with self.cond:
            self.last = _OW.unpack(data)
            self.cond.notify_all()

    def wait_for(self, seq: int, timeout: float) -> tuple[int, ...] | None:
        with self.cond:
            if self.cond.wait_for(lambda: self.last[0] == seq, timeout):
                return self.last
            return None


@dataclass
class _Cand:
    """The driver side of one candidate."""

    name: str
    session: Any
    ping: Any  # .put(bytes)
    data: dict[str, Any]  # tag -> publisher (.put(bytes))
    ow: dict[str, Any] = field(default_factory=dict)  # one-way candidate -> publisher
    reports: _Reports = field(default_factory=_Reports)
    acks: _Acks = field(default_factory=_Acks)
    pongs: _Pongs = field(default_factory=_Pongs)
    node: Any = None
    seq: int = 0
    alive: Callable[[], bool] = lambda: True

    def check_alive(self) -> None:
        """Raise when the responder process is gone (rather than wait for it per sample)."""
        if not self.alive():
            raise RuntimeError("the responder process exited during the run")

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq


def _open_driver(cand: str, port: int, *, tls: dict[str, str] | None, ident: Any, fleet: Any,
                 dummies: Sequence[Any]) -> _Cand:
    from skyseal.transport import Session  # noqa: PLC0415

    proto = "tls" if tls is not None else "tcp"
    session = Session(_session_config(f"{proto}/127.0.0.1:{port}", listen=False, tls=tls))
    c = _Cand(cand, session, None, {})
    try:
        _declare_driver(c, ident, fleet, dummies)
    except BaseException:
        if c.node is not None:
            c.node.close()
        session.close()
        raise
    return c


def _declare_driver(c: _Cand, ident: Any, fleet: Any, dummies: Sequence[Any]) -> None:
    from skyseal.transport import NodeOptions, SecureNode  # noqa: PLC0415

    cand, session = c.name, c.session
    session.subscribe(_ke(cand, "ack"), lambda _k, d: c.acks.on_ack(d))
    session.subscribe(_ke(cand, "owr"), lambda _k, d: c.reports.on_report(d))
    if ident is None:
        c.ping = session.publisher(_ke(cand, "ping"))
        c.data["data"] = session.publisher(_ke(cand, "d/data"), block=True)
        session.subscribe(_ke(cand, "pong"), lambda _k, d: c.pongs.on_pong(d))
        if cand == BASELINE:
            for name, leaf in ((BASELINE, "ow"), (FLOORS[0], "ow-sign"),
                               (FLOORS[1], "ow-aead"), (FLOORS[2], "ow-lean")):
                c.ow[name] = session.publisher(_ke(cand, leaf))
        return
    # no key service; stage stamps for the one-way table (both ends)
    node = c.node = SecureNode(session, ident, fleet.trust, fleet.authorizer,
                               policies=fleet.policies,
                               options=NodeOptions(static_trust=True, stage_stamps=True))
    suite = _suite(cand)
    c.ow[cand] = node.publisher(_ke(cand, "ow"), suite=suite)
    c.ping = node.publisher(_ke(cand, "ping"), suite=suite)
    c.data["data"] = node.publisher(_ke(cand, "d/data"), suite=suite, block=True)
    node.subscriber(_ke(cand, "pong"), lambda m: c.pongs.on_pong(m.payload), suites=[suite],
                    inline=cand.endswith(INLINE))
    if cand == DEFAULT_SUITE:
        peer = next(p for p in fleet.trust.peers() if p.name == f"b-{ident.family.value}")
        for n in RECIPIENTS:
            rcpts = [*dummies[: n - 1], peer.encryption_key]
            c.data[f"r{n}"] = node.publisher(_ke(cand, f"d/r{n}"), suite=suite,
                                             recipients=rcpts, block=True)


@dataclass(frozen=True, slots=True, kw_only=True)
class LatencyRow:
    """Latency of one candidate on one payload, µs: RTT, one-way ≈ RTT/2, added over zenoh.

    ``*_b2b_*``: the same, pinging back to back (the next ping as soon as the
    echo is in) instead of at 50 Hz, for comparison.
    """

    payload: str
    size: int
    candidate: str
    samples: int
    lost: int
    rtt_p50_us: float
    rtt_p99_us: float
    oneway_p50_us: float
    oneway_p99_us: float
    added_p50_us: float
    added_p99_us: float
    oneway_b2b_p50_us: float
    oneway_b2b_p99_us: float
    added_b2b_p50_us: float
    added_b2b_p99_us: float


@dataclass(frozen=True, slots=True, kw_only=True)
class ThroughputRow:
    """Sustained throughput of one candidate on one payload (medians over rounds).

    ``ratio`` is the median over rounds of this candidate's rate divided by
    zenoh's in the same round (recipient rows: the receiver CPU per sample
    divided by the one-recipient figure of the same round).
    """

    payload: str
    size: int
    candidate: str
    recipients: int
    samples_per_s: float
    mb_per_s: float
    ratio: float
    rx_cpu_us: float
    tx_cpu_us: float
    rx_switches: float
    sent: int
    delivered: int
    lost: int
    stalled: int
    rejected: int
    rounds: tuple[float, ...]
    rx_cpu_rounds: tuple[float, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class PacingRow:
    """Wall µs of one step in the driver process, first thing after a 20 ms sleep
    (50 Hz) and back to back: p50/p99 per step (see :data:`PACING_STEPS`)."""

    payload: str
    suite: str
    samples: int
    paced: dict[str, tuple[float, float]]
    b2b: dict[str, tuple[float, float]]


@dataclass(frozen=True, slots=True, kw_only=True)
class OneWayRow:
    """One-way latency of one candidate, µs: the responder's handler entry minus the
    driver's stamp just before ``put()`` (one ``CLOCK_MONOTONIC`` for both processes),
    at 50 Hz and back to back; added = minus zenoh's, same payload, same run.

    ``stages``: per :data:`STAGES` name, ``(p50, p99)`` µs after the same stamp at
    50 Hz; ``stages_b2b`` back to back (SecureNode candidates; the floors have all but
    ``taken`` (``seal``: signed or encrypted; ``open``: verified or decrypted), plain
    zenoh ``put`` and ``deliver``).
    """

    payload: str
    size: int
    candidate: str
    samples: int
    lost: int
    p50_us: float
    p99_us: float
    added_p50_us: float
    added_p99_us: float
    b2b_p50_us: float
    b2b_p99_us: float
    added_b2b_p50_us: float
    added_b2b_p99_us: float
    stages: dict[str, tuple[float, float]]
    stages_b2b: dict[str, tuple[float, float]]


@dataclass(frozen=True, slots=True, kw_only=True)
class Report:
    """Everything ``skyseal bench transport`` measured."""

    latency: tuple[LatencyRow, ...]
    throughput: tuple[ThroughputRow, ...]
    recipients: tuple[ThroughputRow, ...]
    pacing: tuple[PacingRow, ...]
    config: dict[str, Any]
    oneway: tuple[OneWayRow, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"config": self.config,
                "latency": [asdict(r) for r in self.latency],
                "oneway": [asdict(r) for r in self.oneway],
                "throughput": [asdict(r) for r in self.throughput],
                "recipients": [asdict(r) for r in self.recipients],
                "pacing": [asdict(r) for r in self.pacing]}


@dataclass
class _Acc:
    """Per-round results of one throughput series (round index → value)."""

    rates: dict[int, float] = field(default_factory=dict)
    rx_cpu: dict[int, float] = field(default_factory=dict)
    tx_cpu: dict[int, float] = field(default_factory=dict)
    rx_switches: dict[int, float] = field(default_factory=dict)
    sent: int = 0
    delivered: int = 0
    lost: int = 0
    stalled: int = 0
    rejected: int = 0


def _ping_round(c: _Cand, base: bytes, n: int, rtts: list[float], *, paced: bool) -> int:
    """``n`` pings (at 50 Hz if ``paced``); appends RTTs in µs; returns how many got no echo."""
    period = 1.0 / RATE_HZ
    lost = 0
    due = time.perf_counter()
    for _ in range(n):
        if paced:
            due += period
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                due = time.perf_counter()  # late: no catching up with a burst
        seq = c.next_seq()
        payload = _stamp(base, seq, 0)
        t0 = time.perf_counter_ns()
        c.ping.put(payload)
        t1 = c.pongs.wait_for(seq, timeout=1.0)
        if t1 is None:
            c.check_alive()
            lost += 1
        else:
            rtts.append((t1 - t0) / 1000)
    return lost


@dataclass
class _OneWay:
    """The driver side of one one-way candidate: how it sends, where it is reported."""

    name: str
    cand: _Cand
    send: Callable[[bytes], tuple[int, int, int]]  # payload -> (t0, sealed, put) ns
    paced: list[tuple[int, ...]] = field(default_factory=list)
    b2b: list[tuple[int, ...]] = field(default_factory=list)
    lost: int = 0


def _oneway_senders(drivers: Sequence[_Cand], oneway: dict[str, str]) -> list[_OneWay]:
    """Plain zenoh, the three floors, then every SecureNode candidate, in that order."""
    from cryptography.hazmat.primitives.ciphers.aead import AESGCM  # noqa: PLC0415 - the responder process loads only what its candidates use

    from skyseal.crypto import SigningKey  # noqa: PLC0415 - the responder process loads only what its candidates use

    ns = time.monotonic_ns
    out: list[_OneWay] = []
    base = next(d for d in drivers if d.name == BASELINE)
    sk = SigningKey.from_pem(oneway["sk"].encode())
    aead = AESGCM(bytes.fromhex(oneway["aead"]))
    nonce = iter(range(1, 2**63))

    def plain(pub: Any) -> Callable[[bytes], tuple[int, int, int]]:
        def send(data: bytes) -> tuple[int, int, int]:
            t0 = ns()
            pub.put(data)
            t1 = ns()
            return t0, t1, t1
        return send

    def signed(pub: Any) -> Callable[[bytes], tuple[int, int, int]]:
        def send(data: bytes) -> tuple[int, int, int]:
            t0 = ns()
            env = data + sk.sign(data[:_SIGNED_LEN])
            t1 = ns()
            pub.put(env)
            return t0, t1, ns()
        return send

    def sealed(pub: Any) -> Callable[[bytes], tuple[int, int, int]]:
        def send(data: bytes) -> tuple[int, int, int]:
            t0 = ns()
            iv = next(nonce).to_bytes(12, "big")
            env = iv + aead.encrypt(iv, data, None)
            t1 = ns()
            pub.put(env)
            return t0, t1, ns()
        return send

    lean_seal, _ = _lean_pair(bytes.fromhex(oneway["lean"]), _ke(BASELINE, "ow-lean"),
                              _lean_clock)

    def lean(pub: Any) -> Callable[[bytes], tuple[int, int, int]]:
        def send(data: bytes) -> tuple[int, int, int]:
            t0 = ns()
            env = lean_seal(data)
            t1 = ns()
            pub.put(env)
            return t0, t1, ns()
        return send

    def secure(pub: Any) -> Callable[[bytes], tuple[int, int, int]]:
        def send(data: bytes) -> tuple[int, int, int]:
            t0 = ns()
            pub.put(data)
            sealed_at, put_at = pub.stamps
            return t0, sealed_at, put_at
        return send

    out.append(_OneWay(BASELINE, base, plain(base.ow[BASELINE])))
    out.append(_OneWay(FLOORS[0], base, signed(base.ow[FLOORS[0]])))
    out.append(_OneWay(FLOORS[1], base, sealed(base.ow[FLOORS[1]])))
    out.append(_OneWay(FLOORS[2], base, lean(base.ow[FLOORS[2]])))
    out.extend(_OneWay(d.name, d, secure(d.ow[d.name])) for d in drivers if d.node is not None)
    return out


def _oneway_round(o: _OneWay, base: bytes, n: int, *, paced: bool) -> None:
    """``n`` samples (at 50 Hz if ``paced``), each once the last one was reported."""
    period = 1.0 / RATE_HZ
    due = time.perf_counter()
    into = o.paced if paced else o.b2b
    for _ in range(n):
        if paced:
            due += period
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                due = time.perf_counter()
        seq = o.cand.next_seq()
        t0, sealed, put = o.send(_stamp(base, seq, 0))
        rep = o.cand.reports.wait_for(seq, 1.0)
        if rep is None:
            o.cand.check_alive()
            o.lost += 1
            continue
        _seq, deliver, callback, taken, opened = rep
        into.append((t0, sealed, put, callback, taken, opened, deliver))


def _oneway(p: str, base: bytes, drivers: Sequence[_Cand], oneway: dict[str, str], *,
            count: int, block: int, say: Callable[[str], None]) -> list[OneWayRow]:
    """One-way latency and its stages for every one-way candidate, interleaved."""
    ows = _oneway_senders(drivers, oneway)
    for o in ows:  # until one is reported (declarations propagated, keys known)
        deadline = time.monotonic() + _READY_S / 2
        while True:
            seq = o.cand.next_seq()
            o.send(_stamp(base, seq, 0))
            if o.cand.reports.wait_for(seq, 0.2) is not None:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"candidate {o.name}: no one-way report from the responder")
    per_round = max(1, min(block, count))
    rounds = math.ceil(count / per_round)
    for r in range(rounds):
        if r % 10 == 0:
            say(f"bench transport: one-way {p} ({len(base)} B), round {r + 1}/{rounds}")
        for o in _turn(ows, r):
            _oneway_round(o, base, per_round, paced=True)
            _oneway_round(o, base, per_round, paced=False)

    def e2e(rows: list[tuple[int, ...]]) -> list[float]:
        return [(x[6] - x[0]) / 1000 for x in rows]

    def stages(rows: list[tuple[int, ...]], secure: bool, floor: bool
               ) -> dict[str, tuple[float, float]]:
        names = STAGES if secure else (("seal", "put", "callback", "open", "deliver")
                                       if floor else ("put", "deliver"))
        out = {}
        for name in names:
            i = STAGES.index(name) + 1
            v = [(x[i] - x[0]) / 1000 for x in rows]
            out[name] = (pct(v, 50), pct(v, 99))
        return out

    z = e2e(ows[0].paced)
    zb = e2e(ows[0].b2b)
    z50, z99, zb50, zb99 = pct(z, 50), pct(z, 99), pct(zb, 50), pct(zb, 99)
    rows = []
    for o in ows:
        v, vb = e2e(o.paced), e2e(o.b2b)
        secure, floor = o.cand.node is not None, o.name in FLOORS
        rows.append(OneWayRow(
            payload=p, size=len(base), candidate=o.name, samples=len(v), lost=o.lost,
            p50_us=pct(v, 50), p99_us=pct(v, 99), added_p50_us=pct(v, 50) - z50,
            added_p99_us=pct(v, 99) - z99, b2b_p50_us=pct(vb, 50), b2b_p99_us=pct(vb, 99),
            added_b2b_p50_us=pct(vb, 50) - zb50, added_b2b_p99_us=pct(vb, 99) - zb99,
            stages=stages(o.paced, secure, floor), stages_b2b=stages(o.b2b, secure, floor)))
    return rows


def _blast(c: _Cand, tag: str, base: bytes, *, seconds: float, acc: _Acc, rnd: int) -> None:
    """One throughput round: flow-controlled puts for ``seconds``, then the tally."""
    pub = c.data[tag]
    w, k = _window(len(base))
    acks = c.acks
    mark = c.next_seq()
    pub.put(_stamp(base, mark, 1))
    if not acks.wait_for(mark):
        c.check_alive()
        acc.stalled += 1
        return
    with acks.cond:
        count0, cpu0, bad0, sw0 = acks.count, acks.cpu_ns, acks.bad, acks.switches
    plain = _stamp(base, 0, 0)
    sent = 0
    tx0 = time.process_time_ns()
    t0 = time.perf_counter_ns()
    end = t0 + int(seconds * 1e9)
    while True:
        sent += 1
        last = time.perf_counter_ns() >= end
        if last or sent % k == 0:
            seq = c.next_seq()
            pub.put(_stamp(base, seq, 1))
            if last:
                break
            # flow control: at most w samples beyond the last acknowledged one
            ok = acks.wait_for(seq - w // k + 1)
            if not ok:
                c.check_alive()
                acc.stalled += 1
                acc.sent += sent
                return
        else:
            pub.put(plain)
    acc.sent += sent
    if not acks.wait_for(seq):
        c.check_alive()
        acc.stalled += 1
        return
    tx1 = time.process_time_ns()
    with acks.cond:
        t1, count1, cpu1, bad1, sw1 = (acks.t_ns, acks.count, acks.cpu_ns, acks.bad,
                                       acks.switches)
    delivered = count1 - count0
    acc.delivered += delivered
    acc.lost += sent - delivered
    acc.rejected += bad1 - bad0
    acc.rates[rnd] = sent / ((t1 - t0) / 1e9)
    acc.rx_cpu[rnd] = (cpu1 - cpu0) / 1000 / max(1, delivered)
    acc.tx_cpu[rnd] = (tx1 - tx0) / 1000 / sent
    acc.rx_switches[rnd] = (sw1 - sw0) / max(1, delivered)


PACING_STEPS: Final = ("seal", "open", "sign", "verify")
"""``seal``/``open``: the envelope; ``sign``/``verify``: one bare Ed25519 signature or
verification (libsodium) of the same 48 bytes an envelope signs, the floor of each end."""


def _pacing(p: str, base: bytes, *, count: int, rounds: int, say: Callable[[str], None]
            ) -> PacingRow:
    """Each step once per 20 ms vs back to back, in this process, no network.

    Separates what the CPU costs when it wakes for each message (50 Hz) from
    what the same work costs in a tight loop (``skyseal bench crypto``). At
    50 Hz the steps take turns, each timed first after its wake-up, so none is
    warmed by another; untimed work a step needs (the seal before an open, the
    open after a seal, for the replay window) runs after it or before the sleep.
    """
    from skyseal.crypto import (  # noqa: PLC0415
        DecryptionKey,
        Peer,
        Receiver,
        Sender,
        SigningKey,
        StaticTrust,
        allow_all,
        suite_by_name,
    )

    suite = suite_by_name(DEFAULT_SUITE)
    sk, dk = SigningKey.generate(suite.family), DecryptionKey.generate(suite.family)
    vk = sk.public()

    def clock() -> int:
        return time.time_ns() // 1000

    sender = Sender(sk, clock=clock, suite=suite, recipients=[dk.public()])
    receiver = Receiver(trust=StaticTrust([Peer(name="a", role="a", verify_key=vk)]),
                        authorize=allow_all, clock=clock, decryption_key=dk, suites=[suite],
                        max_payload=2 * 1024 * 1024,
                        started_at_us=clock())  # one process, one clock: no start guard
    ke = _ke(DEFAULT_SUITE, "ping")
    receiver.open(sender.seal(base, keyexpr=ke), keyexpr=ke)  # the one unwrap
    digest = os.urandom(48)
    signature = sk.sign(digest)

    def step(name: str) -> float:
        """Run ``name`` (timed) and what it needs (untimed); µs of the timed part."""
        if name == "seal":
            t0 = time.perf_counter_ns()
            env = sender.seal(base, keyexpr=ke)
            t1 = time.perf_counter_ns()
            receiver.open(env, keyexpr=ke)
        elif name == "open":
            env = pending.pop() if pending else sender.seal(base, keyexpr=ke)
            t0 = time.perf_counter_ns()
            receiver.open(env, keyexpr=ke)
            t1 = time.perf_counter_ns()
        elif name == "sign":
            t0 = time.perf_counter_ns()
            sk.sign(digest)
            t1 = time.perf_counter_ns()
        else:
            t0 = time.perf_counter_ns()
            vk.verify(signature, digest)
            t1 = time.perf_counter_ns()
        return (t1 - t0) / 1000

    pending: list[bytes] = []
    times: dict[tuple[str, bool], list[float]] = {
        (k, paced): [] for k in PACING_STEPS for paced in (True, False)}
    per_round = max(1, math.ceil(count / rounds))
    for r in range(rounds):
        say(f"bench transport: seal/open at 50 Hz vs back to back ({p}), round {r + 1}/{rounds}")
        due = time.perf_counter()
        for i in range(per_round * len(PACING_STEPS)):
            name = PACING_STEPS[(i + r) % len(PACING_STEPS)]
            if name == "open":
                pending.append(sender.seal(base, keyexpr=ke))  # before the sleep
            due += 1.0 / RATE_HZ
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            times[name, True].append(step(name))
        for name in PACING_STEPS:
            for _ in range(per_round):
                times[name, False].append(step(name))
    return PacingRow(
        payload=p, suite=DEFAULT_SUITE, samples=per_round * rounds,
        paced={k: (pct(times[k, True], 50), pct(times[k, True], 99)) for k in PACING_STEPS},
        b2b={k: (pct(times[k, False], 50), pct(times[k, False], 99)) for k in PACING_STEPS})


def _ratios(num: dict[int, float], den: dict[int, float]) -> list[float]:
    return [num[r] / den[r] for r in num if r in den and den[r] > 0]


def _warm_up(c: _Cand, base: bytes) -> None:
    """Until an echo and an acknowledgement came back (declarations propagated, keys known)."""
    deadline = time.monotonic() + _READY_S / 2
    while time.monotonic() < deadline:
        seq = c.next_seq()
        c.ping.put(_stamp(base, seq, 0))
        if c.pongs.wait_for(seq, timeout=0.2) is not None:
            break
    else:
        raise RuntimeError(f"candidate {c.name}: no echo from the responder")
    for pub in c.data.values():
        while time.monotonic() < deadline:
            seq = c.next_seq()
            pub.put(_stamp(base, seq, 1))
            if c.acks.wait_for(seq, timeout=0.2):
                break
        else:
            raise RuntimeError(f"candidate {c.name}: no acknowledgement from the responder")


def _start_responder(doc: dict[str, Any]) -> Child:
    """The responder process, given its set-up and ready; ended by pid when the driver is done.

    Raises:
        RuntimeError: it exited or did not get ready.
    """
    env = dict(os.environ)
    env.setdefault("RUST_LOG", "error")
    # our own interpreter and module; its stderr and Zenoh's log lines are passed on
    child = Child("the responder process", [sys.executable, "-m", "skyseal.lab.bench.transport"],
                  env=env, stdin=True, tag=_TAG, stop_signal=None)
    try:
        child.send(json.dumps(doc))
        line = child.wait_line(lambda tagged, _s: tagged, _READY_S, "ready line")
    except BaseException:
        child.stop(timeout=5)
        raise
    if line != "ready":
        status = child.stop(timeout=5)
        raise RuntimeError(f"the responder process failed (exit status {status})")
    return child


def run(
    *,
    candidates: Sequence[str] = CANDIDATES,
    payloads: Sequence[str] = PAYLOADS,
    pings: dict[str, int] | None = None,
    ping_block: int = 10,
    seconds: float = 0.5,
    rounds: int = 4,
    recipient_rounds: int = 12,
    oneway: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> Report:
    """Measure every candidate on every payload, interleaved round by round.

    Args:
        candidates: ``zenoh`` (always measured: the baseline), ``zenoh-mtls``, suite names.
        payloads: names of :data:`PAYLOADS`.
        pings: pings per candidate and payload at 50 Hz, in all (default 300 for
            the setpoint, 100 otherwise), as many again back to back.
        ping_block: pings per candidate per latency round: the candidates take
            turns every ``ping_block`` pings (0.2 s at 50 Hz by default), so a
            burst of load on this shared machine spreads over all of them.
        seconds: length of one throughput round.
        rounds: throughput rounds.
        recipient_rounds: rounds of the receiver-cost series, ``seconds / 2``
            each (0: skip it); it needs the default suite and the setpoint.
        oneway: one-way samples per candidate at 50 Hz (as many again back to
            back), on the setpoint (else the first payload); default 200; 0
            skips the one-way series.
        progress: called with progress lines.

    Raises:
        RuntimeError: the responder process failed or a candidate never answered.
    """
    from skyseal.crypto import DecryptionKey, Family, SigningKey  # noqa: PLC0415 - the responder process loads only what its candidates use
    from skyseal.lab.bench.crypto import PAYLOADS as BODIES  # noqa: PLC0415

    say = progress or (lambda _m: None)
    cands = [BASELINE, *[c for c in dict.fromkeys(candidates) if c != BASELINE]]
    counts = {p: (300 if p == "setpoint" else 100) for p in payloads} | (pings or {})
    bodies = {p: BODIES[p]() for p in payloads}
    tmp = Path(tempfile.mkdtemp(prefix="skyseal-bench-"))
    ports = {c: free_port() for c in cands}
    responder: Child | None = None
    drivers: list[_Cand] = []
    load0 = os.getloadavg()
    started = time.monotonic()
    latency: list[LatencyRow] = []
    throughput: list[ThroughputRow] = []
    rcpt_rows: list[ThroughputRow] = []
    pacing: list[PacingRow] = []
    ow_rows: list[OneWayRow] = []
    ow_payload = "setpoint" if "setpoint" in bodies else next(iter(bodies), None)
    ow_count = 200 if oneway is None else oneway
    try:
        say(f"bench transport: keys and link certificates for {', '.join(cands)}")
        fleet, mine, doc = _material(cands, tmp / "tls", ports)
        doc["ports"] = ports
        # the floors' throwaway keys (the responder verifies and decrypts with them)
        doc["oneway"] = {"sk": SigningKey.generate(Family.ED25519).to_pem().decode(),
                         "aead": os.urandom(32).hex(), "lean": os.urandom(32).hex()}
        dummies = [DecryptionKey.generate(Family.ED25519).public()
                   for _ in range(max(RECIPIENTS) - 1)]
        responder = _start_responder(doc)
        for c in cands:
            fam = _family(c)
            tls = None
            if c == "zenoh-mtls":
                td = tmp / "tls"
                tls = {"root_ca": str(td / "authority.pem"),
                       "certificate": str(td / "bench-a.pem"),
                       "private_key": str(td / "bench-a.key")}
            drivers.append(_open_driver(c, ports[c], tls=tls,
                                        ident=mine.get(fam) if fam else None, fleet=fleet,
                                        dummies=dummies))
            drivers[-1].alive = responder.alive
        say("bench transport: sessions connected; warming up")
        if ow_payload is not None and ow_count > 0:
            ow_rows = _oneway(ow_payload, bodies[ow_payload], drivers, doc["oneway"],
                              count=ow_count, block=ping_block, say=say)
        for p in payloads:
            latency.extend(_latency(p, bodies[p], drivers, count=counts[p],
                                    ping_block=ping_block, say=say))
            throughput.extend(_throughput(p, bodies[p], drivers, seconds=seconds,
                                          rounds=rounds, say=say))
        dflt = next((d for d in drivers if d.name == DEFAULT_SUITE), None)
        if recipient_rounds > 0 and dflt is not None and "setpoint" in bodies:
            rcpt_rows = _recipients(bodies["setpoint"], dflt, seconds=seconds / 2,
                                    rounds=recipient_rounds, say=say)
        if dflt is not None and "setpoint" in bodies:
            pacing.append(_pacing("setpoint", bodies["setpoint"],
                                  count=max(10, counts["setpoint"] // 3), rounds=10,
                                  say=say))
    finally:
        for d in drivers:
            if d.node is not None:
                with contextlib.suppress(Exception):
                    d.node.close()
            with contextlib.suppress(Exception):
                d.session.close()
        if responder is not None:
            responder.stop(timeout=5)
        shutil.rmtree(tmp, ignore_errors=True)
    config = {
        "rate_hz": RATE_HZ, "pings": counts, "ping_block": ping_block,
        "oneway": {"payload": ow_payload, "samples": ow_count},
        "throughput_seconds": seconds, "rounds": rounds, "recipient_rounds": recipient_rounds,
        "windows": {p: dict(zip(("window", "ack_every"), _window(len(b)), strict=True))
                    for p, b in bodies.items()},
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "elapsed_s": round(time.monotonic() - started, 1),
        "python": platform.python_version(), "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }
    return Report(latency=tuple(latency), throughput=tuple(throughput),
                  recipients=tuple(rcpt_rows), pacing=tuple(pacing), config=config,
                  oneway=tuple(ow_rows))


def _latency(p: str, base: bytes, drivers: Sequence[_Cand], *, count: int, ping_block: int,
             say: Callable[[str], None]) -> list[LatencyRow]:
    for d in drivers:
        _warm_up(d, base)
    per_round = max(1, min(ping_block, count))
    ping_rounds = math.ceil(count / per_round)
    paced: dict[str, list[float]] = {d.name: [] for d in drivers}
    b2b: dict[str, list[float]] = {d.name: [] for d in drivers}
    lost = dict.fromkeys(paced, 0)
    for r in range(ping_rounds):
        if r % 10 == 0:
            say(f"bench transport: latency {p} ({len(base)} B), round {r + 1}/{ping_rounds}")
        for d in _turn(drivers, r):
            lost[d.name] += _ping_round(d, base, per_round, paced[d.name], paced=True)
            lost[d.name] += _ping_round(d, base, per_round, b2b[d.name], paced=False)
    z = {k: pct(paced[BASELINE], k) / 2 for k in (50, 99)}
    zb = {k: pct(b2b[BASELINE], k) / 2 for k in (50, 99)}
    out = []
    for d in drivers:
        v, vb = paced[d.name], b2b[d.name]
        o50, o99 = pct(v, 50) / 2, pct(v, 99) / 2
        b50, b99 = pct(vb, 50) / 2, pct(vb, 99) / 2
        out.append(LatencyRow(
            payload=p, size=len(base), candidate=d.name, samples=len(v), lost=lost[d.name],
            rtt_p50_us=pct(v, 50), rtt_p99_us=pct(v, 99), oneway_p50_us=o50,
            oneway_p99_us=o99, added_p50_us=o50 - z[50], added_p99_us=o99 - z[99],
            oneway_b2b_p50_us=b50, oneway_b2b_p99_us=b99, added_b2b_p50_us=b50 - zb[50],
            added_b2b_p99_us=b99 - zb[99]))
    return out


def _turn(items: Sequence[_T], r: int) -> list[_T]:
    """``items`` rotated by ``r``: in every round another candidate goes first."""
    k = r % len(items)
    return [*items[k:], *items[:k]]


def _row(p: str, base: bytes, name: str, *, n: int, a: _Acc, ratio: list[float]
         ) -> ThroughputRow:
    rate = median(list(a.rates.values()))
    return ThroughputRow(
        payload=p, size=len(base), candidate=name, recipients=n,
        samples_per_s=rate, mb_per_s=rate * len(base) / 1e6, ratio=median(ratio),
        rx_cpu_us=median(list(a.rx_cpu.values())), tx_cpu_us=median(list(a.tx_cpu.values())),
        rx_switches=median(list(a.rx_switches.values())),
        sent=a.sent, delivered=a.delivered, lost=a.lost, stalled=a.stalled,
        rejected=a.rejected, rounds=tuple(round(a.rates[r]) for r in sorted(a.rates)),
        rx_cpu_rounds=tuple(round(a.rx_cpu[r], 1) for r in sorted(a.rx_cpu)))


def _throughput(p: str, base: bytes, drivers: Sequence[_Cand], *, seconds: float, rounds: int,
                say: Callable[[str], None]) -> list[ThroughputRow]:
    accs = {d.name: _Acc() for d in drivers}
    for r in range(rounds):
        say(f"bench transport: throughput {p}, round {r + 1}/{rounds}")
        for d in _turn(drivers, r):
            _blast(d, "data", base, seconds=seconds, acc=accs[d.name], rnd=r)
    zr = accs[BASELINE].rates
    return [_row(p, base, d.name, n=1 if d.node is not None and not d.name.endswith("-signed")
                 else 0, a=accs[d.name], ratio=_ratios(accs[d.name].rates, zr))
            for d in drivers]


def _recipients(base: bytes, d: _Cand, *, seconds: float, rounds: int,
                say: Callable[[str], None]) -> list[ThroughputRow]:
    accs = {n: _Acc() for n in RECIPIENTS}
    for r in range(rounds):
        say(f"bench transport: receiver cost vs recipients, round {r + 1}/{rounds}")
        for n in _turn(RECIPIENTS, r):
            _blast(d, f"r{n}", base, seconds=seconds, acc=accs[n], rnd=r)
    one = accs[RECIPIENTS[0]].rx_cpu
    return [_row("setpoint", base, d.name, n=n, a=accs[n], ratio=_ratios(accs[n].rx_cpu, one))
            for n in RECIPIENTS]


# --- report -------------------------------------------------------------------------------


def format_report(rep: Report) -> str:
    """The human tables printed by ``skyseal bench transport``."""
    out = []
    head = (f"{'payload':<11}{'candidate':<15}{'n':>4}{'lost':>5} | {'RTT p50':>8}{'p99':>8} |"
            f" {'1-way p50':>9}{'p99':>8}{'+p50':>7}{'+p99':>7} | {'b2b p50':>8}{'p99':>8}"
            f"{'+p50':>7}{'+p99':>7}")
    out += [f"latency, µs: ping at {RATE_HZ:.0f} Hz, echo from the other process; one-way = "
            "RTT/2; + = one-way minus zenoh's (same payload, same run); b2b = back to back",
            head, "-" * len(head)]
    out.extend(
        f"{r.payload:<11}{r.candidate:<15}{r.samples:>4}{r.lost:>5} | {r.rtt_p50_us:>8.0f}"
        f"{r.rtt_p99_us:>8.0f} | {r.oneway_p50_us:>9.0f}{r.oneway_p99_us:>8.0f}"
        f"{r.added_p50_us:>7.0f}{r.added_p99_us:>7.0f} | {r.oneway_b2b_p50_us:>8.0f}"
        f"{r.oneway_b2b_p99_us:>8.0f}{r.added_b2b_p50_us:>7.0f}{r.added_b2b_p99_us:>7.0f}"
        for r in rep.latency)
    if rep.oneway:
        r0 = rep.oneway[0]
        head = (f"{'candidate':<22}{'n':>4}{'lost':>5} | {'p50':>7}{'p99':>7}{'+p50':>7}"
                f"{'+p99':>7} | {'b2b p50':>8}{'p99':>7}{'+p50':>7}{'+p99':>7}")
        out += ["", f"one-way latency, µs ({r0.payload}, {r0.size} B): the responder's handler "
                    "entry minus the driver's stamp before put(), one CLOCK_MONOTONIC; "
                    f"{RATE_HZ:.0f} Hz and back to back, interleaved; + = minus zenoh's",
                head, "-" * len(head)]
        out.extend(
            f"{w.candidate:<22}{w.samples:>4}{w.lost:>5} | {w.p50_us:>7.0f}{w.p99_us:>7.0f}"
            f"{w.added_p50_us:>7.0f}{w.added_p99_us:>7.0f} | {w.b2b_p50_us:>8.0f}"
            f"{w.b2b_p99_us:>7.0f}{w.added_b2b_p50_us:>7.0f}{w.added_b2b_p99_us:>7.0f}"
            for w in rep.oneway)
        head = f"{'candidate':<22}{'':<9}" + "".join(f"{k:>10}" for k in STAGES)
        out += ["", "one-way stages, µs after the driver's stamp (same samples): seal, put "
                    "returned, node callback, opening began, opened, handler entered",
                head, "-" * len(head)]
        for w in rep.oneway:
            for label, d, i in (("50Hz p50", w.stages, 0), ("50Hz p99", w.stages, 1),
                                ("b2b p50", w.stages_b2b, 0)):
                out.append(f"{w.candidate:<22}{label:<9}" + "".join(
                    f"{d[k][i]:>10.0f}" if k in d else f"{'':>10}" for k in STAGES))
    head = (f"{'payload':<11}{'candidate':<15}{'samples/s':>10}{'MB/s':>8}{'×zenoh':>7} |"
            f" {'rx µs':>7}{'tx µs':>7}{'rx csw':>7} | {'sent':>7}{'lost':>5}")
    out += ["", "throughput without loss: BLOCK, flow-controlled, counted at the receiver "
                "(median of rounds; ×zenoh per round; rx/tx µs = process CPU per sample; "
                "rx csw = receiver context switches per sample)",
            head, "-" * len(head)]
    out.extend(
        f"{r.payload:<11}{r.candidate:<15}{r.samples_per_s:>10.0f}{r.mb_per_s:>8.1f}"
        f"{r.ratio:>7.2f} | {r.rx_cpu_us:>7.1f}{r.tx_cpu_us:>7.1f}{r.rx_switches:>7.2f} | "
        f"{r.sent:>7}"
        f"{r.lost + r.stalled + r.rejected:>5}"
        for r in rep.throughput)
    if rep.recipients:
        head = (f"{'recipients':>10}{'samples/s':>10} | {'rx µs':>7}{'×1':>6}{'tx µs':>7} |"
                f" {'sent':>7}{'lost':>5}")
        out += ["", f"receiver cost vs recipients (setpoint, {DEFAULT_SUITE}, the receiver is the "
                    "last recipient; ×1 per round)", head, "-" * len(head)]
        out.extend(
            f"{r.recipients:>10}{r.samples_per_s:>10.0f} | {r.rx_cpu_us:>7.1f}{r.ratio:>6.2f}"
            f"{r.tx_cpu_us:>7.1f} | {r.sent:>7}{r.lost + r.stalled + r.rejected:>5}"
            for r in rep.recipients)
    for r in rep.pacing:
        out += ["", f"each step alone in one process, no network ({r.payload}, {r.suite}, "
                    f"n={r.samples} per step), wall µs p50/p99; sign/verify: bare Ed25519",
                f"{'':24}" + "".join(f"{k:>14}" for k in PACING_STEPS)]
        for label, d in (("first after 20 ms (50 Hz)", r.paced), ("back to back", r.b2b)):
            out.append(f"{label:<24}" + "".join(
                f"{d[k][0]:>8.0f}/{d[k][1]:<5.0f}" for k in PACING_STEPS))
    return "\n".join(out)


def _clean(r: ThroughputRow) -> bool:
    return r.lost == 0 and r.stalled == 0 and r.rejected == 0


def targets(rep: Report) -> list[tuple[str, bool, str]]:
    """The issue's targets, evaluated on this run: the default suite, with the worker
    and with inline subscriptions (each that was measured)."""
    out: list[tuple[str, bool, str]] = []
    lat = {(r.payload, r.candidate): r for r in rep.latency}
    thr = {(r.payload, r.candidate): r for r in rep.throughput}
    for cand in (DEFAULT_SUITE, DEFAULT_SUITE + INLINE):
        r = lat.get(("setpoint", cand))
        if r is not None:
            # A p99 difference below the p50 difference is the baseline's own tail
            # (scheduling noise), not a faster secure path: the median counts too.
            out.append((f"p99 added one-way latency ≤250 µs over zenoh (setpoint, 50 Hz, "
                        f"{cand})",
                        max(r.added_p99_us, r.added_p50_us) <= 250 and r.lost == 0,
                        f"{r.added_p99_us:.0f} µs (p50 {r.added_p50_us:.0f} µs)"))
        t = thr.get(("setpoint", cand))
        if t is not None:
            out.append((f"≥10,000 verified samples/s on one receiver, no loss (setpoint, "
                        f"{cand})",
                        t.samples_per_s >= 10_000 and _clean(t),
                        f"{t.samples_per_s:,.0f}/s, lost {t.lost + t.stalled + t.rejected}"))
        t = thr.get(("1MiB", cand))
        if t is not None:
            out.append((f"1 MiB frames ≥0.5× zenoh throughput, no loss ({cand})",
                        t.ratio >= 0.5 and _clean(t),
                        f"{t.ratio:.2f}× ({t.mb_per_s:.0f} MB/s)"))
    out += _oneway_targets(rep)
    for cand in thr_cands(rep):
        t = thr[("setpoint", cand)]
        need = 0.5 if _is_stream(cand) else 0.25
        out.append((f"receiver throughput ≥{need}× zenoh's, no loss (setpoint, {cand})",
                    t.ratio >= need and _clean(t), f"{t.ratio:.2f}× ({t.samples_per_s:,.0f}/s)"))
    if rep.recipients:
        last = rep.recipients[-1]
        out.append((f"receiver cost flat: {last.recipients} recipients ≤1.2× 1 recipient",
                    last.ratio <= 1.2 and all(_clean(x) for x in rep.recipients),
                    f"{last.ratio:.2f}× ({rep.recipients[0].rx_cpu_us:.1f} → "
                    f"{last.rx_cpu_us:.1f} µs)"))
    return out


def _is_stream(cand: str) -> bool:
    from skyseal.crypto import suite_by_name  # noqa: PLC0415 - the responder process loads only what its candidates use

    suite = suite_of(cand)
    return suite is not None and bool(getattr(suite_by_name(suite), "stream", False))


def thr_cands(rep: Report) -> list[str]:
    """The candidates with a setpoint throughput target: ed25519 and the stream suite of
    the family, each receive mode that was measured."""
    have = {r.candidate for r in rep.throughput if r.payload == "setpoint"}
    return [c for c in have if (suite_of(c) == DEFAULT_SUITE or _is_stream(c))
            and suite_of(c) is not None]


def _oneway_targets(rep: Report) -> list[tuple[str, bool, str]]:
    """Issue 11's one-way goals, on this run's one-way rows."""
    out: list[tuple[str, bool, str]] = []
    ow = {r.candidate: r for r in rep.oneway}
    floor = ow.get(FLOORS[0])
    for name, r in ow.items():
        if suite_of(name) is None:
            continue
        if _is_stream(name):
            out.append((f"stream-authenticated one-way added ≤+150 µs p50, ≤+250 µs p99 at "
                        f"{RATE_HZ:.0f} Hz ({name})",
                        r.added_p50_us <= 150 and max(r.added_p99_us, r.added_p50_us) <= 250
                        and r.lost == 0,
                        f"+{r.added_p50_us:.0f} / +{r.added_p99_us:.0f} µs"))
            out.append((f"stream-authenticated one-way added ≤+60 µs p50 back to back ({name})",
                        r.added_b2b_p50_us <= 60 and r.lost == 0,
                        f"+{r.added_b2b_p50_us:.0f} µs"))
        elif floor is not None:
            out.append((f"signed one-way added ≤ bare sign+verify floor +100 µs p50 at "
                        f"{RATE_HZ:.0f} Hz ({name})",
                        r.added_p50_us <= floor.added_p50_us + 100 and r.lost == 0,
                        f"+{r.added_p50_us:.0f} µs (floor +{floor.added_p50_us:.0f})"))
    return out


if __name__ == "__main__":
    raise SystemExit(_responder())
