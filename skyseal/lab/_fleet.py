"""Throwaway fleets in a keystore, and their hardened Zenoh links.

:func:`keystore_fleet` provisions what ``skyseal keys init-authority``,
``new-node``, ``issue`` and ``policy`` would: an authority, certified nodes
and a signed policy, in a keystore directory that the CLI, the gateway and
the key service can be pointed at. The authority key is stored *without* a
passphrase, on purpose: the fleet lives for one test, bench or demo run, in
that run's own directory, and child processes load it with nobody there to
type one. A real fleet's authority is passphrase-protected.

:func:`link_configs` writes what ``skyseal keys zenoh-config`` writes (mutual
TLS link certificates and the router's default-deny access control from the
grants), optionally with one link that may read and inject every sample under
some key expressions, as a compromised router on the path could.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from skyseal.keyring import (
    Authority,
    Grant,
    Keystore,
    LinkNode,
    NodeIdentity,
    parse_grants,
    write_zenoh_configs,
)
from skyseal.keyring._files import replace_file

__all__ = ["KeystoreFleet", "keystore_fleet", "link_configs", "write_config"]

_COMPROMISED_RULE: Final = "compromised-router"


@dataclass(frozen=True, slots=True, kw_only=True)
class KeystoreFleet:
    """A fleet provisioned on disk by :func:`keystore_fleet`.

    Attributes:
        root: the keystore directory.
        keystore: the keystore there.
        authority: the fleet authority, with its key.
        grants: the grants of the published policy.
        identities: each provisioned node by name, with its certificate.
    """

    root: Path
    keystore: Keystore
    authority: Authority
    grants: tuple[Grant, ...]
    identities: Mapping[str, NodeIdentity]



def write_config(path: Path, text: str) -> Path:
    """Write a configuration file a skyseal command reads (0644 whatever the umask: the
    commands refuse group- or world-writable files, docs/keystore.md §3)."""
    return replace_file(path, text.encode("utf-8"))

def keystore_fleet(root: Path, nodes: Iterable[tuple[str, str]], *, grants: str,
                   passphrases: Mapping[str, bytes] | None = None,
                   authority_name: str | None = None) -> KeystoreFleet:
    """A new keystore at ``root``: an unprotected authority, certified nodes, a policy.

    Args:
        root: the keystore directory (created; must not hold a keystore yet).
        nodes: ``(name, role)`` of each node to create and certify, in order.
        grants: the policy's grants, TOML (``[[grant]]`` tables).
        passphrases: node name → passphrase its private keys are stored under
            (the others are stored without one).
        authority_name: the authority's name (default: the keyring's).

    Returns:
        The provisioned fleet.
    """
    ks = Keystore(root)
    authority = Authority.create() if authority_name is None else \
        Authority.create(name=authority_name)
    # unprotected on purpose: a throwaway authority for one run (module docstring)
    ks.create_authority(authority, unprotected=True)
    secrets = passphrases or {}
    identities: dict[str, NodeIdentity] = {}
    for name, role in nodes:
        ident = NodeIdentity.generate(name, role=role)
        ks.create_node(ident, passphrase=secrets.get(name))
        cert, _ = ks.issue(authority, ident.request(), role=role)
        ks.install_certificate(cert)
        identities[name] = ident.with_certificate(cert)
    parsed = parse_grants(grants)
    ks.publish_policy(authority, parsed)
    return KeystoreFleet(root=root, keystore=ks, authority=authority, grants=parsed,
                         identities=identities)


def link_configs(fleet: KeystoreFleet, out: Path, *, endpoint: str,
                 links: Sequence[tuple[str, str]], compromised: str | None = None,
                 compromised_keys: Sequence[str] = ("fleet/**",),
                 note: str = "skyseal lab") -> Path:
    """mTLS link material and the router's default-deny ACL, as ``keys zenoh-config``.

    Args:
        fleet: the fleet whose authority signs the link certificates and whose
            grants the router's access control mirrors.
        out: the output directory (must not exist or be empty).
        endpoint: the router's ``tls/HOST:PORT`` listen endpoint.
        links: ``(name, role)`` of each link to make (a node, or a service such
            as the key service).
        compromised: the name of a link (one of ``links``) that is also allowed
            to put and subscribe on ``compromised_keys``, in and out, as a
            compromised router could; ``None``: none.
        compromised_keys: the key expressions that link may read and inject.
        note: who added the rule, in a comment line of ``router.json5``.

    Returns:
        The directory the configs are in.
    """
    nodes = [LinkNode(name, role) for name, role in links]
    written = write_zenoh_configs(fleet.authority, out=out, router_listen=[endpoint],
                                  nodes=nodes, grants=fleet.grants)
    if compromised is not None:
        path = written.router_config
        header, _, body = path.read_text(encoding="utf-8").partition("\n")
        doc = json.loads(body)
        acl = doc["access_control"]
        acl["rules"].append({"id": _COMPROMISED_RULE, "messages": ["put", "declare_subscriber"],
                             "flows": ["ingress", "egress"], "permission": "allow",
                             "key_exprs": list(compromised_keys)})
        for policy in acl["policies"]:
            if policy["id"] == f"node/{compromised}":
                policy["rules"].append(_COMPROMISED_RULE)
        write_config(path, header + f"\n// {note}: + the attackers' compromised-router rule\n"
                     + json.dumps(doc, indent=2) + "\n")
    return written.directory
