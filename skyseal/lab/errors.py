"""Errors of :mod:`skyseal.lab`.

::

    SkysealError
    └── LabError                   anything the harness refuses or cannot do
        └── LabValueError          caller misuse (also ValueError)
            └── ImpairmentValueError   a bad impairment value or proxy address
                                       (a non-loopback target, a loss of 1.5, ...)
"""

from __future__ import annotations

from skyseal.errors import SkysealError

__all__ = ["ImpairmentValueError", "LabError", "LabValueError"]


class LabError(SkysealError):
    """The harness could not do what was asked."""


class LabValueError(ValueError, LabError):
    """A value the caller gave the harness is not acceptable."""


class ImpairmentValueError(LabValueError):
    """An :class:`~skyseal.lab.Impairment` field or a proxy address was refused."""
