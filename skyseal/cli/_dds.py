"""``skyseal dds-profile``: the Fast DDS profile that keeps DDS on this host, for other processes.

Every participant skyseal starts applies it itself; PX4's Micro XRCE-DDS agent and
other ROS 2 nodes on the drone need it too (docs/gateway.md, "DDS confined to the
drone"). Thin: :mod:`skyseal.flight._dds` makes the profile.
"""

from __future__ import annotations

import argparse
import shlex

from skyseal.cli import CliError

__all__ = ["register"]

_HELP = "print or write the Fast DDS profile that keeps DDS participants on this host"

_EPILOG = """\
Without --out the XML goes to stdout. With --out FILE it is written 0600 (an
existing file is refused) and the environment that applies it is printed:
  export FASTRTPS_DEFAULT_PROFILES_FILE=FILE FASTDDS_DEFAULT_PROFILES_FILE=FILE \\
    SKIP_DEFAULT_XML_FILE=1 ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST would make rmw_fastrtps add an unrestricted
UDP transport on top of the profile.) Verify with: ss -H -lunp

examples:
  skyseal dds-profile --out /etc/skyseal/fastdds-localhost.xml
  skyseal dds-profile | less
"""


def _cmd(args: argparse.Namespace) -> int:
    from skyseal.flight import profile_xml, write_profile  # noqa: PLC0415 - pure, no rclpy

    if args.out is None:
        print(profile_xml(), end="")
        return 0
    try:
        path = write_profile(args.out)
    except OSError as exc:
        raise CliError(f"{args.out}: {exc.strerror}") from None
    f = shlex.quote(str(path.resolve()))
    print(f"export FASTRTPS_DEFAULT_PROFILES_FILE={f} FASTDDS_DEFAULT_PROFILES_FILE={f} "
          "SKIP_DEFAULT_XML_FILE=1 ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``dds-profile`` command to the ``skyseal`` parser."""
    p = sub.add_parser("dds-profile", help=_HELP, description=_HELP[:1].upper() + _HELP[1:]
                       + ".", epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", metavar="FILE", help="write the profile to FILE (mode 0600)")
    p.set_defaults(func=_cmd)
