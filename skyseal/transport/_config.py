"""Session configuration: an explicit object, from a dict or a TOML file.

Secure defaults for a link nobody trusts: multicast scouting and gossip off
(peers are named, not discovered or learned), no endpoint unless given.
Anything Zenoh offers that this object does not model can be passed through
``zenoh`` as raw ``{"path/to/key": value}`` overrides; a key Zenoh does not
know is an error naming it.

What weakens a session is refused unless ``allow_insecure`` is true, and then
listed by :meth:`SessionConfig.warnings` for the process to print at start-up
(:meth:`SessionConfig.weaknesses` says what they are):

- multicast scouting or gossip on (anyone on the network finds the session,
  or learns of peers through it);
- a listen or connect endpoint that is not TLS (``tls/``, ``quic/``) on an
  address other than loopback (the link is neither authenticated nor
  encrypted, and a listener takes links around the router's access control);
- raw overrides that turn on the admin space, scouting or gossip, name
  endpoints behind the checks above, turn off mutual TLS or name checks, turn
  off access control, or load plugins.

Plain TCP on loopback (``tcp/127.0.0.1``: the drone's own router, tests) is
allowed, and :meth:`SessionConfig.warnings` names it in one line.

TOML form (``[session]`` table, or the top level)::

    mode = "client"                       # peer | client | router
    connect = ["tls/127.0.0.1:7447"]
    listen = []
    [tls]
    root_ca = "pki/authority.pem"
    certificate = "pki/uav1.pem"
    private_key = "pki/uav1.key"
    [zenoh]                               # raw overrides, applied last
    "transport/shared_memory/enabled" = false
"""

from __future__ import annotations

import ipaddress
import json
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from skyseal.transport._zenoh import translating, zenoh
from skyseal.transport.errors import TransportConfigError, TransportError

__all__ = ["Mode", "SessionConfig", "TlsConfig", "endpoint_host", "is_loopback"]

Mode = Literal["peer", "client", "router"]
_MODES = ("peer", "client", "router")
_TLS_PROTOCOLS = ("tls", "quic")
"""Endpoint protocols whose links are authenticated and encrypted by TLS."""
_CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}
"""Zenoh's ``connect/retry`` for every session: after a lost link, retry after 100, 150,
225, then every 250 ms (docs/gateway.md §10, router restarts)."""
_ENABLING_OVERRIDES = ("adminspace", "scouting/multicast", "scouting/gossip", "plugins",
                       "plugins_loading")
"""Raw override prefixes that may only switch things *off* without ``allow_insecure``."""
_ENDPOINT_OVERRIDES = ("listen", "connect")
_TLS_WEAKENING = {"transport/link/tls/enable_mtls": False,
                  "transport/link/tls/verify_name_on_connect": False,
                  "access_control/enabled": False}
"""Raw overrides that weaken the session when set to the value given here."""


def endpoint_host(endpoint: str) -> tuple[str, str]:
    """``(protocol, host)`` of a Zenoh endpoint such as ``tcp/127.0.0.1:7447``.

    The host has no brackets (``tls/[::1]:7447`` gives ``::1``); metadata
    after ``?`` or ``#`` is ignored.
    """
    proto, _, rest = endpoint.partition("/")
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    if addr.startswith("["):
        host = addr[1:].partition("]")[0]
    else:
        host = addr.rpartition(":")[0] if ":" in addr else addr
    return proto, host


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or ``localhost``) stays on this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _endpoint_weakness(endpoint: str, role: str) -> str | None:
    proto, host = endpoint_host(endpoint)
    if proto in _TLS_PROTOCOLS or is_loopback(host):
        return None
    return f"{role} endpoint {endpoint} is {proto}/ without TLS on a non-loopback address"


def _override_weaknesses(key: str, value: object) -> list[str]:
    path = key.strip("/")
    out: list[str] = []
    if any(path == p or path.startswith(p + "/") for p in _ENABLING_OVERRIDES) \
            and value is not False and value != {"enabled": False}:
        out.append(f"raw override {key!r} = {json.dumps(value)} turns on "
                   f"{path.split('/')[0]}")
    if path in _TLS_WEAKENING and value == _TLS_WEAKENING[path]:
        out.append(f"raw override {key!r} = {json.dumps(value)} turns off {path}")
    # the endpoint lists (``listen/endpoints``, or the whole ``listen`` table) are checked;
    # other keys under them (``connect/retry``, timeouts) are tuning, not endpoints
    role = path.split("/")[0]
    if role in _ENDPOINT_OVERRIDES and (path in (role, f"{role}/endpoints")
                                        or path.startswith(f"{role}/endpoints/")):
        if path == role and isinstance(value, dict):
            value = value.get("endpoints", [])
        eps = value if isinstance(value, list) else [value] if isinstance(value, str) else None
        if eps is None or not all(isinstance(e, str) for e in eps):
            out.append(f"raw override {key!r} names endpoints skyseal cannot check "
                       f"(use {role} = [...] instead)")
        else:
            out.extend(w for e in eps if (w := _endpoint_weakness(e, role)) is not None)
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class TlsConfig:
    """TLS for every ``tls/`` endpoint; mutual TLS unless ``mtls`` is false.

    Attributes:
        root_ca: PEM of the CA that signed the peers' link certificates.
        certificate: this session's PEM certificate (listen and connect side).
        private_key: this session's PEM private key (0600; never in the repository).
        mtls: require and present client certificates.
        verify_name: check the server certificate's subjectAltName against the endpoint host.
    """

    root_ca: Path
    certificate: Path | None = None
    private_key: Path | None = None
    mtls: bool = True
    verify_name: bool = True

    def __post_init__(self) -> None:
        if (self.certificate is None) != (self.private_key is None):
            raise TransportConfigError("tls: certificate and private_key go together")
        if self.mtls and self.certificate is None:
            raise TransportConfigError("tls: mutual TLS needs a certificate and a private key")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base: Path | None = None) -> TlsConfig:
        """Build from a mapping; relative paths are taken relative to ``base``."""
        known = {"root_ca", "certificate", "private_key", "mtls", "verify_name"}
        unknown = set(data) - known
        if unknown:
            raise TransportConfigError(f"tls: unknown key {sorted(unknown)[0]!r}")
        if "root_ca" not in data:
            raise TransportConfigError("tls: root_ca is required")

        def path(key: str) -> Path | None:
            value = data.get(key)
            if value is None:
                return None
            p = Path(str(value))
            return p if p.is_absolute() or base is None else base / p

        root = path("root_ca")
        assert root is not None
        return cls(root_ca=root, certificate=path("certificate"),
                   private_key=path("private_key"), mtls=bool(data.get("mtls", True)),
                   verify_name=bool(data.get("verify_name", True)))

    def zenoh_dict(self) -> dict[str, object]:
        """The ``transport/link/tls`` subtree Zenoh 1.x expects."""
        out: dict[str, object] = {
            "root_ca_certificate": str(self.root_ca),
            "enable_mtls": self.mtls,
            "verify_name_on_connect": self.verify_name,
        }
        if self.certificate is not None and self.private_key is not None:
            out.update(listen_certificate=str(self.certificate),
                       listen_private_key=str(self.private_key),
                       connect_certificate=str(self.certificate),
                       connect_private_key=str(self.private_key))
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionConfig:
    """How to open one Zenoh session.

    Attributes:
        mode: ``peer``, ``client`` or ``router``.
        listen: endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``.
        connect: endpoints to connect to.
        multicast_scouting: discover peers by multicast (off: name them).
        gossip: let peers learn about each other through the ones they know.
        tls: TLS material for ``tls/`` endpoints.
        zenoh: raw overrides ``{"key/path": value}``, applied last.
        allow_insecure: accept what :meth:`weaknesses` lists instead of refusing it
            (the process then prints :meth:`warnings` at start-up).

    Raises:
        TransportConfigError: a bad value, a raw override key Zenoh does not know,
            or a weakness (module docstring) without ``allow_insecure``.
    """

    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False
    tls: TlsConfig | None = None
    zenoh: Mapping[str, object] = field(default_factory=dict)
    allow_insecure: bool = False

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise TransportConfigError(
                f"mode must be one of {', '.join(_MODES)}, not {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if not isinstance(ep, str) or "/" not in ep:
                raise TransportConfigError(f"endpoint {ep!r} is not of the form proto/address")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise TransportConfigError("a client needs at least one connect endpoint")
        for name in ("multicast_scouting", "gossip", "allow_insecure"):
            if not isinstance(getattr(self, name), bool):
                raise TransportConfigError(f"{name} must be true or false")
        _check_override_keys(self.zenoh)
        weak = self.weaknesses()
        if weak and not self.allow_insecure:
            raise TransportConfigError(
                f"{weak[0]}: this weakens the session; to accept it, set allow_insecure = "
                "true in a session TOML and pass it with --config FILE (it is then warned "
                "about at start-up)")

    def weaknesses(self) -> tuple[str, ...]:
        """What in this configuration weakens the session (module docstring), one line each."""
        out: list[str] = []
        if self.multicast_scouting:
            out.append("multicast scouting is on")
        if self.gossip:
            out.append("gossip is on")
        out.extend(w for ep in self.listen if (w := _endpoint_weakness(ep, "listen")))
        out.extend(w for ep in self.connect if (w := _endpoint_weakness(ep, "connect")))
        for key, value in self.zenoh.items():
            out.extend(_override_weaknesses(key, value))
        return tuple(out)

    def warnings(self) -> tuple[str, ...]:
        """Lines a process using this session prints at start-up (nothing if hardened).

        Every accepted weakness, and one line if any endpoint is plain (not TLS)
        on loopback: allowed, but the link has no mutual TLS.
        """
        out = list(self.weaknesses())
        plain = [ep for ep in (*self.listen, *self.connect)
                 if endpoint_host(ep)[0] not in _TLS_PROTOCOLS
                 and _endpoint_weakness(ep, "") is None]
        if plain:
            out.append(f"{', '.join(plain)}: no TLS, so no mutual authentication or router "
                       "access control by certificate (loopback only; see `skyseal keys "
                       "zenoh-config`)")
        return tuple(out)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base: Path | None = None) -> SessionConfig:
        """Build from a mapping (the TOML form of the module docstring).

        Raises:
            TransportConfigError: an unknown key or a value of the wrong type.
        """
        known = {"mode", "listen", "connect", "multicast_scouting", "gossip", "tls", "zenoh",
                 "allow_insecure"}
        unknown = set(data) - known
        if unknown:
            raise TransportConfigError(f"session: unknown key {sorted(unknown)[0]!r}")
        for key in ("listen", "connect"):
            if not isinstance(data.get(key, []), list | tuple):
                raise TransportConfigError(f"session: {key} must be a list of endpoints")
        raw = data.get("zenoh", {})
        if not isinstance(raw, Mapping):
            raise TransportConfigError("session: zenoh must be a table of overrides")
        tls = data.get("tls")
        return cls(
            mode=data.get("mode", "peer"),
            listen=tuple(data.get("listen", ())),
            connect=tuple(data.get("connect", ())),
            multicast_scouting=data.get("multicast_scouting", False),
            gossip=data.get("gossip", False),
            tls=TlsConfig.from_dict(tls, base=base) if tls is not None else None,
            zenoh=dict(raw),
            allow_insecure=data.get("allow_insecure", False),
        )

    @classmethod
    def from_file(cls, path: str | Path) -> SessionConfig:
        """Read a TOML file; a ``[session]`` table is used when present.

        Raises:
            TransportConfigError: unreadable file, bad TOML or bad values (with the file name).
        """
        from skyseal.keyring import KeystoreError  # noqa: PLC0415 - the file rule
        from skyseal.keyring._files import read_public  # noqa: PLC0415 - the file rule

        p = Path(path)
        try:  # a public file (docs/keystore.md §3): regular, no symlink, not g/o writable
            doc = tomllib.loads(read_public(p, what="session configuration").decode("utf-8"))
        except KeystoreError as exc:
            raise TransportConfigError(str(exc)) from None
        except UnicodeDecodeError:
            raise TransportConfigError(f"{p}: not UTF-8 text") from None
        except tomllib.TOMLDecodeError as exc:
            raise TransportConfigError(f"{p}: {exc}") from exc
        section = doc.get("session", doc)
        try:
            return cls.from_dict(section, base=p.parent)
        except TransportConfigError as exc:
            raise TransportConfigError(f"{p}: {exc}") from exc

    def to_zenoh(self) -> Any:
        """The equivalent ``zenoh.Config``.

        Raises:
            TransportConfigError: Zenoh refused a value.
        """
        with translating():
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(self.mode))
            conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
            conf.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
            # reconnect within 100-250 ms of a router's return (Zenoh's default retries
            # after 1 s, 2 s, 4 s: a router restart then outlasts PX4's 1 s COM_OF_LOSS_T)
            conf.insert_json5("connect/retry", json.dumps(_CONNECT_RETRY))
            if self.tls is not None:
                conf.insert_json5("transport/link/tls", json.dumps(self.tls.zenoh_dict()))
            for key, value in self.zenoh.items():
                conf.insert_json5(key, json.dumps(value))
        return conf


def _check_override_keys(overrides: Mapping[str, object]) -> None:
    """Every raw override names a key Zenoh knows, with a value it takes (one line otherwise)."""
    if not overrides:
        return
    probe = zenoh.Config()
    for key, value in overrides.items():
        if not isinstance(key, str) or not key:
            raise TransportConfigError(f"zenoh override key {key!r} must be a non-empty string")
        try:
            with translating():
                probe.insert_json5(key, json.dumps(value))
        except TransportError as exc:
            what = "unknown key" if "unknown key" in str(exc) else "a value Zenoh refuses"
            raise TransportConfigError(f"zenoh override {key!r}: {what}") from None
