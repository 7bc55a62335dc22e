"""Small shared pieces: names and roles, time, durations, fingerprints."""

from __future__ import annotations

import datetime as dt
import hashlib
import re
from typing import Final

from skyseal.keyring.errors import KeyringValueError, RollbackError

__all__ = [
    "UTC",
    "fingerprint",
    "from_us",
    "parse_duration",
    "resolve_now",
    "to_us",
    "validate_name",
    "validate_role",
]

UTC: Final = dt.UTC
_EPOCH: Final = dt.datetime(1970, 1, 1, tzinfo=UTC)
_US: Final = dt.timedelta(microseconds=1)

# Names appear in key expressions (``fleet/<name>/...``), in file names and in
# certificate subjects: one safe chunk, no '/', no wildcard, no '$', no spaces.
_NAME_RE: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,62}\Z")


def _validate(kind: str, value: object) -> str:
    if not isinstance(value, str):
        raise KeyringValueError(f"a node {kind} must be a str, not {type(value).__name__}")
    if not _NAME_RE.match(value) or value.endswith("."):
        raise KeyringValueError(
            f"invalid node {kind} {value!r}: use 1-63 characters from A-Z a-z 0-9 _ . -, "
            "starting with a letter or digit"
        )
    return value


def validate_name(name: object) -> str:
    """Check a node or authority name; returns it.

    Raises:
        KeyringValueError: not 1-63 characters of ``[A-Za-z0-9_.-]`` starting alphanumeric.
    """
    return _validate("name", name)


def validate_role(role: object) -> str:
    """Check a node role (same alphabet as names); returns it.

    Raises:
        KeyringValueError: not a valid role.
    """
    return _validate("role", role)


def resolve_now(now: dt.datetime | None) -> dt.datetime:
    """``now`` itself (it must be timezone-aware), or the current UTC time.

    Raises:
        KeyringValueError: ``now`` is naive or not a datetime.
    """
    if now is None:
        return dt.datetime.now(UTC)
    if not isinstance(now, dt.datetime) or now.tzinfo is None:
        raise KeyringValueError("now must be a timezone-aware datetime")
    return now.astimezone(UTC)


def to_us(when: dt.datetime) -> int:
    """Microseconds since the Unix epoch of an aware datetime."""
    return (when - _EPOCH) // _US


def from_us(us: int) -> dt.datetime:
    """The aware UTC datetime of microseconds since the Unix epoch.

    Raises:
        ValueError: outside the years 1 to 9999 (a peer's or a file's number).
    """
    try:
        return _EPOCH + dt.timedelta(microseconds=us)
    except OverflowError:
        raise ValueError(f"timestamp {us} µs is out of range") from None


_DURATION_RE: Final = re.compile(r"(\d+)\s*([smhd]?)\Z")
_UNITS: Final = {"": 1, "s": 1, "m": 60, "h": 3600, "d": 86400}


def parse_duration(text: str) -> dt.timedelta:
    """``"90"``/``"90s"``, ``"10m"``, ``"2h"``, ``"7d"`` as a positive timedelta.

    Raises:
        KeyringValueError: not such a duration, or zero.
    """
    m = _DURATION_RE.match(text.strip().lower())
    if not m or int(m.group(1)) == 0:
        raise KeyringValueError(
            f"invalid duration {text!r}: use a positive number with s, m, h or d (e.g. 10m)"
        )
    return dt.timedelta(seconds=int(m.group(1)) * _UNITS[m.group(2)])


def fingerprint(der: bytes) -> str:
    """SHA-256 of DER bytes, lower-case hex (what ``openssl x509 -fingerprint -sha256`` shows)."""
    return hashlib.sha256(der).hexdigest()


def moves_forward(what: str, serial: int, digest: bytes,
                  current: tuple[int, bytes] | None) -> bool:
    """The one rule of every signed, serial-numbered document: never backwards.

    Args:
        what: the document's name and its serial's, for errors
            (``"policy serial"``, ``"revocation list number"``).
        serial: the offered document's serial.
        digest: the offered document's content digest.
        current: the current document's ``(serial, digest)``, or ``None``.

    Returns:
        ``True`` when the offer replaces the current one, ``False`` when it is it.

    Raises:
        RollbackError: an older serial, or the same serial with other content.
    """
    if current is None:
        return True
    cur_serial, cur_digest = current
    if serial < cur_serial:
        raise RollbackError(f"{what} {serial} is older than the current {cur_serial}")
    if serial == cur_serial:
        if digest == cur_digest:
            return False
        raise RollbackError(f"{what} {serial} conflicts with the current one "
                            "(same serial, different content)")
    return True
