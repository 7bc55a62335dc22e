"""Envelope v1: the sans-IO crypto core of skyseal.

Bytes in, objects out. Nothing here touches the network, the file system or
the clock: time and randomness are injected. The format is specified in
``docs/envelope-v1.md``.
"""

from skyseal.crypto._keys import (
    DecryptionKey,
    EncryptionKey,
    Random,
    SigningKey,
    VerifyKey,
    recipient_id,
    sender_id,
)
from skyseal.crypto._peer import (
    CHANGES,
    Authorizer,
    Changes,
    Peer,
    StaticTrust,
    TrustStore,
    allow_all,
    follows_changes,
)
from skyseal.crypto._stream import Clock, Opened, Receiver, Sender, envelope_overhead
from skyseal.crypto._suites import DEFAULT_SUITE, SUITES, Family, Suite, suite_by_id, suite_by_name
from skyseal.crypto.errors import EnvelopeValueError, KeyFormatError, Reason, Rejected

__all__ = [
    "CHANGES",
    "DEFAULT_SUITE",
    "SUITES",
    "Authorizer",
    "Changes",
    "Clock",
    "DecryptionKey",
    "EncryptionKey",
    "EnvelopeValueError",
    "Family",
    "KeyFormatError",
    "Opened",
    "Peer",
    "Random",
    "Reason",
    "Receiver",
    "Rejected",
    "Sender",
    "SigningKey",
    "StaticTrust",
    "Suite",
    "TrustStore",
    "VerifyKey",
    "allow_all",
    "envelope_overhead",
    "follows_changes",
    "recipient_id",
    "sender_id",
    "suite_by_id",
    "suite_by_name",
]
