"""The root of every exception skyseal raises, and the whole tree below it.

Every class skyseal raises derives from :class:`SkysealError`; a class that is
also a builtin (``ValueError``) is caller misuse. Each package that raises has
a public ``errors`` module that draws its part in more words::

    SkysealError
    ├── skyseal.crypto.errors
    │   ├── Rejected                     anything a peer can cause on receive; one ``reason``
    │   ├── EnvelopeValueError           a bad argument (also ValueError)
    │   └── KeyFormatError               unloadable key bytes (also ValueError)
    ├── skyseal.keyring.errors
    │   └── KeyringError                 anything the keyring refuses
    │       ├── KeystoreError            an on-disk keystore problem
    │       │   ├── KeystoreNotFoundError
    │       │   ├── KeystoreExistsError
    │       │   ├── KeyPermissionError   a mode or file type breaks the file rule
    │       │   ├── PassphraseError
    │       │   ├── CorruptFileError
    │       │   └── ForeignFileError
    │       ├── CertificateError
    │       ├── IssueRefusedError
    │       ├── PolicyError
    │       ├── RevocationError
    │       ├── RollbackError
    │       ├── EnrollmentError
    │       └── KeyringValueError        caller misuse (also ValueError)
    │           └── KeyExprError         not a valid Zenoh key expression
    ├── skyseal.transport.errors
    │   └── TransportError               anything Zenoh refused, translated in one place
    │       ├── TransportConfigError     bad configuration (also ValueError)
    │       │   └── NoTrustSourceError   a node that would not learn revocations
    │       ├── ConnectError
    │       ├── ClosedError
    │       ├── NoRecipientsError
    │       └── KeyServiceError          a key-service exchange failed
    │           ├── NoReplyError
    │           ├── PinMismatchError
    │           ├── BadReplyError
    │           └── EnrollmentRefusedError   (defined in ``transport._ksproto``)
    ├── skyseal.bridge_ros2.errors
    │   ├── GatewayError                 the gateway could not start
    │   ├── GatewayConfigError           an unusable configuration (also ValueError;
    │   │                                ``field`` names the key at fault)
    │   └── MessageError                 a ROS message type or value (also ValueError)
    ├── skyseal.flight.errors
    │   ├── DdsConfinementError          DDS cannot be kept on this host
    │   └── MavlinkError                 a MAVLink link could not do what was asked
    │       ├── MavlinkConfigError       caller misuse (also ValueError)
    │       └── NoAckError               no COMMAND_ACK after every retransmission
    ├── skyseal.lab.errors
    │   └── LabError                     the harness could not do what was asked
    │       └── LabValueError            caller misuse (also ValueError)
    │           └── ImpairmentValueError
    └── skyseal.cli
        └── CliError                     a command's one-line failure (exit status 2)

Internal exceptions, caught where they are raised or marking a bug, are not
below the root: ``keyring._der.DerError`` (ValueError: bad DER, translated by
its callers), ``transport._ksproto.ProtocolError`` (ValueError: a refused
key-service message), ``transport._hold.HoldStateError`` (RuntimeError: a
missing transition, a bug), ``lab.fuzz._targets.InvariantViolation`` (what the
fuzz runner reports), ``cli._pubsub._Stop`` (ends a loop).
``tests/test_error_tree.py`` checks this drawing against the source.
"""

from __future__ import annotations

__all__ = ["SkysealError"]


class SkysealError(Exception):
    """Base class of all skyseal exceptions."""
