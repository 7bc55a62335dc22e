"""Rotating recipient KEM keys: signed epoch documents (docs/envelope-v1.md §5.1).

A node that rotates its KEM keys holds, besides the HPKE key of its
certificate, a short-lived *epoch* decryption key, and publishes the public
half in a small document signed by its long-term signing key::

    body = "SKKE" ‖ 0x01 ‖ sender_id (16) ‖ kem_epoch (u64) ‖ not_before_us (u64)
           ‖ not_after_us (u64) ‖ len (u8) ‖ family name ‖ len (u16) ‖ public key
    doc  = body ‖ signature over ("skyseal/v1/kem-epoch" ‖ 0x00 ‖ body)

all integers big-endian; the public key in the encoding of envelope-v1 §3.2,
the signature of the family's fixed length. No envelope field changes: a
recipient id (§4.2) is a hash of whatever encryption public key the sender
wraps for, and the wrap's HPKE ``info`` binds that id.

* :func:`sign_epoch` and :func:`verify_epoch` make and check one document
  (checked against the signing key of the sender's certificate in the trust
  store: a document signed by any other key is refused);
* :class:`EpochDirectory` is the sender side: the verified documents of the
  fleet, and :meth:`EpochDirectory.key_for`, the key to wrap for a peer;
* :class:`EpochKeyring` is the node's own side: it makes a new epoch key every
  period and destroys a key a grace period after it stopped being current.
  Keys live in memory only; nothing here writes a file.

Sans-IO: time (µs since the Unix epoch) and randomness are injected.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable
from typing import Final

from skyseal.crypto import (
    CHANGES,
    DecryptionKey,
    EncryptionKey,
    Family,
    KeyFormatError,
    Peer,
    Random,
    SigningKey,
    TrustStore,
)
from skyseal.keyring.errors import CertificateError, KeyringValueError

__all__ = [
    "KEM_EPOCH_LABEL",
    "MAX_EPOCH_DOC",
    "MAX_EPOCH_VALIDITY_US",
    "EpochDirectory",
    "EpochKeyring",
    "KemEpoch",
    "sign_epoch",
    "verify_epoch",
]

KEM_EPOCH_LABEL: Final = b"skyseal/v1/kem-epoch\x00"
"""What an epoch document's signature covers, before the body."""
MAX_EPOCH_DOC: Final = 8192
"""The largest epoch document (a pq one is 4,575 bytes)."""
MAX_EPOCH_VALIDITY_US: Final = 7 * 86_400 * 1_000_000
"""Longest validity a verified document may state (not_after - not_before)."""
_MAGIC: Final = b"SKKE"
_VERSION: Final = 1
_HEAD: Final = 4 + 1 + 16 + 8 + 8 + 8
_SIG_LEN: Final = {Family.ED25519: 64, Family.P256: 64, Family.PQ: 3309}
_U64: Final = 2**64 - 1
_PER_SENDER: Final = 3     # documents kept per sender: the newest few, by epoch number
_MAX_SENDERS: Final = 4096


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class KemEpoch:
    """One verified (or self-made) epoch document.

    Attributes:
        sender_id: the node's 16-byte sender id (its signing key's, envelope-v1 §4.1).
        epoch: the KEM epoch number; a node's numbers only grow (µs of the epoch's
            start at least, so they grow across restarts too).
        not_before_us: senders wrap for the key from then...
        not_after_us: ... until then (exclusive), µs since the Unix epoch.
        encryption_key: the epoch's HPKE public key.
        raw: the signed document's bytes.
    """

    sender_id: bytes
    epoch: int
    not_before_us: int
    not_after_us: int
    encryption_key: EncryptionKey
    raw: bytes = dataclasses.field(repr=False)

    def valid_at(self, now_us: int) -> bool:
        """Whether a sender may wrap for this key at ``now_us``."""
        return self.not_before_us <= now_us < self.not_after_us


def _body(sender_id: bytes, epoch: int, not_before_us: int, not_after_us: int,
          key: EncryptionKey) -> bytes:
    family = key.family.value.encode("ascii")
    return b"".join((_MAGIC, bytes((_VERSION,)), sender_id, epoch.to_bytes(8, "big"),
                     not_before_us.to_bytes(8, "big"), not_after_us.to_bytes(8, "big"),
                     bytes((len(family),)), family, len(key.raw).to_bytes(2, "big"), key.raw))


def sign_epoch(signing_key: SigningKey, *, epoch: int, not_before_us: int, not_after_us: int,
               encryption_key: EncryptionKey) -> KemEpoch:
    """Make and sign an epoch document with the node's long-term signing key.

    Raises:
        KeyringValueError: numbers out of range, an empty window, or a key of
            another family than the signing key.
    """
    for name, value in (("epoch", epoch), ("not_before_us", not_before_us),
                        ("not_after_us", not_after_us)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _U64:
            raise KeyringValueError(f"{name} must be an integer in 0..2**64-1")
    if not not_before_us < not_after_us:
        raise KeyringValueError("not_after_us must be after not_before_us")
    if not isinstance(encryption_key, EncryptionKey) \
            or encryption_key.family is not signing_key.family:
        raise KeyringValueError("the epoch key must be an EncryptionKey of the signer's family")
    sid = signing_key.public().sender_id
    body = _body(sid, epoch, not_before_us, not_after_us, encryption_key)
    raw = body + signing_key.sign(KEM_EPOCH_LABEL + body)
    return KemEpoch(sender_id=sid, epoch=epoch, not_before_us=not_before_us,
                    not_after_us=not_after_us, encryption_key=encryption_key, raw=raw)


def _refuse(why: str) -> CertificateError:
    return CertificateError(f"KEM epoch document refused: {why}")


def verify_epoch(data: bytes, trust: TrustStore) -> tuple[KemEpoch, Peer]:
    """Parse an epoch document and check it against its sender's certificate.

    Checks, in order: length and layout (exact), the sender is known to
    ``trust`` and not revoked, the family is the sender's, the public key
    decodes, the window is not empty and at most :data:`MAX_EPOCH_VALIDITY_US`,
    and the signature verifies with the sender's signing key. Whether the
    window holds *now* is the caller's question (:meth:`KemEpoch.valid_at`).

    Returns:
        The document and the peer that signed it.

    Raises:
        CertificateError: for every refusal (the message says which check; no
            key bytes).
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise _refuse("not bytes")
    raw = bytes(data)
    if not _HEAD + 1 <= len(raw) <= MAX_EPOCH_DOC or raw[:4] != _MAGIC \
            or raw[4] != _VERSION:
        raise _refuse("malformed")
    sid = raw[5:21]
    epoch = int.from_bytes(raw[21:29], "big")
    not_before = int.from_bytes(raw[29:37], "big")
    not_after = int.from_bytes(raw[37:45], "big")
    flen = raw[_HEAD]
    at = _HEAD + 1 + flen
    if len(raw) < at + 2:
        raise _refuse("malformed")
    try:
        family = Family(raw[_HEAD + 1 : at].decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        raise _refuse("unknown key family") from None
    klen = int.from_bytes(raw[at : at + 2], "big")
    body_end = at + 2 + klen
    if len(raw) != body_end + _SIG_LEN[family]:
        raise _refuse("malformed")
    peer = trust.peer(sid)
    if peer is None:
        raise _refuse("unknown sender")
    if peer.revoked:
        raise _refuse("sender revoked")
    if peer.family is not family:
        raise _refuse("key family is not the sender's")
    try:
        key = EncryptionKey.from_raw(family, raw[at + 2 : body_end])
    except KeyFormatError:
        raise _refuse("invalid public key") from None
    if not not_before < not_after or not_after - not_before > MAX_EPOCH_VALIDITY_US:
        raise _refuse("validity window empty or too long")
    body = raw[:body_end]
    if not peer.verify_key.verify(raw[body_end:], KEM_EPOCH_LABEL + body):
        raise _refuse("bad signature")
    return KemEpoch(sender_id=sid, epoch=epoch, not_before_us=not_before,
                    not_after_us=not_after, encryption_key=key, raw=raw), peer


class EpochDirectory:
    """The fleet's verified epoch documents, for senders. Thread-safe.

    Per sender the newest few by epoch number are kept; a document not newer
    than every one held (a replay, an older epoch) is not added.
    :attr:`version` grows with every change, so a publisher can tell that its
    recipients' keys may have changed.
    """

    __slots__ = ("_by_sender", "_lock", "version")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_sender: dict[bytes, tuple[KemEpoch, ...]] = {}
        self.version = 0

    def offer(self, data: bytes, trust: TrustStore, *, now_us: int) -> bool:
        """Verify ``data`` (:func:`verify_epoch`) and keep it if it is new.

        Returns:
            ``True`` if it was added; ``False`` for a document already held, an
            older epoch than the newest held, or one whose window has ended.

        Raises:
            CertificateError: the document was refused.
        """
        doc, _ = verify_epoch(data, trust)
        return self.add(doc, now_us=now_us)

    def add(self, doc: KemEpoch, *, now_us: int) -> bool:
        """Keep an already verified (or self-made) document; see :meth:`offer`."""
        if now_us >= doc.not_after_us:
            return False
        with self._lock:
            held = tuple(d for d in self._by_sender.get(doc.sender_id, ())
                         if now_us < d.not_after_us)
            if held and doc.epoch <= max(d.epoch for d in held):
                return False
            if doc.sender_id not in self._by_sender and len(self._by_sender) >= _MAX_SENDERS:
                self._prune(now_us)
                if len(self._by_sender) >= _MAX_SENDERS:
                    return False
            kept = sorted((*held, doc), key=lambda d: d.epoch)[-_PER_SENDER:]
            self._by_sender = {**self._by_sender, doc.sender_id: tuple(kept)}
            self.version += 1
        CHANGES.bump()
        return True

    def _prune(self, now_us: int) -> None:
        self._by_sender = {
            sid: live for sid, docs in self._by_sender.items()
            if (live := tuple(d for d in docs if now_us < d.not_after_us))}

    def current(self, sender_id: bytes, now_us: int) -> KemEpoch | None:
        """The newest document of ``sender_id`` whose window holds at ``now_us``."""
        docs = self._by_sender.get(bytes(sender_id), ())
        valid = [d for d in docs if d.valid_at(now_us)]
        return max(valid, key=lambda d: d.epoch) if valid else None

    def key_for(self, peer: Peer, now_us: int) -> EncryptionKey | None:
        """The key to wrap for ``peer``: its newest valid epoch key, else its
        certificate's key (a node that does not rotate, or whose document is
        not known or has ended)."""
        doc = self.current(peer.sender_id, now_us)
        if doc is not None and doc.encryption_key.family is peer.family:
            return doc.encryption_key
        return peer.encryption_key

    def forget(self, sender_ids: Iterable[bytes]) -> None:
        """Drop the documents of these senders."""
        gone = {bytes(s) for s in sender_ids}
        with self._lock:
            if gone & self._by_sender.keys():
                self._by_sender = {k: v for k, v in self._by_sender.items() if k not in gone}
                self.version += 1
                CHANGES.bump()

    def __len__(self) -> int:
        return len(self._by_sender)


@dataclasses.dataclass(slots=True)
class _Live:
    doc: KemEpoch
    key: DecryptionKey
    retired_at: int | None = None


@dataclasses.dataclass(frozen=True, slots=True)
class EpochChange:
    """What one :meth:`EpochKeyring.tick` did.

    Attributes:
        made: the new current document and its decryption key, if a new epoch began.
        destroyed: recipient ids of the decryption keys destroyed now.
    """

    made: tuple[KemEpoch, DecryptionKey] | None
    destroyed: tuple[bytes, ...]


class EpochKeyring:
    """A node's own epoch keys: one current, the retired ones until their grace ends.

    Every ``rotate_seconds`` :meth:`tick` makes a new key and signs its document
    (window: from now until ``rotate_seconds + grace_seconds / 2`` later: a
    sender that missed the successor stops wrapping for it half a grace period
    before the key is gone); a key is destroyed ``grace_seconds`` after it stopped
    being current. The decryption keys exist only in this object: nothing is
    written anywhere, so once destroyed (and the receiver's copy removed) no
    file or long-term key of the node opens what was wrapped for them.

    Args:
        signing_key: the node's long-term signing key (signs the documents).
        rotate_seconds: the epoch length (> 0).
        grace_seconds: how long a retired key is kept (> 0).
        rng: randomness for the keys (default ``os.urandom``).

    Raises:
        KeyringValueError: a non-positive period or grace.
    """

    __slots__ = ("_grace_us", "_live", "_rng", "_rotate_us", "_signing_key")

    def __init__(self, signing_key: SigningKey, *, rotate_seconds: float,
                 grace_seconds: float, rng: Random | None = None) -> None:
        for name, value in (("rotate_seconds", rotate_seconds),
                            ("grace_seconds", grace_seconds)):
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not 0 < value < float("inf"):
                raise KeyringValueError(f"{name} must be a positive number")
        self._signing_key = signing_key
        self._rotate_us = int(rotate_seconds * 1_000_000)
        self._grace_us = int(grace_seconds * 1_000_000)
        self._rng = rng
        self._live: list[_Live] = []

    @property
    def current(self) -> KemEpoch | None:
        """The current epoch's document (``None`` before the first :meth:`tick`)."""
        for live in reversed(self._live):
            if live.retired_at is None:
                return live.doc
        return None

    @property
    def keys(self) -> tuple[DecryptionKey, ...]:
        """Every decryption key alive: the current one and the retired ones in grace."""
        return tuple(live.key for live in self._live)

    def tick(self, now_us: int) -> EpochChange:
        """Rotate when due, destroy what is past its grace; say what changed."""
        destroyed = tuple(live.doc.encryption_key.rcpt_id for live in self._live
                          if live.retired_at is not None
                          and now_us >= live.retired_at + self._grace_us)
        if destroyed:
            self._live = [live for live in self._live
                          if live.doc.encryption_key.rcpt_id not in destroyed]
        made = None
        cur = next((live for live in reversed(self._live) if live.retired_at is None), None)
        if cur is None or now_us >= cur.doc.not_before_us + self._rotate_us:
            if cur is not None:
                cur.retired_at = now_us
            key = DecryptionKey.generate(self._signing_key.family, rng=self._rng)
            epoch = max(now_us, (cur.doc.epoch + 1) if cur is not None else 0)
            doc = sign_epoch(self._signing_key, epoch=epoch, not_before_us=now_us,
                             not_after_us=now_us + self._rotate_us + self._grace_us // 2,
                             encryption_key=key.public())
            self._live.append(_Live(doc, key))
            made = (doc, key)
        return EpochChange(made, destroyed)

    def next_due_us(self) -> int | None:
        """When :meth:`tick` next has something to do (``None`` before the first)."""
        times = [live.retired_at + self._grace_us for live in self._live
                 if live.retired_at is not None]
        cur = self.current
        if cur is None:
            return None
        times.append(cur.not_before_us + self._rotate_us)
        return min(times)

    def clear(self) -> tuple[bytes, ...]:
        """Destroy every key now (the node closes); their recipient ids."""
        gone = tuple(live.doc.encryption_key.rcpt_id for live in self._live)
        self._live = []
        return gone

    def __repr__(self) -> str:
        cur = self.current
        return f"EpochKeyring(epoch={None if cur is None else cur.epoch}, live={len(self._live)})"
