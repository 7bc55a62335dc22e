"""The simulated vehicle on real ROS 2 (rclpy + Fast DDS): PX4's offboard contract.

A test-side "PX4 client" node in another DDS participant does what px4_ros_com's
offboard_control does: stream OffboardControlMode + TrajectorySetpoint, send
DO_SET_MODE(offboard) and ARM, and watch /fmu/out. Waits are deadlines, not sleeps.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from px4_msgs.msg import (
    OffboardControlMode,
    TrajectorySetpoint,
    VehicleCommand,
    VehicleLocalPosition,
    VehicleOdometry,
    VehicleStatus,
)
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from skyseal.flight import NavState, VehicleParams
from skyseal.flight._ros_vehicle import PX4_IN_QOS, Px4Topics, SimVehicle

pytestmark = pytest.mark.ros

DEADLINE_S = 20.0
TOPICS = Px4Topics()
# What PX4's ROS 2 clients use to read /fmu/out (px4_ros_com: best effort, depth 5).
CLIENT_TRANSIENT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
CLIENT_VOLATILE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=5,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
FAST = VehicleParams(
    offboard_loss_timeout=0.5,
    failsafe_hold_time=0.5,
    land_speed=1.5,
    disarm_land_delay=0.5,
)


def _now_us() -> int:
    return time.time_ns() // 1000


class Client:
    """The PX4 client: publishes /fmu/in, records /fmu/out, spins its own executor."""

    def __init__(self, context: Context, *, qos: QoSProfile = CLIENT_TRANSIENT_QOS) -> None:
        self.node = Node("skyseal_test_px4_client", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        n = self.node
        self.hb_pub = n.create_publisher(OffboardControlMode, TOPICS.offboard_control_mode,
                                         PX4_IN_QOS)
        self.sp_pub = n.create_publisher(TrajectorySetpoint, TOPICS.trajectory_setpoint,
                                         PX4_IN_QOS)
        self.cmd_pub = n.create_publisher(VehicleCommand, TOPICS.vehicle_command, PX4_IN_QOS)
        self.status: list[tuple[float, VehicleStatus]] = []
        self.odom: list[VehicleOdometry] = []
        self.lpos: list[VehicleLocalPosition] = []
        n.create_subscription(VehicleStatus, TOPICS.vehicle_status,
                              lambda m: self.status.append((time.monotonic(), m)), qos)
        n.create_subscription(VehicleOdometry, TOPICS.vehicle_odometry, self.odom.append, qos)
        n.create_subscription(VehicleLocalPosition, TOPICS.vehicle_local_position,
                              self.lpos.append, qos)
        self.streaming = True
        self.setpoint = (0.0, 0.0, -3.0)
        self.last_hb = -math.inf

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()

    def heartbeat(self) -> None:
        self.hb_pub.publish(OffboardControlMode(timestamp=_now_us(), position=True))
        msg = TrajectorySetpoint(timestamp=_now_us(), yaw=0.0, yawspeed=math.nan)
        msg.position = [float(v) for v in self.setpoint]
        msg.velocity = [math.nan] * 3
        msg.acceleration = [math.nan] * 3
        msg.jerk = [math.nan] * 3
        self.sp_pub.publish(msg)
        self.last_hb = time.monotonic()

    def command(self, command: int, *params: float, target_system: int = 1) -> None:
        msg = VehicleCommand(timestamp=_now_us(), command=command, target_system=target_system,
                             target_component=1, source_system=1, source_component=1,
                             from_external=True)
        for i, value in enumerate(params):
            setattr(msg, f"param{i + 1}", float(value))
        self.cmd_pub.publish(msg)

    def latest_status(self) -> VehicleStatus | None:
        return self.status[-1][1] if self.status else None

    def spin_until(
        self,
        done: Callable[[], bool],
        *,
        each_tick: Callable[[], None] | None = None,
        timeout: float = DEADLINE_S,
        period: float = 0.05,
    ) -> bool:
        """Spin until done() or the deadline; heartbeats at 20 Hz while streaming."""
        deadline = time.monotonic() + timeout
        next_tick = 0.0
        while not done():
            now = time.monotonic()
            if now >= deadline:
                return False
            if now >= next_tick:
                if self.streaming:
                    self.heartbeat()
                if each_tick is not None:
                    each_tick()
                next_tick = now + period
            self.executor.spin_once(timeout_sec=0.01)
        return True


@contextmanager
def _client(context: Context, **kwargs: Any) -> Iterator[Client]:
    client = Client(context, **kwargs)
    try:
        yield client
    finally:
        client.close()


@contextmanager
def _vehicle(context: Context, **kwargs: Any) -> Iterator[SimVehicle]:
    with SimVehicle(context, **kwargs) as sim:
        yield sim


def _status_is(client: Client, *, nav: int, armed: bool) -> bool:
    s = client.latest_status()
    want = VehicleStatus.ARMING_STATE_ARMED if armed else VehicleStatus.ARMING_STATE_DISARMED
    return s is not None and s.nav_state == nav and s.arming_state == want


def _take_off(client: Client) -> None:
    """Stream, then DO_SET_MODE(1, 6) and ARM (re-sent each tick until the status shows
    both: best effort may lose one), as px4_ros_com's offboard_control does."""
    assert client.spin_until(lambda: client.latest_status() is not None), "no vehicle_status"
    start = time.monotonic()

    def offboard_and_arm() -> None:
        if time.monotonic() - start > 0.6:  # the stream first (PX4's rule)
            client.command(VehicleCommand.VEHICLE_CMD_DO_SET_MODE, 1.0, 6.0)
            client.command(VehicleCommand.VEHICLE_CMD_COMPONENT_ARM_DISARM,
                           float(VehicleCommand.ARMING_ACTION_ARM))

    ok = client.spin_until(
        lambda: _status_is(client, nav=VehicleStatus.NAVIGATION_STATE_OFFBOARD, armed=True),
        each_tick=offboard_and_arm,
    )
    assert ok, f"not armed in offboard: {client.latest_status()}"


# --- the flight -------------------------------------------------------------------------


def test_offboard_flight_then_heartbeat_loss_failsafe(
    ros_context_factory: Callable[[], Context],
) -> None:
    vehicle_ctx, client_ctx = ros_context_factory(), ros_context_factory()
    with _vehicle(vehicle_ctx, params=FAST) as sim, _client(client_ctx) as client:
        _take_off(client)
        status = client.latest_status()
        assert status is not None
        assert status.nav_state == int(NavState.OFFBOARD) == 14
        assert status.nav_state_user_intention == 14
        assert status.armed_time > 0
        assert not status.failsafe
        assert status.system_id == 1
        assert status.vehicle_type == VehicleStatus.VEHICLE_TYPE_ROTARY_WING

        # Climbs toward the setpoint (0, 0, -3): NED, so z goes negative.
        def near_target() -> bool:
            return bool(client.lpos) and abs(client.lpos[-1].z + 3.0) < 0.15

        assert client.spin_until(near_target), f"z={client.lpos[-1].z if client.lpos else None}"
        zs = [m.z for m in client.lpos]
        assert min(zs) < -2.8
        assert zs[0] > zs[-1]
        lpos = client.lpos[-1]
        assert all((lpos.xy_valid, lpos.z_valid, lpos.v_xy_valid, lpos.v_z_valid))
        assert lpos.heading_good_for_control
        assert abs(lpos.timestamp - _now_us()) < 2_000_000  # µs in the client's clock
        odom = client.odom[-1]
        assert odom.pose_frame == VehicleOdometry.POSE_FRAME_NED
        assert odom.velocity_frame == VehicleOdometry.VELOCITY_FRAME_NED
        assert odom.position[2] == pytest.approx(-3.0, abs=0.3)
        assert math.isclose(math.hypot(*odom.q), 1.0, abs_tol=1e-5)
        assert odom.timestamp > 0
        # Ascent speed stayed within MPC_Z_VEL_MAX_UP.
        assert min(m.vz for m in client.lpos) >= -FAST.max_speed_up - 0.05

        # The heartbeat stops: failsafe within COM_OF_LOSS_T (+ margin), hold, land, disarm.
        client.streaming = False
        stopped = client.last_hb
        ok = client.spin_until(lambda: bool(client.latest_status().failsafe))  # type: ignore[union-attr]  # a None here fails the test anyway
        assert ok, "no failsafe"
        seen_at, failsafe = next((t, s) for t, s in client.status if s.failsafe)
        assert seen_at - stopped < FAST.offboard_loss_timeout + 0.6
        assert seen_at - stopped > FAST.offboard_loss_timeout - 0.1
        assert failsafe.nav_state == VehicleStatus.NAVIGATION_STATE_AUTO_LOITER
        assert failsafe.nav_state_user_intention == VehicleStatus.NAVIGATION_STATE_OFFBOARD
        assert client.spin_until(
            lambda: client.latest_status().nav_state  # type: ignore[union-attr]  # a None here fails the test anyway
            == VehicleStatus.NAVIGATION_STATE_AUTO_LAND
        )
        assert client.spin_until(
            lambda: client.latest_status().arming_state  # type: ignore[union-attr]  # a None here fails the test anyway
            == VehicleStatus.ARMING_STATE_DISARMED
        ), "did not land and disarm"
        final = client.latest_status()
        assert final is not None
        assert final.latest_disarming_reason == VehicleStatus.ARM_DISARM_REASON_AUTO_DISARM_LAND
        assert not final.failsafe
        assert client.lpos[-1].z == pytest.approx(0.0, abs=0.01)
        counters = sim.counters
        assert counters["offboard_control_mode"] > 10
        assert counters["trajectory_setpoint"] > 10
        assert counters["dropped"] == 0


def test_out_topics_reach_px4_client_qos_profiles(
    ros_context_factory: Callable[[], Context],
) -> None:
    """Best effort + transient local (PX4 clients) and best effort + volatile both match
    the vehicle's writers; late joiners get the last sample from the transient writer."""
    vehicle_ctx, a_ctx, b_ctx = (ros_context_factory() for _ in range(3))
    with _vehicle(vehicle_ctx, rate_hz=50.0), _client(a_ctx, qos=CLIENT_TRANSIENT_QOS) as a, \
            _client(b_ctx, qos=CLIENT_VOLATILE_QOS) as b:
        a.streaming = b.streaming = False
        for client in (a, b):

            def all_arrived(c: Client = client) -> bool:
                return bool(c.status and c.odom and c.lpos)

            assert client.spin_until(all_arrived), "an /fmu/out topic did not arrive"
            status = client.latest_status()
            assert status is not None
            assert status.arming_state == VehicleStatus.ARMING_STATE_DISARMED
            assert status.nav_state == VehicleStatus.NAVIGATION_STATE_AUTO_LOITER
            assert client.lpos[-1].z == 0.0
        info = a.node.get_publishers_info_by_topic(TOPICS.vehicle_status)
        assert len(info) == 1
        assert info[0].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        assert info[0].qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        for topic in (TOPICS.offboard_control_mode, TOPICS.trajectory_setpoint,
                      TOPICS.vehicle_command):
            subs = a.node.get_subscriptions_info_by_topic(topic)
            assert len(subs) == 1, topic
            assert subs[0].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
            assert subs[0].qos_profile.durability == DurabilityPolicy.VOLATILE


def test_offboard_refused_without_stream_and_commands_for_others_ignored(
    ros_context_factory: Callable[[], Context],
) -> None:
    vehicle_ctx, client_ctx = ros_context_factory(), ros_context_factory()
    with _vehicle(vehicle_ctx) as sim, _client(client_ctx) as client:
        client.streaming = False
        assert client.spin_until(lambda: client.latest_status() is not None)
        # Sent until the vehicle has answered one: DENIED, there is no stream.
        ok = client.spin_until(
            lambda: bool(sim.commands),
            each_tick=lambda: client.command(VehicleCommand.VEHICLE_CMD_DO_SET_MODE, 1.0, 6.0),
        )
        assert ok, "command never arrived"
        assert sim.commands[0].command == VehicleCommand.VEHICLE_CMD_DO_SET_MODE
        assert sim.commands[0].ack.result.name == "DENIED"
        # Addressed to system 2: PX4 ignores it (no state change, no record).
        before = len(sim.commands)
        end = time.monotonic() + 0.5
        client.spin_until(
            lambda: time.monotonic() > end,
            each_tick=lambda: client.command(VehicleCommand.VEHICLE_CMD_COMPONENT_ARM_DISARM,
                                             1.0, target_system=2),
        )
        assert sim.state.armed is False
        assert all(r.command != 400 for r in sim.commands[before:])
        status = client.latest_status()
        assert status is not None
        assert status.nav_state == VehicleStatus.NAVIGATION_STATE_AUTO_LOITER


def test_malformed_inputs_never_stop_the_vehicle(
    ros_context_factory: Callable[[], Context],
) -> None:
    """Jazzy does not check field types on the publishing side: garbage, NaN, inf and
    absurd values arrive. The vehicle drops or neutralises them and keeps publishing."""
    vehicle_ctx, client_ctx = ros_context_factory(), ros_context_factory()
    with _vehicle(vehicle_ctx, params=FAST) as sim, _client(client_ctx) as client:
        _take_off(client)
        assert client.spin_until(lambda: bool(client.lpos) and client.lpos[-1].z < -1.0)

        bad: list[TrajectorySetpoint] = []
        huge = TrajectorySetpoint(yaw=0.0)
        huge.position = [1.0e30, 0.0, -3.0]  # absurd: dropped whole
        bad.append(huge)
        infs = TrajectorySetpoint(yaw=math.inf, yawspeed=-math.inf)
        infs.position = [math.inf, -math.inf, math.nan]  # inf -> uncontrolled
        bad.append(infs)
        short = TrajectorySetpoint()
        short.position = [1.0, 2.0]  # unchecked in Jazzy: serialised as garbage or zeros
        bad.append(short)

        sent = [0]

        def send_bad() -> None:
            # One per tick, after the tick's good setpoint: PX4's reader keeps only the
            # latest sample (depth 1), so this is the one the vehicle takes.
            client.sp_pub.publish(bad[sent[0] % len(bad)])
            sent[0] += 1
            client.command(999_999, math.nan, math.inf)  # unknown command id
            client.command(VehicleCommand.VEHICLE_CMD_DO_SET_MODE, math.nan, math.inf)

        client.setpoint = (0.0, 0.0, -3.0)
        ticks = sim.counters["ticks"]
        end = time.monotonic() + 1.5
        client.spin_until(lambda: time.monotonic() > end, each_tick=send_bad)
        assert sim.counters["dropped"] >= 1
        assert sim.counters["ticks"] > ticks + 50  # the loop kept running
        state = sim.state
        assert all(math.isfinite(v) for v in (*state.position, *state.velocity, state.yaw))
        assert state.nav_state is NavState.OFFBOARD
        assert abs(state.position[0]) < 50.0  # never flew off toward 1e30
        results = {r.command: r.ack.result.name for r in sim.commands}
        assert results[999_999] == "UNSUPPORTED"
        # Good setpoints still steer it.
        client.setpoint = (2.0, 0.0, -3.0)
        assert client.spin_until(lambda: abs(client.lpos[-1].x - 2.0) < 0.2)


def test_topics_can_be_namespaced() -> None:
    t = Px4Topics().namespaced("px4_1")
    assert t.trajectory_setpoint == "/px4_1/fmu/in/trajectory_setpoint"
    assert t.vehicle_status == "/px4_1/fmu/out/vehicle_status_v1"
    assert Px4Topics().namespaced("/") == Px4Topics()


def test_rate_must_be_positive(ros_context: Context) -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        SimVehicle(ros_context, rate_hz=0.0)


# --- the command ----------------------------------------------------------------------------

_CLI = """
import argparse, sys
from skyseal.cli import _sim
p = argparse.ArgumentParser(prog="skyseal")
sub = p.add_subparsers(dest="command", required=True)
_sim.register(sub)
args = p.parse_args(sys.argv[1:])
sys.exit(args.func(args))
"""


def test_sim_command_runs_until_sigterm(ros_domain_id: int, tmp_path: Path,
                                        ros_env: None) -> None:
    env = dict(os.environ, ROS_LOG_DIR=str(tmp_path / "log"))
    proc = subprocess.Popen(
        [sys.executable, "-c", _CLI, "sim", "--domain-id", str(ros_domain_id),
         "--rate", "50", "--offboard-loss-timeout", "0.5", "--json-status"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
    )
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(2)]
        assert lines[0].startswith("skyseal sim: running on ROS 2 domain"), lines
        assert '"mode": "AUTO_LOITER"' in lines[1]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert out.strip().endswith("skyseal sim: stopped")


def test_sim_command_rejects_bad_arguments(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", _CLI, "sim", "--domain-id", "999"],
        capture_output=True, text=True, timeout=60, cwd=tmp_path, check=False,
    )
    assert proc.returncode == 2
    assert "0..232" in proc.stderr
