"""Sender and receiver state of envelope v1 streams.

:class:`Sender` owns one stream: its epoch, sequence numbers, the current
content key and when to rotate it and repeat its key block. :class:`Receiver`
owns the unwrapped-key cache, the replay windows and the suite policy, and
runs the receive procedure of docs/envelope-v1.md §8 in its order.

Both are plain objects with injected clocks (``clock()`` returns µs since the
Unix epoch) and randomness; neither does I/O. Neither is thread-safe: give
each thread its own, or lock around calls.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Final

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from skyseal.crypto._budget import LateBudget
from skyseal.crypto._codec import (
    _U32,
    COMMIT_LEN,
    FIXED_LEN,
    FLAG_KEYBLOCK,
    KIND_DATA,
    KIND_KEY,
    MAGIC,
    MAX_CTYPE,
    MAX_KEYEXPR,
    MAX_RECIPIENTS,
    SIG_LABEL,
    VERSION,
    ZERO_NONCE,
    Parsed,
    ctype_is_valid,
    keyexpr_is_valid,
    nonce_for,
    pack_header,
    parse,
)
from skyseal.crypto._keycache import KeyCache
from skyseal.crypto._keys import DecryptionKey, EncryptionKey, Random, SigningKey, VerifyKey
from skyseal.crypto._peer import CHANGES, Authorizer, Peer, TrustStore, follows_changes
from skyseal.crypto._replay import ReplayGuard
from skyseal.crypto._suites import DEFAULT_SUITE, MAC_LEN, Suite, suite_by_name
from skyseal.crypto.errors import EnvelopeValueError, Reason, Rejected

__all__ = ["COMMIT_LEN", "Clock", "Opened", "Receiver", "Sender", "key_commitment"]

Clock = Callable[[], int]
"""Injected clock: microseconds since the Unix epoch (UTC)."""

DEFAULT_MAX_PAYLOAD: Final = 16 * 1024 * 1024
# AES-GCM in pyca/cryptography handles at most 2**31 - 1 bytes per call (beyond it
# its Rust core panics rather than raising), so a payload cap stays well under it
MAX_PAYLOAD_LIMIT: Final = 2**30
DEFAULT_KEY_CACHE_SIZE: Final = 1024
DEFAULT_KEY_BURST: Final = 3
DEFAULT_KEY_RETAIN_SECONDS: Final = 5.0
DEFAULT_LATE_CHECKS_PER_SECOND: Final = 64.0
DEFAULT_LATE_CHECKS_BURST: Final = 256
_KEY_LABEL: Final = b"skyseal/v1/stream-key\x00"
_COMMIT_LABEL: Final = b"skyseal/v1/key-commitment\x00"
_MAC_LABEL: Final = b"skyseal/v1/receiver-mac\x00"
_TAG_LEN: Final = 16
# a DATA header's bytes 32..64: seq, timestamp, key id, and the nonce (key id ‖ seq)
_SEQ_TS_KID: Final = struct.Struct(">QQIIQ")
_U64X2: Final = struct.Struct(">QQ")  # a DATA header's sequence number and timestamp
_BODY_EXTRA: Final = COMMIT_LEN + _TAG_LEN  # an encrypted body beyond its plaintext
_U64_MAX: Final = 2**64 - 1
_U32_MAX: Final = 2**32 - 1
_US: Final = 1_000_000


def key_commitment(sender_id: bytes, epoch: int, key_id: int, content_key: bytes) -> bytes:
    """The 32 bytes an encrypted DATA body starts with: a hash of its content key and
    stream (spec §5, "Key commitment")."""
    return hashlib.sha256(_COMMIT_LABEL + sender_id + epoch.to_bytes(8, "big")
                          + key_id.to_bytes(4, "big") + content_key).digest()


def _mac_digest(header: bytes | memoryview, body: bytes | memoryview) -> bytes:
    """What every receiver-specific MAC of a stream DATA envelope is computed over: a hash of
    the envelope before its MACs (spec §3.3), so R recipients cost one pass over it."""
    h = hashlib.sha256(_MAC_LABEL)
    h.update(header)
    h.update(body)
    return h.digest()


def receiver_mac(mac_key: bytes, digest: bytes) -> bytes:
    """One receiver-specific MAC: HMAC-SHA256 under the recipient's MAC key, first 16 bytes."""
    return hmac.digest(mac_key, digest, "sha256")[:MAC_LEN]


_FAST_STREAMS: Final = 1024  # streams whose fast-path state a receiver keeps


@dataclass(slots=True, kw_only=True)
class _Fast:
    """What the last accepted DATA envelope of a stream established (Receiver.open_next):
    the route arguments it was opened with, the header bytes that stay the same under its
    key, and the objects its checks found. A stream-authenticated suite's, or a
    per-message-signed encrypting suite's without a key block."""

    keyexpr: str
    ctype: str | None
    suites: object
    cap_arg: int | None
    head: bytes      # magic, version, suite, kind, flags
    kid: bytes       # key id (also the nonce's first four bytes)
    mid: bytes       # lengths, reserved, key expression, content type, recipients
    aad_len: int     # where body_len starts
    trailer: int     # bytes of MACs, or of the signature
    limit: int       # the whole-envelope limit of the route
    body_min: int    # the smallest body of the suite (the tag, and a signed suite's commitment)
    body_cap: int    # the largest body of the route
    signed: bool     # a signature over the envelope and a key commitment before the ciphertext
    sender_id: bytes
    epoch: int
    key_id: int
    peer: Peer
    changes: int     # CHANGES.count before peer and the grant were found; -1: ask again
    entry: _Key
    rcount: int
    ke_str: str      # the bound key expression and content type, decoded once
    ctype_str: str
    suite: Suite


class _Key:
    """A content key a receiver holds for (sender, epoch, key id), with what it is bound to.

    For a stream-authenticated suite, the signed KEY envelope it came in binds it to one
    key expression, content type and recipient list, and gives this recipient a MAC key
    and a position in that list; a DATA envelope under the key must match all of them.
    """

    __slots__ = ("aead", "commit", "ctype", "keyexpr", "mac_index", "mac_key", "rcpt_bytes",
                 "rcpt_id", "suite_id")

    def __init__(self, aead: AESGCM, commit: bytes, rcpt_id: bytes, suite_id: int, *,
                 mac_key: bytes = b"", mac_index: int = 0, rcpt_bytes: bytes = b"",
                 keyexpr: bytes = b"", ctype: bytes = b"") -> None:
        self.aead = aead
        self.commit = commit
        self.rcpt_id = rcpt_id  # the decryption key it came through (remove_decryption_key)
        self.suite_id = suite_id
        self.mac_key = mac_key
        self.mac_index = mac_index
        self.rcpt_bytes = rcpt_bytes
        self.keyexpr = keyexpr
        self.ctype = ctype


def _wrap_info(suite: Suite, sender_id: bytes, epoch: int, key_id: int, rcpt_id: bytes) -> bytes:
    return b"".join(
        (
            _KEY_LABEL,
            bytes((suite.id,)),
            sender_id,
            epoch.to_bytes(8, "big"),
            key_id.to_bytes(4, "big"),
            rcpt_id,
        )
    )


def envelope_overhead(suite: Suite) -> int:
    """The most bytes an envelope of ``suite`` can hold beyond its payload (spec §7).

    Fixed header, the longest key expression and content type, ``body_len``, the
    signature and, for encrypting suites, the key commitment, the AES-GCM tag and
    64 recipients each with an id and a wrapped key.
    """
    out = FIXED_LEN + MAX_KEYEXPR + MAX_CTYPE + 4 + suite.sig_len
    if suite.stream:  # the KEY envelope is the larger: its body is the commitment
        out += COMMIT_LEN + MAX_RECIPIENTS * (8 + suite.wrap_len)
    elif suite.encrypted:
        out += _BODY_EXTRA + MAX_RECIPIENTS * (8 + suite.wrap_len)
    return out


def _body_extra(suite: Suite) -> int:
    """A DATA body's bytes beyond its payload: the key commitment and the GCM tag (stream
    suites: the tag only; signed-only suites: none)."""
    if suite.stream:
        return _TAG_LEN
    return _BODY_EXTRA if suite.encrypted else 0


def _payload_cap(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) \
            or not 0 <= value <= MAX_PAYLOAD_LIMIT:
        raise EnvelopeValueError(f"{what} must be an integer in 0..{MAX_PAYLOAD_LIMIT}")
    return value


def _suite(value: Suite | str) -> Suite:
    if isinstance(value, Suite):
        return value
    if isinstance(value, str):
        return suite_by_name(value)
    raise EnvelopeValueError(f"suite must be a Suite or a suite name, not {type(value).__name__}")


def _as_bytes(value: object, what: str) -> bytes:
    if isinstance(value, bytes):
        return value
    if isinstance(value, bytearray | memoryview):
        return bytes(value)
    raise EnvelopeValueError(f"{what} must be bytes-like, not {type(value).__name__}")


def _encoded_keyexpr(keyexpr: object) -> bytes:
    if not isinstance(keyexpr, str):
        raise EnvelopeValueError(f"keyexpr must be a str, not {type(keyexpr).__name__}")
    raw = keyexpr.encode("utf-8")
    if not keyexpr_is_valid(raw):
        raise EnvelopeValueError(
            "keyexpr must be a concrete Zenoh key expression of 1..1024 bytes without wildcards"
        )
    return raw


@dataclass(slots=True)
class Opened:
    """A verified, fresh, authorized and decrypted envelope.

    Attributes:
        payload: the plaintext (empty for a KEY envelope).
        sender: the peer that signed it.
        keyexpr: the key expression it was published on.
        content_type: its bound content type.
        suite: its suite.
        epoch: the sender's stream epoch.
        seq: its sequence number in the epoch.
        timestamp_us: the sender's timestamp, µs since the Unix epoch.
        is_key: it was a stream-key announcement (KEY kind), not data.

    Not frozen: a frozen dataclass costs more than a microsecond per envelope to build
    (every field through ``object.__setattr__``), and the receive path builds one per
    message. Treat it as read-only.
    """

    payload: bytes
    sender: Peer
    keyexpr: str
    content_type: str
    suite: Suite
    epoch: int
    seq: int
    timestamp_us: int
    is_key: bool = False


class Sender:
    """One outgoing stream of envelopes, signed by ``signing_key``.

    Args:
        signing_key: the node's private signing key; its family must match the suite.
        clock: µs since the Unix epoch.
        suite: a :class:`Suite` or suite name; default ``ed25519``.
        recipients: HPKE public keys the content key is wrapped for (encrypting suites).
        rng: randomness for epochs and content keys.
        rotate_after_messages: new content key after this many messages.
        rotate_after_seconds: new content key after this long.
        key_repeat_seconds: repeat the key block in a DATA envelope this often.
        key_burst: the first this many DATA envelopes after a rotation carry the
            key block (at least 1), so one lost datagram does not lose the new key.
        key_retain_seconds: after a rotation by time or count, the previous key
            can still be announced (:meth:`key_envelope` with ``key_id=``) this long;
            0 keeps nothing. Never after a change of recipients.
        max_payload: largest payload accepted by :meth:`seal`.

    Raises:
        EnvelopeValueError: inconsistent arguments (wrong key family, no recipients
            for an encrypting suite, too many recipients).
    """

    __slots__ = (
        "_aead",
        "_burst",
        "_burst_left",
        "_clock",
        "_commit",
        "_fixed",
        "_key_id",
        "_key_sent_at",
        "_key_started_at",
        "_keyblock",
        "_mac_keys",
        "_max_payload",
        "_messages_on_key",
        "_previous",
        "_rcpt_bytes",
        "_recipients",
        "_repeat_us",
        "_retain_us",
        "_rng",
        "_rotate_messages",
        "_rotate_us",
        "_sender_id",
        "_seq",
        "_signing_key",
        "_stream",
        "epoch",
        "suite",
    )

    def __init__(
        self,
        signing_key: SigningKey,
        *,
        clock: Clock,
        suite: Suite | str = DEFAULT_SUITE,
        recipients: Iterable[EncryptionKey] = (),
        rng: Random = os.urandom,
        rotate_after_messages: int = 100_000,
        rotate_after_seconds: float = 600.0,
        key_repeat_seconds: float = 0.25,
        key_burst: int = DEFAULT_KEY_BURST,
        key_retain_seconds: float = DEFAULT_KEY_RETAIN_SECONDS,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
    ) -> None:
        if not isinstance(signing_key, SigningKey):
            raise EnvelopeValueError("signing_key must be a SigningKey")
        self.suite = _suite(suite)
        self._stream = self.suite.stream  # read on every seal
        if signing_key.family is not self.suite.family:
            raise EnvelopeValueError(
                f"a {signing_key.family.value} key cannot sign suite {self.suite.name}"
            )
        if rotate_after_messages < 1 or rotate_after_seconds <= 0 or key_repeat_seconds <= 0:
            raise EnvelopeValueError("rotation and repeat intervals must be positive")
        if isinstance(key_burst, bool) or not isinstance(key_burst, int) or key_burst < 1:
            raise EnvelopeValueError("key_burst must be a positive integer")
        if isinstance(key_retain_seconds, bool) \
                or not isinstance(key_retain_seconds, int | float) \
                or not 0 <= key_retain_seconds < float("inf"):
            raise EnvelopeValueError("key_retain_seconds must be a finite number >= 0")
        self._signing_key = signing_key
        self._sender_id = signing_key.public().sender_id
        self._clock = clock
        self._rng = rng
        self._rotate_messages = rotate_after_messages
        self._rotate_us = int(rotate_after_seconds * _US)
        self._repeat_us = int(key_repeat_seconds * _US)
        self._burst = key_burst
        self._burst_left = 0
        self._retain_us = int(key_retain_seconds * _US)
        # (key id, key block, retained until µs, commitment) of the key before the current one
        self._previous: tuple[int, bytes, int, bytes] | None = None
        self._max_payload = _payload_cap(max_payload, "max_payload")
        self._recipients: tuple[EncryptionKey, ...] = ()
        self._rcpt_bytes = b""
        self._keyblock = b""
        self._aead: AESGCM | None = None
        self._commit = b""
        self._mac_keys: tuple[bytes, ...] = ()  # stream suites, 2+ recipients: one each
        # stream suites: (keyexpr, content type) -> (epoch, key id, header bytes 0..32,
        # header bytes 64..body_len) of the last DATA envelope sealed for them (seal())
        self._fixed: dict[tuple[str, str], tuple[int, int, bytes, bytes]] = {}
        self._key_id = 0
        self._key_started_at = 0
        self._key_sent_at = 0
        self._messages_on_key = 0
        self.epoch = 0
        self._seq = 0
        self._new_epoch()
        self.set_recipients(recipients)

    @property
    def seq(self) -> int:
        """The sequence number of the last envelope produced (0 before the first)."""
        return self._seq

    @property
    def key_id(self) -> int:
        """The current content-key generation (0 for signed-only suites)."""
        return self._key_id

    @property
    def recipients(self) -> tuple[EncryptionKey, ...]:
        """The current recipients, in wire order."""
        return self._recipients

    @property
    def key_ids(self) -> tuple[int, ...]:
        """Key ids :meth:`key_envelope` can announce now: the current one, then the
        previous one while it is retained (empty for signed-only suites)."""
        if not self.suite.encrypted:
            return ()
        prev = self._previous
        if prev is not None and self._clock() < prev[2]:
            return (self._key_id, prev[0])
        return (self._key_id,)

    def _new_epoch(self) -> None:
        epoch = 0
        while epoch == 0:
            epoch = int.from_bytes(self._rng(8), "big")
        self.epoch = epoch
        self._seq = 0
        self._key_id = 0
        self._previous = None  # a KEY envelope cannot name another epoch's key

    def set_recipients(self, recipients: Iterable[EncryptionKey]) -> None:
        """Replace the recipient set; an encrypting stream rotates its key at once."""
        by_id: dict[bytes, EncryptionKey] = {}
        for key in recipients:
            if not isinstance(key, EncryptionKey):
                raise EnvelopeValueError("recipients must be EncryptionKey objects")
            if key.family is not self.suite.family:
                raise EnvelopeValueError(
                    f"a {key.family.value} recipient cannot receive suite {self.suite.name}"
                )
            other = by_id.setdefault(key.rcpt_id, key)
            if other != key:
                raise EnvelopeValueError("two recipients share one recipient id")
        if not self.suite.encrypted:
            if by_id:
                raise EnvelopeValueError(f"suite {self.suite.name} has no recipients")
            return
        if not by_id:
            raise EnvelopeValueError(f"suite {self.suite.name} needs at least one recipient")
        if len(by_id) > MAX_RECIPIENTS:
            raise EnvelopeValueError(f"at most {MAX_RECIPIENTS} recipients")
        self._recipients = tuple(by_id[k] for k in sorted(by_id))
        self._rcpt_bytes = b"".join(k.rcpt_id for k in self._recipients)
        # new recipients: the previous key (wrapped for the old set) is never announced again
        self._rotate(retain=False)

    def rotate(self) -> None:
        """Start a new content key now (no-op for signed-only suites).

        The previous key stays announceable for ``key_retain_seconds`` (spec §5).
        """
        self._rotate(retain=True)

    def _rotate(self, *, retain: bool) -> None:
        if not self.suite.encrypted:
            return
        now = self._clock()
        self._previous = None
        if retain and self._key_id > 0 and self._retain_us > 0:
            self._previous = (self._key_id, self._keyblock, now + self._retain_us,
                              self._commit)
        if self._key_id >= _U32_MAX:
            self._new_epoch()
        self._key_id += 1
        content_key = self._rng(32)
        if len(content_key) != 32:
            raise EnvelopeValueError("rng returned the wrong number of bytes")
        self._aead = AESGCM(content_key)
        self._commit = key_commitment(self._sender_id, self.epoch, self._key_id, content_key)
        if self.suite.stream:
            # each recipient's own MAC key travels in its wrap only (spec §3.3)
            self._mac_keys = tuple(self._rng(32) for _ in self._recipients)
            if any(len(k) != 32 for k in self._mac_keys):
                raise EnvelopeValueError("rng returned the wrong number of bytes")
            material = [content_key + m for m in self._mac_keys]
        else:
            material = [content_key] * len(self._recipients)
        self._keyblock = b"".join(
            k.wrap(m, _wrap_info(self.suite, self._sender_id, self.epoch, self._key_id,
                                 k.rcpt_id))
            for k, m in zip(self._recipients, material, strict=True)
        )
        self._key_started_at = now
        self._key_sent_at = -(2**62)  # send the key block with the next envelope
        self._burst_left = self._burst  # ... and the ones after it (spec §5, "why a burst")
        self._messages_on_key = 0

    def _rotation_due(self, now: int) -> bool:
        """Whether the content key has served its messages or its time (spec §5)."""
        return self._messages_on_key >= self._rotate_messages \
            or now - self._key_started_at >= self._rotate_us

    def _next(self, now: int) -> int:
        if self.suite.encrypted and self._rotation_due(now):
            self.rotate()
        if self._seq >= _U64_MAX:
            self._new_epoch()
            self.rotate()
        self._seq += 1
        return self._seq

    def seal(
        self,
        payload: bytes,
        *,
        keyexpr: str,
        content_type: str = "",
        include_key: bool | None = None,
    ) -> bytes:
        """Encrypt (encrypting suites) and sign ``payload`` for ``keyexpr``.

        Args:
            payload: the plaintext, up to ``max_payload`` bytes.
            keyexpr: the exact Zenoh key expression the envelope will be published on.
            content_type: printable ASCII, e.g. ``ros2:px4_msgs/msg/TrajectorySetpoint``.
            include_key: force (``True``) or suppress (``False``) the key block;
                ``None`` follows the rotation and repeat schedule.

        Returns:
            The envelope bytes.

        Raises:
            EnvelopeValueError: bad argument types or sizes.
        """
        if include_key is None and self._fixed:
            envelope = self.seal_next(payload, keyexpr, content_type, False)
            if envelope is not None:
                return envelope
        header, data, nonce = self._data_header(payload, keyexpr, content_type, include_key)
        if nonce is None:
            return self._finish(header, data)
        assert self._aead is not None
        if type(keyexpr) is str and type(content_type) is str \
                and (self._stream or not header[7] & FLAG_KEYBLOCK):  # what seal_next builds
            if len(self._fixed) >= 16:
                self._fixed.clear()  # a few key expressions per sender; bounded whatever
            self._fixed[(keyexpr, content_type)] = (
                self.epoch, self._key_id, header[:32], header[64 : len(header) - 4])
        if self._stream:
            body = self._aead.encrypt(nonce, data, header)
            return b"".join((header, body, self._macs(header, body)))
        return self._finish(header, self._commit + self._aead.encrypt(nonce, data, header))

    def seal_next(self, payload: bytes | bytearray | memoryview, keyexpr: str,  # noqa: PLR0911 - one per case it declines
                  content_type: str = "", unless_key_due: bool = True) -> bytes | None:
        """An encrypting suite's next DATA envelope, in one frame, or ``None``.

        :meth:`seal`'s fast path, for a publisher's hot loop: the envelope of a
        ``bytes`` payload on a key expression and content type this sender sealed
        for already under its current key, when neither the key's rotation nor a new
        epoch is due, built from the header bytes that cannot change under one key.
        For a per-message-signed suite, only when the envelope carries no key block
        (none due by the burst or the repeat schedule); the signature is made as
        always. For a stream-authenticated suite, with ``unless_key_due`` (the
        default), only when no KEY envelope is due around it: :meth:`announce`
        would return ``None`` both before it and after it at this instant (the key
        announced, its burst complete, no repeat due), so a publisher that gets an
        envelope here skips both calls. The repeat is judged when the envelope is
        sealed rather than once it is on the wire, so one that falls due in between
        goes out with the next envelope.

        ``None`` (nothing changed): another case; use :meth:`seal` (and, for a
        stream-authenticated suite, :meth:`announce` around it). Never raises for a
        peer's reasons; the envelope is the one :meth:`seal` returns in this state.
        """
        if type(payload) is not bytes or type(keyexpr) is not str \
                or type(content_type) is not str:
            return None
        fixed = self._fixed.get((keyexpr, content_type))
        if fixed is None or fixed[0] != self.epoch or fixed[1] != self._key_id \
                or len(payload) > self._max_payload:
            return None
        # the header bytes that stay the same under one key, built once (they were
        # validated then); a rotation or a new epoch rebuilds them (_data_header)
        now = self._clock()
        if self._messages_on_key >= self._rotate_messages \
                or now - self._key_started_at >= self._rotate_us \
                or self._seq >= _U64_MAX:  # _rotation_due, or a new epoch: the general way
            return None
        stream = self._stream
        if (unless_key_due or not stream) and (self._burst_left > 0
                                                or now - self._key_sent_at >= self._repeat_us):
            # a stream: announce(first=False) would have a KEY envelope after this one;
            # a signed suite: this one carries the key block
            return None
        self._seq = seq = self._seq + 1
        kid = self._key_id
        header = b"".join((fixed[2], _SEQ_TS_KID.pack(seq, now, kid, kid, seq), fixed[3],
                           _U32.pack(len(payload) + (_TAG_LEN if stream else _BODY_EXTRA))))
        self._messages_on_key += 1
        assert self._aead is not None
        if not stream:
            return self._finish(header, self._commit + self._aead.encrypt(
                header[52:64], payload, header))
        body = self._aead.encrypt(header[52:64], payload, header)
        if len(self._mac_keys) < 2:
            return header + body
        return b"".join((header, body, self._macs(header, body)))

    def _macs(self, header: bytes | memoryview, body: bytes | memoryview) -> bytes:
        """A stream DATA envelope's trailer: nothing for one recipient (the stream key is
        the sender's and its only recipient's), else one MAC per recipient, in order."""
        if len(self._mac_keys) < 2:
            return b""
        digest = _mac_digest(header, body)
        return b"".join(receiver_mac(k, digest) for k in self._mac_keys)

    def seal_into(
        self,
        out: bytearray,
        payload: bytes | bytearray | memoryview,
        *,
        keyexpr: str,
        content_type: str = "",
        include_key: bool | None = None,
    ) -> bytearray:
        """:meth:`seal`, written into ``out`` (resized to the envelope) instead of new bytes.

        For large payloads: the envelope is built in place (the cipher writes
        into ``out``, the signature goes at its end), so no intermediate copy
        of a ``bytes`` payload is made, and a caller that reuses ``out`` for a
        stream of same-sized payloads touches no newly allocated memory. Same
        arguments, same result as :meth:`seal` (the same bytes for the same
        state).

        Returns:
            ``out``, now holding exactly the envelope.

        Raises:
            EnvelopeValueError: bad argument types or sizes, or ``out`` cannot
                be resized (a memoryview of it is alive); the stream's state is
                then unchanged.
        """
        if not isinstance(out, bytearray):
            raise EnvelopeValueError("out must be a bytearray")
        try:  # before the sequence number and key schedule move on
            out.append(0)
            del out[-1]
        except BufferError:
            raise EnvelopeValueError("out cannot be resized while a view of it exists") from None
        header, data, nonce = self._data_header(payload, keyexpr, content_type, include_key)
        stream = self.suite.stream
        start = len(header)
        lead = 0 if nonce is None or stream else COMMIT_LEN  # the key commitment
        end = start + len(data) + (0 if nonce is None else lead + _TAG_LEN)
        if len(out) < end:
            out.extend(bytes(end - len(out)))
        del out[end:]
        with memoryview(out) as view:
            view[:start] = header
            if nonce is None:
                view[start:end] = data
            else:
                assert self._aead is not None
                view[start : start + lead] = self._commit[:lead]
                self._aead.encrypt_into(nonce, data, header, view[start + lead : end])
            if stream:
                trailer = self._macs(view[:start], view[start:end])
            else:  # hashlib lets go of the GIL for large data
                trailer = self._signing_key.sign(SIG_LABEL + hashlib.sha256(view).digest())
        out += trailer
        return out

    def _data_header(
        self,
        payload: object,
        keyexpr: str,
        content_type: str,
        include_key: bool | None,
    ) -> tuple[bytes, bytes, bytes | None]:
        """Take the next sequence number and build a DATA header: (header, plaintext, nonce).

        ``nonce`` is ``None`` for signed-only suites (the plaintext is the body).
        """
        data = _as_bytes(payload, "payload")
        if len(data) > self._max_payload:
            raise EnvelopeValueError(f"payload of {len(data)} bytes is over {self._max_payload}")
        raw_key = _encoded_keyexpr(keyexpr)
        raw_ctype = self._encoded_ctype(content_type)
        now = self._clock()
        seq = self._next(now)
        if not self.suite.encrypted:
            header = pack_header(
                suite=self.suite, kind=KIND_DATA, flags=0, sender_id=self._sender_id,
                epoch=self.epoch, seq=seq, timestamp=now, key_id=0, nonce=ZERO_NONCE,
                keyexpr=raw_key, ctype=raw_ctype, recipients=b"", rcpt_count=0, keyblock=b"",
                body_len=len(data),
            )
            return header, data, None
        if self.suite.stream:
            # never a key block in an unsigned envelope: KEY envelopes carry it (announce())
            if include_key:
                raise EnvelopeValueError(
                    f"suite {self.suite.name} announces keys in KEY envelopes only")
            nonce = nonce_for(self._key_id, seq)
            header = pack_header(
                suite=self.suite, kind=KIND_DATA, flags=0, sender_id=self._sender_id,
                epoch=self.epoch, seq=seq, timestamp=now, key_id=self._key_id, nonce=nonce,
                keyexpr=raw_key, ctype=raw_ctype, recipients=self._rcpt_bytes,
                rcpt_count=len(self._recipients), keyblock=b"", body_len=len(data) + _TAG_LEN,
            )
            self._messages_on_key += 1
            return header, data, nonce
        with_key = include_key if include_key is not None else (
            self._burst_left > 0 or now - self._key_sent_at >= self._repeat_us
        )
        if with_key:
            self._key_sent_at = now
            if self._burst_left > 0:
                self._burst_left -= 1
        nonce = nonce_for(self._key_id, seq)
        header = pack_header(
            suite=self.suite, kind=KIND_DATA, flags=FLAG_KEYBLOCK if with_key else 0,
            sender_id=self._sender_id, epoch=self.epoch, seq=seq, timestamp=now,
            key_id=self._key_id, nonce=nonce, keyexpr=raw_key, ctype=raw_ctype,
            recipients=self._rcpt_bytes, rcpt_count=len(self._recipients),
            keyblock=self._keyblock if with_key else b"", body_len=len(data) + _BODY_EXTRA,
        )
        self._messages_on_key += 1
        return header, data, nonce

    def key_envelope(self, *, keyexpr: str, content_type: str = "",
                     key_id: int | None = None) -> bytes:
        """A KEY envelope announcing a content key on ``keyexpr``.

        Args:
            keyexpr: the key expression of the stream.
            content_type: the stream's content type.
            key_id: one of :attr:`key_ids`; default the current key. The previous
                key is announced under the next sequence number of the current epoch
                (a KEY envelope has no body, so its nonce is never used with a key).

        Raises:
            EnvelopeValueError: the suite does not encrypt, ``key_id`` is not
                announceable (any more), or bad arguments.
        """
        if not self.suite.encrypted:
            raise EnvelopeValueError(f"suite {self.suite.name} has no content key")
        raw_key = _encoded_keyexpr(keyexpr)
        raw_ctype = self._encoded_ctype(content_type)
        if key_id is not None and (isinstance(key_id, bool) or not isinstance(key_id, int)):
            raise EnvelopeValueError("key_id must be an int or None")
        now = self._clock()
        seq = self._next(now)  # may rotate (or start an epoch): judge key_id after it
        kid, keyblock, commit = self._key_id, self._keyblock, self._commit
        if key_id is not None and key_id != kid:
            prev = self._previous
            if prev is None or prev[0] != key_id or now >= prev[2]:
                raise EnvelopeValueError(f"key id {key_id} is not announceable")
            kid, keyblock, commit = prev[0], prev[1], prev[3]
        # a stream suite's KEY body is the key's commitment (spec §3.3); otherwise empty
        body = commit if self.suite.stream else b""
        header = pack_header(
            suite=self.suite, kind=KIND_KEY, flags=FLAG_KEYBLOCK, sender_id=self._sender_id,
            epoch=self.epoch, seq=seq, timestamp=now, key_id=kid,
            nonce=nonce_for(kid, seq), keyexpr=raw_key, ctype=raw_ctype,
            recipients=self._rcpt_bytes, rcpt_count=len(self._recipients),
            keyblock=keyblock, body_len=len(body),
        )
        return self._finish(header, body)

    def announce(self, *, keyexpr: str, content_type: str = "", first: bool) -> bytes | None:
        """The KEY envelope a stream-authenticated stream must publish now, if any.

        Their DATA envelopes never carry the key block (spec §3.3), so a publisher
        asks twice per message: ``first=True`` just before :meth:`seal` (rotates
        the key when it is due, and returns the announcement of a key not yet
        announced, so it reaches receivers before the first envelope under it),
        and ``first=False`` once that envelope is on its way (returns one while
        the rotation's ``key_burst`` is not complete, or when
        ``key_repeat_seconds`` passed since the last one, for receivers that
        joined late or lost it). Put each on the same key expression as the data.

        Returns:
            The KEY envelope, or ``None`` (always ``None`` for other suites).
        """
        if not self.suite.stream:
            return None
        now = self._clock()
        if first:
            if self._rotation_due(now):
                self.rotate()
            if self._burst_left < self._burst:
                return None  # announced already
        elif self._burst_left <= 0 and now - self._key_sent_at < self._repeat_us:
            return None
        envelope = self.key_envelope(keyexpr=keyexpr, content_type=content_type)
        self._key_sent_at = now
        self._burst_left = max(0, self._burst_left - 1)
        return envelope

    @staticmethod
    def _encoded_ctype(content_type: object) -> bytes:
        if not isinstance(content_type, str):
            raise EnvelopeValueError("content_type must be a str")
        raw = content_type.encode("utf-8")
        if len(raw) > MAX_CTYPE or not ctype_is_valid(raw):
            raise EnvelopeValueError("content_type must be printable ASCII of at most 255 bytes")
        return raw

    def _finish(self, header: bytes, body: bytes) -> bytes:
        digest = hashlib.sha256(header)
        digest.update(body)
        signature = self._signing_key.sign(SIG_LABEL + digest.digest())
        return b"".join((header, body, signature))


def _signature_valid(key: VerifyKey, view: bytes | memoryview, sig_start: int) -> bool:
    """Step 12: the trailer is ``key``'s signature over the envelope before it."""
    digest = hashlib.sha256(view[:sig_start]).digest()
    return key.verify(bytes(view[sig_start:]), SIG_LABEL + digest)


class SignatureCheck:
    """The outcome of :meth:`Receiver.check_ahead`: one envelope's signature, checked
    before :meth:`Receiver.open` runs (on another thread, outside the caller's lock).

    Opaque: only the receiver that made it uses it, for the very ``bytes`` object it
    was made from and the very verify key it was checked with; anything else makes
    :meth:`Receiver.open` check the signature itself.
    """

    __slots__ = ("_data", "_key", "_owner", "valid")

    def __init__(self, owner: Receiver, data: bytes, key: VerifyKey, valid: bool) -> None:
        self._owner = owner
        self._data = data
        self._key = key
        self.valid = valid

    def __repr__(self) -> str:
        return f"SignatureCheck(valid={self.valid})"


class Receiver:
    """Opens envelopes for one node, across all its routes.

    The node may hold several decryption keys: its certificate's and the
    short-lived epoch keys it rotates (docs/envelope-v1.md §5.1). Step 8 finds
    the first recipient entry whose id is one of theirs and unwraps it with
    that key; :meth:`add_decryption_key` and :meth:`remove_decryption_key`
    change the set.

    Args:
        trust: who the senders are (``TrustStore``).
        authorize: may a peer publish on a key expression (``Authorizer``).
        clock: µs since the Unix epoch.
        decryption_key: this node's HPKE private key (its certificate's); ``None``
            accepts only signed-only suites.
        suites: the suites accepted; default only ``ed25519``. Pass a route's
            list per :meth:`open` call with ``suites=`` to narrow it further.
        started_at_us: the first timestamp accepted; default ``max_skew_seconds``
            after ``clock()`` now (spec §6: a sender whose clock runs ahead by up to
            that much may have sealed an envelope stamped so before this receiver
            started, and the replay windows of a previous run are gone).
        max_age_seconds: oldest timestamp accepted, relative to now.
        max_skew_seconds: furthest future timestamp accepted.
        max_payload: largest payload accepted (at most ``MAX_PAYLOAD_LIMIT``); an
            :meth:`open` call can narrow it for its route.
        key_cache_size: unwrapped content keys kept, in all senders together;
            least recently used within a sender, fair between senders
            (:class:`~skyseal.crypto._keycache.KeyCache`).
        replay_window: sequence numbers a replay window judges: ``highest`` and
            the ``replay_window - 1`` below it.
        late_checks_per_second: over-age envelopes whose signature is checked to
            tell ``LATE`` from ``STALE`` (spec §6.1), per second per sender; the
            receiver as a whole gets four times as many.
        late_checks_burst: the per-sender bucket size (receiver-wide: four times);
            0 never checks (every over-age envelope is ``STALE``).

    Raises:
        EnvelopeValueError: inconsistent arguments.
    """

    __slots__ = (
        "_accepted_cache",
        "_authorize",
        "_clock",
        "_dkeys",
        "_family",
        "_fast",
        "_key_cache",
        "_late",
        "_max_age",
        "_max_payload",
        "_max_skew",
        "_memo",
        "_overhead",
        "_replay",
        "_suites",
        "_trust",
        "started_at_us",
        "unwraps",
    )

    def __init__(
        self,
        *,
        trust: TrustStore,
        authorize: Authorizer,
        clock: Clock,
        decryption_key: DecryptionKey | None = None,
        suites: Iterable[Suite | str] = (DEFAULT_SUITE,),
        started_at_us: int | None = None,
        max_age_seconds: float = 2.0,
        max_skew_seconds: float = 0.5,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
        key_cache_size: int = DEFAULT_KEY_CACHE_SIZE,
        replay_window: int = 1024,
        late_checks_per_second: float = DEFAULT_LATE_CHECKS_PER_SECOND,
        late_checks_burst: int = DEFAULT_LATE_CHECKS_BURST,
    ) -> None:
        self._trust = trust
        self._authorize = authorize
        # both answer the same while CHANGES reads the same: open_next asks neither again
        self._memo = follows_changes(trust) and follows_changes(authorize)
        self._clock = clock
        # rcpt_id -> key: the certificate key and any epoch keys (add/remove_decryption_key);
        # replaced, never changed in place, so a reader holds one consistent set
        self._dkeys: dict[bytes, DecryptionKey] = {}
        if decryption_key is not None:
            if not isinstance(decryption_key, DecryptionKey):
                raise EnvelopeValueError("decryption_key must be a DecryptionKey or None")
            self._dkeys = {decryption_key.public().rcpt_id: decryption_key}
        self._family = None if decryption_key is None else decryption_key.family
        self._suites = self._suite_map(suites)
        self._accepted_cache: dict[tuple[Suite | str, ...], dict[int, Suite]] = {}
        for s in self._suites.values():
            if s.encrypted and decryption_key is None:
                raise EnvelopeValueError(f"suite {s.name} needs a decryption key")
            if s.encrypted and decryption_key is not None and decryption_key.family != s.family:
                raise EnvelopeValueError(
                    f"a {decryption_key.family.value} decryption key cannot open suite {s.name}"
                )
        self._max_age = int(max_age_seconds * _US)
        self._max_skew = int(max_skew_seconds * _US)
        self.started_at_us = clock() + self._max_skew + 1 if started_at_us is None \
            else started_at_us
        self._max_payload = _payload_cap(max_payload, "max_payload")
        # whole-envelope bound beyond the payload, over every suite this receiver accepts
        self._overhead = max(envelope_overhead(s) for s in self._suites.values())
        # (sender id ‖ epoch) -> what the last accepted stream DATA envelope of that stream
        # established, for the fast path of the next one (open_next)
        self._fast: dict[bytes, _Fast] = {}
        try:
            # (sender, epoch, key id) -> the content key's cipher, its commitment, the
            # recipient id of the decryption key that unwrapped it and its bindings
            self._key_cache: KeyCache[_Key] = KeyCache(key_cache_size)
            self._replay = ReplayGuard(window=replay_window)
            self._late = LateBudget(rate=late_checks_per_second, burst=late_checks_burst)
        except ValueError as exc:
            raise EnvelopeValueError(str(exc)) from None
        self.unwraps = 0
        """HPKE unwraps performed so far (at most one per sender key rotation)."""

    @property
    def rcpt_ids(self) -> tuple[bytes, ...]:
        """The recipient ids of the decryption keys held now (spec §4.2)."""
        return tuple(self._dkeys)

    def add_decryption_key(self, key: DecryptionKey) -> None:
        """Hold one more decryption key (e.g. an epoch key, docs/envelope-v1.md §5.1).

        An envelope listing its recipient id is unwrapped with it from the next
        :meth:`open` on. Adding a key already held changes nothing.

        Raises:
            EnvelopeValueError: not a :class:`DecryptionKey`, or of another family
                than the receiver's encrypting suites.
        """
        if not isinstance(key, DecryptionKey):
            raise EnvelopeValueError("key must be a DecryptionKey")
        family = self._family
        if family is None:
            family = next((s.family for s in self._suites.values() if s.encrypted), None)
        if family is None or key.family is not family:
            raise EnvelopeValueError(
                f"a {key.family.value} decryption key cannot open this receiver's suites")
        self._family = family
        rid = key.public().rcpt_id
        if rid not in self._dkeys:
            self._dkeys = {**self._dkeys, rid: key}

    def remove_decryption_key(self, rcpt_id: bytes) -> bool:
        """Stop holding the decryption key with this recipient id, and forget every
        content key unwrapped with it.

        From then on an envelope addressed only to that id is ``WRONG_RECIPIENT``,
        and no content key that came through it stays in the key cache (so no
        stream it opened can be read with what this receiver keeps).

        Returns:
            ``True`` if such a key was held.
        """
        rid = _as_bytes(rcpt_id, "rcpt_id")
        if rid not in self._dkeys:
            return False
        self._dkeys = {k: v for k, v in self._dkeys.items() if k != rid}
        self._key_cache.discard_where(lambda entry: entry.rcpt_id == rid)
        return True

    def has_key(self, sender_id: bytes, epoch: int, key_id: int) -> bool:
        """Whether the content key of (sender, epoch, key id) is held: a KEY envelope for it
        would change nothing (a transport may drop such repeats before opening them)."""
        return self._key_cache.get(bytes(sender_id), epoch, key_id) is not None

    def _accepted(self, suites: Iterable[Suite | str]) -> dict[int, Suite]:
        """The suites of this receiver that ``suites`` names, by id (a route's tuple of
        suites is looked up once, then cached: every sample of the route asks)."""
        key = suites if isinstance(suites, tuple) else None
        if key is not None:
            got = self._accepted_cache.get(key)
            if got is not None:
                return got
        narrowed = self._suite_map(suites)
        out = {k: v for k, v in narrowed.items() if k in self._suites}
        if key is not None:
            if len(self._accepted_cache) >= 64:  # a few routes' tuples; bounded whatever
                self._accepted_cache.clear()
            self._accepted_cache[key] = out
        return out

    @staticmethod
    def _suite_map(suites: Iterable[Suite | str]) -> dict[int, Suite]:
        out = {s.id: s for s in (_suite(x) for x in suites)}
        if not out:
            raise EnvelopeValueError("a receiver must accept at least one suite")
        return out

    def open(
        self,
        data: bytes | bytearray | memoryview,
        *,
        keyexpr: str,
        content_type: str | None = None,
        suites: Iterable[Suite | str] | None = None,
        max_payload: int | None = None,
        signature: SignatureCheck | None = None,
    ) -> Opened:
        """Run the receive procedure (spec §8) on ``data``.

        Total: whatever the bytes, the result is an :class:`Opened` or a
        :class:`Rejected`, and the work done is bounded by the payload cap (one
        SHA-256 and one AES-GCM pass over at most the capped envelope, one
        signature check, at most one HPKE unwrap, O(1) replay and key-cache work).

        Args:
            data: the envelope as received.
            keyexpr: the key expression the sample actually arrived on.
            content_type: the content type this route expects, or ``None`` for any.
            suites: narrow the accepted suites for this route (a subset of the
                receiver's; others are ``UNSUPPORTED_SUITE``).
            max_payload: narrow the payload cap for this route (the receiver's
                ``max_payload`` when ``None``; a larger value does not widen it).
                The whole envelope is checked against it, plus the header
                allowance of §7, before anything is parsed or hashed.
            signature: what :meth:`check_ahead` of this receiver found for these
                very bytes: step 12 uses it instead of checking again when it was
                checked with the verify key the sender has now (every other step
                runs as always, in order). Anything else is ignored.

        Returns:
            The verified envelope.

        Raises:
            Rejected: for anything a peer can cause, with the spec's reason.
            EnvelopeValueError: the caller's own arguments are wrong.
        """
        if self._fast and type(data) is bytes:
            opened = self.open_next(data, keyexpr, content_type, suites, max_payload,
                                    signature=signature)
            if opened is not None:
                return opened
        if not isinstance(data, bytes | bytearray | memoryview):
            raise EnvelopeValueError(f"data must be bytes-like, not {type(data).__name__}")
        if not isinstance(keyexpr, str):
            raise EnvelopeValueError("keyexpr must be a str")
        if content_type is not None and not isinstance(content_type, str):
            raise EnvelopeValueError("content_type must be a str or None")
        cap = self._max_payload
        if max_payload is not None and _payload_cap(max_payload, "max_payload") < cap:
            cap = max_payload
        # Small bytes are sliced directly (cheapest); anything else through a
        # memoryview, so hashing and decrypting a 16 MiB envelope copy nothing.
        if isinstance(data, bytes) and len(data) <= 4096:
            view: bytes | memoryview = data
        else:
            view = memoryview(data)
            if not view.c_contiguous:
                raise EnvelopeValueError("data must be a contiguous buffer")
            view = view.cast("B")
        # 1. size of the whole envelope, before anything is parsed or hashed
        if len(view) > cap + self._overhead:
            raise Rejected(Reason.TOO_LARGE)
        try:
            raw_keyexpr = keyexpr.encode("utf-8")
            raw_ctype = None if content_type is None else content_type.encode("ascii")
        except UnicodeEncodeError:
            raise EnvelopeValueError(
                "keyexpr must be encodable as UTF-8 and content_type as ASCII"
            ) from None
        accepted = self._suites if suites is None else self._accepted(suites)
        # 2-4. version, suite, structure
        p = parse(view, accepted)
        suite = p.suite
        stream_data = suite.stream and p.kind == KIND_DATA
        if p.kind == KIND_DATA and p.body_len > cap + _body_extra(suite):
            raise Rejected(Reason.TOO_LARGE)
        # 5. bound key expression; concrete, even when it is the one the sample came on
        # (a Zenoh put on fleet/*/cmd/land reaches every matching subscriber with that key)
        if p.keyexpr != raw_keyexpr:
            raise Rejected(
                Reason.WRONG_KEYEXPR if keyexpr_is_valid(p.keyexpr) else Reason.MALFORMED
            )
        if not keyexpr_is_valid(p.keyexpr):
            raise Rejected(Reason.MALFORMED)
        # 6. content type
        if raw_ctype is not None and p.ctype != raw_ctype:
            raise Rejected(
                Reason.WRONG_CONTENT_TYPE if ctype_is_valid(p.ctype) else Reason.MALFORMED
            )
        if raw_ctype is None and not ctype_is_valid(p.ctype):
            raise Rejected(Reason.MALFORMED)
        # 7. sender (what open_next may keep while CHANGES reads this: read before asking)
        changes = CHANGES.count if self._memo else -1
        peer = self._trust.peer(p.sender_id)
        if peer is None:
            raise Rejected(Reason.UNKNOWN_SENDER)
        if peer.revoked:
            raise Rejected(Reason.REVOKED)
        now = self._clock()
        if not peer.not_before_us <= now <= peer.not_after_us:
            raise Rejected(Reason.EXPIRED)
        if peer.family is not suite.family:
            raise Rejected(Reason.UNSUPPORTED_SUITE)
        # 8. recipient: the first entry naming one of our keys (certificate or epoch)
        my_index, my_rid, dkeys = -1, b"", self._dkeys
        if suite.encrypted:
            start = p.rcpt_start
            for i in range(p.rcpt_count):
                rid = bytes(view[start + 8 * i : start + 8 * i + 8])
                if rid in dkeys:
                    my_index, my_rid = i, rid
                    break
            else:
                raise Rejected(Reason.WRONG_RECIPIENT)
        # 9. freshness: before our start (a capture from before a restart) is stale at
        # once; over age or from the future is judged after the window and the grant
        # (late or stale, spec §6.1)
        ts = p.timestamp
        if ts < self.started_at_us:
            raise Rejected(Reason.STALE)
        future = ts > now + self._max_skew
        over_age = future or ts < now - self._max_age
        # 10. replay window (read only)
        if self._replay.is_replay(p.sender_id, p.epoch, p.seq, ts):
            raise Rejected(Reason.REPLAYED)
        keyexpr_str = p.keyexpr.decode("utf-8")
        # 11. authorization
        if not self._authorize(peer, keyexpr_str):
            raise Rejected(Reason.NOT_AUTHORIZED)
        if over_age and stream_data:
            # no signature to spend: the stream key authenticates it, when it is held
            entry = self._key_cache.get(p.sender_id, p.epoch, p.key_id)
            if entry is None:
                raise Rejected(Reason.STALE)
            self._stream_body(view, p, entry)
            self._replay.commit(p.sender_id, p.epoch, p.seq, ts)
            raise Rejected(Reason.STALE if future else Reason.LATE)
        if over_age and not self._late.take(p.sender_id, now):
            raise Rejected(Reason.STALE)  # no signature spent on it
        # 12. signature over the whole envelope (a stream DATA envelope has none: step 14)
        if not stream_data \
                and not self._signed_by(peer.verify_key, data, view, p.sig_start, signature):
            raise Rejected(Reason.BAD_SIGNATURE)
        if over_age:
            # authentic, first copy, too old or from the future: recorded so a second
            # copy is REPLAYED (and costs no second check) whatever the clocks do later;
            # never unwrapped, decrypted or delivered
            self._replay.commit(p.sender_id, p.epoch, p.seq, ts)
            raise Rejected(Reason.STALE if future else Reason.LATE)
        payload = b""
        if suite.encrypted:
            # 13. content key
            entry = self._key_cache.get(p.sender_id, p.epoch, p.key_id)
            if entry is None and p.keyblock_start >= 0:
                entry = self._unwrap(view, p, my_index, my_rid, dkeys[my_rid])
            if entry is None:
                raise Rejected(Reason.UNKNOWN_KEY)
            if entry.suite_id != suite.id:  # a key serves the suite that announced it only
                raise Rejected(Reason.DECRYPT_FAILED)
            # 14. body: the key commitment first (every recipient that accepts this
            # envelope holds the one key it names), then AES-GCM
            if stream_data:
                payload = self._stream_body(view, p, entry)
            elif p.kind == KIND_DATA:
                body = p.aad_end + COMMIT_LEN
                if view[p.aad_end : body] != entry.commit:
                    raise Rejected(Reason.DECRYPT_FAILED)
                try:
                    payload = entry.aead.decrypt(p.nonce, view[body : p.sig_start],
                                                 view[: p.aad_end])
                except InvalidTag:
                    raise Rejected(Reason.DECRYPT_FAILED) from None
            elif suite.stream and not self._binds(view, p, entry):
                # a KEY envelope for a held key: the same key, bound the same way
                raise Rejected(Reason.DECRYPT_FAILED)
        else:
            payload = bytes(view[p.aad_end : p.sig_start])
        # 15. accept
        self._replay.commit(p.sender_id, p.epoch, p.seq, ts)
        opened = Opened(payload, peer, keyexpr_str, p.ctype.decode("ascii"), suite, p.epoch,
                        p.seq, ts, p.kind == KIND_KEY)
        if (stream_data or (suite.encrypted and p.kind == KIND_DATA and p.keyblock_start < 0)) \
                and isinstance(data, bytes) and view is data and entry is not None:
            self._remember(data, p, entry, peer, opened, keyexpr=keyexpr,
                           content_type=content_type, suites=suites, max_payload=max_payload,
                           cap=cap, changes=changes)
        return opened

    def _signed_by(self, key: VerifyKey, data: object, view: bytes | memoryview, sig_start: int,
                   signature: SignatureCheck | None) -> bool:
        """Step 12: the trailer is ``key``'s signature over the envelope before it. A
        :meth:`check_ahead` of this receiver, made for these very bytes with this key,
        answers instead of checking again."""
        if signature is not None and signature._owner is self and signature._data is data \
                and signature._key is key:
            return signature.valid
        return _signature_valid(key, view, sig_start)

    def _remember(self, data: bytes, p: Parsed, entry: _Key, peer: Peer, opened: Opened, *,
                  keyexpr: str, content_type: str | None, suites: object,
                  max_payload: int | None, cap: int, changes: int) -> None:
        """Keep what this accepted DATA envelope (a stream-authenticated suite's, or an
        encrypting signed suite's without a key block) established for its stream's next."""
        fast = self._fast
        signed = not p.suite.stream
        extra = _BODY_EXTRA if signed else _TAG_LEN  # a body beyond its plaintext
        if len(fast) >= _FAST_STREAMS:
            fast.clear()  # a bound whatever the senders do; the slow path refills it
        fast[data[8:32]] = _Fast(
            keyexpr=keyexpr, ctype=content_type, suites=suites, cap_arg=max_payload,
            head=data[:8], kid=data[48:52], mid=data[64 : p.aad_end - 4], aad_len=p.aad_end - 4,
            trailer=len(data) - p.sig_start, limit=cap + self._overhead,
            body_min=extra, body_cap=cap + extra, signed=signed,
            sender_id=p.sender_id, epoch=p.epoch, key_id=p.key_id, peer=peer, changes=changes,
            entry=entry,
            rcount=p.rcpt_count, ke_str=opened.keyexpr, ctype_str=opened.content_type,
            suite=opened.suite)

    def open_next(self, data: bytes, keyexpr: str, content_type: str | None = None,  # noqa: PLR0911 - one per check group
                  suites: Iterable[Suite | str] | None = None,
                  max_payload: int | None = None, *,
                  signature: SignatureCheck | None = None) -> Opened | None:
        """:meth:`open`'s fast path, in one frame: the next DATA envelope of a stream
        whose last one this receiver accepted under the same route arguments (the
        same objects: ``suites`` is compared by identity), of a stream-authenticated
        suite, or of a per-message-signed encrypting suite without a key block.

        The same checks as the procedure (spec §8), in its order, against what that
        one established. Every header byte that cannot change within the stream
        under one key is compared in slices; the key is looked up again (an eviction
        ends the fast path at once), and so are the sender's trust entry and the grant
        unless both the trust store and the authorizer follow
        :data:`~skyseal.crypto.CHANGES` and it has not moved since they were found (a
        revocation or a policy change moves it: the fast path asks again on the next
        envelope). A signed suite's signature is checked as the
        procedure's step 12 does (``signature`` as :meth:`open` takes it).

        Returns:
            The verified envelope; ``None`` for anything else (another case, or
            anything unexpected), with nothing changed: call :meth:`open`, whose
            procedure gives the only reasons.

        Raises:
            Rejected: the procedure's verdict where every step before it passed as
                the procedure would judge them: ``REPLAYED``; for a signed suite also
                ``BAD_SIGNATURE`` and ``DECRYPT_FAILED`` (so no forged envelope costs a
                second signature check).
        """
        if type(data) is not bytes:
            return None
        f = self._fast.get(data[8:32])
        if f is None or f.keyexpr != keyexpr or f.ctype != content_type \
                or f.suites is not suites or f.cap_arg != max_payload:
            return None
        n = len(data)
        a = f.aad_len
        if n > f.limit or n < a + 4 or data[:8] != f.head or data[48:52] != f.kid \
                or data[52:56] != f.kid or data[64:a] != f.mid or data[56:64] != data[32:40]:
            return None
        body_end = a + 4 + _U32.unpack_from(data, a)[0]
        if body_end + f.trailer != n or body_end - a - 4 < f.body_min \
                or body_end - a - 4 > f.body_cap:
            return None
        seq, ts = _U64X2.unpack_from(data, 32)
        # the sender's trust entry and the grant as they were found, while nothing that
        # answers them changed since (CHANGES); else asked again, as the procedure does
        changes = CHANGES.count
        kept = f.changes == changes
        peer = f.peer if kept else self._trust.peer(f.sender_id)
        now = self._clock()
        if seq == 0 or peer is not f.peer or not peer.not_before_us <= now <= peer.not_after_us \
                or ts < self.started_at_us or ts > now + self._max_skew \
                or ts < now - self._max_age:
            return None
        sid, epoch = f.sender_id, f.epoch
        if self._replay.is_replay(sid, epoch, seq, ts):
            if f.entry.rcpt_id in self._dkeys:
                # every step before the window's (§8 steps 1-9) passed as the whole
                # procedure would judge them: its verdict, without running it again
                raise Rejected(Reason.REPLAYED)
            return None
        if not kept:
            if not self._authorize(peer, f.ke_str):
                return None
            if self._memo:
                f.changes = changes  # both asked again, after reading the count
        if self._key_cache.get(sid, epoch, f.key_id) is not f.entry:
            return None
        entry = f.entry
        if f.signed:
            # 12: the signature (steps 1-11 passed as the procedure judges them)
            if not self._signed_by(peer.verify_key, data, data, body_end, signature):
                raise Rejected(Reason.BAD_SIGNATURE)
            # 13-14: the key held (above), its commitment, then AES-GCM
            body = a + 4 + COMMIT_LEN
            if data[a + 4 : body] != entry.commit:
                raise Rejected(Reason.DECRYPT_FAILED)
            try:
                payload = entry.aead.decrypt(data[52:64], data[body:body_end], data[: a + 4])
            except InvalidTag:
                raise Rejected(Reason.DECRYPT_FAILED) from None
            self._replay.commit(sid, epoch, seq, ts)
            return Opened(payload, peer, f.ke_str, f.ctype_str, f.suite, epoch, seq, ts, False)
        if f.rcount > 1:
            digest = _mac_digest(data[: a + 4], data[a + 4 : body_end])
            at = body_end + MAC_LEN * entry.mac_index
            if not hmac.compare_digest(receiver_mac(entry.mac_key, digest),
                                       data[at : at + MAC_LEN]):
                return None
        try:
            payload = entry.aead.decrypt(data[52:64], data[a + 4 : body_end], data[: a + 4])
        except InvalidTag:
            return None
        self._replay.commit(sid, epoch, seq, ts)
        return Opened(payload, peer, f.ke_str, f.ctype_str, f.suite, epoch, seq, ts, False)

    def check_ahead(self, data: bytes) -> SignatureCheck | None:  # noqa: PLR0911 - one per step
        """Check ``data``'s signature now, for an :meth:`open` of it that follows.

        For a caller that serialises :meth:`open` under a lock: the signature check,
        the one step of the procedure that costs a public-key operation (and that
        releases the GIL while it runs), can run before, outside the lock, while
        another thread feeds the receiver. Safe to call concurrently with any
        method of this receiver: it changes no state of the receiver (the trust
        store may rebuild its own view, under its own lock).

        Meant for envelopes that passed :meth:`precheck` (an ingress filter), whose
        structure, key expression and content type it does not check again. It
        spends a signature check only where :meth:`open` would reach its own, as
        the receiver's state is now: the sender known, unrevoked, within its
        validity and of the suite's family; the timestamp after the receiver's
        start and neither over age nor from the future (those :meth:`open` judges
        within its late budget, spec §6.1); not a replay by the window; granted.
        :meth:`open` still runs every step, in order, on whatever this finds.

        Returns:
            The check, to pass as :meth:`open`'s ``signature``; ``None`` when there
            is nothing to check ahead (not a well-formed envelope of a signing
            suite this receiver takes, a stream-authenticated DATA envelope, or one
            that a step before the signature's would refuse or leave to the late
            budget).

        The next envelope of an established stream of a signed suite (the case
        :meth:`open_next` opens) is recognised by the header bytes that stream's
        last accepted envelope fixed, as :meth:`open_next` does, without parsing it.
        """
        if type(data) is not bytes:
            return None
        f = self._fast.get(data[8:32])
        if f is not None and f.signed:
            # open_next's header test, as it has it (kept inline there: its one-way path)
            n, a = len(data), f.aad_len
            if a + 4 <= n <= f.limit and data[:8] == f.head and data[48:52] == f.kid \
                    and data[52:56] == f.kid and data[64:a] == f.mid \
                    and data[56:64] == data[32:40]:
                sig_start = a + 4 + _U32.unpack_from(data, a)[0]
                if sig_start + f.trailer == n and f.body_min <= sig_start - a - 4 <= f.body_cap:
                    return self._ahead_next(f, data, sig_start)
        try:
            p = parse(data, self._suites)
        except Rejected:
            return None
        suite = p.suite
        if suite.stream and p.kind == KIND_DATA:
            return None  # no signature: one AES-GCM pass authenticates it
        peer = self._trust.peer(p.sender_id)
        if peer is None or peer.revoked or peer.family is not suite.family:
            return None
        now = self._clock()
        ts = p.timestamp
        if not peer.not_before_us <= now <= peer.not_after_us or ts < self.started_at_us \
                or ts > now + self._max_skew or ts < now - self._max_age:
            return None
        if self._replay.is_replay(p.sender_id, p.epoch, p.seq, ts) \
                or not self._authorize(peer, p.keyexpr.decode("utf-8")):
            return None
        key = peer.verify_key
        return SignatureCheck(self, data, key, _signature_valid(key, data, p.sig_start))

    def _ahead_next(self, f: _Fast, data: bytes, sig_start: int) -> SignatureCheck | None:
        """:meth:`check_ahead` for the next envelope of ``f``'s stream (its structure
        and bindings as established): the same gates before the signature, the trust
        entry and grant kept as :meth:`open_next` keeps them."""
        seq, ts = _U64X2.unpack_from(data, 32)
        kept = f.changes == CHANGES.count
        peer = f.peer if kept else self._trust.peer(f.sender_id)
        now = self._clock()
        if seq == 0 or peer is not f.peer or not peer.not_before_us <= now <= peer.not_after_us \
                or ts < self.started_at_us or ts > now + self._max_skew \
                or ts < now - self._max_age \
                or self._replay.is_replay(f.sender_id, f.epoch, seq, ts) \
                or (not kept and not self._authorize(peer, f.ke_str)):
            return None
        key = peer.verify_key
        return SignatureCheck(self, data, key, _signature_valid(key, data, sig_start))

    def precheck(  # noqa: PLR0911 - one return per spec step, as open() has one raise each
        self,
        data: bytes | bytearray | memoryview,
        *,
        keyexpr: str,
        content_type: str | None = None,
        suites: Iterable[Suite | str] | None = None,
        max_payload: int | None = None,
        replay: bool = True,
    ) -> Reason | None:
        """The verdict of :meth:`open`'s cheap steps (spec §8, steps 1-11), nothing more.

        For an ingress filter that must drop junk before any queue: the same
        size, structure, key expression, content type, sender, recipient,
        freshness, replay-window and authorization checks as :meth:`open`, in
        its order and with its reasons, but no hash, no signature check, no
        unwrap, no decryption, and no change of state (the replay window and
        the late budget are only read or not touched). Work and allocation are
        bounded by the envelope's header limits, never by its payload.

        Args:
            data: the envelope as received.
            keyexpr: the key expression the sample actually arrived on.
            content_type: as for :meth:`open`.
            suites: as for :meth:`open`.
            max_payload: as for :meth:`open`.
            replay: judge the replay window (step 10); ``False`` for a caller
                that hands copies of one envelope to several routes and judges
                those itself.

        Returns:
            The reason :meth:`open` would reject ``data`` with at one of these
            steps, or ``None`` when they pass. ``None`` is no promise: the
            signature, the content key or the body may still fail, and an
            over-age or future envelope is left to :meth:`open` (``LATE`` or
            ``STALE``, its replay state committed when it verifies).

        Raises:
            EnvelopeValueError: the caller's own arguments are wrong.
        """
        if not isinstance(data, bytes | bytearray | memoryview):
            raise EnvelopeValueError(f"data must be bytes-like, not {type(data).__name__}")
        if not isinstance(keyexpr, str):
            raise EnvelopeValueError("keyexpr must be a str")
        if content_type is not None and not isinstance(content_type, str):
            raise EnvelopeValueError("content_type must be a str or None")
        cap = self._max_payload
        if max_payload is not None and _payload_cap(max_payload, "max_payload") < cap:
            cap = max_payload
        if isinstance(data, bytes) and len(data) <= 4096:
            view: bytes | memoryview = data
        else:
            view = memoryview(data)
            if not view.c_contiguous:
                raise EnvelopeValueError("data must be a contiguous buffer")
            view = view.cast("B")
        if len(view) > cap + self._overhead:
            return Reason.TOO_LARGE
        try:
            raw_keyexpr = keyexpr.encode("utf-8")
            raw_ctype = None if content_type is None else content_type.encode("ascii")
        except UnicodeEncodeError:
            raise EnvelopeValueError(
                "keyexpr must be encodable as UTF-8 and content_type as ASCII"
            ) from None
        # parse()'s first verdicts, without its unpacking or an exception: most junk ends here
        if len(view) < FIXED_LEN or view[:4] != MAGIC:
            return Reason.MALFORMED
        if view[4] != VERSION:
            return Reason.UNSUPPORTED_VERSION
        accepted = self._suites if suites is None else self._accepted(suites)
        try:
            p = parse(view, accepted)
        except Rejected as exc:
            return exc.reason
        suite = p.suite
        if p.kind == KIND_DATA and p.body_len > cap + _body_extra(suite):
            return Reason.TOO_LARGE
        if p.keyexpr != raw_keyexpr:
            return Reason.WRONG_KEYEXPR if keyexpr_is_valid(p.keyexpr) else Reason.MALFORMED
        if not keyexpr_is_valid(p.keyexpr):
            return Reason.MALFORMED
        if raw_ctype is not None and p.ctype != raw_ctype:
            return Reason.WRONG_CONTENT_TYPE if ctype_is_valid(p.ctype) else Reason.MALFORMED
        if raw_ctype is None and not ctype_is_valid(p.ctype):
            return Reason.MALFORMED
        peer = self._trust.peer(p.sender_id)
        if peer is None:
            return Reason.UNKNOWN_SENDER
        if peer.revoked:
            return Reason.REVOKED
        now = self._clock()
        if not peer.not_before_us <= now <= peer.not_after_us:
            return Reason.EXPIRED
        if peer.family is not suite.family:
            return Reason.UNSUPPORTED_SUITE
        if suite.encrypted:
            start, dkeys = p.rcpt_start, self._dkeys
            if not any(bytes(view[start + 8 * i : start + 8 * i + 8]) in dkeys
                       for i in range(p.rcpt_count)):
                return Reason.WRONG_RECIPIENT
        ts = p.timestamp
        if ts < self.started_at_us:
            return Reason.STALE
        if replay and self._replay.is_replay(p.sender_id, p.epoch, p.seq, ts):
            return Reason.REPLAYED
        if not self._authorize(peer, p.keyexpr.decode("utf-8")):
            return Reason.NOT_AUTHORIZED
        return None

    def _unwrap(
        self,
        view: bytes | memoryview,
        p: Parsed,
        index: int,
        rcpt_id: bytes,
        dkey: DecryptionKey,
    ) -> _Key:
        suite = p.suite
        w = suite.wrap_len
        start = p.keyblock_start + index * w
        info = _wrap_info(suite, p.sender_id, p.epoch, p.key_id, rcpt_id)
        self.unwraps += 1
        key = dkey.unwrap(bytes(view[start : start + w]), info, 64 if suite.stream else 32)
        if key is None:
            raise Rejected(Reason.DECRYPT_FAILED)
        content = key[:32]
        commit = key_commitment(p.sender_id, p.epoch, p.key_id, content)
        if suite.stream:
            # only a KEY envelope carries a stream key (parse() refuses a key block in
            # DATA): its body is the commitment, and what it binds, every DATA under it
            if view[p.aad_end : p.aad_end + COMMIT_LEN] != commit:
                raise Rejected(Reason.DECRYPT_FAILED)
            r0 = p.rcpt_start
            entry = _Key(AESGCM(content), commit, rcpt_id, suite.id, mac_key=key[32:],
                         mac_index=index, rcpt_bytes=bytes(view[r0 : r0 + 8 * p.rcpt_count]),
                         keyexpr=p.keyexpr, ctype=p.ctype)
        else:
            entry = _Key(AESGCM(content), commit, rcpt_id, suite.id)
        self._key_cache.put(p.sender_id, p.epoch, p.key_id, entry)
        return entry

    @staticmethod
    def _binds(view: bytes | memoryview, p: Parsed, entry: _Key) -> bool:
        """Whether ``p`` (of a stream suite) names the key expression, content type and
        recipients the KEY envelope of ``entry``'s key bound it to."""
        r0 = p.rcpt_start
        return p.keyexpr == entry.keyexpr and p.ctype == entry.ctype \
            and view[r0 : r0 + 8 * p.rcpt_count] == entry.rcpt_bytes \
            and (p.kind == KIND_DATA or view[p.aad_end : p.aad_end + COMMIT_LEN] == entry.commit)

    def _stream_body(self, view: bytes | memoryview, p: Parsed, entry: _Key) -> bytes:
        """Authenticate and decrypt a stream DATA envelope under its held key (spec §3.3):
        bound as its KEY envelope said, this receiver's MAC when it has one, then
        AES-256-GCM. Raises ``DECRYPT_FAILED`` for any of them."""
        if entry.suite_id != p.suite.id or not self._binds(view, p, entry):
            raise Rejected(Reason.DECRYPT_FAILED)
        if p.rcpt_count > 1:
            digest = _mac_digest(view[: p.aad_end], view[p.aad_end : p.sig_start])
            at = p.sig_start + MAC_LEN * entry.mac_index
            if not hmac.compare_digest(receiver_mac(entry.mac_key, digest),
                                       view[at : at + MAC_LEN]):
                raise Rejected(Reason.DECRYPT_FAILED)
        try:
            return entry.aead.decrypt(p.nonce, view[p.aad_end : p.sig_start], view[: p.aad_end])
        except InvalidTag:
            raise Rejected(Reason.DECRYPT_FAILED) from None

