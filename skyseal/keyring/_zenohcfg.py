"""Hop-by-hop hardening: Zenoh mTLS material and router access control from the policy.

Defence in depth only: the signed and encrypted envelopes stay the protection
(the threat model lets the attacker control a router). What this adds is that
a router configured from the fleet's policy refuses links from anyone without
a link certificate of the fleet authority, and drops, at the first hop,
samples that the policy would have the receiver reject anyway.

Generated file set (docs/zenoh-hardening.md)::

    <out>/
      authority.pem        the fleet authority certificate: the TLS root of every link
      <router>.pem/.key    the router's link certificate (serverAuth+clientAuth, SAN) and key
      router.json5         Zenoh router config: TLS/QUIC listeners, mTLS, access_control
      <node>.pem/.key      each node's link certificate (clientAuth) and key (0600, O_EXCL)
      <node>.json5         Zenoh client config of the node
      <node>.toml          the same as a skyseal SessionConfig (SessionConfig.from_file)

Endpoints are ``tls/HOST:PORT`` (TLS over TCP) or ``quic/HOST:PORT`` (QUIC,
for the wireless hop: UDP-based, reliable streams, no TCP head-of-line
blocking across streams, connection migration). Zenoh 1.x configures both
from the one ``transport/link/tls`` section (root CA, listen and connect
certificate and key, ``enable_mtls``, ``verify_name_on_connect``,
``close_link_on_expiration``), so one certificate set serves both, and the
router's access control sees the same certificate CN on either link.

Link keys are not envelope identity keys. The TLS key sits in a file Zenoh
reads unencrypted and signs handshakes with; an envelope signing key may be
ML-DSA (which rustls cannot use) and may be passphrase-protected. Keeping them
apart means a leaked link key lets an attacker onto the router as that node
(then limited to the node's grants) but never lets them sign an envelope. Link
certificates deliberately carry no ``SkysealNode`` extension, so one can never
be parsed as an envelope :class:`~skyseal.keyring.NodeCertificate`.

Access control (``access_control`` of ``router.json5``), one subject per node
keyed by its certificate CN, rules derived from the grants with ``${name}``
expanded per node. What Zenoh checks (tested, zenoh 1.10): a rule *includes*
the key expression of the message (no wildcard matches a chunk that starts with
``@``: ``**`` does not include ``@skyseal/alerts/uav1``); within one subject a
deny wins; across the subjects a link matches, any allow wins.

- publish on P: ``put`` ingress on P, and ``declare_subscriber`` egress on P
  plus every subscribe expression of the policy that intersects P (a client
  with a declared publisher sends only where the router has told it of a
  matching subscriber);
- subscribe on S: ``declare_subscriber`` ingress and ``put`` egress on S;
- key recovery ``@skyseal/key/**`` (answers wrapped for the stream's
  recipients): ``put``, ``declare_subscriber``, ``query``, ``reply``,
  ``declare_queryable``, ingress and egress, for every node. A querier needs
  ``query`` ingress and ``reply`` egress; a queryable needs
  ``declare_queryable`` ingress, ``query`` egress and ``reply`` ingress;
- the key service ``@skyseal/ks/**``: every node may ask (``query`` ingress,
  ``reply`` egress) and follow the updates (``declare_subscriber`` both ways
  and ``put`` egress on ``@skyseal/ks/updates/**``); only the key service's
  links (``key_services=``, default: the nodes of role ``keyservice``) may
  serve there (``declare_queryable`` and ``reply`` ingress, ``query`` egress)
  and put updates (``put`` ingress on ``@skyseal/ks/updates/**``). So no
  insider can flood the CRL channel or answer, or even see, an enrollment
  query. ``delete`` is allowed to nobody;
- epoch KEM documents ``@skyseal/kem/**`` (docs/envelope-v1.md §5.1): every node
  follows and asks (``declare_subscriber`` both ways, ``query`` both ways,
  ``reply`` and ``put`` egress); each node puts and serves only its own
  ``@skyseal/kem/<name>`` (``put``, ``declare_queryable``, ``reply`` ingress);
- alerts ``@skyseal/alerts/**`` and metrics ``@skyseal/metrics/**`` are not
  shared: like any key, only the grants open them (a node's own with a
  publish grant such as ``@skyseal/alerts/${name}/**``, everyone's to a role
  with a subscribe grant such as ``@skyseal/alerts/**``). They say why probes
  were rejected, so a node without such a grant must not read them.

With ``default_deny`` that whitelist is all there is. Otherwise the default
permission is allow and each node gets a deny of ``put``/``delete`` ingress on
every publish expression of the policy that none of its own publish grants
intersects, a deny of ``put`` egress on alerts and metrics unless a subscribe
grant of its intersects them, and, unless it is the key service, a deny of
``put``/``delete``/``declare_queryable``/``reply`` ingress and ``query``
egress on ``@skyseal/ks/**``; an empty catch-all subject denies all of them to
any link that is not a listed node. Zenoh checks a deny by inclusion, so a
*wildcard* put (``fleet/**``, ``@skyseal/**``) passes an ingress deny: only
``default_deny`` stops it.

Pure: no Zenoh import (the keyring must not import Zenoh); :func:`write_zenoh_configs`
writes files through the keystore's primitives (private keys 0600, O_EXCL).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Literal

from cryptography import x509
from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from skyseal.crypto import Family
from skyseal.keyring._authority import Authority
from skyseal.keyring._certs import AuthorityCertificate, hash_for
from skyseal.keyring._common import resolve_now, validate_name, validate_role
from skyseal.keyring._files import PRIVATE_MODE, ensure_dir, write_new
from skyseal.keyring._keyexpr import _includes, _intersects, _split, canonize
from skyseal.keyring._policy import NAME_PLACEHOLDER, Grant
from skyseal.keyring.errors import (
    CertificateError,
    KeyringValueError,
    KeystoreExistsError,
)

__all__ = [
    "DEFAULT_LINK_VALIDITY",
    "KEY_SERVICE_KEYEXPR",
    "KEY_SERVICE_ROLE",
    "KEY_SERVICE_UPDATES",
    "SKYSEAL_KEYEXPRS",
    "SKYSEAL_MESSAGES",
    "Endpoint",
    "LinkKeyType",
    "LinkNode",
    "LinkRequest",
    "ZenohConfigSet",
    "access_control",
    "client_config",
    "issue_link_certificate",
    "new_link_key",
    "parse_endpoint",
    "router_config",
    "write_zenoh_configs",
]

DEFAULT_LINK_VALIDITY: Final = dt.timedelta(days=365)
SKYSEAL_KEYEXPRS: Final = ("@skyseal/key/**",)
"""skyseal's shared key space: key recovery (not the key service's, which only its own
identity serves, nor alerts or metrics, which only the grants open)."""
SKYSEAL_MESSAGES: Final = ("put", "declare_subscriber", "query", "reply", "declare_queryable")
"""What every node may do in :data:`SKYSEAL_KEYEXPRS` (both flows)."""
KEY_SERVICE_KEYEXPR: Final = "@skyseal/ks/**"
"""Every key of the key service (``skyseal.transport._ksproto.KE_PREFIX``)."""
KEY_SERVICE_UPDATES: Final = "@skyseal/ks/updates/**"
"""The key service's publications: CRL, policy, certificates."""
KEM_KEYEXPR: Final = "@skyseal/kem/**"
"""Every node's signed epoch KEM documents (``skyseal.transport._kem.KEM_PREFIX``): each
node puts and serves only its own ``@skyseal/kem/<name>``, every node may follow all."""
KEY_SERVICE_ROLE: Final = "keyservice"
"""The role whose links are the key service's, unless ``key_services=`` names them."""
_SEALED_INFRA: Final = ("@skyseal/alerts/**", "@skyseal/metrics/**")
RESERVED_NAMES: Final = frozenset({"authority", "router"})
"""Node names whose files would collide with the generated ``authority.pem``/``router.json5``."""

LinkKeyType = Literal["p256", "ed25519"]
_KEY_TYPES: Final = ("p256", "ed25519")
_BACKDATE: Final = dt.timedelta(minutes=5)
_HEADER: Final = "// generated by `skyseal keys zenoh-config`; regenerate rather than edit\n"
_DNS_LABEL: Final = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?\Z")
_ENDPOINT: Final = re.compile(r"(?P<proto>[a-z0-9_-]+)/(?P<addr>[^?#]+)(?P<meta>[?#].*)?\Z")

LinkPublicKey = ec.EllipticCurvePublicKey | ed25519.Ed25519PublicKey


# --- endpoints -------------------------------------------------------------------------


TLS_PROTOCOLS: Final = ("tls", "quic")
"""Endpoint protocols whose links are mutual TLS: TLS over TCP, and QUIC (TLS 1.3 over UDP)."""


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed ``tls/HOST:PORT`` or ``quic/HOST:PORT`` Zenoh endpoint.

    Attributes:
        text: the endpoint as given (Zenoh reads this).
        host: the host part without brackets: an IP address or a DNS name.
        port: the TCP (``tls``) or UDP (``quic``) port.
        ip: the host as an IP address, or ``None`` for a DNS name.
        protocol: ``tls`` or ``quic``.
    """

    text: str
    host: str
    port: int
    ip: ipaddress.IPv4Address | ipaddress.IPv6Address | None
    protocol: str = "tls"

    @property
    def unspecified(self) -> bool:
        """Whether the host is ``0.0.0.0`` or ``::`` (listen everywhere)."""
        return self.ip is not None and self.ip.is_unspecified

    def san(self) -> x509.GeneralName:
        """The subjectAltName entry a client checks when connecting here."""
        if self.ip is not None:
            return x509.IPAddress(self.ip)
        return x509.DNSName(self.host)


def parse_endpoint(text: str) -> Endpoint:
    """Parse a ``tls/HOST:PORT`` or ``quic/HOST:PORT`` endpoint (``tls/[::1]:7447`` for IPv6).

    Raises:
        KeyringValueError: not a ``tls/`` or ``quic/`` endpoint, or a bad host or port.
    """
    if not isinstance(text, str):
        raise KeyringValueError("an endpoint must be a str")
    m = _ENDPOINT.match(text)
    if m is None:
        raise KeyringValueError(f"endpoint {text!r} is not of the form tls/HOST:PORT")
    proto = m.group("proto")
    if proto not in TLS_PROTOCOLS:
        raise KeyringValueError(
            f"endpoint {text!r}: mutual TLS needs a tls/ or quic/ endpoint, not {proto}/"
        )
    addr = m.group("addr")
    if addr.startswith("["):
        host, sep, port_text = addr[1:].partition("]:")
        if not sep:
            raise KeyringValueError(f"endpoint {text!r}: write IPv6 as tls/[ADDR]:PORT")
    else:
        host, sep, port_text = addr.rpartition(":")
        if not sep or ":" in host:
            raise KeyringValueError(f"endpoint {text!r} is not of the form tls/HOST:PORT")
    if not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise KeyringValueError(f"endpoint {text!r}: port must be 1-65535")
    try:
        ip: ipaddress.IPv4Address | ipaddress.IPv6Address | None = ipaddress.ip_address(host)
    except ValueError:
        ip = None
        labels = host.rstrip(".").split(".")
        if len(host) > 253 or not all(_DNS_LABEL.match(label) for label in labels):
            raise KeyringValueError(
                f"endpoint {text!r}: {host!r} is neither an IP address nor a DNS name"
            ) from None
    return Endpoint(text=text, host=host, port=int(port_text), ip=ip, protocol=proto)


# --- link keys and certificates --------------------------------------------------------


def new_link_key(key_type: LinkKeyType = "p256") -> tuple[bytes, LinkPublicKey]:
    """A fresh TLS link key: its unencrypted PKCS#8 PEM (Zenoh reads it as is) and public key.

    Raises:
        KeyringValueError: unknown key type.
    """
    private: ec.EllipticCurvePrivateKey | ed25519.Ed25519PrivateKey
    if key_type == "p256":
        private = ec.generate_private_key(ec.SECP256R1())
    elif key_type == "ed25519":
        private = ed25519.Ed25519PrivateKey.generate()
    else:
        raise KeyringValueError(f"link key type must be one of {', '.join(_KEY_TYPES)}")
    pem = private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
    return pem, private.public_key()


def _check_link_public(public: object, what: str) -> LinkPublicKey:
    if isinstance(public, ed25519.Ed25519PublicKey):
        return public
    if isinstance(public, ec.EllipticCurvePublicKey) and isinstance(public.curve, ec.SECP256R1):
        return public
    raise CertificateError(f"{what}: a link key must be ECDSA P-256 or Ed25519")


class LinkRequest:
    """A TLS certificate request made on a node with its own link key (PKCS#10).

    Only the subject CN (the node name) and the public key are taken from it;
    the authority decides every extension.
    """

    __slots__ = ("name", "public_key")

    def __init__(self, csr: x509.CertificateSigningRequest) -> None:
        """Check a CSR: valid self-signature, one CN that is a node name, a P-256/Ed25519 key.

        Raises:
            CertificateError: anything else.
        """
        try:
            valid = csr.is_signature_valid
        except (ValueError, TypeError, UnsupportedAlgorithm):
            valid = False
        if not valid:
            raise CertificateError("link certificate request signature is invalid")
        try:
            attrs = csr.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        except (ValueError, TypeError):  # parsed on first use
            raise CertificateError("link certificate request has a malformed subject name"
                                   ) from None
        value = attrs[0].value if len(attrs) == 1 else None
        if not isinstance(value, str):
            raise CertificateError("link certificate request must have exactly one CN")
        try:
            self.name = validate_name(value)
        except KeyringValueError as exc:
            raise CertificateError(f"link certificate request: {exc}") from None
        try:
            public = csr.public_key()
        except (ValueError, UnsupportedAlgorithm):
            raise CertificateError(f"link request of {value!r} has an unreadable key") from None
        self.public_key = _check_link_public(public, f"link request of {value!r}")

    @classmethod
    def from_pem(cls, data: bytes) -> LinkRequest:
        """Load a PEM (or DER) CSR, e.g. from ``openssl req -new``.

        Raises:
            CertificateError: not a CSR, or refused (see the constructor).
        """
        data = bytes(data)
        if b"PRIVATE KEY-----" in data:
            raise CertificateError("that file holds a private key, not a certificate request")
        try:
            if data.lstrip().startswith(b"-----"):
                csr = x509.load_pem_x509_csr(data)
            else:
                csr = x509.load_der_x509_csr(data)
        except ValueError:
            raise CertificateError("not a certificate request (PKCS#10 CSR)") from None
        return cls(csr)

    def __repr__(self) -> str:
        return f"LinkRequest(name={self.name!r})"


def _check_mtls_authority(authority: AuthorityCertificate) -> None:
    if authority.family is Family.PQ:
        raise KeyringValueError(
            f"authority {authority.name!r} is pq (ML-DSA-65), which TLS (rustls) cannot verify: "
            "Zenoh mutual TLS needs an ed25519 or p256 fleet authority "
            "(see docs/zenoh-hardening.md)"
        )


def issue_link_certificate(
    authority: Authority,
    public_key: LinkPublicKey,
    *,
    name: str,
    server: Sequence[Endpoint] = (),
    validity: dt.timedelta = DEFAULT_LINK_VALIDITY,
    now: dt.datetime | None = None,
) -> x509.Certificate:
    """A TLS link certificate for ``name``, signed by the fleet authority.

    CN = ``name``; BasicConstraints CA:FALSE and KeyUsage digitalSignature
    (critical); EKU clientAuth, plus serverAuth and a subjectAltName per
    ``server`` endpoint host for a router; SKI and AKI (the authority's key
    id); validity clipped to the authority's.

    Raises:
        KeyringValueError: a pq authority, bad name or validity.
        CertificateError: an unsupported key, or the authority is not valid now.
    """
    cert = authority.certificate
    _check_mtls_authority(cert)
    validate_name(name)
    public = _check_link_public(public_key, f"link key of {name!r}")
    when = resolve_now(now)
    if not isinstance(validity, dt.timedelta) or validity <= dt.timedelta(0):
        raise KeyringValueError("validity must be a positive timedelta")
    if not cert.not_before <= when <= cert.not_after:
        raise CertificateError(f"authority {cert.name!r} is not valid at {when.isoformat()}")
    start = when.replace(microsecond=0)
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if server:
        usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(cert.x509.subject)
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start - _BACKDATE)
        .not_valid_after(min(start + validity, cert.not_after))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=False,
                crl_sign=False, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier(key_identifier=cert.key_id, authority_cert_issuer=None,
                                        authority_cert_serial_number=None),
            critical=False,
        )
    )
    if server:
        sans: list[x509.GeneralName] = []
        for ep in server:
            if not ep.unspecified and ep.san() not in sans:
                sans.append(ep.san())
        if not sans:
            raise KeyringValueError("a router certificate needs a host name or a specific address")
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return builder.sign(authority.signing_key.crypto_key, hash_for(cert.family))


# --- access control --------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LinkNode:
    """A node the router will know, by link certificate CN, with its policy role.

    Raises:
        KeyringValueError: an invalid name or role.
    """

    name: str
    role: str

    def __post_init__(self) -> None:
        validate_name(self.name)
        validate_role(self.role)


def _minimal(exprs: Iterable[str]) -> list[str]:
    """Canonical, deduplicated, without expressions another one already includes; sorted."""
    unique = sorted({canonize(e) for e in exprs})
    chunks = {e: _split(e, wildcards=True) for e in unique}
    return [e for e in unique
            if not any(f != e and _includes(chunks[f], chunks[e]) for f in unique)]


def _expand(grants: Sequence[Grant], node: LinkNode, attr: str) -> list[str]:
    out: list[str] = []
    for g in grants:
        if g.name == node.name or (g.name is None and g.role == node.role):
            out.extend("/".join(node.name if c == NAME_PLACEHOLDER else c for c in e.split("/"))
                       for e in getattr(g, attr))
    return _minimal(out)


def _any_intersects(exprs: Iterable[str], target: str) -> bool:
    t = _split(target, wildcards=True)
    return any(_intersects(_split(e, wildcards=True), t) for e in exprs)


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str], permission: str,
          key_exprs: Sequence[str]) -> dict[str, object]:
    return {"id": rule_id, "messages": list(messages), "flows": list(flows),
            "permission": permission, "key_exprs": list(key_exprs)}


def _key_service_names(nodes: Sequence[LinkNode], key_services: Sequence[str] | None
                       ) -> frozenset[str]:
    names = {n.name for n in nodes}
    if key_services is None:
        return frozenset(n.name for n in nodes if n.role == KEY_SERVICE_ROLE)
    if isinstance(key_services, str):
        raise KeyringValueError("key_services must be a sequence of node names, not a str")
    unknown = [k for k in key_services if k not in names]
    if unknown:
        raise KeyringValueError(f"key service {unknown[0]!r} is not one of the listed nodes")
    return frozenset(key_services)


def access_control(
    grants: Sequence[Grant], nodes: Sequence[LinkNode], *, default_deny: bool,
    key_services: Sequence[str] | None = None,
) -> dict[str, object]:
    """The ``access_control`` section for a router in front of ``nodes`` (module docstring).

    Args:
        grants: the policy's grants.
        nodes: the links the router knows, by certificate CN.
        default_deny: whitelist (``True``) or allow with deny rules.
        key_services: the nodes whose links are the key service's: only they may
            put on ``@skyseal/ks/updates/**`` and serve ``@skyseal/ks/**``
            (default: every node of role :data:`KEY_SERVICE_ROLE`; none: nobody).

    Raises:
        KeyringValueError: duplicate node names, a key service that is not a listed node.
    """
    names = [n.name for n in nodes]
    if len(set(names)) != len(names):
        raise KeyringValueError("duplicate node names")
    services = _key_service_names(nodes, key_services)
    ordered = sorted(nodes, key=lambda n: n.name)
    pub = {n.name: _expand(grants, n, "publish") for n in ordered}
    sub = {n.name: _expand(grants, n, "subscribe") for n in ordered}
    # Not minimised: uav2's own telemetry must stay a separate deny for uav1
    # even when a wider publish grant of someone else would swallow it.
    every_pub = sorted({e for exprs in pub.values() for e in exprs})
    all_pub = _minimal(every_pub)
    all_sub = _minimal(e for exprs in sub.values() for e in exprs)

    # Every node: key recovery; ask the key service and follow its updates.
    # Only the key service: serve its key expressions and publish its updates.
    rules = [
        _rule("skyseal", SKYSEAL_MESSAGES, ("ingress", "egress"), "allow", SKYSEAL_KEYEXPRS),
        _rule("key-service/ask", ["query"], ["ingress"], "allow", [KEY_SERVICE_KEYEXPR]),
        _rule("key-service/answers", ["reply"], ["egress"], "allow", [KEY_SERVICE_KEYEXPR]),
        _rule("key-service/follow", ["declare_subscriber"], ["ingress", "egress"], "allow",
              [KEY_SERVICE_UPDATES]),
        _rule("key-service/updates", ["put"], ["egress"], "allow", [KEY_SERVICE_UPDATES]),
        # epoch KEM documents: everyone follows and asks; each node speaks only on its own
        # key (its rule below); a query reaches only queryables declared on their own key
        _rule("kem/follow", ["declare_subscriber"], ["ingress", "egress"], "allow",
              [KEM_KEYEXPR]),
        _rule("kem/ask", ["query"], ["ingress", "egress"], "allow", [KEM_KEYEXPR]),
        _rule("kem/answers", ["reply"], ["egress"], "allow", [KEM_KEYEXPR]),
        _rule("kem/deliver", ["put"], ["egress"], "allow", [KEM_KEYEXPR]),
    ]
    shared = [str(r["id"]) for r in rules]
    if services:
        rules += [
            _rule("key-service/serve", ["declare_queryable", "reply"], ["ingress"], "allow",
                  [KEY_SERVICE_KEYEXPR]),
            _rule("key-service/queries", ["query"], ["egress"], "allow", [KEY_SERVICE_KEYEXPR]),
            _rule("key-service/publish", ["put"], ["ingress"], "allow", [KEY_SERVICE_UPDATES]),
        ]
    own = ["key-service/serve", "key-service/queries", "key-service/publish"]
    not_service = ["not-key-service", "not-key-service/queries"]
    if not default_deny:
        # Denies for every link that is not the key service's (a deny is checked by
        # inclusion: a wildcard such as @skyseal/** passes the ingress one; the
        # egress one still keeps every concrete query from its queryable).
        rules += [
            _rule("not-key-service", ["put", "delete", "declare_queryable", "reply"],
                  ["ingress"], "deny", [KEY_SERVICE_KEYEXPR]),
            _rule("not-key-service/queries", ["query"], ["egress"], "deny",
                  [KEY_SERVICE_KEYEXPR]),
        ]
    subjects: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    for n in ordered:
        rules.append(_rule(f"kem/{n.name}", ["put", "declare_queryable", "reply"], ["ingress"],
                           "allow", [f"{KEM_KEYEXPR[:-3]}/{n.name}"]))
        mine = [*shared, f"kem/{n.name}"]
        others = [f"{KEM_KEYEXPR[:-3]}/{o.name}" for o in ordered if o.name != n.name]
        if not default_deny and others:
            rules.append(_rule(f"deny-kem/{n.name}", ["put", "delete", "declare_queryable",
                                                      "reply"], ["ingress"], "deny", others))
            mine.append(f"deny-kem/{n.name}")
        if n.name in services:
            mine += own
        elif not default_deny:
            mine += not_service
        p, s = pub[n.name], sub[n.name]
        if default_deny:
            if p:
                rules.append(_rule(f"publish/{n.name}", ["put"], ["ingress"], "allow", p))
                feeds = p + [e for e in all_sub if _any_intersects(p, e)]
                rules.append(_rule(f"publish-matching/{n.name}", ["declare_subscriber"],
                                   ["egress"], "allow", _minimal(feeds)))
                mine += [f"publish/{n.name}", f"publish-matching/{n.name}"]
            if s:
                rules.append(_rule(f"subscribe/{n.name}", ["declare_subscriber"], ["ingress"],
                                   "allow", s))
                rules.append(_rule(f"deliver/{n.name}", ["put"], ["egress"], "allow", s))
                mine += [f"subscribe/{n.name}", f"deliver/{n.name}"]
        else:
            denied = _minimal(e for e in every_pub if not _any_intersects(p, e))
            if denied:
                rules.append(_rule(f"deny-publish/{n.name}", ["put", "delete"], ["ingress"],
                                   "deny", denied))
                mine.append(f"deny-publish/{n.name}")
            unread = [e for e in _SEALED_INFRA if not _any_intersects(s, e)]
            if unread:
                # Checked on the concrete key of each alert or metrics sample, so a
                # wildcard subscription does not pass it.
                rules.append(_rule(f"deny-read/{n.name}", ["put"], ["egress"], "deny", unread))
                mine.append(f"deny-read/{n.name}")
        subjects.append({"id": f"node/{n.name}", "cert_common_names": [n.name]})
        policies.append({"id": f"node/{n.name}", "rules": mine, "subjects": [f"node/{n.name}"]})
    if not default_deny:
        # A link that is no listed node (another certificate of this authority)
        # matches only this subject; a listed node matches it too, but its own
        # subject's allow wins (any subject allowing is enough).
        unlisted = [*not_service, "deny-read/unlisted", "deny-kem/unlisted"]
        rules.append(_rule("deny-kem/unlisted", ["put", "delete", "declare_queryable", "reply"],
                           ["ingress"], "deny", [KEM_KEYEXPR]))
        rules.append(_rule("deny-read/unlisted", ["put"], ["egress"], "deny",
                           list(_SEALED_INFRA)))
        if all_pub:
            rules.append(_rule("deny-publish/unlisted", ["put", "delete"], ["ingress"], "deny",
                               all_pub))
            unlisted.append("deny-publish/unlisted")
        subjects.append({"id": "unlisted"})
        policies.append({"id": "unlisted", "rules": unlisted, "subjects": ["unlisted"]})
    return {
        "enabled": True,
        "default_permission": "deny" if default_deny else "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# --- configs ---------------------------------------------------------------------------


def _tls(root: Path, cert: Path, key: Path, *, listen: bool) -> dict[str, object]:
    out: dict[str, object] = {"root_ca_certificate": str(root), "enable_mtls": True,
                              "verify_name_on_connect": True,
                              "close_link_on_expiration": True}
    if listen:
        out.update(listen_certificate=str(cert), listen_private_key=str(key))
    out.update(connect_certificate=str(cert), connect_private_key=str(key))
    return out


def router_config(*, listen: Sequence[str], root: Path, cert: Path, key: Path,
                  acl: Mapping[str, object]) -> dict[str, object]:
    """The router's Zenoh config (a JSON-able dict)."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "adminspace": {"enabled": False},
        "transport": {"link": {"tls": _tls(root, cert, key, listen=True)}},
        "access_control": dict(acl),
    }


CONNECT_RETRY: Final = {"period_init_ms": 100, "period_max_ms": 250,
                        "period_increase_factor": 1.5}
"""A node's reconnect schedule after a lost link (the same as every skyseal
``SessionConfig``'s): after 100, 150, 225, then every 250 ms, so a router restart costs
the restart and at most 250 ms more, not Zenoh's default 1 s, 2 s, 4 s."""


def client_config(*, connect: Sequence[str], root: Path, cert: Path, key: Path
                  ) -> dict[str, object]:
    """A node's Zenoh client config (a JSON-able dict)."""
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect), "retry": dict(CONNECT_RETRY)},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": _tls(root, cert, key, listen=False)}},
    }


def _json5(doc: Mapping[str, object]) -> bytes:
    return (_HEADER + json.dumps(doc, indent=2) + "\n").encode()


def _session_toml(*, connect: Sequence[str], root: Path, cert: Path, key: Path) -> bytes:
    q = json.dumps  # a JSON string is a TOML basic string
    lines = [
        "# generated by `skyseal keys zenoh-config`: a skyseal SessionConfig "
        "(SessionConfig.from_file)",
        'mode = "client"',
        f"connect = [{', '.join(q(e) for e in connect)}]",
        "multicast_scouting = false",
        "gossip = false",
        "",
        "[tls]",
        f"root_ca = {q(str(root))}",
        f"certificate = {q(str(cert))}",
        f"private_key = {q(str(key))}",
        "mtls = true",
        "verify_name = true",
        "",
        "[zenoh]",
        '"transport/link/tls/close_link_on_expiration" = true',
        "",
    ]
    return "\n".join(lines).encode()


@dataclass(frozen=True, slots=True, kw_only=True)
class ZenohConfigSet:
    """What :func:`write_zenoh_configs` wrote.

    Attributes:
        directory: the output directory.
        router_config: ``router.json5``.
        node_configs: node name → its ``<node>.json5``.
        files: every file written, in order.
        keys: the private link keys written (0600).
        awaiting_keys: nodes certified from a request: their key stays on the node.
        acl: the ``access_control`` section written into ``router.json5``.
    """

    directory: Path
    router_config: Path
    node_configs: Mapping[str, Path]
    files: tuple[Path, ...]
    keys: tuple[Path, ...]
    awaiting_keys: tuple[str, ...] = ()
    acl: Mapping[str, object] = field(default_factory=dict)


def write_zenoh_configs(
    authority: Authority,
    *,
    out: str | Path,
    router_listen: Sequence[str],
    nodes: Sequence[LinkNode],
    grants: Sequence[Grant],
    router_name: str = "router1",
    router_connect: Sequence[str] = (),
    default_deny: bool = True,
    key_services: Sequence[str] | None = None,
    requests: Sequence[LinkRequest] = (),
    key_type: LinkKeyType = "p256",
    validity: dt.timedelta = DEFAULT_LINK_VALIDITY,
    install_dir: str | Path | None = None,
    now: dt.datetime | None = None,
) -> ZenohConfigSet:
    """Write the link PKI and Zenoh configs for a router and ``nodes`` into ``out``.

    Args:
        authority: the fleet authority (ed25519 or p256); it signs every link certificate.
        out: the output directory (created 0700; no existing file is overwritten).
        router_listen: the router's ``tls/HOST:PORT`` and ``quic/HOST:PORT`` listen
            endpoints (one certificate set serves both).
        nodes: the nodes (name and policy role) to configure.
        grants: the policy's grants; the router's access control mirrors them.
        router_name: the router's certificate CN.
        router_connect: the endpoints nodes connect to (default: ``router_listen``);
            their hosts go into the router certificate's subjectAltName.
        default_deny: whitelist only what the grants allow (the default; ``False``
            allows by default and denies ungranted publish expressions, which cannot
            stop wildcard puts).
        key_services: the nodes whose links are the key service's (default: every
            node of role ``keyservice``); only they may publish its updates and
            serve its key expressions.
        requests: link CSRs made on nodes (or the router) with their own keys;
            those get a certificate and no generated key.
        key_type: the type of generated link keys.
        validity: lifetime of the link certificates (clipped to the authority's).
        install_dir: the directory the configs name for their files (default:
            ``out`` made absolute), for when the set is copied elsewhere.
        now: the issue time (default: now).

    Returns:
        What was written.

    Raises:
        KeyringValueError: a pq authority, bad endpoints or names, a request for
            an unknown node.
        KeystoreExistsError: a file to be written exists already (nothing is written).
        KeystoreError: files cannot be written.
    """
    _check_mtls_authority(authority.certificate)
    validate_name(router_name)
    if router_name == "authority":
        raise KeyringValueError("the router cannot be called 'authority'")
    if not router_listen:
        raise KeyringValueError("the router needs at least one listen endpoint")
    listen = [parse_endpoint(e) for e in router_listen]
    connect = [parse_endpoint(e) for e in router_connect] or listen
    unspecified = [e.text for e in connect if e.unspecified]
    if unspecified:
        raise KeyringValueError(
            f"nodes cannot connect to {unspecified[0]!r}: give the address or name they "
            "should use (router_connect / --router-connect)"
        )
    for n in nodes:
        if not isinstance(n, LinkNode):
            raise KeyringValueError("nodes must be LinkNode(name, role) values")
        if n.name in RESERVED_NAMES or n.name == router_name:
            raise KeyringValueError(
                f"node name {n.name!r} collides with the router's or the authority's files"
            )
    names = [n.name for n in nodes]
    if len(set(names)) != len(names):
        raise KeyringValueError("duplicate node names")
    by_request: dict[str, LinkRequest] = {}
    for r in requests:
        if r.name != router_name and r.name not in names:
            raise KeyringValueError(
                f"link request for {r.name!r}, which is neither the router nor a listed node"
            )
        if r.name in by_request:
            raise KeyringValueError(f"two link requests for {r.name!r}")
        by_request[r.name] = r

    directory = Path(out).expanduser().absolute()
    base = Path(install_dir).expanduser() if install_dir is not None else directory
    if not base.is_absolute():
        raise KeyringValueError(f"install directory {str(base)!r} must be an absolute path")
    when = resolve_now(now)
    acl = access_control(grants, nodes, default_deny=default_deny, key_services=key_services)

    # Build everything in memory first, check no target exists, then write.
    writes: list[tuple[str, bytes, int]] = [
        ("authority.pem", authority.certificate.to_pem(), 0o644)
    ]
    awaiting: list[str] = []

    def link(name: str, server: Sequence[Endpoint]) -> None:
        request = by_request.get(name)
        if request is None:
            key_pem, public = new_link_key(key_type)
            writes.append((f"{name}.key", key_pem, PRIVATE_MODE))
        else:
            public = request.public_key
            awaiting.append(name)
        cert = issue_link_certificate(authority, public, name=name, server=server,
                                      validity=validity, now=when)
        writes.append((f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644))

    root = base / "authority.pem"
    link(router_name, [*listen, *connect])
    writes.append(("router.json5", _json5(router_config(
        listen=[e.text for e in listen], root=root, cert=base / f"{router_name}.pem",
        key=base / f"{router_name}.key", acl=acl)), 0o644))
    connect_text = [e.text for e in connect]
    for n in sorted(nodes, key=lambda n: n.name):
        link(n.name, ())
        cert, key = base / f"{n.name}.pem", base / f"{n.name}.key"
        writes.append((f"{n.name}.json5", _json5(client_config(
            connect=connect_text, root=root, cert=cert, key=key)), 0o644))
        writes.append((f"{n.name}.toml", _session_toml(
            connect=connect_text, root=root, cert=cert, key=key), 0o644))

    for name, _, _ in writes:
        if (directory / name).exists():
            raise KeystoreExistsError(
                f"{directory / name} already exists; refusing to overwrite it "
                "(write into a new directory)"
            )
    ensure_dir(directory)
    files: list[Path] = []
    keys: list[Path] = []
    for name, data, mode in writes:
        path = write_new(directory / name, data, mode=mode)
        files.append(path)
        if mode == PRIVATE_MODE:
            keys.append(path)
    return ZenohConfigSet(
        directory=directory,
        router_config=directory / "router.json5",
        node_configs={n.name: directory / f"{n.name}.json5" for n in nodes},
        files=tuple(files),
        keys=tuple(keys),
        awaiting_keys=tuple(awaiting),
        acl=acl,
    )
