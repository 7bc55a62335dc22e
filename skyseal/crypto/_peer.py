"""What a receiver knows about a sender, and the hooks it asks.

The crypto core does not parse certificates or policies: :mod:`skyseal.keyring`
turns those into :class:`Peer` values and answers :class:`TrustStore` and
:data:`Authorizer` calls. Look-ups happen per envelope, so a revocation or a
policy change takes effect on the next envelope.

A store or authorizer whose class sets ``follows_changes = True`` promises more:
its answers change only by a change of its state that bumps :data:`CHANGES`
once it is visible (never by time alone: a peer's validity is the caller's to
check). Then an answer found while ``CHANGES.count`` read ``n`` still stands
while it reads ``n``, and a receiver need not ask again for each envelope of a
stream (:meth:`~skyseal.crypto.Receiver.open_next`). Every store of
:mod:`skyseal.keyring`, :class:`StaticTrust` and :func:`allow_all` make it; a
subclass that answers otherwise must set it ``False``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Final, Protocol

from skyseal.crypto._keys import EncryptionKey, VerifyKey
from skyseal.crypto._suites import Family
from skyseal.crypto.errors import EnvelopeValueError

__all__ = ["CHANGES", "Authorizer", "Changes", "Peer", "StaticTrust", "TrustStore", "allow_all",
           "follows_changes"]


class Changes:
    """A count of the changes made to what the stores that follow it answer.

    ``count`` is read without a lock (an int attribute: one atomic read); a bump
    takes a lock, so no two bumps make one step. Bump after the change is visible:
    whoever read the count before it sees another count after it.
    """

    __slots__ = ("_lock", "count")

    def __init__(self) -> None:
        self.count = 0
        self._lock = threading.Lock()

    def bump(self) -> None:
        """Count a change (call once it is visible to every reader)."""
        with self._lock:
            self.count += 1


CHANGES: Final = Changes()
"""The process's one count: the stores of :mod:`skyseal.keyring` and :class:`StaticTrust`
bump it (see the module's text)."""


def follows_changes(store: object) -> bool:
    """Whether ``store`` (a trust store or an authorizer) changes its answers only with a
    bump of :data:`CHANGES` (its class, or itself, sets ``follows_changes = True``)."""
    return getattr(store, "follows_changes", False) is True


@dataclass(frozen=True, slots=True, kw_only=True)
class Peer:
    """A fleet member as a receiver sees it.

    Attributes:
        name: node name from its certificate.
        role: node role from its certificate (``gcs``, ``uav``, ...).
        verify_key: the node's signing public key; its sender id names the node.
        encryption_key: the node's HPKE public key, ``None`` for sign-only nodes.
        not_before_us: start of certificate validity, µs since the Unix epoch.
        not_after_us: end of certificate validity, µs since the Unix epoch.
        revoked: the authority revoked this node.
    """

    name: str
    role: str
    verify_key: VerifyKey
    encryption_key: EncryptionKey | None = None
    not_before_us: int = 0
    not_after_us: int = 2**63 - 1
    revoked: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.verify_key, VerifyKey):
            raise EnvelopeValueError("verify_key must be a VerifyKey")
        if self.encryption_key is not None and self.encryption_key.family != self.family:
            raise EnvelopeValueError("encryption key and signing key are of different families")

    @property
    def sender_id(self) -> bytes:
        """The 16-byte id envelopes carry for this node."""
        return self.verify_key.sender_id

    @property
    def family(self) -> Family:
        """The node's key family."""
        return self.verify_key.family


class TrustStore(Protocol):
    """Answers "who is this sender?"; ``None`` for a sender nobody vouches for."""

    def peer(self, sender_id: bytes, /) -> Peer | None:
        """The peer with this sender id, or ``None``."""


Authorizer = Callable[[Peer, str], bool]
"""``authorize(peer, keyexpr)``: may ``peer`` publish on the exact ``keyexpr``?"""


def allow_all(peer: Peer, keyexpr: str) -> bool:
    """An :data:`Authorizer` that grants everything (tests and the signed-only demo path)."""
    return True


allow_all.follows_changes = True  # type: ignore[attr-defined]  # a function's own attribute: mypy types none


class StaticTrust:
    """A fixed set of peers in memory: enough for tests and single-process tools."""

    __slots__ = ("_by_id",)
    follows_changes: Final = True  # add() bumps CHANGES

    def __init__(self, peers: Iterable[Peer] = ()) -> None:
        self._by_id: dict[bytes, Peer] = {}
        for p in peers:
            self.add(p)

    def add(self, peer: Peer) -> None:
        """Trust ``peer`` (replacing an entry with the same sender id)."""
        self._by_id[peer.sender_id] = peer
        CHANGES.bump()

    def peer(self, sender_id: bytes, /) -> Peer | None:
        """The peer with this sender id, or ``None``."""
        return self._by_id.get(bytes(sender_id))
