"""Errors of :mod:`skyseal.flight`.

::

    SkysealError
    ├── DdsConfinementError        DDS cannot be kept on this host, or a participant
    │                              is not: it must not run
    └── MavlinkError               a MAVLink link could not do what was asked
        ├── MavlinkConfigError     a URL, key or option refused (also ValueError)
        └── NoAckError             no COMMAND_ACK after every retransmission

A command the autopilot refuses (DENIED, UNSUPPORTED, ...) is a result
(``MavResult``), not an error. Frames a peer sends that fail signing are counted
and dropped by the face or sink, never raised.
"""

from __future__ import annotations

from skyseal.errors import SkysealError

__all__ = ["DdsConfinementError", "MavlinkConfigError", "MavlinkError", "NoAckError"]


class DdsConfinementError(SkysealError):
    """DDS cannot be confined to this host, or a participant is not: it must not run."""


class MavlinkError(SkysealError):
    """A MAVLink link could not do what was asked."""


class MavlinkConfigError(ValueError, MavlinkError):
    """A URL, key or option the MAVLink face or sink does not accept (caller misuse)."""


class NoAckError(MavlinkError):
    """No COMMAND_ACK for a command arrived in time (after every retransmission)."""
