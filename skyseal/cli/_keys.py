"""``skyseal keys``: fleet authority, node identities, policy, revocation, enrollment tokens.

Thin: argument handling and printing over :mod:`skyseal.keyring`, imported only
when a ``keys`` command runs so that ``skyseal --help`` stays fast. The
keystore directory comes from ``--keystore DIR``, else ``$SKYSEAL_KEYSTORE``,
else ``$XDG_DATA_HOME/skyseal``, else ``~/.local/share/skyseal``; the
passphrase from ``--passphrase-file FILE``, else ``$SKYSEAL_PASSPHRASE``, else
none. Both are read when the command runs, never at import. Nothing here
prints private key material; ``enroll-token`` prints the token (a one-time
secret) once, alone on stdout.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from skyseal.cli import CliError

if TYPE_CHECKING:
    from skyseal.keyring import (
        Authority,
        AuthorityCertificate,
        Keystore,
        NodeCertificate,
        NodeRequest,
        Policy,
        RevocationList,
    )

__all__ = ["register"]

_FAMILIES = ("ed25519", "p256", "pq")
_REASONS = ("unspecified", "key-compromise", "affiliation-changed", "superseded",
            "cessation-of-operation")

_GROUP_EPILOG = """\
keystore directory: --keystore DIR, else $SKYSEAL_KEYSTORE, else
$XDG_DATA_HOME/skyseal, else ~/.local/share/skyseal (layout: docs/keystore.md).
passphrase for private keys: --passphrase-file FILE, else $SKYSEAL_PASSPHRASE.

a fleet on one machine, start to finish:
  skyseal keys init-authority --family ed25519
  skyseal keys new-node gcs1 --role gcs
  skyseal keys new-node uav1 --role uav
  skyseal keys issue ~/.local/share/skyseal/nodes/gcs1/request.csr --role gcs
  skyseal keys issue ~/.local/share/skyseal/nodes/uav1/request.csr --role uav
  skyseal keys policy grants.toml
  skyseal keys list
  skyseal keys revoke uav1 --reason key-compromise
"""

_Handler = Callable[[argparse.Namespace], int]


# --- shared plumbing ---------------------------------------------------------------


def _keystore(args: argparse.Namespace) -> Keystore:
    from skyseal.keyring import Keystore, default_root  # noqa: PLC0415 - keep start-up light

    root = Path(args.keystore).expanduser() if args.keystore else default_root(os.environ)
    return Keystore(root)


def _existing_keystore(args: argparse.Namespace) -> Keystore:
    ks = _keystore(args)
    if not ks.root.is_dir():
        raise CliError(f"no keystore at {ks.root}: the directory does not exist (check "
                       f"--keystore; `{_hint(args, 'keys', 'init-authority')}` creates one)")
    return ks


def _hint(args: argparse.Namespace, *words: str, secret: bool = False) -> str:
    """``skyseal WORDS`` as a runnable line, with the ``--keystore`` this command was given
    and, when ``secret``, its ``--passphrase-file`` (the environment is inherited anyway)."""
    import shlex  # noqa: PLC0415 - lazy: keep start-up light

    line = ["skyseal", *words]
    if getattr(args, "keystore", None):
        line += ["--keystore", str(args.keystore)]
    if secret and getattr(args, "passphrase_file", None):
        line += ["--passphrase-file", str(args.passphrase_file)]
    return shlex.join(line)


def _passphrase(args: argparse.Namespace) -> bytes | None:
    """``--passphrase-file FILE`` (the one reader every command uses), else the environment."""
    from skyseal.keyring._files import read_passphrase  # noqa: PLC0415 - keep start-up light

    path = getattr(args, "passphrase_file", None)
    if path:
        return read_passphrase(Path(path))
    env = os.environ.get("SKYSEAL_PASSPHRASE")
    return env.encode() if env else None


@contextmanager
def _hint_passphrase() -> Iterator[None]:
    from skyseal.keyring import PassphraseError  # noqa: PLC0415 - lazy: keep start-up light

    try:
        yield
    except PassphraseError as exc:
        raise CliError(f"{exc} (give --passphrase-file FILE or set SKYSEAL_PASSPHRASE, or run "
                       "it on a terminal to be asked)") from None


def _ask(prompt: str, *, confirm: bool = False) -> bytes | None:
    """A passphrase typed on the terminal, or ``None`` when stdin is not a terminal."""
    import getpass  # noqa: PLC0415 - lazy: keep start-up light

    if not sys.stdin.isatty():
        return None
    try:
        first = getpass.getpass(prompt)
        if confirm and getpass.getpass("again: ") != first:
            raise CliError("the two passphrases differ")
    except EOFError:
        return None
    if not first:
        raise CliError("an empty passphrase protects nothing")
    return first.encode()


def _authority_passphrase(ks: Keystore, args: argparse.Namespace) -> bytes | None:
    """The authority key's passphrase: file, environment, else asked on a terminal."""
    ks.authority_certificate()  # a clear error when there is no authority here
    passphrase = _passphrase(args)
    if passphrase is None and ks.authority_key_protected():
        passphrase = _ask(f"passphrase of {ks.authority_dir / 'authority.key'}: ")
    return passphrase


def _load_authority(ks: Keystore, args: argparse.Namespace) -> Authority:
    """The keystore's authority with its key; one line saying how to give the passphrase."""
    with _hint_passphrase():
        return ks.load_authority(passphrase=_authority_passphrase(ks, args))


def _read_input(path: str, what: str) -> bytes:
    """A file named on the command line, under the public-file rule (docs/keystore.md §3)."""
    from skyseal.keyring._files import read_public  # noqa: PLC0415 - keep start-up light

    return read_public(Path(path), what=what)


def _write_output(path: str, data: bytes) -> None:
    if path == "-":
        sys.stdout.buffer.write(data)
        sys.stdout.flush()
        return
    try:
        Path(path).write_bytes(data)
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror}") from None


def _when(t: dt.datetime | None) -> str:
    if t is None:
        return "-"
    return t.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _days(value: str) -> dt.timedelta:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number of days: {value!r}") from None
    if not 1 <= n <= 36500:
        raise argparse.ArgumentTypeError("validity must be 1 to 36500 days")
    return dt.timedelta(days=n)


def _ttl(value: str) -> dt.timedelta:
    from skyseal.keyring import KeyringValueError, parse_duration  # noqa: PLC0415 - lazy: keep start-up light

    try:
        ttl = parse_duration(value)
    except KeyringValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if ttl > dt.timedelta(days=7):
        raise argparse.ArgumentTypeError("an enrollment token may live at most 7 days")
    return ttl


def _parse_serial(text: str) -> int | None:
    t = text.strip().lower().replace(":", "")
    t = t.removeprefix("0x")
    if not t or t.strip("0123456789abcdef"):
        return None
    return int(t, 16)


def _status(cert: NodeCertificate, crl: RevocationList | None, now: dt.datetime) -> str:
    if crl is not None and crl.is_revoked(cert.serial):
        return "revoked"
    if now > cert.not_after:
        return "expired"
    if now < cert.not_before:
        return "not yet valid"
    return "valid"


# --- subcommands ---------------------------------------------------------------------


def _cmd_init_authority(args: argparse.Namespace) -> int:
    from skyseal.keyring import Authority, KeystoreExistsError  # noqa: PLC0415 - lazy: keep start-up light

    ks = _keystore(args)
    if ks.has_authority() or (ks.authority_dir / "authority.key").exists():
        raise KeystoreExistsError(f"{ks.authority_dir / 'authority.key'} already exists; "
                                  "refusing to overwrite it")
    if args.no_passphrase:
        if args.passphrase_file:
            raise CliError("give --passphrase-file FILE or --no-passphrase, not both")
        if os.environ.get("SKYSEAL_PASSPHRASE"):
            raise CliError("--no-passphrase, but SKYSEAL_PASSPHRASE is set: unset it, or drop "
                           "--no-passphrase to protect the key with it")
        passphrase = None
    else:
        passphrase = _passphrase(args) or _ask("passphrase for the new authority key: ",
                                               confirm=True)
        if passphrase is None:
            raise CliError("the authority key needs a passphrase: give --passphrase-file FILE, "
                           "set SKYSEAL_PASSPHRASE or run this on a terminal to be asked "
                           "(--no-passphrase stores it unprotected)")
    authority = Authority.create(name=args.name, family=args.family, validity=args.validity_days)
    d = ks.create_authority(authority, passphrase=passphrase, unprotected=passphrase is None)
    cert = authority.certificate
    print(f"created fleet authority {cert.name!r} ({cert.family.value}) in {d}")
    print(f"  valid until  {_when(cert.not_after)}")
    print(f"  fingerprint  sha256:{cert.fingerprint}")
    print(f"  pin          {cert.pin}")
    print(f"  key          {d / 'authority.key'} "
          f"({'passphrase-protected' if passphrase else 'NOT passphrase-protected'})")
    if passphrase is None:
        print(f"warning: {d / 'authority.key'} is not passphrase-protected (--no-passphrase): "
              "whoever can read it can issue certificates for the whole fleet", file=sys.stderr)
    return 0


def _cmd_new_node(args: argparse.Namespace) -> int:
    from skyseal.keyring import KeystoreNotFoundError, NodeIdentity  # noqa: PLC0415 - lazy: keep start-up light

    ks = _keystore(args)
    family = args.family
    if family is None:
        try:
            family = ks.trusted_authority().family.value
        except KeystoreNotFoundError:
            family = "ed25519"
    passphrase = _passphrase(args)
    identity = NodeIdentity.generate(args.name, role=args.role, family=family)
    d = ks.create_node(identity, passphrase=passphrase)
    print(f"created node {identity.name!r} (role {identity.role}, {identity.family.value}) in {d}")
    print(f"  sender id  {identity.sender_id.hex()}")
    print(f"  request    {d / 'request.csr'}")
    if ks.has_authority():
        issue = _hint(args, "keys", "issue", str(d / "request.csr"), "--role", identity.role,
                      secret=True)
        print(f"next: `{issue}`")
    else:
        print(f"next: copy {d / 'request.csr'} to the authority's machine and run there "
              f"`skyseal keys issue request.csr --role {identity.role}`")
    return 0


def _cmd_issue(args: argparse.Namespace) -> int:
    from skyseal.keyring import NodeRequest  # noqa: PLC0415 - lazy: keep start-up light

    ks = _existing_keystore(args)
    request = NodeRequest.from_pem(_read_input(args.request, "certificate request"))
    if args.role is None:
        raise CliError(f"pass --role ROLE: the role you grant {request.name!r} (the request asks "
                       f"for {request.role!r}; it is issued only if the two are the same)")
    if args.role != request.role:
        raise CliError(f"refusing to issue: the request for {request.name!r} asks for role "
                       f"{request.role!r}, but --role {args.role} was granted")
    replaced = ks.live_certificates(request.name)
    if replaced and not args.replace:
        c = replaced[-1]
        if c.verify_key == request.verify_key:  # the same request offered again
            path = ks.issued_path(c)
            raise CliError(f"refusing to issue a second certificate for this request: "
                           f"{request.name!r} has one (serial {c.serial_hex}, role {c.role}) "
                           f"in {path}; give the node that file, or pass --replace to revoke "
                           "it (superseded) and issue a new one")
        raise CliError(f"refusing to issue: {request.name!r} already has a valid certificate "
                       f"(serial {c.serial_hex}, role {c.role}); pass --replace to revoke it "
                       "(superseded) and issue this one")
    authority = _load_authority(ks, args)
    cert, path = ks.issue(authority, request, role=args.role, replace=args.replace,
                          validity=args.validity_days)
    print(f"issued certificate for {cert.name!r} (role {cert.role}, {cert.family.value})")
    print(f"  serial       {cert.serial_hex}")
    print(f"  role         {cert.role}")
    print(f"  valid until  {_when(cert.not_after)}")
    print(f"  recorded in  {path}")
    for c in replaced:
        print(f"  replaced     serial {c.serial_hex} (revoked: superseded)")
    if args.output:
        _write_output(args.output, cert.to_pem())
        if args.output != "-":
            print(f"  written to   {args.output}")
    if _is_local_request(ks, request):
        installed = ks.install_certificate(cert)
        print(f"  installed    {installed}")
    return 0


def _is_local_request(ks: Keystore, request: NodeRequest) -> bool:
    from skyseal.keyring import KeystoreNotFoundError  # noqa: PLC0415 - lazy: keep start-up light

    try:
        local = ks.node_request(request.name)
    except KeystoreNotFoundError:
        return False
    return local.verify_key == request.verify_key and local.encryption_key == request.encryption_key


def _cmd_policy(args: argparse.Namespace) -> int:
    from skyseal.keyring import CorruptFileError, read_grants  # noqa: PLC0415 - lazy: keep start-up light

    ks = _existing_keystore(args)
    ks.authority_certificate()  # a clear error when there is no authority here
    grants = read_grants(args.grants)
    if not grants and not args.allow_empty:
        raise CliError(f"refusing to sign: {args.grants} has no grants, and a policy without "
                       "grants lets no node publish or subscribe anything; add [[grant]] "
                       "tables, or pass --allow-empty to lock every node out on purpose")
    unknown = ks.unknown_grant_targets(grants)
    if unknown and not args.allow_unknown:
        raise CliError(f"refusing to sign: {', '.join(unknown)} in {args.grants} matches no "
                       f"certificate, request or enrollment token in {ks.root} (a typo grants "
                       "nothing); fix it, or pass --allow-unknown for nodes that come later")
    try:
        ks.policy()
        damaged = None
    except CorruptFileError as exc:
        damaged = exc
    authority = _load_authority(ks, args)
    policy = ks.publish_policy(authority, grants, replace_damaged=True)
    if damaged is not None:
        print(f"warning: replaced a damaged policy ({damaged})", file=sys.stderr)
    print(f"signed policy serial {policy.serial} with {len(policy.grants)} grant(s): "
          f"{ks.authority_dir / 'policy.bin'}")
    return 0


def _cmd_revoke(args: argparse.Namespace) -> int:
    from skyseal.keyring import RevocationReason  # noqa: PLC0415 - lazy: keep start-up light

    ks = _existing_keystore(args)
    ks.authority_certificate()  # a clear error when there is no authority here
    issued = ks.issued()
    targets = [c for c in issued if c.name == args.target]
    if not targets:
        serial = _parse_serial(args.target)
        targets = [c for c in issued if serial is not None and c.serial == serial]
    if not targets:
        raise CliError(f"unknown node or serial {args.target!r} (see "
                       f"`{_hint(args, 'keys', 'list')}`)")
    crl = ks.revocations()
    fresh = [c for c in targets if crl is None or not crl.is_revoked(c.serial)]
    if not fresh:
        raise CliError(f"{args.target!r} is already revoked")
    authority = _load_authority(ks, args)
    new = ks.revoke(authority, [c.serial for c in fresh], reason=RevocationReason(args.reason))
    for c in fresh:
        print(f"revoked {c.name!r} serial {c.serial_hex} ({args.reason})")
    print(f"revocation list number {new.number}: {ks.authority_dir / 'crl.pem'}")
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    from skyseal.keyring import CorruptFileError, KeystoreNotFoundError  # noqa: PLC0415 - lazy: keep start-up light

    ks = _existing_keystore(args)
    now = dt.datetime.now(dt.UTC)
    print(f"keystore {ks.root}")
    try:
        authority: AuthorityCertificate | None = ks.trusted_authority()
    except KeystoreNotFoundError:
        authority = None
    if authority is None:
        print("authority: none")
    else:
        where = "kept here" if ks.has_authority() else "pinned"
        print(f"authority: {authority.name} ({authority.family.value}, {where}) pin "
              f"{authority.pin}, valid until {_when(authority.not_after)}")
    try:
        policy = ks.policy() if authority else None
    except CorruptFileError as exc:  # reported, so that it can be replaced (keys policy)
        policy = None
        fix = (f"sign a new one with `{_hint(args, 'keys', 'policy', 'GRANTS.toml')}`"
               if ks.has_authority() else "import a good one with `skyseal keys import`")
        print(f"policy: DAMAGED: {exc}; {fix}")
    else:
        print("policy: none" if policy is None else
              f"policy: serial {policy.serial}, {len(policy.grants)} grant(s), issued "
              f"{_when(policy.issued_at)}")
    crl = ks.revocations() if authority else None
    print("revocation list: none" if crl is None else
          f"revocation list: number {crl.number}, {len(crl.serials)} revoked, next update "
          f"{_when(crl.next_update)}")
    names = ks.node_names()
    if names:
        print("nodes kept here:")
        for name in names:
            req = ks.node_request(name)
            cert = ks.node_certificate(name)
            state = ("awaiting certificate" if cert is None else
                     f"serial {cert.serial_hex}  {_status(cert, crl, now)}, expires "
                     f"{_when(cert.not_after)}")
            print(f"  {name:<16} role {req.role:<10} {req.family.value:<8} {state}")
    if ks.has_authority():
        issued = ks.issued()
        print(f"issued certificates: {len(issued)}")
        for c in issued:
            print(f"  {c.name:<16} role {c.role:<10} {c.family.value:<8} serial {c.serial_hex}"
                  f"  {_status(c, crl, now)}, expires {_when(c.not_after)}")
        records = list(ks.tokens().records())
        if records:
            print("enrollment tokens:")
            for r in records:
                state = "used" if r.used else ("expired" if r.expired(now) else "unused")
                print(f"  {r.id_hex}  {r.name:<16} role {r.role:<10} {state}, expires "
                      f"{_when(r.expires_at)}")
    peers = ks.peer_certificates()
    if peers:
        print("peer certificates:")
        for c in peers:
            print(f"  {c.name:<16} role {c.role:<10} {c.family.value:<8} serial {c.serial_hex}"
                  f"  {_status(c, crl, now)}, expires {_when(c.not_after)}")
    return 0


def _show_node_cert(cert: NodeCertificate, ks: Keystore | None, source: str) -> None:
    from skyseal.keyring import CertificateError, KeystoreError  # noqa: PLC0415 - lazy: keep start-up light

    print(f"node certificate ({source})")
    print(f"  name          {cert.name}")
    print(f"  role          {cert.role}")
    print(f"  family        {cert.family.value}")
    print(f"  serial        {cert.serial_hex}")
    print(f"  valid         {_when(cert.not_before)} .. {_when(cert.not_after)}")
    print(f"  sender id     {cert.sender_id.hex()}")
    print(f"  recipient id  {cert.encryption_key.rcpt_id.hex()}")
    print(f"  fingerprint   sha256:{cert.fingerprint}")
    issuer = cert.x509.issuer.rfc4514_string()
    status = "unverified (no trusted authority in this keystore)"
    if ks is not None:
        try:
            authority = ks.trusted_authority()
            authority.verify(cert, check_time=False)
            crl = ks.revocations()
            status = _status(cert, crl, dt.datetime.now(dt.UTC))
        except CertificateError:
            status = "NOT issued by this keystore's authority"
        except KeystoreError:
            pass
    print(f"  issuer        {issuer}")
    print(f"  status        {status}")


def _show_request(req: NodeRequest, source: str) -> None:
    print(f"certificate request ({source})")
    print(f"  name          {req.name}")
    print(f"  role          {req.role}")
    print(f"  family        {req.family.value}")
    print(f"  sender id     {req.sender_id.hex()}")
    print(f"  recipient id  {req.encryption_key.rcpt_id.hex()}")
    print("  signature     valid (proof of possession of the signing key)")


def _show_authority(cert: AuthorityCertificate, source: str) -> None:
    print(f"authority certificate ({source})")
    print(f"  name          {cert.name}")
    print(f"  family        {cert.family.value}")
    print(f"  valid         {_when(cert.not_before)} .. {_when(cert.not_after)}")
    print(f"  fingerprint   sha256:{cert.fingerprint}")
    print(f"  pin           {cert.pin}")


def _show_policy(policy: Policy, source: str) -> None:
    print(f"policy ({source})")
    print(f"  serial        {policy.serial}")
    print(f"  issued        {_when(policy.issued_at)}")
    for g in policy.grants:
        print(f"  grant {g.selector}")
        for e in g.publish:
            print(f"    publish     {e}")
        for e in g.subscribe:
            print(f"    subscribe   {e}")


def _show_crl(crl: RevocationList, source: str) -> None:
    print(f"revocation list ({source})")
    print(f"  number        {crl.number}")
    print(f"  updated       {_when(crl.last_update)}, next {_when(crl.next_update)}")
    for e in crl.entries:
        print(f"  revoked       serial {e.serial:x} at {_when(e.revoked_at)} ({e.reason.value})")


def _show_file(path: Path, ks: Keystore) -> None:
    from skyseal.keyring import (  # noqa: PLC0415 - lazy: keep start-up light
        AuthorityCertificate,
        CertificateError,
        KeystoreError,
        NodeCertificate,
        NodeRequest,
        Policy,
        PolicyError,
        RevocationError,
        RevocationList,
    )

    data = _read_input(str(path), "file")
    source = str(path)
    if b"PRIVATE KEY-----" in data:
        raise CliError(f"{path} is a private key; skyseal never prints private keys")
    if data.startswith(b"SKSP"):
        try:
            _show_policy(Policy.load(data, authority=ks.trusted_authority()), source)
        except (PolicyError, KeystoreError) as exc:
            raise CliError(f"{path}: cannot verify the policy: {exc}") from None
        return
    if b"-----BEGIN X509 CRL-----" in data:
        try:
            _show_crl(RevocationList.load(data, authority=ks.trusted_authority()), source)
        except (RevocationError, KeystoreError) as exc:
            raise CliError(f"{path}: cannot verify the revocation list: {exc}") from None
        return
    if b"CERTIFICATE REQUEST-----" in data:
        _show_request(NodeRequest.from_pem(data), source)
        return
    try:
        cert = NodeCertificate.from_pem(data)
    except CertificateError:
        try:
            _show_authority(AuthorityCertificate.from_pem(data), source)
        except CertificateError:
            raise CliError(f"{path}: not a skyseal certificate, request, policy or "
                           "revocation list") from None
        return
    _show_node_cert(cert, ks, source)


def _cmd_show(args: argparse.Namespace) -> int:
    from skyseal.keyring import KeystoreNotFoundError, validate_name  # noqa: PLC0415 - lazy: keep start-up light

    ks = _keystore(args)
    target = args.target
    path = Path(target)
    if "/" in target or path.is_file():
        _show_file(path, ks)
        return 0
    if not ks.root.is_dir():
        _existing_keystore(args)
    if target == "authority":
        try:
            _show_authority(ks.trusted_authority(), "trusted authority")
        except KeystoreNotFoundError as exc:
            raise CliError(str(exc)) from None
        return 0
    try:
        validate_name(target)
    except ValueError:
        raise CliError(f"unknown node {target!r}") from None
    shown = 0
    if target in ks.node_names():
        cert = ks.node_certificate(target)
        if cert is None:
            _show_request(ks.node_request(target), f"node kept here, awaiting certificate: "
                                                   f"{ks.node_dir(target) / 'request.csr'}")
            shown += 1
    files: dict[str, list[str]] = {}
    certs: dict[str, NodeCertificate] = {}
    for p, c in ks.certificate_files():
        if c.name == target:
            files.setdefault(c.fingerprint, []).append(str(p))
            certs[c.fingerprint] = c
    for fp, c in sorted(certs.items(), key=lambda item: item[1].not_before):
        _show_node_cert(c, ks, ", ".join(files[fp]))
        shown += 1
    if not shown:
        raise CliError(f"unknown node {target!r} in {ks.root} (see "
                       f"`{_hint(args, 'keys', 'list')}`)")
    return 0


def _cmd_export_public(args: argparse.Namespace) -> int:
    ks = _existing_keystore(args)
    authority = ks.trusted_authority()
    crl = ks.revocations()
    now = dt.datetime.now(dt.UTC)
    chunks = [f"# skyseal authority {authority.name} pin {authority.pin}\n".encode(),
              authority.to_pem()]
    seen: set[str] = set()
    found = 0
    for _, cert in ks.certificate_files():
        if args.name is not None and cert.name != args.name:
            continue
        if cert.fingerprint in seen or _status(cert, crl, now) == "revoked":
            continue
        seen.add(cert.fingerprint)
        found += 1
        chunks.append(f"# skyseal node {cert.name} role {cert.role} serial {cert.serial_hex}\n"
                      .encode())
        chunks.append(cert.to_pem())
    if args.name is not None and not found:
        raise CliError(f"unknown node {args.name!r}: no unrevoked certificate in {ks.root}")
    _write_output(args.output, b"".join(chunks))
    if args.output != "-":
        print(f"exported the authority and {found} node certificate(s) to {args.output}")
    return 0


def _cmd_enroll_token(args: argparse.Namespace) -> int:
    ks = _existing_keystore(args)
    ks.authority_certificate()  # a clear error when there is no authority here
    replaced = ks.live_certificates(args.name)
    if replaced and not args.replace:
        c = replaced[-1]
        raise CliError(f"refusing a token: {args.name!r} already has a valid certificate "
                       f"(serial {c.serial_hex}, role {c.role}); pass --replace to revoke it "
                       "(superseded) now and enroll the node anew")
    authority = _load_authority(ks, args) if replaced else None
    token, record = ks.new_token(name=args.name, role=args.role, ttl=args.ttl,
                                 replace=bool(replaced), authority=authority)
    print(token.to_string())
    for c in replaced:
        print(f"revoked {c.name!r} serial {c.serial_hex} (superseded)", file=sys.stderr)
    print(f"one-time token {record.id_hex} for {record.name!r} (role {record.role}), expires "
          f"{_when(record.expires_at)}; it is shown only now", file=sys.stderr)
    return 0


def _cmd_mavlink_key(args: argparse.Namespace) -> int:
    from skyseal.keyring import KeystoreExistsError  # noqa: PLC0415 - lazy: keep start-up light

    ks = _keystore(args)
    path = ks.mavlink_key_path(args.name)
    if path.exists():
        print(f"MAVLink 2 signing key {args.name!r}: {path} (exists, kept)")
    else:
        ks.create_mavlink_key(args.name)
        print(f"created MAVLink 2 signing key {args.name!r}: {path}")
    if args.out:
        try:
            out = ks.copy_mavlink_key(args.name, args.out)
        except KeystoreExistsError:
            raise CliError(f"{args.out} already exists; refusing to overwrite it") from None
        print(f"  copied to  {out} (0600): the vehicle's --mavlink-key-file")
    return 0


_PEM_BLOCK = re.compile(rb"-----BEGIN ([A-Z0-9 ]+)-----.+?-----END \1-----", re.DOTALL)


def _split_pem(data: bytes) -> list[bytes]:
    return [m.group(0) for m in _PEM_BLOCK.finditer(data)]


def _cmd_import(args: argparse.Namespace) -> int:
    from skyseal.keyring import (  # noqa: PLC0415 - lazy: keep start-up light
        AuthorityCertificate,
        CertificateError,
        KeystoreNotFoundError,
        NodeCertificate,
        Policy,
        RevocationList,
    )

    ks = _keystore(args)
    pin = args.pin.lower() if args.pin else None
    if pin is not None and (len(pin) < 32 or pin.strip("0123456789abcdef")):
        raise CliError("--pin must be at least 32 hex digits of the authority fingerprint")
    authorities: list[AuthorityCertificate] = []
    nodes: list[NodeCertificate] = []
    crls: list[bytes] = []
    policies: list[bytes] = []
    for name in args.files:
        data = _read_input(name, "file")
        if data.startswith(b"SKSP"):
            policies.append(data)
            continue
        blocks = _split_pem(data)
        if not blocks:
            raise CliError(f"{name}: not a PEM bundle, revocation list or policy document")
        for block in blocks:
            if b"PRIVATE KEY" in block.split(b"\n", 1)[0]:
                raise CliError(f"{name} contains a private key; refusing to import it")
            if block.startswith(b"-----BEGIN X509 CRL-----"):
                crls.append(block)
                continue
            try:
                nodes.append(NodeCertificate.from_pem(block))
            except CertificateError:
                try:
                    authorities.append(AuthorityCertificate.from_pem(block))
                except CertificateError:
                    raise CliError(f"{name}: holds a block that is not a skyseal "
                                   "certificate") from None
    for authority in authorities:
        try:
            trusted = ks.trusted_authority()
        except KeystoreNotFoundError:
            trusted = None
        if trusted is None and (pin is None or not authority.fingerprint.startswith(pin)):
            raise CliError(
                f"refusing to trust new authority {authority.name!r} without a matching "
                f"--pin (its pin is {authority.pin}; check it with the fleet operator)"
            )
        ks.pin_authority(authority)
        print(f"trusted authority {authority.name!r} pin {authority.pin}")
    for cert in nodes:
        local = cert.name in ks.node_names()
        if local and ks.node_request(cert.name).verify_key == cert.verify_key:
            print(f"installed {ks.install_certificate(cert)}")
        else:
            print(f"added peer {ks.add_peer(cert)}")
    authority_cert = ks.trusted_authority() if (crls or policies) else None
    for block in crls:
        assert authority_cert is not None
        crl = RevocationList.load(block, authority=authority_cert)
        changed = ks.import_revocations(crl)
        print(f"revocation list number {crl.number}" + ("" if changed else " (already current)"))
    for data in policies:
        assert authority_cert is not None
        policy = Policy.load(data, authority=authority_cert)
        changed = ks.import_policy(policy)
        print(f"policy serial {policy.serial}" + ("" if changed else " (already current)"))
    return 0


# --- parser ----------------------------------------------------------------------------


def _add(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    handler: _Handler,
    *,
    help_text: str,
    epilog: str,
    parents: list[argparse.ArgumentParser],
) -> argparse.ArgumentParser:
    p = sub.add_parser(
        name,
        help=help_text,
        description=help_text[:1].upper() + help_text[1:] + ".",
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=parents,
    )
    p.set_defaults(func=handler)
    return p


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``keys`` command group to the ``skyseal`` parser."""
    keys = sub.add_parser(
        "keys",
        help="fleet authority, node identities, policy, revocation, enrollment tokens",
        description="Manage the fleet's keys and trust: a fleet authority issues X.509\n"
                    "certificates to nodes, signs the grants policy and the revocation list.",
        epilog=_GROUP_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cmds = keys.add_subparsers(dest="keys_command", metavar="SUBCOMMAND", required=True)

    store = argparse.ArgumentParser(add_help=False)
    store.add_argument("--keystore", metavar="DIR",
                       help="keystore directory (default: $SKYSEAL_KEYSTORE, else "
                            "~/.local/share/skyseal)")
    secret = argparse.ArgumentParser(add_help=False)
    secret.add_argument("--passphrase-file", metavar="FILE",
                        help="file holding the private-key passphrase (default: "
                             "$SKYSEAL_PASSPHRASE, else none)")

    p = _add(cmds, "init-authority", _cmd_init_authority,
             help_text="create the fleet authority (root key and self-signed certificate)",
             epilog="The authority key is passphrase-protected: the passphrase comes from\n"
                    "--passphrase-file FILE, else $SKYSEAL_PASSPHRASE, else it is asked for on a\n"
                    "terminal (twice). Every command that uses the key (issue, policy, revoke,\n"
                    "zenoh-config, keyservice, enroll-token --replace) then needs it too.\n"
                    "--no-passphrase stores the key unprotected (with a warning): whoever can\n"
                    "read it can issue certificates for the whole fleet.\n\n"
                    "examples:\n"
                    "  skyseal keys init-authority                  # asks for the passphrase\n"
                    "  skyseal keys init-authority --family pq --name fleet-ca "
                    "--validity-days 1825 --passphrase-file ~/.ca-pass\n"
                    "  skyseal keys init-authority --keystore /tmp/lab --no-passphrase\n",
             parents=[store, secret])
    p.add_argument("--no-passphrase", action="store_true",
                   help="store the authority key without a passphrase (prints a warning)")
    p.add_argument("--family", choices=_FAMILIES, default="ed25519",
                   help="key family: ed25519 (default), p256 or pq (ML-DSA-65)")
    p.add_argument("--name", default="skyseal-authority",
                   help="the authority's certificate name (default: skyseal-authority)")
    p.add_argument("--validity-days", type=_days, default=dt.timedelta(days=3650),
                   metavar="N", help="certificate lifetime in days (default: 3650)")

    p = _add(cmds, "new-node", _cmd_new_node,
             help_text="generate a node's keys and certificate request, on the node",
             epilog="The private keys stay in <keystore>/nodes/NAME/ (mode 0600); only\n"
                    "request.csr goes to the authority.\n\n"
                    "examples:\n"
                    "  skyseal keys new-node uav1 --role uav\n"
                    "  skyseal keys new-node gcs1 --role gcs --family p256\n",
             parents=[store, secret])
    p.add_argument("name", metavar="NAME", help="node name (1-63 of A-Z a-z 0-9 _ . -)")
    p.add_argument("--role", required=True, help="node role, e.g. gcs or uav")
    p.add_argument("--family", choices=_FAMILIES, default=None,
                   help="key family (default: the authority's, else ed25519)")

    p = _add(cmds, "issue", _cmd_issue,
             help_text="sign a node's certificate request (on the authority)",
             epilog="A request only asks; the operator grants. The request's role must be the\n"
                    "--role given here, and a name that already has a valid certificate is\n"
                    "refused unless --replace, which revokes the old certificate (superseded)\n"
                    "in the same step. The certificate is recorded under\n"
                    "<keystore>/authority/issued/; when the node's keys are in the same keystore\n"
                    "it is also installed as its node.crt.\n\n"
                    "examples:\n"
                    "  skyseal keys issue uav1.csr --role uav -o uav1.crt\n"
                    "  skyseal keys issue ~/.local/share/skyseal/nodes/uav1/request.csr "
                    "--role uav --validity-days 90\n"
                    "  skyseal keys issue uav1-new.csr --role uav --replace  # new keys for uav1\n",
             parents=[store, secret])
    p.add_argument("request", metavar="REQUEST.csr", help="the node's certificate request")
    p.add_argument("--role", metavar="ROLE",
                   help="the role you grant (required; must be the role the request asks for)")
    p.add_argument("--replace", action="store_true",
                   help="the name has a valid certificate: revoke it (superseded) and issue "
                        "this one")
    p.add_argument("--validity-days", type=_days, default=dt.timedelta(days=365), metavar="N",
                   help="certificate lifetime in days (default: 365)")
    p.add_argument("-o", "--out", "--output", dest="output", metavar="FILE",
                   help="also write the certificate here ('-' for stdout)")

    p = _add(cmds, "policy", _cmd_policy,
             help_text="compile a TOML grants file into the next signed policy",
             epilog="grants file (docs/keystore.md):\n"
                    "  [[grant]]\n"
                    "  role = \"gcs\"\n"
                    "  publish = [\"fleet/*/cmd/**\"]\n"
                    "  subscribe = [\"fleet/*/telemetry/**\"]\n\n"
                    "  [[grant]]\n"
                    "  role = \"uav\"              # ${name} is each node's own name\n"
                    "  publish = [\"fleet/${name}/telemetry/**\"]\n"
                    "  subscribe = [\"fleet/${name}/cmd/**\"]\n\n"
                    "Refused: a file with no grants (unless --allow-empty), and a role or name\n"
                    "that no certificate issued here, peer certificate, node request or\n"
                    "enrollment token has (unless --allow-unknown): a typo grants nothing.\n"
                    "A damaged current policy.bin is replaced (with a warning).\n\n"
                    "example:\n  skyseal keys policy grants.toml\n",
             parents=[store, secret])
    p.add_argument("grants", metavar="GRANTS.toml", help="the grants file")
    p.add_argument("--allow-empty", action="store_true",
                   help="sign a grants file with no grants (every node is locked out)")
    p.add_argument("--allow-unknown", action="store_true",
                   help="sign grants for roles or names no certificate, request or token "
                        "here has yet")

    p = _add(cmds, "revoke", _cmd_revoke,
             help_text="revoke a node (all its certificates) or one certificate serial",
             epilog="A name revokes every certificate issued to it; otherwise the argument\n"
                    "is a serial in hex as `skyseal keys list` shows it.\n\n"
                    "examples:\n"
                    "  skyseal keys revoke uav1 --reason key-compromise\n"
                    "  skyseal keys revoke 5f3a...c1\n",
             parents=[store, secret])
    p.add_argument("target", metavar="NAME|SERIAL", help="node name or certificate serial (hex)")
    p.add_argument("--reason", choices=_REASONS, default="unspecified",
                   help="revocation reason (default: unspecified)")

    from skyseal.cli import _keys_rotation  # noqa: PLC0415 - it imports this module's helpers

    _keys_rotation.register(cmds, store, secret)

    _add(cmds, "list", _cmd_list,
         help_text="list the authority, nodes, issued certificates, policy, CRL and tokens",
         epilog="example:\n  skyseal keys list --keystore ./fleet\n", parents=[store])

    p = _add(cmds, "show", _cmd_show,
             help_text="show a node, the authority, or a certificate/request/policy/CRL file",
             epilog="examples:\n"
                    "  skyseal keys show uav1\n"
                    "  skyseal keys show authority\n"
                    "  skyseal keys show ./uav1.crt\n", parents=[store])
    p.add_argument("target", metavar="NAME|FILE",
                   help="node name, 'authority', or a file path")

    p = _add(cmds, "export-public", _cmd_export_public,
             help_text="write the authority and node certificates as a PEM bundle for peers",
             epilog="Only public certificates are exported; revoked ones are left out.\n\n"
                    "examples:\n"
                    "  skyseal keys export-public -o fleet.pem\n"
                    "  skyseal keys export-public uav1 -o uav1-bundle.pem\n",
             parents=[store])
    p.add_argument("name", metavar="NAME", nargs="?", default=None,
                   help="only this node's certificates (default: all)")
    p.add_argument("-o", "--out", "--output", dest="output", metavar="FILE", default="-",
                   help="output file (default: stdout)")

    p = _add(cmds, "enroll-token", _cmd_enroll_token,
             help_text="make a one-time enrollment token for a new node",
             epilog="The token (sks1-...) is printed once on stdout; the authority keeps only\n"
                    "a public key derived from its secret, which checks the node's proof but\n"
                    "cannot make one. It also pins the authority for the new node. The\n"
                    "key service issues the name and role bound into the token, nothing else.\n"
                    "A name that already has a valid certificate is refused unless --replace,\n"
                    "which revokes that certificate (superseded) now; this needs the authority\n"
                    "key and so its passphrase.\n\n"
                    "examples:\n"
                    "  skyseal keys enroll-token uav7 --role uav\n"
                    "  skyseal keys enroll-token gcs2 --role gcs --ttl 1h\n"
                    "  skyseal keys enroll-token uav1 --role uav --replace  # uav1 lost its keys\n",
             parents=[store, secret])
    p.add_argument("name", metavar="NAME", help="the node name the token enrolls")
    p.add_argument("--role", required=True, help="the role the node will get")
    p.add_argument("--ttl", type=_ttl, default=dt.timedelta(minutes=10),
                   help="lifetime: e.g. 90s, 10m (default), 2h; at most 7d")
    p.add_argument("--replace", action="store_true",
                   help="the name has a valid certificate: revoke it (superseded) now")

    p = _add(cmds, "mavlink-key", _cmd_mavlink_key,
             help_text="create (or reuse) a MAVLink 2 signing key and copy it for the vehicle",
             epilog="The key is 32 random bytes, written as 64 hex digits to\n"
                    "<keystore>/mavlink/NAME.key (mode 0600, never overwritten); an existing\n"
                    "key is kept. The gateway's MAVLink route reads it (signing_key_file), the\n"
                    "vehicle gets the --out copy (skyseal sim --mavlink-key-file FILE). The key\n"
                    "is never printed.\n\n"
                    "examples:\n"
                    "  skyseal keys mavlink-key uav1\n"
                    "  skyseal keys mavlink-key uav1 --out /media/usb/uav1-mavlink.key\n",
             parents=[store])
    p.add_argument("name", metavar="NAME", help="what the key is for, e.g. the vehicle's name")
    p.add_argument("--out", metavar="FILE",
                   help="also copy the key to FILE (created 0600; never overwritten)")

    p = _add(cmds, "import", _cmd_import,
             help_text="import certificates (a bundle), a revocation list or a policy",
             epilog="Node certificates for nodes kept here are installed as their node.crt;\n"
                    "others are kept under peers/. A first authority certificate is only\n"
                    "trusted with --pin matching its fingerprint (as printed by init-authority\n"
                    "or carried in an enrollment token).\n\n"
                    "examples:\n"
                    "  skyseal keys import fleet.pem --pin 3f9a0c...\n"
                    "  skyseal keys import crl.pem policy.bin\n",
             parents=[store])
    p.add_argument("files", metavar="FILE", nargs="+", help="PEM bundle, crl.pem or policy.bin")
    p.add_argument("--pin", metavar="HEX",
                   help="expected authority fingerprint prefix (at least 32 hex digits)")

    from skyseal.cli._zenoh_config import register_keys  # noqa: PLC0415 - avoids a cycle

    register_keys(cmds)
