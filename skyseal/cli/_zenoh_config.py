"""``skyseal keys zenoh-config``: Zenoh mTLS material and router access control from the policy.

Added to the ``keys`` group by :func:`register_keys`. The keystore and
passphrase options work as for the other ``keys`` commands (their helpers in
:mod:`skyseal.cli._keys` are imported when called, so ``_keys`` may import
this module at its top without a cycle). Generation lives
in :mod:`skyseal.keyring._zenohcfg`; this module only reads arguments and
prints what was written (never key material).
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from skyseal.cli import CliError

if TYPE_CHECKING:
    from skyseal.keyring import Grant, Keystore, NodeCertificate

__all__ = ["register_keys"]

_EPILOG = """\
Writes into --out (a new directory, or one without these files; nothing is
overwritten):
  authority.pem              the fleet authority: the TLS root of every link
  ROUTER.pem, ROUTER.key     the router's link certificate (SAN = router host) and key
  router.json5               Zenoh router config: TLS/QUIC listeners, mTLS, access control
  NODE.pem, NODE.key         each node's link certificate (CN = node name) and key
  NODE.json5, NODE.toml      the node's Zenoh client config / skyseal SessionConfig

Nodes: --nodes, else every node with a valid, unrevoked certificate issued by this
authority; each node's role comes from that certificate. Grants: --grants FILE,
else the keystore's current signed policy. ${name} in a grant is each node's name.

Link keys (0600) are TLS keys only, separate from the nodes' envelope keys. In
production make each node's key on the node and pass its CSR with --csr, e.g.
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \\
      -keyout uav1.key -subj /CN=uav1 -out uav1-link.csr
The authority must be ed25519 or p256 (TLS cannot use a pq authority).
Access control is default-deny (a whitelist of the grants). --default-allow
keeps Zenoh's permissive default plus deny rules, which cannot stop a wildcard
put such as fleet/** (docs/zenoh-hardening.md).

Endpoints are tls/HOST:PORT (TLS over TCP) or quic/HOST:PORT (QUIC over UDP,
for the wireless hop); one certificate set serves both, and a router may
listen on both (nodes then try the connect endpoints in order).

examples:
  skyseal keys zenoh-config --out zenoh --router-listen tls/127.0.0.1:7447
  skyseal keys zenoh-config --out zenoh --router-listen quic/0.0.0.0:7447 \
      --router-listen tls/0.0.0.0:7447 --router-connect quic/10.0.0.1:7447
  skyseal keys zenoh-config --out zenoh --router-listen tls/0.0.0.0:7447 \\
      --router-connect tls/10.0.0.1:7447 --nodes gcs1,uav1 --csr uav1-link.csr
  skyseal router --config zenoh/router.json5
"""


def _names(value: str) -> list[str]:
    names = [n.strip() for n in value.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("give at least one node name")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError("a node is listed twice")
    return names


def _valid_certificates(ks: Keystore, now: dt.datetime) -> dict[str, NodeCertificate]:
    """The newest valid, unrevoked certificate this authority issued, per node name."""
    crl = ks.revocations()
    latest: dict[str, NodeCertificate] = {}
    for cert in ks.issued():  # by name, then issue time
        if crl is not None and crl.is_revoked(cert.serial):
            continue
        if not cert.not_before <= now <= cert.not_after:
            continue
        latest[cert.name] = cert
    return latest


def _grants(args: argparse.Namespace, ks: Keystore) -> tuple[Grant, ...]:
    from skyseal.cli._keys import _hint  # noqa: PLC0415 - see the module docstring
    from skyseal.keyring import read_grants  # noqa: PLC0415 - keep start-up light

    if args.grants:
        return read_grants(args.grants)
    policy = ks.policy()
    if policy is None:
        raise CliError(f"no policy in {ks.root}: sign one with "
                       f"`{_hint(args, 'keys', 'policy', 'GRANTS.toml', secret=True)}`, or pass "
                       "--grants FILE")
    return policy.grants


def _cmd_zenoh_config(args: argparse.Namespace) -> int:
    from skyseal.cli._keys import (  # noqa: PLC0415 - see the module docstring
        _existing_keystore,
        _hint,
        _load_authority,
        _read_input,
    )
    from skyseal.keyring import CertificateError  # noqa: PLC0415
    from skyseal.keyring._zenohcfg import (  # noqa: PLC0415
        LinkNode,
        LinkRequest,
        write_zenoh_configs,
    )

    ks = _existing_keystore(args)
    authority_cert = ks.authority_certificate()
    if authority_cert.family.value == "pq":
        raise CliError(
            f"authority {authority_cert.name!r} is pq (ML-DSA-65), which TLS cannot use: "
            "Zenoh mutual TLS needs an ed25519 or p256 fleet authority (docs/zenoh-hardening.md)"
        )
    now = dt.datetime.now(dt.UTC)
    valid = _valid_certificates(ks, now)
    if args.nodes is None:
        names = sorted(valid)
        if not names:
            raise CliError(f"no node has a valid certificate from this authority in {ks.root}: "
                           "issue some first (see `skyseal keys issue --help`) or pass "
                           "--nodes")
    else:
        names = args.nodes
        missing = [n for n in names if n not in valid]
        if missing:
            raise CliError(f"no valid, unrevoked certificate issued to {missing[0]!r} in "
                           f"{ks.root} (see `{_hint(args, 'keys', 'list')}`); its role comes "
                           "from there")
    nodes = [LinkNode(name=n, role=valid[n].role) for n in names]
    grants = _grants(args, ks)
    requests = []
    for path in args.csr:
        try:
            requests.append(LinkRequest.from_pem(_read_input(path, "certificate request")))
        except CertificateError as exc:
            raise CliError(f"{path}: {exc}") from None
    authority = _load_authority(ks, args)
    result = write_zenoh_configs(
        authority, out=args.out, router_listen=args.router_listen,
        router_connect=args.router_connect, router_name=args.router_name, nodes=nodes,
        grants=grants, default_deny=args.default_deny, requests=requests,
        key_type=args.key_type, validity=args.validity_days, install_dir=args.install_dir,
        now=now,
    )
    mode = "default deny" if args.default_deny else "default allow + deny rules"
    d = result.directory
    print(f"wrote Zenoh mTLS configuration for router {args.router_name!r} and {len(nodes)} "
          f"node(s) to {d} (access control: {mode})")
    print(f"  TLS root      {d / 'authority.pem'} (authority {authority_cert.name!r}, pin "
          f"{authority_cert.pin})")
    print(f"  router        {result.router_config}  (run: skyseal router --config "
          f"{result.router_config})")
    for n in nodes:
        print(f"  node {n.name:<9}{result.node_configs[n.name]}  (role {n.role})")
    for path in result.keys:
        print(f"  private key   {path} (0600)")
    for name in result.awaiting_keys:
        print(f"  certified     {name} from its request: install its own key as "
              f"{Path(args.install_dir or d) / (name + '.key')}")
    router_key = d / f"{args.router_name}.key"
    if [p for p in result.keys if p != router_key]:
        print("note: node link keys were generated here; in production generate each node's "
              "TLS key on the node and certify only its request with --csr", file=sys.stderr)
    if not args.default_deny:
        print("note: default-allow access control cannot stop wildcard puts (fleet/**); "
              "drop --default-allow for the default-deny whitelist", file=sys.stderr)
    return 0


def register_keys(keys_sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``zenoh-config`` to the ``skyseal keys`` sub-command group."""
    from skyseal.cli._keys import _days  # noqa: PLC0415 - see the module docstring

    help_text = "write Zenoh mTLS certificates and router access control from the policy"
    p = keys_sub.add_parser(
        "zenoh-config",
        help=help_text,
        description=help_text[:1].upper() + help_text[1:] + " (hop-by-hop hardening; the "
                    "envelopes stay the real protection).",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--keystore", metavar="DIR",
                   help="keystore with the fleet authority (default: $SKYSEAL_KEYSTORE, else "
                        "~/.local/share/skyseal)")
    p.add_argument("--passphrase-file", metavar="FILE",
                   help="file holding the authority key's passphrase (default: "
                        "$SKYSEAL_PASSPHRASE, else none)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--router-listen", required=True, action="append", metavar="EP",
                   help="router listen endpoint, tls/HOST:PORT or quic/HOST:PORT "
                        "(repeatable)")
    p.add_argument("--router-connect", action="append", default=[], metavar="EP",
                   help="endpoint nodes connect to (tls/ or quic/), if not the listen "
                        "endpoints (repeatable; needed for tls/0.0.0.0:PORT); its host goes "
                        "into the router's SAN")
    p.add_argument("--router-name", default="router1", metavar="NAME",
                   help="the router certificate's CN (default: router1)")
    p.add_argument("--nodes", type=_names, default=None, metavar="NAME,...",
                   help="nodes to configure (default: every node with a valid certificate)")
    p.add_argument("--grants", metavar="GRANTS.toml",
                   help="grants file to mirror (default: the keystore's signed policy)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--default-deny", dest="default_deny", action="store_true", default=True,
                      help="whitelist only what the grants allow (the default)")
    mode.add_argument("--default-allow", dest="default_deny", action="store_false",
                      help="Zenoh's allow-by-default plus deny rules (weaker: wildcard puts "
                           "pass)")
    p.add_argument("--csr", action="append", default=[], metavar="FILE",
                   help="certify this node-made TLS request (CN = node name) instead of "
                        "generating the node's key (repeatable)")
    p.add_argument("--key-type", choices=("p256", "ed25519"), default="p256",
                   help="type of generated link keys (default: p256)")
    p.add_argument("--validity-days", type=_days, default=dt.timedelta(days=365), metavar="N",
                   help="link certificate lifetime in days (default: 365)")
    p.add_argument("--install-dir", metavar="DIR",
                   help="absolute directory the configs name for their files, when the set "
                        "is installed elsewhere (default: --out)")
    p.set_defaults(func=_cmd_zenoh_config)
