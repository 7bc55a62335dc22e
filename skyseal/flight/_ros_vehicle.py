"""The simulated multirotor on PX4's ROS 2 topics (px4_msgs, PX4 v1.16 uXRCE-DDS names).

:class:`SimVehicle` runs a :class:`~skyseal.flight._model.Multirotor` at a fixed rate
on the wall clock and speaks PX4's offboard contract, so a client written for a real
PX4 (px4_ros_com's ``offboard_control``, the skyseal gateway) flies it unchanged:

- reads ``/fmu/in/offboard_control_mode``, ``/fmu/in/trajectory_setpoint`` and
  ``/fmu/in/vehicle_command`` with PX4's reader QoS (best effort, volatile);
- writes ``/fmu/out/vehicle_odometry``, ``/fmu/out/vehicle_local_position`` and
  ``/fmu/out/vehicle_status_v1`` with PX4's writer QoS (best effort, transient local).

Usage::

    ctx = Context(); ctx.init(domain_id=7)
    with SimVehicle(ctx, params=VehicleParams(offboard_loss_timeout=1.0)) as sim:
        ...                       # sim.state, sim.counters

Everything ROS (and rclpy's ``Any``) stays in this module. Callbacks validate what
they receive: a sample that cannot be used is counted and dropped, never raised.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from px4_msgs.msg import (
    OffboardControlMode,
    TrajectorySetpoint,
    VehicleCommand,
    VehicleLocalPosition,
    VehicleOdometry,
    VehicleStatus,
)
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from skyseal.flight._dds import confine_dds, confinement_check
from skyseal.flight._model import (
    Ack,
    CommandResult,
    Multirotor,
    NavState,
    VehicleParams,
    VehicleState,
)

__all__ = [
    "PX4_IN_QOS",
    "PX4_OUT_QOS",
    "CommandRecord",
    "Px4Topics",
    "SimVehicle",
]

# rclpy is untyped: its classes are used through Any-typed names, inside this module.
_QoS: Any = QoSProfile
_Node: Any = Node

# PX4 v1.16 uXRCE-DDS client (docs "uXRCE-DDS > PX4 ROS 2 QoS Settings"): subscribers
# best effort + volatile, keep last; publishers best effort + transient local, keep
# last (XRCE depth 0; DDS needs at least 1).
PX4_IN_QOS: QoSProfile = _QoS(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
PX4_OUT_QOS: QoSProfile = _QoS(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
_COMMAND_QOS: QoSProfile = _QoS(
    history=HistoryPolicy.KEEP_LAST,
    depth=8,  # VehicleCommand.ORB_QUEUE_LENGTH: PX4 queues this many commands
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)

# Setpoints beyond these magnitudes are treated as malformed and dropped whole: no
# flight in this simulator is 100 km from home or faster than 1 km/s.
_MAX_ABS_POSITION = 1.0e5  # m
_MAX_ABS_VELOCITY = 1.0e3  # m/s
_MAX_ABS_ACCELERATION = 1.0e3  # m/s^2
_MAX_ABS_YAWSPEED = 1.0e3  # rad/s
_MAX_STEP = 0.1  # s: a longer stall of the loop slows the simulation instead
_STATUS_PERIOD = 0.2  # s; also published at once on every change
_LOCAL_POSITION_DIVIDER = 2  # vehicle_local_position at half the loop rate

# Navigation states this simulator can be switched into (VehicleStatus masks).
_SELECTABLE_MASK = sum(
    1 << int(n)
    for n in (
        NavState.AUTO_LOITER,
        NavState.AUTO_RTL,
        NavState.OFFBOARD,
        NavState.AUTO_TAKEOFF,
        NavState.AUTO_LAND,
    )
)


@dataclass(frozen=True, slots=True, kw_only=True)
class Px4Topics:
    """PX4 v1.16 DDS topic names; ``namespaced("px4_1")`` for a multi-vehicle setup."""

    offboard_control_mode: str = "/fmu/in/offboard_control_mode"
    trajectory_setpoint: str = "/fmu/in/trajectory_setpoint"
    vehicle_command: str = "/fmu/in/vehicle_command"
    vehicle_odometry: str = "/fmu/out/vehicle_odometry"
    vehicle_local_position: str = "/fmu/out/vehicle_local_position"
    # VehicleStatus.MESSAGE_VERSION == 1 in v1.16, so PX4 adds the _v1 suffix.
    vehicle_status: str = "/fmu/out/vehicle_status_v1"

    def namespaced(self, namespace: str) -> Px4Topics:
        """The same names under ``/<namespace>`` (PX4's ``uxrce_dds_client -n``)."""
        ns = "/" + namespace.strip("/")
        if ns == "/":
            return self
        return Px4Topics(
            offboard_control_mode=ns + self.offboard_control_mode,
            trajectory_setpoint=ns + self.trajectory_setpoint,
            vehicle_command=ns + self.vehicle_command,
            vehicle_odometry=ns + self.vehicle_odometry,
            vehicle_local_position=ns + self.vehicle_local_position,
            vehicle_status=ns + self.vehicle_status,
        )


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """One VehicleCommand handled: its id, the answer, and the model time."""

    command: int
    ack: Ack
    time_s: float


def _vec3(values: Any, limit: float) -> tuple[float, float, float] | None:
    """Three floats (NaN kept, inf -> NaN) or None when malformed or out of range."""
    try:
        items = [float(v) for v in values]
    except (TypeError, ValueError):
        return None
    if len(items) != 3:
        return None
    out = [math.nan if math.isinf(v) else v for v in items]
    if any(abs(v) > limit for v in out if not math.isnan(v)):
        return None
    return (out[0], out[1], out[2])


def _scalar(value: Any, limit: float) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    if math.isinf(v):
        return math.nan
    if not math.isnan(v) and abs(v) > limit:
        return None
    return v


class SimVehicle:
    """A :class:`Multirotor` on PX4's ROS 2 topics, spun by its own executor thread.

    Args:
        context: an initialised rclpy context (its domain id is the vehicle's).
        params: model and PX4-parameter values.
        rate_hz: model and vehicle_odometry rate (wall clock).
        topics: topic names.
        node_name: the ROS node name.
        system_id: MAVLink system id (VehicleCommand.target_system must match or be 0).
        component_id: MAVLink component id (target_component must match or be 0).
        home: (lat [deg], lon [deg], alt AMSL [m]) of the local origin.
        on_change: called from the executor thread with the new state whenever
            arming, nav_state or failsafe changes; must not block.

    Raises:
        ValueError: ``rate_hz`` is not a positive finite number.
    """

    def __init__(
        self,
        context: Context,
        *,
        params: VehicleParams | None = None,
        rate_hz: float = 100.0,
        topics: Px4Topics | None = None,
        node_name: str = "skyseal_sim_px4",
        system_id: int = 1,
        component_id: int = 1,
        home: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
        on_change: Callable[[VehicleState], None] | None = None,
    ) -> None:
        if not isinstance(rate_hz, int | float) or not math.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError("rate_hz must be a positive finite number")
        self._context = context
        self._node_name = node_name
        self._model = Multirotor(params)
        self._rate_hz = float(rate_hz)
        self._topics = topics if topics is not None else Px4Topics()
        self._system_id = system_id
        self._component_id = component_id
        self._home = home
        self._on_change = on_change
        self._lock = threading.Lock()
        self._state = self._model.state
        self._counters: dict[str, int] = {
            "offboard_control_mode": 0,
            "trajectory_setpoint": 0,
            "vehicle_command": 0,
            "dropped": 0,
            "ticks": 0,
        }
        self._commands: list[CommandRecord] = []
        self._boot = time.monotonic()
        self._last_tick: float | None = None
        self._last_status_pub = -math.inf
        self._last_key: tuple[object, ...] | None = None
        self._tick_count = 0
        self._node: Any = None
        self._executor: SingleThreadedExecutor | None = None
        self._thread: threading.Thread | None = None
        self._owned_context: Context | None = None
        self._start()

    @classmethod
    def open(cls, *, domain_id: int, **kwargs: Any) -> SimVehicle:
        """A vehicle on its own rclpy context for ``domain_id``; closing it shuts that down.

        Its DDS participant stays on this host (:func:`skyseal.flight.confine_dds`:
        loopback UDP and shared memory only; this changes the process environment).
        Other arguments are those of the constructor.

        Raises:
            ValueError: ``domain_id`` is outside 0..232 (what Fast DDS accepts).
            DdsConfinementError: DDS could not be kept on this host.
        """
        if isinstance(domain_id, bool) or not isinstance(domain_id, int) or not (
            0 <= domain_id <= 232
        ):
            raise ValueError("domain_id must be an integer in 0..232")
        confine_dds()
        context = Context()
        context.init(domain_id=domain_id)
        vehicle: SimVehicle | None = None
        try:
            with confinement_check("the simulated vehicle"):  # the first node: participant
                vehicle = cls(context, **kwargs)
        except BaseException:
            if vehicle is not None:
                vehicle.close()
            context.try_shutdown()
            raise
        vehicle._owned_context = context
        return vehicle

    # --- lifecycle -----------------------------------------------------------------

    def _start(self) -> None:
        node: Any = _Node(self._node_name, context=self._context)
        try:
            t = self._topics
            node.create_subscription(
                OffboardControlMode, t.offboard_control_mode, self._on_offboard, PX4_IN_QOS
            )
            node.create_subscription(
                TrajectorySetpoint, t.trajectory_setpoint, self._on_setpoint, PX4_IN_QOS
            )
            node.create_subscription(
                VehicleCommand, t.vehicle_command, self._on_command, _COMMAND_QOS
            )
            self._pub_odom = node.create_publisher(VehicleOdometry, t.vehicle_odometry, PX4_OUT_QOS)
            self._pub_lpos = node.create_publisher(
                VehicleLocalPosition, t.vehicle_local_position, PX4_OUT_QOS
            )
            self._pub_status = node.create_publisher(VehicleStatus, t.vehicle_status, PX4_OUT_QOS)
            self._timer = node.create_timer(
                1.0 / self._rate_hz, self._tick, clock=Clock(clock_type=ClockType.STEADY_TIME)
            )
            executor = SingleThreadedExecutor(context=self._context)
            executor.add_node(node)
        except BaseException:
            node.destroy_node()
            raise
        self._node = node
        self._executor = executor
        self._thread = threading.Thread(target=self._spin, name="skyseal-sim-px4", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        executor = self._executor
        assert executor is not None
        with contextlib.suppress(ExternalShutdownException):  # context shut down under us
            executor.spin()

    def close(self) -> None:
        """Stop the executor thread and destroy the node. Idempotent."""
        executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(timeout_sec=5.0)
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        node, self._node = self._node, None
        if node is not None:
            node.destroy_node()
        context, self._owned_context = self._owned_context, None
        if context is not None:
            context.try_shutdown()

    def __enter__(self) -> SimVehicle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- reading -------------------------------------------------------------------

    @property
    def state(self) -> VehicleState:
        """The vehicle state after the latest tick."""
        with self._lock:
            return self._state

    @property
    def counters(self) -> dict[str, int]:
        """Samples received per input topic, samples dropped as malformed, loop ticks."""
        with self._lock:
            return dict(self._counters)

    @property
    def commands(self) -> list[CommandRecord]:
        """Every VehicleCommand handled so far (addressed to this vehicle), oldest first."""
        with self._lock:
            return list(self._commands)

    @property
    def topics(self) -> Px4Topics:
        """The topic names in use."""
        return self._topics

    # --- callbacks (executor thread) -------------------------------------------------

    def _drop(self) -> None:
        with self._lock:
            self._counters["dropped"] += 1

    def _on_offboard(self, msg: OffboardControlMode) -> None:
        try:
            flags = {
                name: getattr(msg, name) is True
                for name in (
                    "position",
                    "velocity",
                    "acceleration",
                    "attitude",
                    "body_rate",
                    "thrust_and_torque",
                    "direct_actuator",
                )
            }
            with self._lock:
                self._counters["offboard_control_mode"] += 1
                self._model.offboard_heartbeat(**flags)
        except Exception:  # noqa: BLE001 - outermost callback boundary: count and drop
            self._drop()

    def _on_setpoint(self, msg: TrajectorySetpoint) -> None:
        try:
            position = _vec3(msg.position, _MAX_ABS_POSITION)
            velocity = _vec3(msg.velocity, _MAX_ABS_VELOCITY)
            acceleration = _vec3(msg.acceleration, _MAX_ABS_ACCELERATION)
            yaw = _scalar(msg.yaw, 1.0e3)
            yawspeed = _scalar(msg.yawspeed, _MAX_ABS_YAWSPEED)
            if None in (position, velocity, acceleration, yaw, yawspeed):
                self._drop()
                return
            with self._lock:
                self._counters["trajectory_setpoint"] += 1
                self._model.set_setpoint(
                    position=position,
                    velocity=velocity,
                    acceleration=acceleration,
                    yaw=math.nan if yaw is None else yaw,
                    yawspeed=math.nan if yawspeed is None else yawspeed,
                )
        except Exception:  # noqa: BLE001 - outermost callback boundary: count and drop
            self._drop()

    def _on_command(self, msg: VehicleCommand) -> None:
        try:
            target_system = int(msg.target_system)
            target_component = int(msg.target_component)
            if target_system not in (0, self._system_id) or target_component not in (
                0,
                self._component_id,
            ):
                return  # not for us: PX4 ignores it silently
            command = int(msg.command)
            params = [
                float(msg.param1),
                float(msg.param2),
                float(msg.param3),
                float(msg.param4),
                float(msg.param5),
                float(msg.param6),
                float(msg.param7),
            ]
            with self._lock:
                self._counters["vehicle_command"] += 1
                ack = self._model.command(command, params)
                self._commands.append(CommandRecord(command, ack, self._model.time_s))
                del self._commands[:-100]
            if self._node is not None and ack.result is not CommandResult.ACCEPTED:
                self._node.get_logger().info(
                    f"command {command}: {ack.result.name} {ack.reason}".rstrip(),
                    throttle_duration_sec=1.0,  # a peer must not be able to flood the log
                )
        except Exception:  # noqa: BLE001 - outermost callback boundary: count and drop
            self._drop()

    def _tick(self) -> None:
        try:
            now = time.monotonic()
            dt = 0.0 if self._last_tick is None else min(max(now - self._last_tick, 0.0), _MAX_STEP)
            self._last_tick = now
            with self._lock:
                state = self._model.step(dt)
                self._state = state
                self._counters["ticks"] += 1
            self._tick_count += 1
            self._publish(state, now)
        except Exception:  # noqa: BLE001 - outermost callback boundary: keep the loop alive
            self._drop()

    # --- publishing ----------------------------------------------------------------

    def _now_us(self) -> int:
        node = self._node
        assert node is not None
        return int(node.get_clock().now().nanoseconds // 1000)

    def _us(self, model_time: float | None, state: VehicleState, stamp: int) -> int:
        """A model time expressed in the published (node clock) microseconds; 0 = never."""
        if model_time is None:
            return 0
        return max(0, stamp - round((state.time_s - model_time) * 1e6))

    def _publish(self, state: VehicleState, now: float) -> None:
        stamp = self._now_us()
        self._pub_odom.publish(self._odometry(state, stamp))
        if self._tick_count % _LOCAL_POSITION_DIVIDER == 0:
            self._pub_lpos.publish(self._local_position(state, stamp))
        key = (state.arming_state, state.nav_state, state.failsafe, state.landed)
        changed = key != self._last_key
        if changed or now - self._last_status_pub >= _STATUS_PERIOD:
            self._pub_status.publish(self._status(state, stamp))
            self._last_status_pub = now
        if changed:
            mode_key = key[:3]
            previous = self._last_key[:3] if self._last_key is not None else None
            self._last_key = key
            if mode_key != previous and self._on_change is not None:
                self._on_change(state)

    def _odometry(self, s: VehicleState, stamp: int) -> VehicleOdometry:
        msg = VehicleOdometry()
        msg.timestamp = stamp
        msg.timestamp_sample = stamp
        msg.pose_frame = VehicleOdometry.POSE_FRAME_NED
        msg.position = [float(v) for v in s.position]
        msg.q = [float(v) for v in s.q]
        msg.velocity_frame = VehicleOdometry.VELOCITY_FRAME_NED
        msg.velocity = [float(v) for v in s.velocity]
        msg.angular_velocity = [0.0, 0.0, float(s.yawspeed)]
        msg.position_variance = [0.0001, 0.0001, 0.0001]
        msg.orientation_variance = [0.0001, 0.0001, 0.0001]
        msg.velocity_variance = [0.0001, 0.0001, 0.0001]
        msg.reset_counter = 0
        msg.quality = 0
        return msg

    def _local_position(self, s: VehicleState, stamp: int) -> VehicleLocalPosition:
        msg = VehicleLocalPosition()
        msg.timestamp = stamp
        msg.timestamp_sample = stamp
        msg.xy_valid = msg.z_valid = msg.v_xy_valid = msg.v_z_valid = True
        msg.x, msg.y, msg.z = (float(v) for v in s.position)
        msg.vx, msg.vy, msg.vz = (float(v) for v in s.velocity)
        msg.z_deriv = float(s.velocity[2])
        msg.ax, msg.ay, msg.az = (float(v) for v in s.acceleration)
        msg.heading = float(s.yaw)
        msg.heading_var = 0.0001
        msg.unaided_heading = math.nan
        msg.heading_good_for_control = True
        msg.tilt_var = 0.0001
        msg.xy_global = msg.z_global = True
        msg.ref_timestamp = self._us(0.0, s, stamp)
        msg.ref_lat, msg.ref_lon = float(self._home[0]), float(self._home[1])
        msg.ref_alt = float(self._home[2])
        msg.dist_bottom_valid = True
        msg.dist_bottom = float(max(0.0, -s.position[2]))
        msg.dist_bottom_var = 0.0001
        msg.dist_bottom_sensor_bitfield = VehicleLocalPosition.DIST_BOTTOM_SENSOR_RANGE
        msg.eph = msg.epv = 0.01
        msg.evh = msg.evv = 0.01
        msg.dead_reckoning = False
        msg.vxy_max = msg.vz_max = math.inf
        msg.hagl_min = msg.hagl_max_z = msg.hagl_max_xy = math.inf
        return msg

    def _status(self, s: VehicleState, stamp: int) -> VehicleStatus:
        msg = VehicleStatus()
        msg.timestamp = stamp
        msg.armed_time = self._us(s.armed_since, s, stamp)
        msg.takeoff_time = self._us(s.takeoff_time, s, stamp) if s.armed else 0
        msg.arming_state = int(s.arming_state)
        msg.latest_arming_reason = int(s.latest_arming_reason)
        msg.latest_disarming_reason = int(s.latest_disarming_reason)
        msg.nav_state_timestamp = self._us(s.nav_state_since, s, stamp)
        msg.nav_state_user_intention = int(s.nav_state_user_intention)
        msg.nav_state = int(s.nav_state)
        msg.executor_in_charge = 0
        msg.valid_nav_states_mask = _SELECTABLE_MASK
        msg.can_set_nav_states_mask = _SELECTABLE_MASK
        msg.failure_detector_status = VehicleStatus.FAILURE_NONE
        msg.hil_state = VehicleStatus.HIL_STATE_OFF
        msg.vehicle_type = VehicleStatus.VEHICLE_TYPE_ROTARY_WING
        msg.failsafe = bool(s.failsafe)
        msg.failsafe_and_user_took_over = False
        msg.failsafe_defer_state = VehicleStatus.FAILSAFE_DEFER_STATE_DISABLED
        msg.gcs_connection_lost = False
        msg.system_type = 2  # MAV_TYPE_QUADROTOR
        msg.system_id = self._system_id
        msg.component_id = self._component_id
        msg.safety_button_available = False
        msg.safety_off = True
        msg.power_input_valid = True
        msg.pre_flight_checks_pass = True
        return msg
