"""The suite table of envelope v1 (docs/envelope-v1.md §3).

One row per suite id; every algorithm and every length follows from the row.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from skyseal.crypto.errors import EnvelopeValueError

__all__ = ["SUITES", "Family", "Suite", "suite_by_id", "suite_by_name"]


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
    sig_len: int
    wrap_len: int  # HPKE enc + 32-byte content key + 16-byte tag; 0 when not encrypted


_SIG_LEN = {Family.ED25519: 64, Family.P256: 64, Family.PQ: 3309}
_WRAP_LEN = {Family.ED25519: 32 + 48, Family.P256: 65 + 48, Family.PQ: 1120 + 48}


def _row(suite_id: int, family: Family, *, encrypted: bool) -> Suite:
    return Suite(
        id=suite_id,
        name=family.value if encrypted else f"{family.value}-signed",
        family=family,
        encrypted=encrypted,
        sig_len=_SIG_LEN[family],
        wrap_len=_WRAP_LEN[family] if encrypted else 0,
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
