"""The fuzz targets: one harness per parser or receive path a peer or a file can reach.

A harness is a function of one input (``bytes``) that returns when the code
under test gave a result or its documented clear rejection, and raises
anything else: an exception of another type escapes, and a broken
cross-check raises :class:`InvariantViolation`. Time and memory per input are
bounded by the runner (:mod:`skyseal.lab.fuzz._child`), not here.

Inputs start with a *control byte* where a target has modes (which parser,
re-sign the mutated bytes with the fixture key so the fuzzer gets past the
signature, ...); the rest is the data. Harnesses are built by :func:`build`
(keys and receivers are made once, per process) and are deterministic:
every receiver reads a fixed clock and is made afresh per input.

Nothing here imports atheris; tests call the harnesses directly.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

__all__ = [
    "CDR_TYPES",
    "PLANTED",
    "TARGETS",
    "Harness",
    "InvariantViolation",
    "Observer",
    "Target",
    "build",
    "chunks",
    "default_targets",
    "iter_seeds",
    "key_stream_sender",
    "pack_chunks",
]

Harness = Callable[[bytes], None]


class InvariantViolation(Exception):
    """A harness cross-check failed (e.g. ``precheck`` and ``open`` disagree)."""


@dataclass(frozen=True, slots=True)
class Target:
    """One fuzz target.

    Attributes:
        name: what ``skyseal fuzz`` calls it.
        summary: what it covers, one line.
        make: builds the harness (keys, receivers, message types) once per process.
        instrument: module name prefixes atheris instruments for coverage.
        max_len: the largest input the fuzzer generates.
        hidden: not in the default selection (the planted-bug check target).
    """

    name: str
    summary: str
    make: Callable[[], Harness]
    instrument: tuple[str, ...] = ("skyseal",)
    max_len: int = 8192
    hidden: bool = False


# --- input framing ------------------------------------------------------------------------

_MAX_CHUNKS: Final = 4


def chunks(data: bytes) -> list[bytes]:
    """Split ``data`` into at most four parts, each a 2-byte big-endian length and that many
    bytes; the last part takes what is left (a length past the end ends it)."""
    out: list[bytes] = []
    pos = 0
    while pos < len(data) and len(out) < _MAX_CHUNKS - 1:
        if pos + 2 > len(data):
            break
        n = int.from_bytes(data[pos:pos + 2], "big")
        if pos + 2 + n > len(data):
            break
        out.append(data[pos + 2:pos + 2 + n])
        pos += 2 + n
    out.append(data[pos:])
    return out


def pack_chunks(parts: list[bytes]) -> bytes:
    """The inverse of :func:`chunks` (all parts but the last length-prefixed)."""
    head = b"".join(len(p).to_bytes(2, "big") + p for p in parts[:-1])
    return head + (parts[-1] if parts else b"")


class _Reader:
    """Structured values drawn from fuzz bytes (zeros once they run out)."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def take(self, n: int) -> bytes:
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out.ljust(n, b"\0")

    def u8(self) -> int:
        return self.take(1)[0]

    def uint(self, n: int) -> int:
        return int.from_bytes(self.take(n), "big")

    def rest(self) -> bytes:
        out = self.data[self.pos:]
        self.pos = len(self.data)
        return out


# --- envelopes ----------------------------------------------------------------------------

_RESIGN: Final = 0x01
_OWN_KEYEXPR: Final = 0x02
_ANY_CTYPE: Final = 0x04
_PRECHECK: Final = 0x08
_SEQUENCE: Final = 0x10


def _envelope_tools() -> tuple[Callable[[bytes], bytes], Callable[[bytes], str | None]]:
    """``resign(envelope)`` (a re-signed copy when its header names a fixture sender and
    suite, else the bytes unchanged) and ``own_keyexpr(envelope)`` (the key expression
    its header carries, when it decodes)."""
    from skyseal.crypto import SUITES  # noqa: PLC0415 - instrumented by the runner
    from skyseal.crypto._codec import FIXED_LEN, SIG_LABEL  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.lab.fuzz._fixtures import fleet  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    by_id = {(sk.public().sender_id, fam): sk for (_, fam), sk in fleet().signing.items()}

    def resign(env: bytes) -> bytes:
        if len(env) < FIXED_LEN:
            return env
        suite = SUITES.get(env[5])
        key = by_id.get((bytes(env[8:24]), suite.family)) if suite is not None else None
        if suite is None or key is None or len(env) <= suite.sig_len:
            return env
        body = env[:-suite.sig_len]
        return body + key.sign(SIG_LABEL + hashlib.sha256(body).digest())

    def own_keyexpr(env: bytes) -> str | None:
        if len(env) < FIXED_LEN:
            return None
        n = int.from_bytes(env[64:66], "big")
        try:
            return env[FIXED_LEN:FIXED_LEN + n].decode("utf-8")
        except UnicodeDecodeError:
            return None

    return resign, own_keyexpr


def _receiver(family: Any) -> Any:
    """A fresh uav1 receiver of ``family`` (every suite of that family) on the fixed clock."""
    from skyseal.crypto import SUITES, Receiver  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.lab.fuzz._fixtures import STARTED_AT_US, T0, fleet  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    f = fleet()
    return Receiver(trust=f.trust, authorize=f.authorize, clock=lambda: T0,
                    decryption_key=f.decryption["uav1", family],
                    suites=[s for s in SUITES.values() if s.family is family],
                    started_at_us=STARTED_AT_US, late_checks_burst=4)


def _make_envelope() -> Harness:
    """The decoder alone: ``parse`` over every suite, and ``precheck`` (no crypto)."""
    from skyseal.crypto import SUITES, Family, Rejected  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.crypto._codec import (  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
        ctype_is_valid,
        keyexpr_is_valid,
        parse,
    )
    from skyseal.lab.fuzz._fixtures import KE  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    _, own_keyexpr = _envelope_tools()
    receivers = {fam: _receiver(fam) for fam in Family}
    structural = {"malformed", "unsupported_version", "unsupported_suite"}

    def one(data: bytes) -> None:
        verdicts: list[object] = []
        for view in (data, memoryview(bytearray(data))):
            try:
                p = parse(view, SUITES)
            except Rejected as exc:
                if exc.reason.value not in structural:
                    raise InvariantViolation(f"parse rejected with {exc.reason}") from None
                verdicts.append(exc.reason.value)
                continue
            if p.sig_start + p.suite.sig_len != len(data) or not \
                    p.rcpt_start + 8 * p.rcpt_count <= p.aad_end <= p.sig_start:
                raise InvariantViolation("parse returned offsets outside the envelope")
            keyexpr_is_valid(p.keyexpr)
            ctype_is_valid(p.ctype)
            verdicts.append((p.suite.id, p.seq, p.keyexpr, p.body_len))
        if verdicts[0] != verdicts[1]:
            raise InvariantViolation("parse of bytes and of a memoryview differ")
        suite = SUITES.get(data[5]) if len(data) > 5 else None
        rx = receivers[suite.family if suite is not None else Family.ED25519]
        rx.precheck(data, keyexpr=own_keyexpr(data) or KE, content_type=None)

    return one


Observer = Callable[[object], None]


def _make_receive(observe: Observer | None = None) -> Harness:
    """``Receiver.open`` after ``precheck``: one to four envelopes on one fresh receiver."""
    from skyseal.crypto import SUITES, Family, Opened, Rejected  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.lab.fuzz._fixtures import CT, KE  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    resign, own_keyexpr = _envelope_tools()
    _receiver(Family.ED25519)  # keys made now, not on the first input

    def one(data: bytes) -> None:
        if not data:
            return
        flags, rest = data[0], data[1:]
        envelopes = chunks(rest) if flags & _SEQUENCE else [rest]
        if flags & _RESIGN:
            envelopes = [resign(e) for e in envelopes]
        first = envelopes[0]
        suite = SUITES.get(first[5]) if len(first) > 5 else None
        rx = _receiver(suite.family if suite is not None else Family.ED25519)
        ctype = None if flags & _ANY_CTYPE else CT
        for env in envelopes:
            keyexpr = (own_keyexpr(env) if flags & _OWN_KEYEXPR else None) or KE
            verdict = rx.precheck(env, keyexpr=keyexpr, content_type=ctype) \
                if flags & _PRECHECK else None
            try:
                opened = rx.open(env, keyexpr=keyexpr, content_type=ctype)
            except Rejected as exc:
                if observe is not None:
                    observe(exc.reason)
                if verdict is not None and exc.reason is not verdict:
                    raise InvariantViolation(
                        f"precheck said {verdict.value}, open rejected {exc.reason.value}"
                    ) from None
                continue
            if observe is not None:
                observe(opened)
            if verdict is not None:
                raise InvariantViolation(f"precheck said {verdict.value}, open accepted")
            if not isinstance(opened, Opened) or opened.keyexpr != keyexpr or \
                    (ctype is not None and opened.content_type != ctype) or \
                    (opened.is_key and opened.payload):
                raise InvariantViolation("open returned an envelope it should have refused")

    return one


def _make_key(observe: Observer | None = None) -> Harness:
    """KEY announcements: query replies handed to the receive core, which holds a sample
    for its key; the same bytes fed as a sample on the stream's key expression."""
    from skyseal.crypto import SUITES, Family, Sender  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.lab.fuzz._fixtures import CT, KE, T0, derive, fleet  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.transport._core import (  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
        AskKey,
        AskSender,
        Deliver,
        ReceiveCore,
        Reject,
        Route,
        sender_id_of,
    )
    from skyseal.transport._metrics import Metrics  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    resign, _ = _envelope_tools()
    f = fleet()
    gcs1 = f.signing["gcs1", Family.ED25519]
    sender = key_stream_sender(Sender, derive, f, T0)
    held = sender.seal(b"held for its key", keyexpr=KE, content_type=CT, include_key=False)
    sid = gcs1.public().sender_id
    suites = tuple(s for s in SUITES.values() if s.family is Family.ED25519)
    actions = (Deliver, Reject, AskKey, AskSender)

    def one(data: bytes) -> None:
        if not data:
            return
        flags, rest = data[0], data[1:]
        replies = chunks(rest) if flags & _SEQUENCE else [rest]
        if flags & _RESIGN:
            replies = [resign(r) for r in replies]
        core = ReceiveCore(_receiver(Family.ED25519), f.trust, metrics=Metrics(),
                           hold_seconds=1.0, key_query_interval=0.1, fanout_seconds=2.5,
                           look_up_senders=False, now=0.0, unverified_rate=1e6)
        core.add(Route(id=1, keyexpr=KE, content_type=CT, suites=suites, queue_size=8,
                       inline=bool(flags & _ANY_CTYPE)))
        out = list(core.feed(1, KE, held, 0.0))
        now = 0.0
        for reply in replies:
            now += 0.01
            if flags & _OWN_KEYEXPR:  # the same bytes as a sample on the stream
                out += core.feed(1, KE, reply, now)
            if sender_id_of(reply) == sid:  # what the node passes on (node._query_key)
                core.post_key_reply(sid, KE, reply)
            for _ in range(16):  # bounded: each step takes one item
                step = core.step(now)
                core.done()
                if step is None:
                    break
                out += step
        if observe is not None:
            observe(out)
        if not all(isinstance(a, actions) for a in out):
            raise InvariantViolation("the core returned something that is not an action")
        seen: set[tuple[int, int]] = set()
        for a in out:
            if isinstance(a, Deliver):
                stream = (a.opened.epoch, a.opened.seq)
                if stream in seen:
                    raise InvariantViolation("one envelope was delivered twice")
                seen.add(stream)

    return one


def key_stream_sender(sender_cls: Any, derive: Any, f: Any, t0: int) -> Any:
    """The gcs1 stream whose KEY envelopes the ``key`` target's seeds carry (fixed epoch
    and content key: the same on every run)."""
    from skyseal.crypto import Family  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    return sender_cls(f.signing["gcs1", Family.ED25519], clock=lambda: t0, suite="ed25519",
                      recipients=[f.decryption["uav1", Family.ED25519].public()],
                      rng=derive("fuzz/key-stream"))


# --- keyring documents --------------------------------------------------------------------


def _authority() -> Any:
    from skyseal.keyring import AuthorityCertificate  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.lab.fuzz._fixtures import keyring_fleet  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    return AuthorityCertificate(keyring_fleet().certificate)


_POLICY_LABEL: Final = b"skyseal/v1/policy\x00"


def _make_policy() -> Harness:
    """Signed policy documents (``Policy.load``; mutated, or re-signed with lengths and pin
    fixed up so the body's JSON and grants are reached) and grants files (``parse_grants``)."""
    from skyseal.crypto import Peer  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.keyring import KeyExprError, Policy, PolicyError, parse_grants  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.lab.fuzz._fixtures import fleet, keyring_fleet  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    authority = _authority()
    key = keyring_fleet().key
    pin = bytes.fromhex(authority.pin)
    peers = [p for p in (fleet().trust.peer(sk.public().sender_id)
                         for sk in fleet().signing.values()) if isinstance(p, Peer)]
    asks = ("fleet/uav1/cmd/setpoint", "fleet/uav1/telemetry/odometry", "fleet/**")

    def one(data: bytes) -> None:
        if not data:
            return
        mode, rest = data[0], data[1:]
        if mode & 0x80:
            with contextlib.suppress(PolicyError):
                parse_grants(rest.decode("utf-8", "replace"), source="fuzz")
            return
        if mode & 0x01 and len(rest) >= 44:  # re-sign: rest is header + body
            head = bytearray(rest[:44])
            if mode & 0x02:
                head[24:40] = pin
            if mode & 0x04:
                head[40:44] = struct.pack(">I", len(rest) - 44)
            signed = bytes(head) + rest[44:]
            rest = signed + key.sign(_POLICY_LABEL + hashlib.sha256(signed).digest())
        try:
            policy = Policy.load(rest, authority=authority)
        except PolicyError:
            return
        for peer in peers:
            for ke in asks:
                try:
                    policy.may_publish(peer, ke)
                    policy.may_subscribe(peer, ke)
                except KeyExprError:
                    raise InvariantViolation("a fixed key expression was refused") from None
        policy.subscribers_of("fleet/uav1/cmd/setpoint")
        policy.recipients("fleet/uav1/cmd/setpoint", peers)

    return one


def _make_crl() -> Harness:
    """Revocation lists: mutated PEM/DER (``RevocationList.load``), and lists built from
    fuzzed fields and signed by the authority (or another key) to reach the checks after
    the signature."""
    import datetime as dt  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    from cryptography import x509  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from cryptography.x509.oid import NameOID  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    from skyseal.keyring import RevocationError, RevocationList  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.lab.fuzz._fixtures import T0_DT, keyring_fleet  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    authority = _authority()
    kf = keyring_fleet()
    other_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "other")])
    reasons = list(x509.ReasonFlags)
    epoch = dt.datetime(1950, 1, 1, tzinfo=dt.UTC)

    def when(r: _Reader) -> dt.datetime:
        return epoch + dt.timedelta(seconds=r.uint(4) * 2)  # 1950 ... 2222

    def built(r: _Reader) -> bytes | None:
        flags = r.u8()
        b = x509.CertificateRevocationListBuilder() \
            .issuer_name(other_name if flags & 0x01 else authority.x509.subject) \
            .last_update(when(r)).next_update(when(r))
        if not flags & 0x02:
            b = b.add_extension(x509.CRLNumber(r.uint(r.u8() % 24)), critical=False)
        if not flags & 0x04:
            b = b.add_extension(x509.AuthorityKeyIdentifier(
                key_identifier=r.take(20) if flags & 0x08 else authority.key_id,
                authority_cert_issuer=None, authority_cert_serial_number=None), critical=False)
        for _ in range(r.u8() % 6):
            rb = x509.RevokedCertificateBuilder().serial_number(r.uint(1 + r.u8() % 21)) \
                .revocation_date(when(r))
            reason = r.u8()
            if reason < len(reasons):
                rb = rb.add_extension(x509.CRLReason(reasons[reason]), critical=False)
            b = b.add_revoked_certificate(rb.build())
        key = kf.other_key if flags & 0x10 else kf.key
        try:
            crl = b.sign(key.crypto_key, None)
        except (ValueError, TypeError):  # the builder refuses what it cannot encode
            return None
        from cryptography.hazmat.primitives import serialization  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

        return crl.public_bytes(serialization.Encoding.DER)

    def one(data: bytes) -> None:
        if not data:
            return
        if data[0] & 0x01:
            try:
                der = built(_Reader(data[1:]))
            except ValueError:
                return  # e.g. a serial number the builder cannot encode
            if der is None:
                return
        else:
            der = data[1:]
        try:
            crl = RevocationList.load(der, authority=authority)
        except RevocationError:
            return
        crl.is_current(T0_DT)
        crl.is_revoked(1)
        crl.to_pem()
        crl.digest  # noqa: B018 - the property computes

    return one


def _make_cert() -> Harness:
    """Certificates and requests: node and authority certificates (``from_pem``, then
    ``AuthorityCertificate.verify``), node requests (mutated, or built with a fuzzed name
    and node-info extension and signed, to reach the checks after the signature) and the
    node-info DER alone."""
    from cryptography import x509  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from cryptography.hazmat.primitives import serialization  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from cryptography.x509.oid import NameOID  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    from skyseal.crypto import Family  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.keyring import (  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
        AuthorityCertificate,
        CertificateError,
        KeyringValueError,
        NodeCertificate,
        NodeRequest,
    )
    from skyseal.keyring._certs import NODE_INFO_OID  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.keyring._der import DerError, decode_node_info  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.lab.fuzz._fixtures import T0_DT, fleet  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    authority = _authority()
    node_key = fleet().signing["uav1", Family.ED25519]

    def one(data: bytes) -> None:
        if not data:
            return
        mode, rest = data[0] % 5, data[1:]
        if mode == 0:
            try:
                cert = NodeCertificate.from_pem(rest)
            except CertificateError:
                return
            with contextlib.suppress(CertificateError):
                authority.verify(cert, now=T0_DT)
        elif mode == 1:
            with contextlib.suppress(CertificateError):
                AuthorityCertificate.from_pem(rest)
        elif mode == 2:
            with contextlib.suppress(CertificateError):
                NodeRequest.from_pem(rest)
        elif mode == 3:
            with contextlib.suppress(DerError):
                decode_node_info(rest)
        else:
            parts = chunks(rest)
            try:
                name = parts[0].decode("utf-8")
                csr = (x509.CertificateSigningRequestBuilder()
                       .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                       .add_extension(x509.UnrecognizedExtension(NODE_INFO_OID, parts[-1]),
                                      critical=False)
                       .sign(node_key.crypto_key, None))
            except (ValueError, TypeError):  # the builder refuses what it cannot encode
                return
            with contextlib.suppress(CertificateError, KeyringValueError):
                NodeRequest.from_pem(csr.public_bytes(serialization.Encoding.DER))

    return one


def _make_enroll() -> Harness:
    """Enrollment: the key service's request and reply messages, token strings and token
    records (``decode_request``, ``decode_reply``, ``EnrollmentToken.parse``,
    ``TokenRecord.from_json``), and the checks a decoded message goes on to."""
    from skyseal.crypto import Family  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.keyring import (  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
        CertificateError,
        EnrollmentError,
        EnrollmentToken,
        NodeRequest,
        TokenRecord,
    )
    from skyseal.lab.fuzz._fixtures import fleet  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.transport._ksproto import ProtocolError, decode_reply, decode_request  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    verify = fleet().signing["gcs1", Family.ED25519].public()

    def one(data: bytes) -> None:
        if not data:
            return
        mode, rest = data[0] % 4, data[1:]
        if mode == 0:
            try:
                req = decode_request(rest)
            except ProtocolError:
                return
            req.proof_ok(verify)
            with contextlib.suppress(CertificateError):
                NodeRequest.from_pem(req.csr_der)
        elif mode == 1:
            try:
                reply = decode_reply(rest)
            except ProtocolError:
                return
            reply.signature_ok(verify, b"request")
        elif mode == 2:
            with contextlib.suppress(EnrollmentError):
                EnrollmentToken.parse(rest.decode("utf-8", "replace"))
        else:
            with contextlib.suppress(EnrollmentError):
                TokenRecord.from_json(rest)

    return one


# --- the gateway --------------------------------------------------------------------------

CDR_TYPES: Final = (
    "px4_msgs/msg/TrajectorySetpoint",
    "px4_msgs/msg/VehicleCommand",
    "px4_msgs/msg/VehicleOdometry",
    "px4_msgs/msg/VehicleStatus",
)
"""The message types of the example routes (examples/gateway.toml), inbound first."""


def _float_bits(x: float) -> bytes:
    return struct.pack("<f", x)


def _make_cdr() -> Harness:
    """The gateway's CDR ingress: the TrajectorySetpoint fast path (``_setpoint_cdr.decode``),
    cross-checked against rclpy's deserializer, and ``MessageType.deserialize`` of every
    routed type, then ``to_data`` of what it returned."""
    from skyseal.bridge_ros2 import _setpoint_cdr  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports
    from skyseal.bridge_ros2._messages import MessageError, message_type, to_data  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    types = [message_type(n) for n in CDR_TYPES]

    def one(data: bytes) -> None:
        if not data:
            return
        mtype, rest = types[data[0] % len(types)], data[1:]
        fast = _setpoint_cdr.decode(rest) if mtype is types[0] else None
        try:
            msg = mtype.deserialize(rest)
        except MessageError:
            if fast is not None:
                raise InvariantViolation("the fast path decoded what rclpy refuses") from None
            return
        doc = to_data(msg)
        if not isinstance(doc, dict):
            raise InvariantViolation("to_data did not return a mapping")
        if fast is not None:
            stamp, sp = fast
            slow = [*msg.position, *msg.velocity, *msg.acceleration, *msg.jerk, msg.yaw,
                    msg.yawspeed]
            mine = [*sp.position, *sp.velocity, *sp.acceleration, *sp.jerk, sp.yaw,
                    sp.yawspeed]
            if int(msg.timestamp) != stamp or any(
                    _float_bits(a) != _float_bits(b) and not (math.isnan(a) and math.isnan(b))
                    for a, b in zip(slow, mine, strict=True)):
                raise InvariantViolation("the fast path and rclpy decode different values")

    return one


def _make_routes() -> Harness:
    """The route file: ``GatewayConfig.from_text`` over TOML text."""
    from skyseal.bridge_ros2._routes import GatewayConfig, GatewayConfigError  # noqa: PLC0415 - imported when the harness is built, under atheris's instrument_imports

    base = Path("/nonexistent/skyseal-fuzz")  # relative paths resolve here; nothing is read

    def one(data: bytes) -> None:
        with contextlib.suppress(GatewayConfigError):
            GatewayConfig.from_text(data.decode("utf-8", "replace"), source="fuzz", base=base)

    return one


# --- the planted bug ----------------------------------------------------------------------

PLANTED: Final = b"SKY\x5e\xa1\xed!"
"""The byte pattern the planted target raises on (its seed differs in one byte)."""


def _make_planted() -> Harness:
    """A target with a planted bug: ``RuntimeError`` when the input starts with
    :data:`PLANTED`. The campaign's own test: the fuzzer must find it and report it."""

    def one(data: bytes) -> None:
        if data[:4] == PLANTED[:4] and data[4:5] == PLANTED[4:5] and data[5:7] == PLANTED[5:7]:
            raise RuntimeError("planted bug reached")

    return one


TARGETS: Final = {
    t.name: t
    for t in (
        Target("envelope", "envelope v1 decoder: parse over every suite, precheck",
               _make_envelope, max_len=8192),
        Target("receive", "Receiver.open and precheck (cross-checked), 1-4 envelopes, "
               "optionally re-signed", _make_receive, max_len=16384),
        Target("key", "KEY announcements: key query replies and samples through the "
               "receive core (a sample held for its key)", _make_key, max_len=16384),
        Target("policy", "signed policy documents (Policy.load, re-signed bodies) and "
               "grants TOML (parse_grants)", _make_policy, instrument=("skyseal", "tomllib")),
        Target("crl", "revocation lists: PEM/DER and built-and-signed from fuzzed fields",
               _make_crl, max_len=4096),
        Target("cert", "node/authority certificates, node requests (mutated and "
               "built-and-signed), node-info DER", _make_cert, max_len=4096),
        Target("enroll", "enrollment request/reply messages, token strings, token records",
               _make_enroll, instrument=("skyseal", "json"), max_len=4096),
        Target("cdr", "gateway CDR ingress: TrajectorySetpoint fast path vs rclpy, "
               "deserialize of every routed type", _make_cdr, max_len=1024),
        Target("routes", "route file: GatewayConfig.from_text", _make_routes,
               instrument=("skyseal", "tomllib"), max_len=4096),
        Target("planted", "a planted bug, for the fuzzer's own test", _make_planted,
               instrument=(), max_len=64, hidden=True),
    )
}
"""Every target by name; :func:`default_targets` leaves out the hidden one."""


def default_targets() -> list[str]:
    """The targets a plain ``skyseal fuzz`` runs."""
    return [n for n, t in TARGETS.items() if not t.hidden]


def build(name: str) -> Harness:
    """The harness of target ``name`` (raises ``KeyError`` for an unknown one)."""
    return TARGETS[name].make()


def iter_seeds(directory: Path) -> Iterator[tuple[Path, bytes]]:
    """The seed files of one target's corpus directory, by name."""
    for path in sorted(directory.iterdir()):
        if path.is_file():
            yield path, path.read_bytes()
