"""A ``kind = "mavlink"`` route with the real sink: sealed setpoint → gateway → signed MAVLink.

The autopilot is skyseal.flight's simulated vehicle behind its MAVLink face,
which verifies MAVLink 2 signatures itself; the gateway builds its sink with
the default factory (``skyseal.flight``'s ``MavlinkSetpointSink``) from the
route's URL and key file.
"""

from __future__ import annotations

import contextlib
import logging
import secrets
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from test_gateway_support import (
    GRANTS,
    SETPOINT,
    connector,
    domain_id,
    keep_sending,
    listener,
    ros_context,
    ros_env,
    setpoint_cdr,
    wait_for,
)

from skyseal.bridge_ros2 import (
    Gateway,
    GatewayConfig,
    GatewayConfigError,
    GatewayError,
    message_type,
)
from skyseal.keyring import Fleet
from skyseal.transport import NodeOptions, SecureNode, SecurePublisher, Session

pytestmark = pytest.mark.ros

flight = pytest.importorskip("skyseal.flight")


def config(port: int, key_file: Path | None) -> str:
    signing = "insecure = true" if key_file is None else f'signing_key_file = "{key_file}"'
    return f"""
[gateway]
metrics_period_s = 0

[[route]]
name = "mavlink"
kind = "mavlink"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/mavlink_setpoint"
type = "{SETPOINT}"
url = "udpout:127.0.0.1:{port}"
{signing}
roles = ["gcs"]
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5.0
"""


@dataclass
class Link:
    gateway: Gateway
    vehicle: Any
    pub: SecurePublisher


@pytest.fixture
def link(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Link]:
    key = secrets.token_bytes(32)
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(key.hex() + "\n", encoding="ascii")
    key_file.chmod(0o600)
    with _link(tmp_path, monkeypatch, key, key_file) as made:
        yield made


@contextlib.contextmanager
def _link(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, key: bytes | None,
          key_file: Path | None) -> Iterator[Link]:
    ros_env(monkeypatch, str(tmp_path / "ros_log"))
    fleet = Fleet.create(name="mavlink-test")
    gcs, uav = fleet.enroll("gcs1", role="gcs"), fleet.enroll("uav1", role="uav")
    fleet.set_policy(GRANTS)
    ctx = ros_context(domain_id())
    sessions: list[Session] = []
    closers = []
    try:
        vehicle = flight.MavlinkVehicle(flight.Multirotor(), "udpin:127.0.0.1:0",
                                        signing_key=key)
        closers.append(vehicle.close)
        drone, endpoint = listener(sessions)
        ground = connector(sessions, endpoint)
        # one in-memory fleet and no key service: the nodes opt out explicitly
        quiet = NodeOptions(alerts=False, metrics_period=0, static_trust=True)
        node = SecureNode(drone, uav, fleet.trust, fleet.authorizer, policies=fleet.policies,
                          options=quiet)
        closers.append(node.close)
        gcs_node = SecureNode(ground, gcs, fleet.trust, fleet.authorizer,
                              policies=fleet.policies, options=quiet)
        closers.append(gcs_node.close)
        cfg = GatewayConfig.from_text(config(vehicle.local_port, key_file))
        gateway = Gateway(node, cfg, context=ctx)
        closers.append(gateway.close)
        pub = gcs_node.publisher("fleet/uav1/cmd/mavlink_setpoint",
                                 content_type=message_type(SETPOINT).content_type, block=True)
        yield Link(gateway=gateway, vehicle=vehicle, pub=pub)
    finally:
        for close in reversed(closers):
            close()
        for s in reversed(sessions):
            s.close()
        ctx.try_shutdown()


def test_verified_setpoints_reach_the_vehicle_signed(link: Link) -> None:
    metrics = link.vehicle.metrics
    good = setpoint_cdr(position=[1.0, 2.0, -3.0], yaw=0.5)
    assert keep_sending(lambda: link.pub.put(good), lambda: metrics()["setpoints"] >= 3)
    assert metrics()["accepted"] >= 3          # every frame's MAVLink 2 signature verified
    assert metrics()["unsigned_refused"] == 0
    assert link.gateway.count("mavlink", "accepted") >= 3
    # outside the fence: the gateway stops it, the vehicle never sees it
    assert wait_for(lambda: metrics()["setpoints"] == link.gateway.count("mavlink", "accepted"))
    seen = metrics()["setpoints"]
    forwarded = link.gateway.count("mavlink", "accepted")
    for _ in range(5):
        link.pub.put(setpoint_cdr(position=[50.0, 0.0, -3.0], yaw=0.5))
    assert wait_for(lambda: link.gateway.count("mavlink", "rejected_geofence") == 5)
    assert link.gateway.count("mavlink", "accepted") == forwarded
    assert metrics()["setpoints"] == seen  # (UDP on loopback: anything sent would be here)


def test_key_file_must_be_private(tmp_path: Path) -> None:
    from skyseal.bridge_ros2 import mavlink_sink  # noqa: PLC0415

    key_file = tmp_path / "k"
    key_file.write_bytes(secrets.token_bytes(32))
    key_file.chmod(0o644)
    (route,) = GatewayConfig.from_text(config(9, key_file)).routes
    with pytest.raises(GatewayError, match=r"accessible by group or others .* chmod 600"):
        mavlink_sink(route)
    key_file.chmod(0o600)
    key_file.write_bytes(b"short")
    with pytest.raises(GatewayError, match="32 bytes or 64 hex digits"):
        mavlink_sink(route)


def test_unsigned_route_needs_insecure_and_is_warned_about(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    """Without a key a route refuses to load; with insecure = true it works and warns once."""
    with pytest.raises(GatewayConfigError, match=r"needs signing_key_file .*insecure = true"):
        GatewayConfig.from_text(config(9, None).replace("insecure = true", ""))
    caplog.set_level(logging.WARNING, logger="skyseal.bridge_ros2")
    with _link(tmp_path, monkeypatch, None, None) as unsigned:
        warned = [r.getMessage() for r in caplog.records if "unsigned" in r.getMessage()]
        assert len(warned) == 1
        assert "route 'mavlink' sends MAVLink to udpout:127.0.0.1:" in warned[0]
        assert "unsigned (insecure = true)" in warned[0]
        metrics = unsigned.vehicle.metrics
        good = setpoint_cdr(position=[1.0, 2.0, -3.0], yaw=0.5)
        assert keep_sending(lambda: unsigned.pub.put(good), lambda: metrics()["setpoints"] >= 3)
        assert not unsigned.vehicle.signed
