"""The Fast DDS profile that keeps skyseal's participants on this host (no ROS needed).

What the profile does to real participants is shown by
tests/bridge_ros2/test_dds_confinement.py (network namespaces, an attacker).
"""

from __future__ import annotations

import os
import re
import socket
import stat
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from skyseal.flight import (
    DdsConfinementError,
    confine_dds,
    confinement_check,
    profile_xml,
    write_profile,
)
from skyseal.flight._dds import udp_sockets

NS = "{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}"


def _find(root: ET.Element, path: str) -> list[ET.Element]:
    """``a/b/c`` below ``root``, each step in the Fast DDS profiles namespace."""
    return list(root.iterfind("./" + "/".join(NS + step for step in path.split("/"))))


def _text(root: ET.Element, path: str) -> list[str]:
    return [(e.text or "").strip() for e in _find(root, path)]


def test_profile_is_the_default_participant_loopback_and_shared_memory_only() -> None:
    root = ET.fromstring(profile_xml())  # noqa: S314 - our own constant
    (participant,) = _find(root, "profiles/participant")
    assert participant.get("is_default_profile") == "true"
    rtps = "rtps"
    assert _text(participant, f"{rtps}/useBuiltinTransports") == ["false"]
    used = _text(participant, f"{rtps}/userTransports/transport_id")
    kinds = {}
    for d in _find(root, "profiles/transport_descriptors/transport_descriptor"):
        (tid,) = _text(d, "transport_id")
        kinds[tid] = (_text(d, "type")[0], _text(d, "interfaceWhiteList/address"))
    assert sorted(kinds[t] for t in used) == [("SHM", []), ("UDPv4", ["127.0.0.1"])]
    builtin = f"{rtps}/builtin"
    assert _text(participant, f"{builtin}/metatrafficUnicastLocatorList/locator/udpv4/address") \
        == ["127.0.0.1"]
    assert _text(participant, f"{builtin}/initialPeersList/locator/udpv4/address") == ["127.0.0.1"]
    assert not list(participant.iter(f"{NS}metatrafficMulticastLocatorList"))
    assert not list(participant.iter(f"{NS}defaultMulticastLocatorList"))


def test_confine_dds_fills_a_child_environment() -> None:
    env = {"ROS_STATIC_PEERS": "10.0.0.9", "ROS_SUPER_CLIENT": "TRUE",
           "FASTDDS_ENVIRONMENT_FILE": "/tmp/x.json", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    path = confine_dds(env)
    assert env == {"FASTRTPS_DEFAULT_PROFILES_FILE": str(path),
                   "FASTDDS_DEFAULT_PROFILES_FILE": str(path), "SKIP_DEFAULT_XML_FILE": "1",
                   "ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",
                   "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    assert path.read_text(encoding="utf-8") == profile_xml()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert confine_dds({}) == path  # one file per process


@pytest.mark.parametrize("rmw", ["rmw_cyclonedds_cpp", "rmw_zenoh_cpp"])
def test_an_rmw_that_ignores_the_profile_is_refused(rmw: str) -> None:
    env = {"RMW_IMPLEMENTATION": rmw}
    with pytest.raises(DdsConfinementError, match=f"RMW_IMPLEMENTATION={rmw} ignores"):
        confine_dds(env)
    assert env == {"RMW_IMPLEMENTATION": rmw}


def test_write_profile_is_private_and_never_overwrites(tmp_path: Path) -> None:
    out = write_profile(tmp_path / "skyseal-dds.xml")
    assert out.read_text(encoding="utf-8") == profile_xml()
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    with pytest.raises(FileExistsError):
        write_profile(out)
    link = tmp_path / "link.xml"
    link.symlink_to(tmp_path / "elsewhere.xml")
    with pytest.raises(FileExistsError):  # O_EXCL: a dangling symlink is not followed
        write_profile(link)
    assert not (tmp_path / "elsewhere.xml").exists()


def test_udp_sockets_reads_this_process() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert ("127.0.0.1", port) in udp_sockets().values()
        assert ("127.0.0.1", port) in udp_sockets(os.getpid()).values()
    assert ("127.0.0.1", port) not in udp_sockets().values()


def test_confinement_check_passes_loopback_sockets() -> None:
    with confinement_check("probe"), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s6:
            s6.bind(("::1", 0))


def test_confinement_check_fails_a_socket_on_every_interface() -> None:
    """What an unconfined Fast DDS participant does: UDP on 0.0.0.0."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with pytest.raises(DdsConfinementError,
                           match=r"^probe: DDS is not confined to this host \(UDP bound on "
                                 r"0\.0\.0\.0:\d+\)"), confinement_check("probe"):
            s.bind(("0.0.0.0", 0))  # noqa: S104 - the exposure the check must catch
    finally:
        s.close()


def test_confinement_check_ignores_sockets_opened_before() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))  # noqa: S104 - e.g. another library's, not DDS's
        with confinement_check("probe"):
            pass


_PROBE = textwrap.dedent("""
    import os, sys
    from rclpy.context import Context
    from rclpy.node import Node
    from skyseal.flight import DdsConfinementError, confine_dds, confinement_check

    mode, domain = sys.argv[1], int(sys.argv[2])
    if mode in ("late", "gone"):  # a participant first, as a library might have made one
        early = Context()
        early.init(args=[], domain_id=domain)
        node = Node("skyseal_test_early", context=early)
        if mode == "gone":  # and gone again: Fast DDS has read its (default) profile
            node.destroy_node()
            early.try_shutdown()
    try:
        confine_dds()
        if mode == "LOCALHOST":  # rmw_fastrtps's range on top of the profile
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        ctx = Context()
        ctx.init(args=[], domain_id=domain)
        with confinement_check("probe"):
            probe = Node("skyseal_test_probe", context=ctx)  # kept: a node's sockets
    except DdsConfinementError as exc:
        print(exc)
    else:
        print("confined")
""")


@pytest.mark.ros
@pytest.mark.parametrize(("mode", "expected"), [
    ("SYSTEM_DEFAULT", r"^confined$"),
    # LOCALHOST makes rmw_fastrtps 8.4 add a UDPv4 transport without the white list
    ("LOCALHOST", r"^probe: DDS is not confined to this host \(UDP bound on 0\.0\.0\.0:"),
    ("late", r"^a DDS participant already exists in this process without the skyseal "),
    ("gone", r"^probe: DDS is not confined to this host \(UDP bound on 0\.0\.0\.0:"),
])
def test_real_participants(tmp_path: Path, mode: str, expected: str) -> None:
    """What Fast DDS really binds: loopback under the profile; refused otherwise."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("ROS_", "FASTRTPS_", "FASTDDS_")) and k != "SKIP_DEFAULT_XML_FILE"}
    env["ROS_LOG_DIR"] = str(tmp_path)
    r = subprocess.run([sys.executable, "-c", _PROBE, mode, str(os.getpid() % 200 + 21)],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120,
                       check=False)
    assert r.returncode == 0, r.stderr
    assert re.search(expected, r.stdout), r.stdout
