"""What a hostile link puts on a receiver's key expression, kind by kind, as fast as it can.

Each :class:`JunkSource` makes the bytes of one attack kind for a target key
expression; :meth:`JunkSource.next` is cheap (a slice of a pool built once,
a few header bytes patched), so one attacker process reaches the rate a real
flooder would, not the rate of its own signing. The kinds, and the cheapest
check that must stop each (docs/transport.md, "Receive pipeline"):

- ``garbage``: random bytes, 16 to 600 long; stopped by magic, version and
  structure;
- ``uncertified``: envelopes signed by a key nobody certified; stopped as an
  unknown sender (one certificate fetch per sender, rate-limited);
- ``random_ids``: those envelopes with a fresh random sender id each; unknown
  sender, without a fetch per id;
- ``bad_signature``: a known sender's id on an envelope it did not sign; the
  signature check (one verification each: the costliest kind);
- ``oversized``: a known sender's id on an envelope larger than the route's
  cap; the size check, before any hash;
- ``replay``: genuine envelopes captured on the link, put again; the replay
  window;
- ``seq_jump``: an insider's genuine envelopes whose sequence number jumps by
  2^40 each time; authorization or the route's safety filter, and the
  window's cost must not grow with the jump.

Header fields are patched at their envelope-v1 offsets (docs/envelope-v1.md
§2): a receiver cannot check an unknown sender's signature, and a forged one
fails whatever it covers, so fresh timestamps and rising sequence numbers on
forged envelopes only make sure they meet the check they are meant for rather
than a cheaper one (``stale``, ``replayed``).
"""

from __future__ import annotations

import os
import random
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Final

from skyseal.crypto import EncryptionKey, Sender, SigningKey
from skyseal.crypto._stream import DEFAULT_MAX_PAYLOAD

__all__ = ["KINDS", "JunkSource", "junk_source"]

KINDS: Final = ("garbage", "uncertified", "random_ids", "bad_signature", "oversized", "replay",
                "seq_jump")

# envelope v1 fixed header offsets (docs/envelope-v1.md §2)
_SENDER = slice(8, 24)
_SEQ = slice(32, 40)
_TS = slice(40, 48)
_NONCE_SEQ = slice(56, 64)  # the nonce is key_id (4) ‖ seq (8): kept consistent with seq
_U64: Final = struct.Struct(">Q")
_POOL: Final = 64
_JUMP: Final = 1 << 40


@dataclass
class JunkSource:
    """Bytes of one attack kind, one envelope per :meth:`next` call."""

    kind: str
    _make: Callable[[int], bytes]
    sent: int = 0
    _rng: random.Random = field(default_factory=lambda: random.Random(1))  # noqa: S311 - junk, not a secret

    def next(self, now_us: int) -> bytes:
        """The next attack sample, stamped ``now_us`` where the kind needs a fresh stamp."""
        self.sent += 1
        return self._make(now_us)


def _patched(base: bytes, *, now_us: int, seq: int | None = None,
             sender: bytes | None = None) -> bytes:
    out = bytearray(base)
    out[_TS] = _U64.pack(now_us)
    if seq is not None:
        out[_SEQ] = out[_NONCE_SEQ] = _U64.pack(seq)
    if sender is not None:
        out[_SENDER] = sender
    return bytes(out)


def junk_source(
    kind: str,
    *,
    keyexpr: str,
    content_type: str,
    payload: bytes,
    recipient: EncryptionKey,
    clock: Callable[[], int],
    known_sender_id: bytes = b"",
    insider: SigningKey | None = None,
    captures: Callable[[], Sequence[bytes]] | None = None,
    oversize: int = 1 << 20,
    seed: int = 1,
) -> JunkSource:
    """An attack source of ``kind`` (one of :data:`KINDS`) against ``keyexpr``.

    Args:
        kind: the attack kind.
        keyexpr: where the samples go (and what forged envelopes are bound to).
        content_type: bound into forged envelopes.
        payload: a plausible plaintext for the route (e.g. a setpoint's CDR).
        recipient: the target's encryption key (forged envelopes are sealed for it).
        clock: µs since the Unix epoch (the receiver's freshness window).
        known_sender_id: a fleet member's sender id (``bad_signature``, ``oversized``).
        insider: a fleet member's own signing key (``seq_jump``).
        captures: genuine envelopes seen on the link so far (``replay``).
        oversize: the payload size of ``oversized`` envelopes.
        seed: for the random parts.

    Raises:
        ValueError: an unknown kind, or what it needs is missing.
    """
    rng = random.Random(seed)  # noqa: S311 - junk, not a secret
    outsider = SigningKey.generate()

    def forged(n: int, size: int | None = None) -> list[bytes]:
        sender = Sender(outsider, clock=clock, recipients=[recipient],
                        max_payload=max(DEFAULT_MAX_PAYLOAD, size or 0))
        body = payload if size is None else os.urandom(size)
        return [sender.seal(body, keyexpr=keyexpr, content_type=content_type)
                for _ in range(n)]

    if kind == "garbage":
        pool = [os.urandom(rng.randrange(16, 600)) for _ in range(_POOL)]

        def make(now: int) -> bytes:
            del now
            return pool[rng.randrange(_POOL)]
    elif kind == "uncertified":
        pool = forged(_POOL)
        counter = iter(range(1, 1 << 62))

        def make(now: int) -> bytes:
            return _patched(pool[rng.randrange(_POOL)], now_us=now, seq=next(counter))
    elif kind == "random_ids":
        pool = forged(_POOL)

        def make(now: int) -> bytes:
            return _patched(pool[rng.randrange(_POOL)], now_us=now, seq=1,
                            sender=rng.randbytes(16))
    elif kind in ("bad_signature", "oversized"):
        if len(known_sender_id) != 16:
            raise ValueError(f"{kind} needs known_sender_id (16 bytes)")
        pool = forged(_POOL) if kind == "bad_signature" else forged(2, oversize)
        counter = iter(range(1 << 20, 1 << 62))

        def make(now: int) -> bytes:
            return _patched(pool[rng.randrange(len(pool))], now_us=now, seq=next(counter),
                            sender=known_sender_id)
    elif kind == "replay":
        if captures is None:
            raise ValueError("replay needs captures")
        seen = captures

        def make(now: int) -> bytes:
            del now
            got = seen()
            return got[rng.randrange(len(got))] if got else b""
    elif kind == "seq_jump":
        if insider is None:
            raise ValueError("seq_jump needs an insider's signing key")
        jumper = Sender(insider, clock=clock, recipients=[recipient])

        def make(now: int) -> bytes:
            del now
            # the attack itself: move the stream's sequence number far ahead each time
            jumper._seq = min(jumper._seq + _JUMP, (1 << 64) - 2)
            return jumper.seal(payload, keyexpr=keyexpr, content_type=content_type)
    else:
        raise ValueError(f"unknown attack kind {kind!r} (one of {', '.join(KINDS)})")
    return JunkSource(kind, make, _rng=rng)
