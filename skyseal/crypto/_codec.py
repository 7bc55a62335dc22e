"""Byte layout of envelope v1 (docs/envelope-v1.md §2): pack and parse, nothing else.

Parsing validates structure only; trust, freshness and cryptography are the
receiver's business (:mod:`skyseal.crypto._stream`). Every structural failure
raises :class:`Rejected` with the reason the spec assigns.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from typing import Final

from skyseal.crypto._suites import MAC_LEN, Suite
from skyseal.crypto.errors import Reason, Rejected

__all__ = [
    "FIXED_LEN",
    "FLAG_KEYBLOCK",
    "KIND_DATA",
    "KIND_KEY",
    "MAGIC",
    "MAX_CTYPE",
    "MAX_KEYEXPR",
    "MAX_RECIPIENTS",
    "SIG_LABEL",
    "VERSION",
    "Parsed",
    "nonce_for",
    "pack_header",
    "parse",
]

MAGIC: Final = b"SKSL"
VERSION: Final = 1
KIND_DATA: Final = 0x01
KIND_KEY: Final = 0x02
FLAG_KEYBLOCK: Final = 0x01
MAX_KEYEXPR: Final = 1024
MAX_CTYPE: Final = 255
MAX_RECIPIENTS: Final = 64
SIG_LABEL: Final = b"skyseal/v1/signature\x00"
ZERO_NONCE: Final = bytes(12)
COMMIT_LEN: Final = 32
"""The key commitment: the start of an encrypted DATA body, the whole body of a
stream-authenticated suite's KEY envelope (spec §5)."""

# magic, version, suite, kind, flags, sender_id, epoch, seq, timestamp, key_id,
# nonce, keyexpr_len, ctype_len, rcpt_count, reserved
_FIXED: Final = struct.Struct(">4sBBBB16sQQQI12sHBBH")
FIXED_LEN: Final = _FIXED.size  # 70
_U32: Final = struct.Struct(">I")
_NONCE: Final = struct.Struct(">IQ")
_WILDCARDS: Final = frozenset(b"*$?#")
_CONTROL: Final = frozenset(range(0x20)) | {0x7F}


def nonce_for(key_id: int, seq: int) -> bytes:
    """The AES-GCM nonce of a DATA envelope: ``key_id (4) ‖ seq (8)``."""
    return _NONCE.pack(key_id, seq)


@dataclass(slots=True)
class Parsed:
    """A structurally valid envelope; nothing in it has been authenticated yet.

    Not frozen: a frozen dataclass costs several µs per envelope to build, and
    this object never leaves the receive path.
    """

    suite: Suite
    kind: int
    flags: int
    sender_id: bytes
    epoch: int
    seq: int
    timestamp: int
    key_id: int
    nonce: bytes
    keyexpr: bytes
    ctype: bytes
    rcpt_start: int
    rcpt_count: int
    keyblock_start: int  # -1 without a key block
    aad_end: int  # also the start of the body
    body_len: int
    sig_start: int  # the trailer: the signature, or a stream DATA envelope's MACs


def pack_header(
    *,
    suite: Suite,
    kind: int,
    flags: int,
    sender_id: bytes,
    epoch: int,
    seq: int,
    timestamp: int,
    key_id: int,
    nonce: bytes,
    keyexpr: bytes,
    ctype: bytes,
    recipients: bytes,
    rcpt_count: int,
    keyblock: bytes,
    body_len: int,
) -> bytes:
    """The associated data of an envelope: everything before the body."""
    fixed = _FIXED.pack(
        MAGIC, VERSION, suite.id, kind, flags, sender_id, epoch, seq, timestamp, key_id, nonce,
        len(keyexpr), len(ctype), rcpt_count, 0,
    )
    return b"".join((fixed, keyexpr, ctype, recipients, keyblock, _U32.pack(body_len)))


def _malformed() -> Rejected:
    return Rejected(Reason.MALFORMED)


@functools.lru_cache(maxsize=1024)
def keyexpr_is_valid(raw: bytes) -> bool:
    """True when ``raw`` is a concrete Zenoh key expression envelope v1 may name: 1 to
    1024 bytes of UTF-8, no wildcard (``*``, ``$``, ``?``, ``#``), no control character
    (NUL and the other C0 codes, DEL), no empty chunk (no leading or trailing ``/``, no
    ``//``): Zenoh's canonical form of a key. Cached: a receiver asks for every sample,
    of the few key expressions its routes carry."""
    if not raw or len(raw) > MAX_KEYEXPR or not _WILDCARDS.isdisjoint(raw) \
            or not _CONTROL.isdisjoint(raw) or raw[:1] == b"/" or raw[-1:] == b"/" \
            or b"//" in raw:
        return False
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def ctype_is_valid(raw: bytes) -> bool:
    """True when ``raw`` is printable ASCII (0x20-0x7E)."""
    return raw.isascii() and raw.decode("ascii").isprintable()


def parse(data: bytes | memoryview, suites: dict[int, Suite]) -> Parsed:
    """Parse the structure of ``data`` (the caller checked its total size).

    Args:
        data: the whole envelope.
        suites: the suites this receiver accepts, by id (unknown and not accepted
            are the same rejection).

    Returns:
        The parsed header and the offsets of the variable parts.

    Raises:
        Rejected: MALFORMED, UNSUPPORTED_VERSION or UNSUPPORTED_SUITE.
    """
    n = len(data)
    if n < FIXED_LEN:
        raise _malformed()
    (magic, version, suite_id, kind, flags, sid, epoch, seq, ts, key_id, nonce,
     klen, tlen, rcount, reserved) = _FIXED.unpack_from(data, 0)
    if magic != MAGIC:
        raise _malformed()
    if version != VERSION:
        raise Rejected(Reason.UNSUPPORTED_VERSION)
    suite = suites.get(suite_id)
    if suite is None:
        raise Rejected(Reason.UNSUPPORTED_SUITE)
    if (
        reserved
        or flags & ~FLAG_KEYBLOCK
        or kind not in (KIND_DATA, KIND_KEY)
        or seq == 0
        or klen == 0
        or klen > MAX_KEYEXPR
        or rcount > MAX_RECIPIENTS
    ):
        raise _malformed()
    has_keyblock = flags & FLAG_KEYBLOCK
    if suite.encrypted:
        if rcount == 0 or key_id == 0 or nonce != _NONCE.pack(key_id, seq):
            raise _malformed()
        if kind == KIND_KEY and not has_keyblock:
            raise _malformed()
        if suite.stream and kind == KIND_DATA and has_keyblock:
            raise _malformed()  # unsigned: a key block here would be nobody's word
    elif rcount or key_id or flags or kind != KIND_DATA or nonce != ZERO_NONCE:
        raise _malformed()
    off = FIXED_LEN
    keyexpr = bytes(data[off : off + klen])
    off += klen
    ctype = bytes(data[off : off + tlen])
    off += tlen
    rcpt_start = off
    off += 8 * rcount
    keyblock_start = -1
    if has_keyblock:
        keyblock_start = off
        off += suite.wrap_len * rcount
    if off + 4 > n:
        raise _malformed()
    (body_len,) = _U32.unpack_from(data, off)
    off += 4
    aad_end = off
    stream_data = suite.stream and kind == KIND_DATA
    # the trailer: the signature, or (stream DATA) one MAC per recipient when there are two
    # or more, and nothing for one recipient
    trailer = (MAC_LEN * rcount if rcount > 1 else 0) if stream_data else suite.sig_len
    if off + body_len + trailer != n:
        raise _malformed()
    if stream_data:
        if body_len < 16:  # GCM tag
            raise _malformed()
    elif suite.encrypted and kind == KIND_DATA and body_len < 48:  # key commitment + GCM tag
        raise _malformed()
    if kind == KIND_KEY and body_len != (COMMIT_LEN if suite.stream else 0):
        raise _malformed()
    if rcount > 1:
        prev = b""
        for i in range(rcount):
            rid = bytes(data[rcpt_start + 8 * i : rcpt_start + 8 * i + 8])
            if rid <= prev:
                raise _malformed()
            prev = rid
    # positional: this runs once per envelope and keyword passing costs measurably
    return Parsed(suite, kind, flags, sid, epoch, seq, ts, key_id, nonce, keyexpr, ctype,
                  rcpt_start, rcount, keyblock_start, aad_end, body_len, aad_end + body_len)
