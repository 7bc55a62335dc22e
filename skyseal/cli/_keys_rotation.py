"""``skyseal keys rotate-authority`` and ``retire-authority``: the fleet authority's
rotation (docs/keystore.md, "Authority rotation"); handlers over skyseal.keyring."""

from __future__ import annotations

import argparse
import datetime as dt
import sys
from pathlib import Path
from typing import Any

from skyseal.cli import CliError
from skyseal.cli._keys import (
    _add,
    _authority_passphrase,
    _days,
    _existing_keystore,
    _hint,
    _load_authority,
    _when,
)

__all__ = ["register"]


def _cmd_rotate_authority(args: argparse.Namespace) -> int:
    ks = _existing_keystore(args)
    old = _load_authority(ks, args)
    protected = ks.authority_key_protected()
    passphrase = None
    if args.no_passphrase:
        if args.new_passphrase_file:
            raise CliError("give --new-passphrase-file FILE or --no-passphrase, not both")
    elif args.new_passphrase_file:
        from skyseal.keyring._files import read_passphrase  # noqa: PLC0415 - only --new-passphrase-file needs it

        passphrase = read_passphrase(Path(args.new_passphrase_file))
    else:
        passphrase = _authority_passphrase(ks, args) if protected else None
        if passphrase is None:
            raise CliError("the new authority key needs a passphrase: give "
                           "--new-passphrase-file FILE (or --passphrase-file FILE / "
                           "SKYSEAL_PASSPHRASE to reuse the old one), or --no-passphrase")
    print(f"rotating fleet authority {old.name!r} (pin {old.certificate.pin}) in "
          f"{ks.authority_dir}")
    new, transition = ks.rotate_authority(old, passphrase=passphrase,
                                          unprotected=passphrase is None,
                                          window=args.window_days, name=args.name)
    d = ks.authority_dir
    print(f"  new authority  {new.name!r} ({new.family.value}), pin {new.certificate.pin}")
    print(f"  fingerprint    sha256:{new.certificate.fingerprint}")
    print(f"  transition     {d / 'transition.pem'} (cross-signed by both)")
    print(f"  window         until {_when(transition.retire_at)}: both authorities accepted")
    print(f"  old authority  {d / 'retiring'}/ (key kept until retire-authority)")
    print("  CRL and policy signed again by the new authority")
    print("next:")
    print(f"  1. restart the key service on this keystore (`{_hint(args, 'keyservice')}` with "
          "its --listen/--connect):")
    print("     it serves the transition, and nodes move over by themselves (no manual")
    print("     copying); new certificates are issued by the new authority")
    print("  2. give new nodes the new pin (enroll-token carries it)")
    print(f"  3. before {_when(transition.retire_at)}: "
          f"`{_hint(args, 'keys', 'retire-authority', secret=True)}` destroys the old key")
    if passphrase is None:
        print(f"warning: {d / 'authority.key'} is not passphrase-protected", file=sys.stderr)
    return 0


def _cmd_retire_authority(args: argparse.Namespace) -> int:
    ks = _existing_keystore(args)
    transition = ks.transition()
    if transition is None:
        raise CliError(f"no authority rotation in {ks.authority_dir} (see `skyseal keys "
                       "rotate-authority --help`)")
    current = _load_authority(ks, args)
    crl = ks.retire_authority(current, compromised=args.compromised)
    print(f"retired authority {transition.old.name!r} (pin {transition.old.pin})")
    if crl is not None:
        reason = "key-compromise" if args.compromised else "superseded"
        print(f"  revocation list number {crl.number} lists its cross-certificate "
              f"(serial {transition.backward_serial:x}, {reason}): nodes stop accepting it "
              "as soon as they have this CRL")
    else:
        print(f"  its window closed at {_when(transition.retire_at)}: no node accepts it")
    print(f"  key deleted    {ks.authority_dir / 'retiring' / 'authority.key'}")
    print(f"  kept           {ks.authority_dir / 'transition.pem'} (public: nodes that were "
          "offline still move over)")
    return 0


def register(cmds: Any, store: argparse.ArgumentParser,
             secret: argparse.ArgumentParser) -> None:
    """Add the two rotation subcommands to ``skyseal keys``."""
    p = _add(cmds, "rotate-authority", _cmd_rotate_authority,
             help_text="replace the fleet authority by a new one, cross-signed by the old",
             epilog="Makes a new authority key and a transition (docs/keystore.md, \"Authority\n"
                    "rotation\"): the old authority signs the new key and the new one signs\n"
                    "the old. Until the window closes every node accepts both: nodes that pin\n"
                    "the old authority learn the new one from the key service and verify it\n"
                    "with the old pin; new certificates, policies and CRLs are signed by the\n"
                    "new authority (the current CRL and policy are signed again at once).\n"
                    "After the window the old authority's certificates are refused.\n\n"
                    "The old key needs its passphrase (--passphrase-file, $SKYSEAL_PASSPHRASE\n"
                    "or asked); the new key gets --new-passphrase-file FILE, else the same\n"
                    "passphrase, or none with --no-passphrase.\n\n"
                    "examples:\n"
                    "  skyseal keys rotate-authority --window-days 30\n"
                    "  skyseal keys rotate-authority --name fleet-ca-2027 "
                    "--new-passphrase-file ~/.ca2-pass\n",
             parents=[store, secret])
    p.add_argument("--window-days", type=_days, default=dt.timedelta(days=30), metavar="N",
                   help="how long both authorities are accepted (default: 30)")
    p.add_argument("--name", default=None,
                   help="the new authority's certificate name (default: the old one's)")
    p.add_argument("--new-passphrase-file", metavar="FILE",
                   help="passphrase for the new authority key (default: the old key's)")
    p.add_argument("--no-passphrase", action="store_true",
                   help="store the new authority key without a passphrase (prints a warning)")

    p = _add(cmds, "retire-authority", _cmd_retire_authority,
             help_text="end an authority rotation: delete the old key, stop accepting it",
             epilog="Run it on the authority's keystore once every node has moved over (the\n"
                    "key service's nodes do so by themselves). Before the window closes, the\n"
                    "new authority's next CRL lists the old one's cross-certificate, and nodes\n"
                    "stop accepting the old authority as soon as they have it. --compromised\n"
                    "marks it key-compromise. The old key file is overwritten and deleted;\n"
                    "the transition stays, so a node that was offline still moves over.\n\n"
                    "examples:\n"
                    "  skyseal keys retire-authority\n"
                    "  skyseal keys retire-authority --compromised   # the old key leaked\n",
             parents=[store, secret])
    p.add_argument("--compromised", action="store_true",
                   help="the old key leaked: revoke it as key-compromise (at once)")
