"""Fast DDS confined to this host: the one XML profile every participant skyseal starts uses.

Why: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` limits *discovery* only. Under it
rmw_fastrtps 8.4 (Jazzy) turns the built-in transports off and adds its own shared
memory and UDPv4 transports, the UDPv4 one with no interface list, so every
participant still binds UDP on ``0.0.0.0`` and on each interface's address. A node
elsewhere that names the drone in ``ROS_STATIC_PEERS`` is answered, and then reads
and writes every topic (docs/gateway.md, "DDS confinement").

What the profile (:func:`profile_xml`) says, for Fast DDS 2.14 (the default
participant profile, ``is_default_profile="true"``):

- ``useBuiltinTransports=false``; one UDPv4 transport whose ``interfaceWhiteList``
  is ``127.0.0.1`` (Fast DDS then binds, and sends from, that address only) with
  ``maxInitialPeersRange`` 32 (what rmw_fastrtps uses for LOCALHOST: participants
  0..31 on this host find each other); and shared memory, which is host-local and
  carries data between local participants as before;
- metatraffic unicast on ``127.0.0.1``, no metatraffic multicast (an explicit
  unicast list keeps Fast DDS from adding its default multicast locator), initial
  peers ``127.0.0.1`` only;
- user data on the locators the two transports give by default: shared memory and
  UDPv4 on the white-listed ``127.0.0.1``. Fast DDS XML has no shared-memory
  locator, so an explicit UDP list here would turn shared memory off for data.

How it is applied (:func:`confine_dds`): Fast DDS reads
``FASTRTPS_DEFAULT_PROFILES_FILE`` (2.x; ``FASTDDS_DEFAULT_PROFILES_FILE`` from 3.0,
set too) once per process, when rmw_fastrtps creates the first participant (on an
rclpy context's first node). The profile goes to a 0600 file in a private 0700
temporary directory, removed at exit; a world-writable path would let another
local user swap in an open profile before it is read. ``SKIP_DEFAULT_XML_FILE=1``
stops Fast DDS from also loading a ``DEFAULT_FASTRTPS_PROFILES.xml`` from the
working directory, whose default profile would replace this one.
``ROS_AUTOMATIC_DISCOVERY_RANGE`` is set to ``SYSTEM_DEFAULT``, not ``LOCALHOST``:
under ``LOCALHOST`` rmw_fastrtps adds its unrestricted UDPv4 transport *on top of*
the XML's (measured with ``ss -lunp``: sockets on ``0.0.0.0`` and the interface's
address reappear), while under ``SYSTEM_DEFAULT`` it leaves the XML's participant
settings alone. Variables that would add peers or transports are removed:
``ROS_STATIC_PEERS``, ``ROS_LOCALHOST_ONLY``, ``ROS_DISCOVERY_SERVER`` and
``ROS_SUPER_CLIENT`` (Fast DDS turns a participant into a discovery-server client,
with transports of its own), ``FASTDDS_ENVIRONMENT_FILE`` (which can set them) and
``FASTDDS_BUILTIN_TRANSPORTS``. Another RMW than rmw_fastrtps would ignore the
profile: :func:`confine_dds` refuses it.

Checks: :func:`confine_dds` refuses to run after this process already has a Fast
DDS participant it did not confine (its profile would be ignored), and
:func:`confinement_check` wraps the creation of a context's first node and fails
if any UDP socket that appeared meanwhile is bound to anything but loopback. A
profile Fast DDS could not parse (it then logs and uses its defaults) fails there
instead of running open.

Why here: the vehicle side (:class:`~skyseal.flight.SimVehicle`) and the gateway
both start participants, and ``skyseal.bridge_ros2`` may import ``skyseal.flight``
but not the other way round. The module is pure: it imports no rclpy, writes one
file and sets environment variables, which is all Fast DDS reads.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import sys
import tempfile
import threading
from collections.abc import Iterator, MutableMapping
from pathlib import Path

from skyseal.flight.errors import DdsConfinementError

__all__ = [
    "PROFILE_ENV",
    "PROFILE_NAME",
    "DdsConfinementError",
    "confine_dds",
    "confinement_check",
    "profile_xml",
    "udp_sockets",
    "write_profile",
]

PROFILE_NAME = "skyseal_confined"
"""The participant profile's name in the XML."""

PROFILE_ENV = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
"""Where Fast DDS 2.x and 3.x look for the XML profile file."""

_DROPPED = ("ROS_STATIC_PEERS", "ROS_LOCALHOST_ONLY", "ROS_DISCOVERY_SERVER",
            "ROS_SUPER_CLIENT", "FASTDDS_ENVIRONMENT_FILE", "FASTDDS_BUILTIN_TRANSPORTS")
_FAST_RMWS = ("rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")

_XML = f"""\
<?xml version="1.0" encoding="UTF-8" ?>
<!-- skyseal: every DDS participant on this host only (loopback UDP and shared memory).
     Give it to any other ROS 2 process on the drone with
     FASTRTPS_DEFAULT_PROFILES_FILE=<this file> (Fast DDS 3: FASTDDS_DEFAULT_PROFILES_FILE),
     SKIP_DEFAULT_XML_FILE=1 and ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>skyseal_udp_loopback</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>skyseal_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="{PROFILE_NAME}" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>skyseal_udp_loopback</transport_id>
          <transport_id>skyseal_shm</transport_id>
        </userTransports>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def profile_xml() -> str:
    """The Fast DDS XML profile that confines a process's participants to this host."""
    return _XML


def write_profile(path: str | os.PathLike[str]) -> Path:
    """Write the profile to a new file ``path``, mode 0600 (refused if it exists).

    Returns:
        The path written.

    Raises:
        OSError: the file exists or cannot be created.
    """
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(_XML)
    return p


class _State:
    """This process's profile file, and whether it was in place before any participant."""

    lock = threading.Lock()
    path: Path | None = None
    confined = False


def _own_profile() -> Path:
    """This process's private copy of the profile (made once, removed at exit). Lock held."""
    if _State.path is None or not _State.path.is_file():
        directory = Path(tempfile.mkdtemp(prefix="skyseal-dds-"))  # mode 0700
        atexit.register(shutil.rmtree, directory, ignore_errors=True)
        _State.path = write_profile(directory / "fastdds-profile.xml")
    return _State.path


def _has_participant() -> bool:
    """Whether Fast DDS already made a participant here (it maps its shared memory then)."""
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            # a path Fast DDS names, matched in our own memory map, never opened
            return any("/dev/shm/fastrtps_" in line for line in fh)  # noqa: S108 - Fast DDS's path, read
    except OSError:  # not Linux: confinement_check still inspects the sockets
        return False


def confine_dds(environ: MutableMapping[str, str] | None = None) -> Path:
    """Make every DDS participant created from now on stay on this host.

    Call it before the first rclpy context of the process is initialised (rcl reads
    ``ROS_AUTOMATIC_DISCOVERY_RANGE`` then) and before its first node (Fast DDS reads
    the profile then). Calling it again is harmless. With ``environ`` other than
    ``os.environ`` it only fills that mapping (for a child process's environment,
    which then uses this process's profile file while this process lives).

    Args:
        environ: the environment to change; default ``os.environ``.

    Returns:
        The profile file the environment now names.

    Raises:
        DdsConfinementError: ``RMW_IMPLEMENTATION`` names an RMW that ignores Fast DDS
            profiles, or this process already has a participant it did not confine.
    """
    own = environ is None or environ is os.environ
    env: MutableMapping[str, str] = os.environ if environ is None else environ
    rmw = env.get("RMW_IMPLEMENTATION", "").strip()
    if rmw and rmw not in _FAST_RMWS:
        raise DdsConfinementError(f"RMW_IMPLEMENTATION={rmw} ignores the Fast DDS profile "
                                  "that keeps DDS on this host; use rmw_fastrtps_cpp")
    with _State.lock:
        if own and not _State.confined:
            if _has_participant():
                raise DdsConfinementError(
                    "a DDS participant already exists in this process without the skyseal "
                    "profile (Fast DDS reads it once): confine DDS before the first rclpy node")
            _State.confined = True
        path = _own_profile()
    for name in PROFILE_ENV:
        env[name] = str(path)
    env["SKIP_DEFAULT_XML_FILE"] = "1"
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
    env["RMW_IMPLEMENTATION"] = rmw or _FAST_RMWS[0]
    for name in _DROPPED:
        env.pop(name, None)
    return path


def udp_sockets(pid: int | str = "self") -> dict[int, tuple[str, int]]:
    """The UDP sockets process ``pid`` holds: inode -> (local address, port).

    Reads ``/proc/<pid>/fd`` and ``/proc/<pid>/net/udp{,6}`` (Linux); empty where
    there is no ``/proc``.
    """
    base = Path("/proc") / str(pid)
    inodes: set[int] = set()
    with contextlib.suppress(OSError):
        for fd in (base / "fd").iterdir():
            with contextlib.suppress(OSError):
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(int(target[8:-1]))
    out: dict[int, tuple[str, int]] = {}
    for table in ("udp", "udp6"):
        with contextlib.suppress(OSError), open(base / "net" / table, encoding="ascii") as fh:
            next(fh, None)  # header
            for row in fh:
                cols = row.split()
                if len(cols) > 9 and int(cols[9]) in inodes:
                    out[int(cols[9])] = _address(cols[1])
    return out


def _address(hex_addr: str) -> tuple[str, int]:
    """``0100007F:1CE8`` (the kernel's host-order hex) -> ("127.0.0.1", 7400)."""
    import ipaddress  # noqa: PLC0415 - only when sockets are inspected

    host, port = hex_addr.split(":")
    raw = bytes.fromhex(host)
    if sys.byteorder == "little":  # each 32-bit word is printed in host order
        raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return str(ipaddress.ip_address(raw)), int(port, 16)


def _loopback(address: str) -> bool:
    import ipaddress  # noqa: PLC0415

    ip = ipaddress.ip_address(address)
    mapped = getattr(ip, "ipv4_mapped", None)
    return bool((mapped or ip).is_loopback)


@contextlib.contextmanager
def confinement_check(what: str = "the ROS 2 node") -> Iterator[None]:
    """Around the creation of a context's first node: fail if DDS bound off loopback.

    The participant (and its sockets) comes with the first node. Every UDP socket
    this process gained inside the block must be bound to a loopback address;
    nothing else in skyseal opens UDP sockets meanwhile (Zenoh links are TCP,
    scouting is off).

    Raises:
        DdsConfinementError: a new UDP socket listens on another address.
    """
    before = set(udp_sockets())
    yield
    exposed = sorted({f"{a}:{p}" for inode, (a, p) in udp_sockets().items()
                      if inode not in before and not _loopback(a)})
    if exposed:
        raise DdsConfinementError(f"{what}: DDS is not confined to this host (UDP bound on "
                                  f"{', '.join(exposed[:4])}); was the skyseal profile "
                                  "replaced or unreadable?")
