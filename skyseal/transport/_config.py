"""Session configuration: an explicit object, from a dict or a TOML file.

Secure defaults for a link nobody trusts: multicast scouting off (peers are
named, not discovered), no endpoint unless given. Anything Zenoh offers that
this object does not model can be passed through ``zenoh`` as raw
``{"path/to/key": value}`` overrides.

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

import json
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from skyseal.transport._zenoh import translating, zenoh
from skyseal.transport.errors import TransportConfigError

__all__ = ["Mode", "SessionConfig", "TlsConfig"]

Mode = Literal["peer", "client", "router"]
_MODES = ("peer", "client", "router")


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
    """

    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = True
    tls: TlsConfig | None = None
    zenoh: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise TransportConfigError(
                f"mode must be one of {', '.join(_MODES)}, not {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if not isinstance(ep, str) or "/" not in ep:
                raise TransportConfigError(f"endpoint {ep!r} is not of the form proto/address")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise TransportConfigError("a client needs at least one connect endpoint")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base: Path | None = None) -> SessionConfig:
        """Build from a mapping (the TOML form of the module docstring).

        Raises:
            TransportConfigError: an unknown key or a value of the wrong type.
        """
        known = {"mode", "listen", "connect", "multicast_scouting", "gossip", "tls", "zenoh"}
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
            multicast_scouting=bool(data.get("multicast_scouting", False)),
            gossip=bool(data.get("gossip", True)),
            tls=TlsConfig.from_dict(tls, base=base) if tls is not None else None,
            zenoh=dict(raw),
        )

    @classmethod
    def from_file(cls, path: str | Path) -> SessionConfig:
        """Read a TOML file; a ``[session]`` table is used when present.

        Raises:
            TransportConfigError: unreadable file, bad TOML or bad values (with the file name).
        """
        p = Path(path)
        try:
            doc = tomllib.loads(p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise TransportConfigError(f"{p}: cannot read: {exc.strerror}") from exc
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
            if self.tls is not None:
                conf.insert_json5("transport/link/tls", json.dumps(self.tls.zenoh_dict()))
            for key, value in self.zenoh.items():
                conf.insert_json5(key, json.dumps(value))
        return conf
