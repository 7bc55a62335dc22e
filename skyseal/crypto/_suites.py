"""The suite table of envelope v1 (docs/envelope-v1.md §3).

One row per suite id; every algorithm and every length follows from the row.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final

from skyseal.crypto.errors import EnvelopeValueError

__all__ = ["MAC_LEN", "SUITES", "Family", "Suite", "suite_by_id", "suite_by_name"]


class Family(enum.StrEnum):
    """Key family: which signature and which HPKE KEM a node's keys use."""

    ED25519 = "ed25519"
    P256 = "p256"
    PQ = "pq"


@dataclass(frozen=True, slots=True, kw_only=True)
class Suite:
    """One row of the suite table."""

    id: int
    name: str
    family: Family
    encrypted: bool
    sig_len: int  # of every envelope, or (stream-authenticated suites) of KEY envelopes only
    wrap_len: int  # HPKE enc + the wrapped key material + 16-byte tag; 0 when not encrypted
    stream: bool = False
    """Stream-authenticated (spec §3.3): a signed KEY envelope announces the stream key; DATA
    envelopes carry no signature, only AES-256-GCM under it (and, with two or more
    recipients, one receiver-specific MAC each)."""


_SIG_LEN = {Family.ED25519: 64, Family.P256: 64, Family.PQ: 3309}
_ENC_LEN = {Family.ED25519: 32, Family.P256: 65, Family.PQ: 1120}  # HPKE enc
MAC_LEN: Final = 16
"""Bytes of one receiver-specific MAC of a stream-authenticated DATA envelope."""


def _row(suite_id: int, family: Family, *, encrypted: bool, stream: bool = False) -> Suite:
    # the wrap carries the 32-byte content key, and for stream suites the recipient's
    # 32-byte MAC key after it; + the HPKE AEAD tag
    wrapped = 64 if stream else 32
    suffix = "-stream" if stream else "" if encrypted else "-signed"
    return Suite(
        id=suite_id,
        name=family.value + suffix,
        family=family,
        encrypted=encrypted,
        sig_len=_SIG_LEN[family],
        wrap_len=_ENC_LEN[family] + wrapped + 16 if encrypted else 0,
        stream=stream,
    )


SUITES: dict[int, Suite] = {
    s.id: s
    for s in (
        _row(0x01, Family.ED25519, encrypted=True),
        _row(0x02, Family.P256, encrypted=True),
        _row(0x03, Family.PQ, encrypted=True),
        _row(0x41, Family.ED25519, encrypted=False),
        _row(0x42, Family.P256, encrypted=False),
        _row(0x43, Family.PQ, encrypted=False),
        _row(0x81, Family.ED25519, encrypted=True, stream=True),
        _row(0x82, Family.P256, encrypted=True, stream=True),
        _row(0x83, Family.PQ, encrypted=True, stream=True),
    )
}
_BY_NAME = {s.name: s for s in SUITES.values()}

DEFAULT_SUITE = SUITES[0x01]


def suite_by_id(suite_id: int) -> Suite | None:
    """The suite with this wire id, or ``None`` when there is none."""
    return SUITES.get(suite_id)


def suite_by_name(name: str) -> Suite:
    """The suite called ``name`` (``"ed25519"``, ``"pq-signed"``, ...).

    Raises:
        EnvelopeValueError: no suite has that name.
    """
    try:
        return _BY_NAME[name]
    except KeyError:
        known = ", ".join(sorted(_BY_NAME))
        raise EnvelopeValueError(f"unknown suite {name!r}; known suites: {known}") from None
