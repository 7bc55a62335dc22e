"""The crypto bench (``skyseal bench crypto``): per-message CPU of envelope v1, side by side.

For every payload and suite, in one run and interleaved round by round:

- ``skyseal``: :class:`~skyseal.crypto.Sender` ``seal`` and
  :class:`~skyseal.crypto.Receiver` ``open`` (all checks included);
- ``raw``: the suite's bare primitives on the same payload (AES-256-GCM,
  SHA-256, one signature or verification; for a stream-authenticated suite,
  one AES-256-GCM pass, and the receiver-specific MACs it would carry with
  more than one recipient: none here, one recipient), i.e. the floor any
  envelope of this suite could reach in Python;
- ``legacy``: the earlier research scheme (RSA-2048 + AES-CBC, base64 fields;
  :mod:`skyseal.lab.bench._legacy`).

Times are CPU time per message (``time.process_time_ns``), the median over
rounds. Ratios are computed from numbers of the same run. A stream-authenticated
suite's KEY envelopes (one signature per ``key_repeat_seconds``, 0.25 s, on the
sender; one dictionary lookup on a receiver that holds the key) are not in its
per-message figures: at 50 Hz they add a signature per 12.5 messages to the sender.
"""

from __future__ import annotations

import hashlib
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

from cryptography.hazmat.primitives.asymmetric import ed25519
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from skyseal.crypto import (
    DecryptionKey,
    Peer,
    Receiver,
    Sender,
    SigningKey,
    StaticTrust,
    allow_all,
    suite_by_name,
)
from skyseal.crypto._codec import SIG_LABEL
from skyseal.lab.bench._legacy import LegacyNode

__all__ = ["PAYLOADS", "Row", "run", "trajectory_setpoint_cdr"]

KE = "fleet/uav1/cmd/setpoint"
TEXT_27 = b"Move forward 10 meters now."
assert len(TEXT_27) == 27


def trajectory_setpoint_cdr() -> tuple[bytes, str]:
    """A real TrajectorySetpoint serialised by rclpy, and where it came from."""
    from px4_msgs.msg import TrajectorySetpoint  # noqa: PLC0415 - optional, heavy import
    from rclpy.serialization import serialize_message  # noqa: PLC0415

    msg = TrajectorySetpoint()
    msg.timestamp = 1_700_000_000_000_000
    msg.position = [1.0, 2.0, -5.0]
    msg.velocity = [float("nan")] * 3
    msg.acceleration = [float("nan")] * 3
    msg.jerk = [float("nan")] * 3
    msg.yaw = 0.5
    msg.yawspeed = float("nan")
    return bytes(serialize_message(msg)), "rclpy CDR"


def _text(n: int) -> bytes:
    base = b"skyseal benchmark payload: the quick brown fox jumps over the lazy drone. "
    return (base * (n // len(base) + 1))[:n]


PAYLOADS: dict[str, Callable[[], bytes]] = {
    "text-27B": lambda: TEXT_27,
    "setpoint": lambda: trajectory_setpoint_cdr()[0],
    "text-3888B": lambda: _text(3888),
    "64KiB": lambda: _text(64 * 1024),
    "1MiB": lambda: _text(1024 * 1024),
}


@dataclass(frozen=True, slots=True, kw_only=True)
class Row:
    """One measured line of the table (µs of CPU per message)."""

    payload: str
    size: int
    suite: str
    envelope_bytes: int
    sender_us: float
    receiver_us: float
    raw_sender_us: float
    raw_receiver_us: float
    legacy_sender_us: float
    legacy_receiver_us: float
    raw_openssl_receiver_us: float | None = None

    @property
    def speedup_sender(self) -> float:
        return self.legacy_sender_us / self.sender_us

    @property
    def speedup_receiver(self) -> float:
        return self.legacy_receiver_us / self.receiver_us

    @property
    def overhead_sender(self) -> float:
        return self.sender_us / self.raw_sender_us

    @property
    def overhead_receiver(self) -> float:
        return self.receiver_us / self.raw_receiver_us

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d.update(speedup_sender=self.speedup_sender, speedup_receiver=self.speedup_receiver,
                 overhead_sender=self.overhead_sender, overhead_receiver=self.overhead_receiver)
        return d


def _clock() -> int:
    return time.time_ns() // 1000


def _cpu_per_item(fn: Callable[[object], object], items: Sequence[object]) -> float:
    start = time.process_time_ns()
    for item in items:
        fn(item)
    return (time.process_time_ns() - start) / len(items) / 1000


def _raw_item(item: object) -> tuple[bytes, bytes, bytes]:
    assert isinstance(item, tuple)
    body, sig, aad = item
    assert isinstance(body, bytes)
    assert isinstance(sig, bytes)
    assert isinstance(aad, bytes)
    return body, sig, aad  # no copies: the raw floor must not pay for any


class _Case:
    """Everything needed to measure one (payload, suite) pair."""

    def __init__(self, payload: bytes, suite_name: str, legacy: tuple[LegacyNode, LegacyNode]
                 ) -> None:
        self.payload = payload
        self.suite = suite_by_name(suite_name)
        fam = self.suite.family
        self.gcs_sk, self.uav_dk = SigningKey.generate(fam), DecryptionKey.generate(fam)
        rcpts = [self.uav_dk.public()] if self.suite.encrypted else []
        self.sender = Sender(self.gcs_sk, clock=_clock, suite=self.suite, recipients=rcpts)
        # the receiver's own stream source, so its windows only ever see fresh envelopes
        self.feed = Sender(self.gcs_sk, clock=_clock, suite=self.suite, recipients=rcpts)
        trust = StaticTrust([Peer(name="gcs", role="gcs", verify_key=self.gcs_sk.public())])
        self.receiver = Receiver(trust=trust, authorize=allow_all, clock=_clock,
                                 decryption_key=self.uav_dk, suites=[self.suite],
                                 max_age_seconds=600, max_payload=2 * 1024 * 1024,
                                 started_at_us=_clock())  # one process: no start guard
        if self.suite.stream:  # the stream key reaches the receiver in a KEY envelope
            key = self.feed.announce(keyexpr=KE, first=True)
            assert key is not None
            self.receiver.open(key, keyexpr=KE)
        self.aead = AESGCM(b"\x01" * 32)
        self.nonce = b"\x00" * 12
        self.aad = b"\x00" * 120
        self.vk = self.gcs_sk.public()
        self.legacy_gcs, self.legacy_uav = legacy
        self.openssl_vk: ed25519.Ed25519PublicKey | None = None
        if fam.value == "ed25519" and not self.suite.stream:  # stream DATA: no signature
            pk = self.vk.crypto_key
            assert isinstance(pk, ed25519.Ed25519PublicKey)
            self.openssl_vk = pk

    # sender side -------------------------------------------------------
    def seal(self, _: object) -> bytes:
        return self.sender.seal(self.payload, keyexpr=KE)

    def raw_seal(self, _: object) -> bytes:
        body = self.aead.encrypt(self.nonce, self.payload, self.aad) if self.suite.encrypted \
            else self.payload
        if self.suite.stream:
            return body
        digest = hashlib.sha256(self.aad)
        digest.update(body)
        return self.gcs_sk.sign(SIG_LABEL + digest.digest())

    def legacy_seal(self, _: object) -> str:
        return self.legacy_gcs.seal(self.payload, self.legacy_uav.public)

    # receiver side -----------------------------------------------------
    def envelopes(self, n: int) -> list[bytes]:
        return [self.feed.seal(self.payload, keyexpr=KE) for _ in range(n)]

    def open(self, env: object) -> object:
        assert isinstance(env, bytes)
        return self.receiver.open(env, keyexpr=KE)

    def raw_items(self, n: int) -> list[tuple[bytes, bytes, bytes]]:
        out = []
        for _ in range(n):
            body = self.aead.encrypt(self.nonce, self.payload, self.aad) \
                if self.suite.encrypted else self.payload
            if self.suite.stream:
                out.append((body, b"", self.aad))
                continue
            digest = hashlib.sha256(self.aad)
            digest.update(body)
            out.append((body, self.gcs_sk.sign(SIG_LABEL + digest.digest()), self.aad))
        return out

    def raw_open(self, item: object) -> object:
        body, sig, aad = _raw_item(item)
        if self.suite.stream:
            return self.aead.decrypt(self.nonce, body, aad)
        digest = hashlib.sha256(aad)
        digest.update(body)
        if not self.vk.verify(sig, SIG_LABEL + digest.digest()):
            raise AssertionError("raw verify failed")
        return self.aead.decrypt(self.nonce, body, aad) if self.suite.encrypted else body

    def raw_open_openssl(self, item: object) -> object:
        body, sig, aad = _raw_item(item)
        digest = hashlib.sha256(aad)
        digest.update(body)
        assert self.openssl_vk is not None
        self.openssl_vk.verify(sig, SIG_LABEL + digest.digest())
        return self.aead.decrypt(self.nonce, body, aad) if self.suite.encrypted else body

    def legacy_items(self, n: int) -> list[str]:
        return [self.legacy_gcs.seal(self.payload, self.legacy_uav.public) for _ in range(n)]

    def legacy_open(self, msg: object) -> bytes:
        assert isinstance(msg, str)
        return self.legacy_uav.open(msg, self.legacy_gcs.public)


def _batch(size: int) -> int:
    if size >= 512 * 1024:
        return 8
    if size >= 32 * 1024:
        return 40
    return 150


def run(
    *,
    suites: Sequence[str] = ("ed25519", "p256", "pq", "ed25519-signed", "ed25519-stream"),
    payloads: Sequence[str] = tuple(PAYLOADS),
    rounds: int = 7,
    batch_scale: float = 1.0,
    progress: Callable[[str], None] | None = None,
) -> list[Row]:
    """Measure every (payload, suite) pair; returns one :class:`Row` each."""
    legacy = (LegacyNode(), LegacyNode())
    rows = []
    for pname in payloads:
        payload = PAYLOADS[pname]()
        n = max(2, int(_batch(len(payload)) * batch_scale))
        for sname in suites:
            if progress:
                progress(f"bench crypto: {pname} ({len(payload)} B) / {sname}")
            case = _Case(payload, sname, legacy)
            case.receiver.open(case.feed.seal(payload, keyexpr=KE), keyexpr=KE)  # one unwrap
            samples: dict[str, list[float]] = {k: [] for k in (
                "seal", "raw_seal", "legacy_seal", "open", "raw_open", "legacy_open",
                "raw_openssl")}
            idx = list(range(n))
            for _ in range(rounds):
                # interleaved: every candidate measured in every round
                samples["seal"].append(_cpu_per_item(case.seal, idx))
                samples["raw_seal"].append(_cpu_per_item(case.raw_seal, idx))
                samples["legacy_seal"].append(_cpu_per_item(case.legacy_seal, idx))
                samples["open"].append(_cpu_per_item(case.open, case.envelopes(n)))
                raw = case.raw_items(n)
                samples["raw_open"].append(_cpu_per_item(case.raw_open, raw))
                if case.openssl_vk is not None:
                    samples["raw_openssl"].append(_cpu_per_item(case.raw_open_openssl, raw))
                samples["legacy_open"].append(_cpu_per_item(case.legacy_open,
                                                            case.legacy_items(n)))
            med = {k: statistics.median(v) for k, v in samples.items() if v}
            rows.append(Row(
                payload=pname, size=len(payload), suite=sname,
                envelope_bytes=len(case.feed.seal(
                    payload, keyexpr=KE, include_key=None if case.suite.stream else False)),
                sender_us=med["seal"], receiver_us=med["open"],
                raw_sender_us=med["raw_seal"], raw_receiver_us=med["raw_open"],
                legacy_sender_us=med["legacy_seal"], legacy_receiver_us=med["legacy_open"],
                raw_openssl_receiver_us=med.get("raw_openssl"),
            ))
    return rows


def format_table(rows: Sequence[Row]) -> str:
    """The human table printed by ``skyseal bench crypto``."""
    head = (f"{'payload':<11}{'suite':<15}{'env B':>8} | {'send µs':>9}{'raw':>9}{'legacy':>9}"
            f"{'×legacy':>8}{'÷raw':>6} | {'recv µs':>9}{'raw':>9}{'legacy':>9}{'×legacy':>8}"
            f"{'÷raw':>6}")
    lines = [head, "-" * len(head)]
    lines.extend(
        f"{r.payload:<11}{r.suite:<15}{r.envelope_bytes:>8} | {r.sender_us:>9.1f}"
        f"{r.raw_sender_us:>9.1f}{r.legacy_sender_us:>9.1f}{r.speedup_sender:>8.1f}"
        f"{r.overhead_sender:>6.2f} | {r.receiver_us:>9.1f}{r.raw_receiver_us:>9.1f}"
        f"{r.legacy_receiver_us:>9.1f}{r.speedup_receiver:>8.1f}{r.overhead_receiver:>6.2f}"
        for r in rows
    )
    ed = [r for r in rows if r.raw_openssl_receiver_us is not None]
    if ed:
        lines.append("")
        lines.append("ed25519 verify library (raw receiver µs): libsodium vs OpenSSL/cryptography")
        for r in ed:
            assert r.raw_openssl_receiver_us is not None
            lines.append(f"  {r.payload:<11}{r.suite:<15} libsodium {r.raw_receiver_us:8.1f}"
                         f"   openssl {r.raw_openssl_receiver_us:8.1f}"
                         f"   ratio {r.raw_openssl_receiver_us / r.raw_receiver_us:5.2f}")
    return "\n".join(lines)


def targets(rows: Sequence[Row]) -> list[tuple[str, bool, str]]:
    """The issue's targets, evaluated on this run (TrajectorySetpoint, default suite)."""
    out = []
    for r in rows:
        if r.payload == "setpoint" and r.suite == "ed25519":
            out.append(("sender ≥5× faster than legacy", r.speedup_sender >= 5,
                        f"{r.speedup_sender:.1f}×"))
            out.append(("receiver ≥5× faster than legacy", r.speedup_receiver >= 5,
                        f"{r.speedup_receiver:.1f}×"))
            out.append(("sender ≤1.3× raw primitives", r.overhead_sender <= 1.3,
                        f"{r.overhead_sender:.2f}×"))
            out.append(("receiver ≤1.3× raw primitives", r.overhead_receiver <= 1.3,
                        f"{r.overhead_receiver:.2f}×"))
        if r.payload == "setpoint" and r.suite == "ed25519-stream":
            out.append(("stream-authenticated receiver ≤1.3× raw primitives (AES-GCM open)",
                        r.overhead_receiver <= 1.3, f"{r.overhead_receiver:.2f}×"))
    return out
