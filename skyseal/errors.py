"""The root of every exception skyseal raises.

Each subpackage draws its own short tree below this root in its ``errors.py``::

    SkysealError
    ├── skyseal.crypto.Rejected              a peer's bytes were refused (reason enum)
    ├── skyseal.crypto.EnvelopeValueError    caller misuse (also ValueError)
    ├── skyseal.crypto.KeyFormatError        unreadable key bytes (also ValueError)
    └── skyseal.keyring.KeyringError         keystore, certificate, policy problems
        └── ...                              (see skyseal.keyring.errors)
"""

from __future__ import annotations

__all__ = ["SkysealError"]


class SkysealError(Exception):
    """Base class of all skyseal exceptions."""
