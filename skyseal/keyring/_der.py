"""The few DER constructs skyseal's private X.509 extension needs.

``SkysealNode ::= SEQUENCE { version INTEGER (1), role UTF8String,
family UTF8String, encryptionKey OCTET STRING }`` is all there is, so a
thirty-line strict encoder/decoder is simpler to audit than an ASN.1 library.
Decoding accepts exactly the DER encoding (definite, minimal lengths) and
nothing else.
"""

from __future__ import annotations

from typing import Final

__all__ = ["DerError", "decode_node_info", "encode_node_info"]

_SEQUENCE: Final = 0x30
_INTEGER: Final = 0x02
_UTF8STRING: Final = 0x0C
_OCTET_STRING: Final = 0x04
NODE_INFO_VERSION: Final = 1


class DerError(ValueError):
    """Internal: bytes are not the expected DER; callers translate it."""


def _tlv(tag: int, content: bytes) -> bytes:
    n = len(content)
    if n < 0x80:
        head = bytes([n])
    else:
        raw = n.to_bytes((n.bit_length() + 7) // 8, "big")
        head = bytes([0x80 | len(raw)]) + raw
    return bytes([tag]) + head + content


def _read(data: bytes, pos: int, tag: int) -> tuple[bytes, int]:
    if pos + 2 > len(data) or data[pos] != tag:
        raise DerError("unexpected tag")
    first = data[pos + 1]
    pos += 2
    if first < 0x80:
        n = first
    else:
        k = first & 0x7F
        if k == 0 or k > 4 or pos + k > len(data) or data[pos] == 0:
            raise DerError("bad length")
        n = int.from_bytes(data[pos : pos + k], "big")
        if n < 0x80:
            raise DerError("non-minimal length")
        pos += k
    if pos + n > len(data):
        raise DerError("truncated")
    return data[pos : pos + n], pos + n


def encode_node_info(*, role: str, family: str, encryption_key: bytes) -> bytes:
    """DER of ``SkysealNode``."""
    body = (
        _tlv(_INTEGER, bytes([NODE_INFO_VERSION]))
        + _tlv(_UTF8STRING, role.encode())
        + _tlv(_UTF8STRING, family.encode())
        + _tlv(_OCTET_STRING, encryption_key)
    )
    return _tlv(_SEQUENCE, body)


def decode_node_info(data: bytes) -> tuple[str, str, bytes]:
    """``(role, family, encryption_key)`` from the DER of ``SkysealNode``.

    Raises:
        DerError: not exactly that DER, or an unknown version.
    """
    body, end = _read(data, 0, _SEQUENCE)
    if end != len(data):
        raise DerError("trailing bytes")
    version, pos = _read(body, 0, _INTEGER)
    if version != bytes([NODE_INFO_VERSION]):
        raise DerError("unknown version")
    role, pos = _read(body, pos, _UTF8STRING)
    family, pos = _read(body, pos, _UTF8STRING)
    key, pos = _read(body, pos, _OCTET_STRING)
    if pos != len(body):
        raise DerError("trailing bytes")
    try:
        return role.decode(), family.decode(), key
    except UnicodeDecodeError as exc:
        raise DerError("not UTF-8") from exc
