"""Grants and the signed policy document.

A *grant* gives one node (by ``name``) or every node of a ``role`` the right to
publish and/or subscribe on Zenoh key expressions. A grant expression may use
the placeholder chunk ``${name}``, replaced by the name of the node asking:
``role = "uav"`` with ``publish = ["fleet/${name}/telemetry/**"]`` lets each
UAV publish only its own telemetry. Grants only ever allow; there is no deny.

The grants file is TOML (docs/keystore.md, "Grants file")::

    [[grant]]
    role = "gcs"
    publish = ["fleet/*/cmd/**"]
    subscribe = ["fleet/*/telemetry/**"]

The authority compiles it into a signed policy document (``policy.bin``)::

    offset size  field
         0    4  magic "SKSP"
         4    1  version 0x01 (anything else: refused)
         5    3  reserved, zero
         8    8  serial, big-endian, >= 1, strictly increasing per authority
        16    8  issued_at, µs since the Unix epoch, big-endian
        24   16  authority pin: SHA-256(authority certificate DER)[0:16]
        40    4  body length B, big-endian, at most 1 MiB
        44    B  body: canonical JSON (sorted keys, no spaces, ASCII) {"grants": [...]}
      44+B    S  signature by the authority key (S = 64, 64 or 3309 by family)

The signature is over ``"skyseal/v1/policy" ‖ 0x00 ‖ SHA-256(bytes 0 … 44+B)``.
A document is refused when its magic, version, reserved bytes, lengths, pin,
signature, body encoding (it must be exactly the canonical encoding of its
grants) or grants are wrong.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import struct
import threading
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from skyseal.crypto import CHANGES, Family, Peer, SigningKey, suite_by_name
from skyseal.keyring._certs import AuthorityCertificate
from skyseal.keyring._common import (
    from_us,
    moves_forward,
    resolve_now,
    to_us,
    validate_name,
    validate_role,
)
from skyseal.keyring._files import read_public
from skyseal.keyring._keyexpr import Chunks, _includes, _intersects, _split
from skyseal.keyring.errors import (
    KeyExprError,
    KeyringValueError,
    KeystoreError,
    KeystoreNotFoundError,
    PolicyError,
)

__all__ = [
    "NAME_PLACEHOLDER",
    "Grant",
    "Policy",
    "PolicyStore",
    "Subscribers",
    "parse_grants",
    "read_grants",
]

NAME_PLACEHOLDER: Final = "${name}"
"""A grant chunk replaced by the asking node's name."""

_MAGIC: Final = b"SKSP"
_VERSION: Final = 1
_HEADER: Final = struct.Struct(">4sB3sQQ16sI")
_LABEL: Final = b"skyseal/v1/policy\x00"
_MAX_BODY: Final = 1 << 20
_CACHE_MAX: Final = 4096
_GRANT_KEYS: Final = frozenset({"name", "role", "publish", "subscribe"})


def _pattern(expr: object) -> str:
    """Validate a grant expression (``${name}`` allowed as a whole chunk)."""
    if not isinstance(expr, str):
        raise KeyExprError(f"a grant key expression must be a str, not {type(expr).__name__}")
    chunks = expr.split("/")
    for chunk in chunks:
        if NAME_PLACEHOLDER in chunk and chunk != NAME_PLACEHOLDER:
            raise KeyExprError(f"{expr!r}: {NAME_PLACEHOLDER} must be a whole chunk")
    probe = "/".join("x" if c == NAME_PLACEHOLDER else c for c in chunks)
    try:
        _split(probe, wildcards=True)
    except KeyExprError as exc:
        raise KeyExprError(str(exc).replace(repr(probe), repr(expr))) from None
    return expr


@dataclass(frozen=True, slots=True, kw_only=True)
class Grant:
    """Publish/subscribe rights of one node (``name``) or of every node of a ``role``.

    Attributes:
        name: the node this grant is for (exactly one of ``name`` and ``role``).
        role: the role this grant is for.
        publish: key expressions the node(s) may publish on.
        subscribe: key expressions the node(s) may subscribe to.
    """

    name: str | None = None
    role: str | None = None
    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if (self.name is None) == (self.role is None):
            raise KeyringValueError("a grant names exactly one of 'name' and 'role'")
        if self.name is not None:
            validate_name(self.name)
        if self.role is not None:
            validate_role(self.role)
        for attr in ("publish", "subscribe"):
            value = getattr(self, attr)
            if not isinstance(value, tuple):
                raise KeyringValueError(f"grant {attr} must be a tuple of key expressions")
            for expr in value:
                _pattern(expr)
        if not self.publish and not self.subscribe:
            raise KeyringValueError(f"grant for {self.selector} allows nothing")

    @property
    def selector(self) -> str:
        """``name=<name>`` or ``role=<role>``, for messages."""
        return f"name={self.name}" if self.name is not None else f"role={self.role}"

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> Grant:
        """A grant from a TOML/JSON table.

        Raises:
            KeyringValueError: unknown keys, wrong types, bad names or expressions.
        """
        unknown = set(data) - _GRANT_KEYS
        if unknown:
            raise KeyringValueError(f"unknown grant key(s): {', '.join(sorted(unknown))}")
        lists: dict[str, tuple[str, ...]] = {}
        for attr in ("publish", "subscribe"):
            value = data.get(attr, [])
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise KeyringValueError(f"grant '{attr}' must be a list of strings")
            lists[attr] = tuple(value)
        name, role = data.get("name"), data.get("role")
        if name is not None and not isinstance(name, str):
            raise KeyringValueError("grant 'name' must be a string")
        if role is not None and not isinstance(role, str):
            raise KeyringValueError("grant 'role' must be a string")
        return cls(name=name, role=role, publish=lists["publish"], subscribe=lists["subscribe"])

    def to_dict(self) -> dict[str, object]:
        """The table form (what :meth:`from_dict` reads)."""
        out: dict[str, object] = {}
        if self.name is not None:
            out["name"] = self.name
        if self.role is not None:
            out["role"] = self.role
        out["publish"] = list(self.publish)
        out["subscribe"] = list(self.subscribe)
        return out


def parse_grants(text: str, *, source: str = "grants") -> tuple[Grant, ...]:
    """Grants from TOML text: a list of ``[[grant]]`` tables.

    Args:
        text: the TOML document.
        source: what to call it in error messages (usually the file name).

    Raises:
        PolicyError: invalid TOML, unknown top-level keys, or an invalid grant.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PolicyError(f"{source}: invalid TOML: {exc}") from None
    unknown = set(doc) - {"grant"}
    if unknown:
        raise PolicyError(f"{source}: unknown top-level key(s): {', '.join(sorted(unknown))}")
    tables = doc.get("grant", [])
    if not isinstance(tables, list):
        raise PolicyError(f"{source}: 'grant' must be an array of tables ([[grant]])")
    grants: list[Grant] = []
    for i, table in enumerate(tables, 1):
        if not isinstance(table, dict):
            raise PolicyError(f"{source}: grant #{i} is not a table")
        try:
            grants.append(Grant.from_dict(table))
        except KeyringValueError as exc:
            raise PolicyError(f"{source}: grant #{i}: {exc}") from None
    return tuple(grants)


def read_grants(path: str | Path) -> tuple[Grant, ...]:
    """Grants from a TOML file (see :func:`parse_grants`).

    Raises:
        PolicyError: unreadable file, invalid TOML or an invalid grant.
    """
    p = Path(path)
    try:  # a public file (docs/keystore.md §3): regular, no symlink, not g/o writable
        text = read_public(p, what="grants file").decode("utf-8")
    except KeystoreNotFoundError:
        raise PolicyError(f"{p}: cannot read grants file: no such file") from None
    except KeystoreError as exc:
        raise PolicyError(str(exc)) from None
    except UnicodeDecodeError:
        raise PolicyError(f"{p}: cannot read grants file: not UTF-8") from None
    return parse_grants(text, source=str(p))


def _body(grants: Sequence[Grant]) -> bytes:
    doc = {"grants": [g.to_dict() for g in grants]}
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


@dataclass(frozen=True, slots=True)
class _Compiled:
    pattern: Chunks
    templated: bool


def _compile(exprs: Iterable[str]) -> tuple[_Compiled, ...]:
    out = []
    for expr in exprs:
        chunks = tuple(expr.split("/"))
        out.append(_Compiled(chunks, NAME_PLACEHOLDER in chunks))
    return tuple(out)


def _bind(c: _Compiled, name: str) -> Chunks | None:
    if not c.templated:
        return c.pattern
    try:
        validate_name(name)  # a name is one safe chunk: never a wildcard, never '/'
    except KeyringValueError:
        return None
    return tuple(name if chunk == NAME_PLACEHOLDER else chunk for chunk in c.pattern)


@dataclass(frozen=True, slots=True, kw_only=True)
class Subscribers:
    """Who the policy lets subscribe to (part of) a key expression.

    Attributes:
        keyexpr: the key expression asked about.
        names: nodes granted by name.
        roles: roles every member of which is granted.
        role_templates: ``(role, expression)`` pairs with ``${name}``: a member of
            the role is granted when its own name fits (see :meth:`admits`).
    """

    keyexpr: str
    names: frozenset[str] = frozenset()
    roles: frozenset[str] = frozenset()
    role_templates: frozenset[tuple[str, str]] = frozenset()

    def admits(self, peer: Peer) -> bool:
        """Whether ``peer`` is one of these subscribers."""
        if peer.name in self.names or peer.role in self.roles:
            return True
        target = _split(self.keyexpr, wildcards=True)
        for role, expr in self.role_templates:
            if role != peer.role:
                continue
            bound = _bind(_Compiled(tuple(expr.split("/")), templated=True), peer.name)
            if bound is not None and _intersects(bound, target):
                return True
        return False


@dataclass(frozen=True, slots=True)
class _Rules:
    publish: tuple[_Compiled, ...] = ()
    subscribe: tuple[_Compiled, ...] = ()


def _index(grants: Sequence[Grant]) -> tuple[dict[str, _Rules], dict[str, _Rules]]:
    by_name: dict[str, _Rules] = {}
    by_role: dict[str, _Rules] = {}
    for g in grants:
        table, key = (by_name, g.name) if g.name is not None else (by_role, g.role)
        assert key is not None
        old = table.get(key, _Rules())
        table[key] = _Rules(
            old.publish + _compile(g.publish), old.subscribe + _compile(g.subscribe)
        )
    return by_name, by_role


class Policy:
    """A verified, signed set of grants: the answer to "may this node publish here?".

    Obtain one from :meth:`load` (verifies) or from
    :meth:`skyseal.keyring.Authority.sign_policy`. Immutable; answers are cached.
    """

    __slots__ = ("_by_name", "_by_role", "_cache", "_data", "authority_pin", "grants",
                 "issued_at", "serial")

    def __init__(self, *, data: bytes, serial: int, issued_at: dt.datetime,
                 authority_pin: bytes, grants: tuple[Grant, ...]) -> None:
        # Private: use load() or Authority.sign_policy().
        self._data = data
        self.serial = serial
        self.issued_at = issued_at
        self.authority_pin = authority_pin
        self.grants = grants
        self._by_name, self._by_role = _index(grants)
        self._cache: dict[tuple[str, str, str, str], bool] = {}

    # --- encoding -------------------------------------------------------------

    @classmethod
    def sign(cls, grants: Iterable[Grant], *, authority: AuthorityCertificate, key: SigningKey,
             serial: int, now: dt.datetime) -> Policy:
        """Encode and sign (used by :meth:`skyseal.keyring.Authority.sign_policy`).

        Raises:
            KeyringValueError: bad serial or grants, or a body over 1 MiB.
        """
        grants = tuple(grants)
        if not all(isinstance(g, Grant) for g in grants):
            raise KeyringValueError("grants must be Grant objects")
        if not isinstance(serial, int) or not 1 <= serial < 2**64:
            raise KeyringValueError("policy serial must be an integer from 1 to 2**64-1")
        body = _body(grants)
        if len(body) > _MAX_BODY:
            raise KeyringValueError("policy body exceeds 1 MiB")
        pin = bytes.fromhex(authority.pin)
        head = _HEADER.pack(_MAGIC, _VERSION, b"\0\0\0", serial, to_us(now), pin, len(body))
        signed = head + body
        signature = key.sign(_LABEL + hashlib.sha256(signed).digest())
        return cls(data=signed + signature, serial=serial, issued_at=from_us(to_us(now)),
                   authority_pin=pin, grants=grants)

    @classmethod
    def load(cls, data: bytes, *, authority: AuthorityCertificate) -> Policy:
        """Parse and verify a policy document.

        Raises:
            PolicyError: not a policy document, an unknown version, another
                authority's, a bad signature, or invalid grants.
        """
        data = bytes(data)
        if len(data) < _HEADER.size or data[:4] != _MAGIC:
            raise PolicyError("not a skyseal policy document")
        magic, version, reserved, serial, issued_us, pin, body_len = _HEADER.unpack_from(data)
        del magic
        if version != _VERSION:
            raise PolicyError(f"unsupported policy document version {version}")
        if reserved != b"\0\0\0" or serial == 0 or body_len > _MAX_BODY:
            raise PolicyError("malformed policy document header")
        if pin != bytes.fromhex(authority.pin):
            raise PolicyError(f"policy document was signed by another authority than "
                              f"{authority.name!r}")
        end = _HEADER.size + body_len
        sig_len = suite_by_name(authority.family.value).sig_len
        if len(data) != end + sig_len:
            raise PolicyError("malformed policy document (wrong length)")
        signed, signature = data[:end], data[end:]
        if not authority.verify_key.verify(signature, _LABEL + hashlib.sha256(signed).digest()):
            raise PolicyError("policy document signature is invalid")
        body = data[_HEADER.size:end]
        try:
            doc = json.loads(body.decode("ascii"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise PolicyError("malformed policy body") from None
        tables = doc.get("grants") if isinstance(doc, dict) and set(doc) == {"grants"} else None
        if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
            raise PolicyError("malformed policy body")
        try:
            grants = tuple(Grant.from_dict(t) for t in tables)
        except KeyringValueError as exc:
            raise PolicyError(f"invalid grant in policy body: {exc}") from None
        if _body(grants) != body:
            raise PolicyError("policy body is not in canonical form")
        try:
            issued_at = from_us(issued_us)
        except ValueError:
            raise PolicyError("policy document issue time is out of range") from None
        return cls(data=data, serial=serial, issued_at=issued_at, authority_pin=pin,
                   grants=grants)

    def to_bytes(self) -> bytes:
        """The signed document."""
        return self._data

    @property
    def digest(self) -> bytes:
        """SHA-256 of the signed document."""
        return hashlib.sha256(self._data).digest()

    # --- questions --------------------------------------------------------------

    def _rules(self, peer: Peer) -> tuple[_Rules, ...]:
        out = []
        if (r := self._by_name.get(peer.name)) is not None:
            out.append(r)
        if (r := self._by_role.get(peer.role)) is not None:
            out.append(r)
        return tuple(out)

    def _allowed(self, op: str, peer: Peer, keyexpr: str) -> bool:
        if not isinstance(peer, Peer):
            raise KeyringValueError("peer must be a skyseal.crypto.Peer")
        if peer.revoked:
            return False
        key = (op, peer.name, peer.role, keyexpr)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        target = _split(keyexpr, wildcards=True)
        answer = False
        for rules in self._rules(peer):
            for c in rules.publish if op == "pub" else rules.subscribe:
                bound = _bind(c, peer.name)
                if bound is not None and _includes(bound, target):
                    answer = True
                    break
            if answer:
                break
        if len(self._cache) >= _CACHE_MAX:
            self._cache.clear()
        self._cache[key] = answer
        return answer

    def may_publish(self, peer: Peer, keyexpr: str) -> bool:
        """Whether ``peer`` may publish on every key of ``keyexpr`` (usually one exact key).

        A revoked peer may do nothing.

        Raises:
            KeyExprError: ``keyexpr`` is not a valid key expression.
        """
        return self._allowed("pub", peer, keyexpr)

    def may_subscribe(self, peer: Peer, keyexpr: str) -> bool:
        """Whether ``peer`` may subscribe to ``keyexpr`` (a key or a wildcard expression).

        Raises:
            KeyExprError: ``keyexpr`` is not a valid key expression.
        """
        return self._allowed("sub", peer, keyexpr)

    def subscribers_of(self, keyexpr: str) -> Subscribers:
        """Names and roles that may subscribe to some key of ``keyexpr``: the recipients.

        Raises:
            KeyExprError: ``keyexpr`` is not a valid key expression.
        """
        target = _split(keyexpr, wildcards=True)
        names: set[str] = set()
        roles: set[str] = set()
        templates: set[tuple[str, str]] = set()
        for name, rules in self._by_name.items():
            for c in rules.subscribe:
                bound = _bind(c, name)
                if bound is not None and _intersects(bound, target):
                    names.add(name)
                    break
        for role, rules in self._by_role.items():
            for c in rules.subscribe:
                if c.templated:
                    templates.add((role, "/".join(c.pattern)))
                elif _intersects(c.pattern, target):
                    roles.add(role)
                    break
        templates = {t for t in templates if t[0] not in roles}
        return Subscribers(keyexpr=keyexpr, names=frozenset(names), roles=frozenset(roles),
                           role_templates=frozenset(templates))

    def recipients(self, keyexpr: str, peers: Iterable[Peer], *,
                   now: dt.datetime | None = None, now_us: int | None = None,
                   family: Family | None = None) -> tuple[Peer, ...]:
        """The peers that should receive what is published on ``keyexpr``.

        The one recipient filter of skyseal (a secure publisher resolves its
        recipients here). Keeps peers the policy lets subscribe, that are not
        revoked, have an encryption key (of ``family``, when given) and, when
        ``now`` or ``now_us`` (µs since the Unix epoch) is given, are valid
        then; one peer per recipient id (the first), sorted by recipient id,
        as envelopes list them.

        Raises:
            KeyExprError: ``keyexpr`` is not a valid key expression.
        """
        subs = self.subscribers_of(keyexpr)
        if now_us is None and now is not None:
            now_us = to_us(resolve_now(now))
        by_id: dict[bytes, Peer] = {}
        for p in peers:
            key = p.encryption_key
            if p.revoked or key is None or (family is not None and key.family is not family):
                continue
            if now_us is not None and not p.not_before_us <= now_us <= p.not_after_us:
                continue
            if subs.admits(p):
                by_id.setdefault(key.rcpt_id, p)
        return tuple(by_id[k] for k in sorted(by_id))

    def __repr__(self) -> str:
        return f"Policy(serial={self.serial}, grants={len(self.grants)})"


class PolicyStore:
    """The current policy of one authority; only ever moves forward.

    Reads take no lock and see either the old or the new policy; updates are
    serialised, and each bumps :data:`skyseal.crypto.CHANGES`.
    """

    __slots__ = ("_authority", "_current", "_lock")
    follows_changes: Final = True  # update() bumps CHANGES

    def __init__(self, authority: AuthorityCertificate, current: Policy | None = None) -> None:
        """Hold policies of ``authority``, starting from ``current``.

        Raises:
            PolicyError: ``current`` belongs to another authority.
        """
        self._authority = authority
        self._lock = threading.Lock()
        self._current: Policy | None = None
        if current is not None:
            self.update(current)

    @property
    def authority(self) -> AuthorityCertificate:
        """Whose policies this store holds."""
        return self._authority

    @property
    def current(self) -> Policy | None:
        """The newest accepted policy, or ``None`` (then nothing is allowed)."""
        return self._current

    def update(self, policy: Policy | bytes) -> bool:
        """Offer a policy (an object or document bytes, verified here).

        Returns:
            ``True`` when it replaced the current policy, ``False`` when it is the
            current policy again.

        Raises:
            PolicyError: not a valid policy of this store's authority.
            RollbackError: an older serial, or the same serial with other content.
        """
        if not isinstance(policy, Policy):
            policy = Policy.load(policy, authority=self._authority)
        elif policy.authority_pin != bytes.fromhex(self._authority.pin):
            raise PolicyError("policy belongs to another authority")
        with self._lock:
            current = self._current
            if not moves_forward("policy serial", policy.serial, policy.digest,
                                 None if current is None else (current.serial, current.digest)):
                return False
            self._current = policy
        CHANGES.bump()
        return True
