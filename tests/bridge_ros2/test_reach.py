"""The gateway's start-up check: what it sends reaches someone under the policy, or a line says not.

The check itself is pure (``skyseal.bridge_ros2._reach``); the gateway object and
process that print it are in test_gateway_reach.py.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from skyseal.bridge_ros2 import GatewayConfig
from skyseal.bridge_ros2._reach import Flow, unreached
from skyseal.crypto import Family
from skyseal.keyring import Fleet

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

OLD_README_GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]

[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]
"""
"""What the README's walk-through signed before: commands only."""


def flows(name: str = "uav1") -> list[Flow]:
    """examples/gateway.toml's routes, its alerts and metrics, and the node's own."""
    config = GatewayConfig.from_file(EXAMPLES / "gateway.toml")
    out = [Flow(label=f"route {r.name!r}", keyexpr=r.bind(name).keyexpr,
                outbound=r.direction == "outbound", family=Family.ED25519)
           for r in config.routes]
    out += [Flow(label=label, keyexpr=key, outbound=True, family=Family.ED25519)
            for label, key in (("gateway alerts", f"@skyseal/alerts/{name}/gateway"),
                               ("gateway metrics", f"@skyseal/metrics/{name}/gateway"),
                               ("node alerts", f"@skyseal/alerts/{name}"),
                               ("node metrics", f"@skyseal/metrics/{name}"))]
    return out


@pytest.fixture(scope="module")
def fleet() -> Fleet:
    fleet = Fleet.create(name="reach-test")
    for name, role in (("gcs1", "gcs"), ("uav1", "uav"), ("uav2", "uav")):
        fleet.enroll(name, role=role)
    return fleet


def check(fleet: Fleet, grants: str, *, name: str = "uav1",
          known: tuple[str, ...] | None = None) -> tuple[str, ...]:
    fleet.set_policy(grants)
    peers = [p for p in fleet.trust.peers() if known is None or p.name in known]
    (me,) = fleet.trust.by_name(name)
    return unreached(flows(name), policy=fleet.policies.current, peers=peers, me=me,
                     now_us=time.time_ns() // 1000)


def test_the_example_grants_let_every_flow_of_the_example_gateway_reach_someone(
        fleet: Fleet) -> None:
    grants = (EXAMPLES / "grants.toml").read_text(encoding="utf-8")
    assert check(fleet, grants) == ()
    assert check(fleet, grants, name="uav2") == ()  # ${name}: not written for uav1 alone


def test_command_only_grants_warn_once_per_output(fleet: Fleet) -> None:
    lines = check(fleet, OLD_README_GRANTS)
    labels = [line.split(" (", 1)[0] for line in lines]
    assert labels == ["route 'odometry'", "route 'status'", "gateway alerts", "gateway metrics",
                      "node alerts", "node metrics"]
    odometry = lines[0]
    assert odometry.startswith("route 'odometry' (fleet/uav1/telemetry/vehicle_odometry): ")
    assert "uav1 (role uav) may not publish on it" in odometry
    assert "no role or node may subscribe to it" in odometry
    assert "no_recipients" in odometry


def test_a_reader_granted_but_unknown_is_named(fleet: Fleet) -> None:
    grants = (EXAMPLES / "grants.toml").read_text(encoding="utf-8")
    lines = check(fleet, grants, known=("uav1",))
    assert len(lines) == 6  # the inbound routes still reach uav1 itself
    assert all("the policy lets role gcs read it, but none of the 1 nodes" in ln for ln in lines)
    assert not any("may not publish" in ln for ln in lines)


def test_publish_granted_but_nobody_reads(fleet: Fleet) -> None:
    grants = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**", "@skyseal/alerts/${name}/**",
           "@skyseal/metrics/${name}/**"]
subscribe = ["fleet/${name}/cmd/**"]
"""
    lines = check(fleet, grants)
    assert len(lines) == 6
    assert not any("may not publish" in ln for ln in lines)
    assert all("no role or node may subscribe to it" in ln for ln in lines)


def test_an_inbound_route_the_node_may_not_subscribe_to(fleet: Fleet) -> None:
    grants = (EXAMPLES / "grants.toml").read_text(encoding="utf-8").replace(
        'subscribe = ["fleet/${name}/cmd/**"]', 'subscribe = ["fleet/${name}/cmd/vehicle_command"]')
    (line,) = check(fleet, grants)
    assert line.startswith("route 'setpoint' (fleet/uav1/cmd/trajectory_setpoint): uav1 "
                           "(role uav) may not subscribe to it")


def test_signed_only_outputs_need_no_recipient(fleet: Fleet) -> None:
    fleet.set_policy(OLD_README_GRANTS.replace('subscribe = ["fleet/${name}/cmd/**"]',
                                               'subscribe = ["fleet/${name}/cmd/**"]\n'
                                               'publish = ["public/${name}/**"]'))
    (me,) = fleet.trust.by_name("uav1")
    flow = Flow(label="route 'beacon'", keyexpr="public/uav1/beacon", outbound=True,
                encrypted=False)
    assert unreached([flow], policy=fleet.policies.current, peers=fleet.trust.peers(), me=me,
                     now_us=time.time_ns() // 1000) == ()


def test_no_policy_is_one_line_per_flow(fleet: Fleet) -> None:
    (me,) = fleet.trust.by_name("uav1")
    lines = unreached(flows(), policy=None, peers=fleet.trust.peers(), me=me, now_us=0)
    assert len(lines) == len(flows())
    assert all("no policy yet" in ln for ln in lines)
