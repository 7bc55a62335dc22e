"""A simulated multirotor with PX4's flight-mode rules: pure Python, no I/O, no clock.

Both vehicle faces (ROS 2 px4_msgs in :mod:`skyseal.flight._ros_vehicle`, MAVLink
elsewhere) drive one :class:`Multirotor`. Time is the model's own: the sum of the
``dt`` values given to :meth:`Multirotor.step`; every input is stamped with the model
time at which it is given. Frames are PX4's: local NED (x north, y east, z down, so
``z <= 0`` is up), metres, seconds, radians; yaw is the heading about NED z.

API::

    params = VehicleParams(offboard_loss_timeout=1.0, failsafe_hold_time=5.0, ...)
    uav = Multirotor(params)

    uav.step(dt)                         # advance dynamics + mode logic by dt seconds
    uav.state                            # VehicleState snapshot (immutable)
    uav.drain_messages()                 # [(time_s, text)], PX4-like status texts

    # commands: each returns an Ack (result: CommandResult = MAV_RESULT, reason: str);
    # bool(ack) is True when accepted
    uav.arm(force=False)                 # denied: not landed, failsafe, offboard selected
    uav.disarm(force=False)              #   without a stream, Land/RTL selected; disarm
                                         #   denied in the air
    uav.set_mode(NavState.OFFBOARD)      # OFFBOARD, AUTO_LOITER, AUTO_LAND,
    uav.request_offboard()               #   AUTO_TAKEOFF, AUTO_RTL; others UNSUPPORTED
    uav.land()                           # == set_mode(NavState.AUTO_LAND)
    uav.takeoff(altitude=None)           # metres above home; None = params value
    uav.return_to_launch()
    uav.command(cmd_id, params7)         # MAV_CMD / VehicleCommand dispatcher
                                         #   (400, 176, 21, 22, 20, 17, 100001)

    # offboard inputs (PX4's OffboardControlMode and TrajectorySetpoint)
    uav.offboard_heartbeat(position=True, velocity=False, acceleration=False,
                           attitude=False, body_rate=False,
                           thrust_and_torque=False, direct_actuator=False)
    uav.set_setpoint(position=(x, y, z), velocity=(vx, vy, vz),
                     acceleration=(ax, ay, az), yaw=psi, yawspeed=r)  # NaN = free

    # MAVLink helpers (PX4 custom_mode encoding)
    px4_custom_mode(NavState.OFFBOARD)   # -> (main_mode=6, sub_mode=0)
    nav_state_for_custom_mode(4, 3)      # -> NavState.AUTO_LOITER

Offboard rules (PX4 v1.16 docs "Offboard Mode", PX4 commander sources; details and
where each was read in docs/flight.md): the external controller streams a
proof-of-life signal (``OffboardControlMode`` with at least one control flag) at
2 Hz or more. Offboard can be selected only while that stream is present: the
latest sample is younger than ``1 / offboard_min_rate_hz`` (plus 10 % for jitter)
and the stream, with no gap longer than that, is at least ``offboard_stream_warmup``
old (0.5 s by default: two samples at 2 Hz. The docs say "more than a second";
PX4's own check looks only at recency; px4_ros_com's example switches after 0.9 s).
Arming with offboard selected needs the same. When no sample arrived for
``COM_OF_LOSS_T`` (``offboard_loss_timeout``) while offboard is in effect and the
vehicle is armed, the offboard-loss failsafe holds position for
``failsafe_hold_time`` (as PX4's COM_FAIL_ACT_T delay does) and then runs
``offboard_loss_action`` (land by default, which ends in a disarm after touchdown).
The failsafe clears on a mode change or on disarm; the heartbeat coming back does
not resume offboard by itself.

Dynamics (see docs/flight.md for the limits of this choice): a point mass with a
velocity loop of time constant ``velocity_time_constant``, acceleration limited
separately horizontally, up and down; a position loop (P gain, with a
square-root braking profile so it stops within its acceleration limit) on top;
speeds clamped to ``max_speed_xy`` / ``max_speed_up`` / ``max_speed_down``. Yaw is a
rate-limited first-order loop. Attitude is derived from the commanded specific force
and yaw (a multirotor tilts to accelerate). Ground contact at ``z = 0``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

__all__ = [
    "Ack",
    "ArmingState",
    "CommandResult",
    "DisarmReason",
    "Multirotor",
    "NavState",
    "OffboardLossAction",
    "VehicleParams",
    "VehicleState",
    "nav_state_for_custom_mode",
    "px4_custom_mode",
]

Vec3 = tuple[float, float, float]
GRAVITY = 9.80665
_NAN3: Vec3 = (math.nan, math.nan, math.nan)
_ZERO3: Vec3 = (0.0, 0.0, 0.0)
_MAX_SUBSTEP = 0.01  # s; dynamics are integrated in steps no longer than this
_GROUND_EPS = 0.05  # m above ground still counted as on the ground
_LANDED_SPEED = 0.3  # m/s: slower than this near the ground counts as landed
_TAKEOFF_DONE_EPS = 0.15  # m: takeoff complete within this of the takeoff altitude
_RTL_ARRIVE_XY = 0.5  # m
_RATE_JITTER = 1.1  # a "2 Hz" stream may have gaps up to 10 % longer than 0.5 s

# VehicleCommand / MAV_CMD ids (px4_msgs VehicleCommand.msg, MAVLink common.xml).
CMD_NAV_LOITER_UNLIM = 17
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_SET_NAV_STATE = 100001
FORCE_MAGIC = 21196  # param2 of ARM_DISARM that forces it (PX4 and MAVLink spec)
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1


class NavState(enum.IntEnum):
    """PX4 ``vehicle_status.nav_state`` values (the ones this model can be in, and more)."""

    MANUAL = 0
    ALTCTL = 1
    POSCTL = 2
    AUTO_MISSION = 3
    AUTO_LOITER = 4
    AUTO_RTL = 5
    POSITION_SLOW = 6
    ACRO = 10
    DESCEND = 12
    TERMINATION = 13
    OFFBOARD = 14
    STAB = 15
    AUTO_TAKEOFF = 17
    AUTO_LAND = 18
    AUTO_FOLLOW_TARGET = 19
    AUTO_PRECLAND = 20
    ORBIT = 21


class ArmingState(enum.IntEnum):
    """PX4 ``vehicle_status.arming_state``."""

    DISARMED = 1
    ARMED = 2


class DisarmReason(enum.IntEnum):
    """PX4 ``ARM_DISARM_REASON_*`` (used for both arming and disarming reasons)."""

    TRANSITION_TO_STANDBY = 0
    COMMAND_INTERNAL = 3
    COMMAND_EXTERNAL = 4
    AUTO_DISARM_LAND = 7
    AUTO_DISARM_PREFLIGHT = 8
    FAILURE_DETECTOR = 11


class CommandResult(enum.IntEnum):
    """MAVLink ``MAV_RESULT`` (also PX4's ``vehicle_command_ack.result``)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class OffboardLossAction(enum.Enum):
    """What the offboard-loss failsafe does after its hold time (a subset of COM_OBL_RC_ACT)."""

    HOLD = "hold"
    LAND = "land"
    RETURN = "return"


@dataclass(frozen=True, slots=True)
class Ack:
    """The answer to a command: a MAV_RESULT and a short human-readable reason."""

    result: CommandResult
    reason: str = ""

    def __bool__(self) -> bool:
        return self.result is CommandResult.ACCEPTED


def _accepted(reason: str = "") -> Ack:
    return Ack(CommandResult.ACCEPTED, reason)


def _denied(reason: str) -> Ack:
    return Ack(CommandResult.DENIED, reason)


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleParams:
    """Model and PX4-parameter values; defaults are PX4 v1.16 defaults where one exists.

    Raises:
        ValueError: a value is not finite, or not positive where it must be.
        TypeError: ``offboard_loss_action`` is not an :class:`OffboardLossAction`.
    """

    max_speed_xy: float = 12.0  # MPC_XY_VEL_MAX [m/s]
    max_speed_up: float = 3.0  # MPC_Z_VEL_MAX_UP [m/s]
    max_speed_down: float = 1.5  # MPC_Z_VEL_MAX_DN [m/s]
    max_accel_xy: float = 5.0  # MPC_ACC_HOR_MAX [m/s^2]
    max_accel_up: float = 4.0  # MPC_ACC_UP_MAX [m/s^2]
    max_accel_down: float = 3.0  # MPC_ACC_DOWN_MAX [m/s^2]
    max_yaw_rate: float = math.radians(45.0)  # MPC_YAWRAUTO_MAX [rad/s]
    position_gain_xy: float = 0.95  # MPC_XY_P [1/s]
    position_gain_z: float = 1.0  # MPC_Z_P [1/s]
    yaw_gain: float = 2.8  # MC_YAW_P [1/s]
    velocity_time_constant: float = 0.25  # s (model: closed velocity loop)
    land_speed: float = 0.7  # MPC_LAND_SPEED [m/s]
    takeoff_altitude: float = 2.5  # MIS_TAKEOFF_ALT [m above home]
    takeoff_speed: float = 1.5  # MPC_TKO_SPEED [m/s]
    return_altitude: float = 30.0  # RTL_RETURN_ALT [m above home] (PX4: 60)
    offboard_loss_timeout: float = 1.0  # COM_OF_LOSS_T [s]
    offboard_min_rate_hz: float = 2.0  # "proof of life" at 2 Hz or more
    offboard_stream_warmup: float = 0.5  # stream age before offboard may engage [s]
    failsafe_hold_time: float = 5.0  # COM_FAIL_ACT_T [s]
    offboard_loss_action: OffboardLossAction = OffboardLossAction.LAND
    disarm_land_delay: float = 2.0  # COM_DISARM_LAND [s]; <= 0 disables
    disarm_preflight_delay: float = 10.0  # COM_DISARM_PRFLT [s]; <= 0 disables

    def __post_init__(self) -> None:
        for name in (
            "max_speed_xy",
            "max_speed_up",
            "max_speed_down",
            "max_accel_xy",
            "max_accel_up",
            "max_accel_down",
            "max_yaw_rate",
            "position_gain_xy",
            "position_gain_z",
            "yaw_gain",
            "velocity_time_constant",
            "land_speed",
            "takeoff_altitude",
            "takeoff_speed",
            "return_altitude",
            "offboard_loss_timeout",
            "offboard_min_rate_hz",
        ):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"VehicleParams.{name} must be a positive finite number")
        for name in (
            "offboard_stream_warmup",
            "failsafe_hold_time",
            "disarm_land_delay",
            "disarm_preflight_delay",
        ):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"VehicleParams.{name} must be a finite number")
        if not isinstance(self.offboard_loss_action, OffboardLossAction):
            raise TypeError("VehicleParams.offboard_loss_action must be an OffboardLossAction")


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleState:
    """One immutable snapshot of the vehicle (what PX4 would publish)."""

    time_s: float
    position: Vec3  # NED [m]
    velocity: Vec3  # NED [m/s]
    acceleration: Vec3  # NED [m/s^2]
    yaw: float  # [rad], -pi..pi
    yawspeed: float  # [rad/s]
    q: tuple[float, float, float, float]  # body FRD -> NED, (w, x, y, z)
    armed: bool
    arming_state: ArmingState
    nav_state: NavState  # mode in effect
    nav_state_user_intention: NavState  # mode the user asked for
    nav_state_since: float  # model time of the last nav_state change
    landed: bool
    ground_contact: bool
    failsafe: bool
    offboard_signal: bool  # proof of life present (not timed out)
    offboard_available: bool  # signal established long enough to engage offboard
    armed_since: float | None
    takeoff_time: float | None
    latest_arming_reason: DisarmReason
    latest_disarming_reason: DisarmReason

    @property
    def altitude(self) -> float:
        """Height above home [m] (``-z``)."""
        return -self.position[2]


@dataclass(slots=True)
class _Setpoint:
    position: Vec3 = _NAN3
    velocity: Vec3 = _NAN3
    acceleration: Vec3 = _NAN3
    yaw: float = math.nan
    yawspeed: float = math.nan


@dataclass(slots=True)
class _Heartbeat:
    position: bool = False
    velocity: bool = False
    acceleration: bool = False
    other: bool = False  # attitude / rates / thrust / actuators: signal only

    @property
    def any(self) -> bool:
        return self.position or self.velocity or self.acceleration or self.other


@dataclass(slots=True)
class _Target:
    """What the controller tracks this instant (per axis NaN = not controlled)."""

    position: list[float] = field(default_factory=lambda: [math.nan] * 3)
    velocity: list[float] = field(default_factory=lambda: [math.nan] * 3)
    acceleration: list[float] = field(default_factory=lambda: [math.nan] * 3)
    yaw: float = math.nan
    yawspeed: float = math.nan
    max_down: float | None = None  # tighter descent limit (landing)
    max_up: float | None = None  # tighter climb limit (takeoff)


# PX4 custom_mode: main mode in byte 2, sub mode in byte 3 (px4_custom_mode.h).
_MAIN_AUTO = 4
_MAIN_OFFBOARD = 6
_CUSTOM_MODES: dict[NavState, tuple[int, int]] = {
    NavState.MANUAL: (1, 0),
    NavState.ALTCTL: (2, 0),
    NavState.POSCTL: (3, 0),
    NavState.POSITION_SLOW: (3, 1),
    NavState.AUTO_TAKEOFF: (_MAIN_AUTO, 2),
    NavState.AUTO_LOITER: (_MAIN_AUTO, 3),
    NavState.AUTO_MISSION: (_MAIN_AUTO, 4),
    NavState.AUTO_RTL: (_MAIN_AUTO, 5),
    NavState.AUTO_LAND: (_MAIN_AUTO, 6),
    NavState.AUTO_FOLLOW_TARGET: (_MAIN_AUTO, 8),
    NavState.AUTO_PRECLAND: (_MAIN_AUTO, 9),
    NavState.ACRO: (5, 0),
    NavState.OFFBOARD: (_MAIN_OFFBOARD, 0),
    NavState.STAB: (7, 0),
    NavState.DESCEND: (_MAIN_AUTO, 6),  # PX4 reports Descend as AUTO.LAND
    NavState.TERMINATION: (1, 0),  # PX4 reports Termination as MANUAL
    NavState.ORBIT: (3, 2),
}
_CUSTOM_TO_NAV: dict[tuple[int, int], NavState] = {
    (1, 0): NavState.MANUAL,
    (2, 0): NavState.ALTCTL,
    (3, 0): NavState.POSCTL,
    (3, 1): NavState.POSITION_SLOW,
    (3, 2): NavState.ORBIT,
    (4, 2): NavState.AUTO_TAKEOFF,
    (4, 3): NavState.AUTO_LOITER,
    (4, 4): NavState.AUTO_MISSION,
    (4, 5): NavState.AUTO_RTL,
    (4, 6): NavState.AUTO_LAND,
    (4, 8): NavState.AUTO_FOLLOW_TARGET,
    (4, 9): NavState.AUTO_PRECLAND,
    (5, 0): NavState.ACRO,
    (6, 0): NavState.OFFBOARD,
    (7, 0): NavState.STAB,
}
# PX4 mode_req_prevent_arming (ModeUtil/mode_requirements.cpp).
_PREVENT_ARMING = frozenset(
    {
        NavState.AUTO_RTL,
        NavState.DESCEND,
        NavState.TERMINATION,
        NavState.AUTO_LAND,
        NavState.AUTO_FOLLOW_TARGET,
        NavState.AUTO_PRECLAND,
        NavState.ORBIT,
    }
)
_SELECTABLE = frozenset(
    {
        NavState.OFFBOARD,
        NavState.AUTO_LOITER,
        NavState.AUTO_LAND,
        NavState.AUTO_TAKEOFF,
        NavState.AUTO_RTL,
    }
)


def px4_custom_mode(nav_state: NavState) -> tuple[int, int]:
    """PX4's (main_mode, sub_mode) for a nav_state, as MAVLink HEARTBEAT.custom_mode carries.

    ``custom_mode = (main_mode << 16) | (sub_mode << 24)``.
    """
    return _CUSTOM_MODES.get(NavState(nav_state), (0, 0))


def nav_state_for_custom_mode(main_mode: int, sub_mode: int = 0) -> NavState | None:
    """The nav_state PX4 selects for a DO_SET_MODE (main, sub) pair; None if unknown.

    ``AUTO`` with sub mode 0 means Hold (loiter) in this model.
    """
    if main_mode == _MAIN_AUTO and sub_mode == 0:
        return NavState.AUTO_LOITER
    return _CUSTOM_TO_NAV.get((main_mode, sub_mode))


def _finite3(values: Sequence[float] | None) -> Vec3:
    """Three floats with anything missing, non-numeric or non-finite replaced by NaN."""
    if values is None:
        return _NAN3
    out = [math.nan, math.nan, math.nan]
    try:
        items = list(values)
    except TypeError:
        return _NAN3
    if len(items) != 3:
        return _NAN3
    for i, value in enumerate(items):
        out[i] = _finite(value)
    return (out[0], out[1], out[2])


def _finite(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    f = float(value)
    return f if math.isfinite(f) else math.nan


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _clamp(value: float, low: float, high: float) -> float:
    return min(max(value, low), high)


def _quaternion(force: Vec3, yaw: float) -> tuple[float, float, float, float]:
    """Attitude (w, x, y, z) whose body z axis opposes the specific force, at this yaw."""
    fx, fy, fz = force
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    zb = (0.0, 0.0, 1.0) if norm < 1e-6 else (-fx / norm, -fy / norm, -fz / norm)
    yc = (-math.sin(yaw), math.cos(yaw), 0.0)
    xb = (
        yc[1] * zb[2] - yc[2] * zb[1],
        yc[2] * zb[0] - yc[0] * zb[2],
        yc[0] * zb[1] - yc[1] * zb[0],
    )
    n = math.sqrt(sum(c * c for c in xb))
    xb = (xb[0] / n, xb[1] / n, xb[2] / n)
    yb = (
        zb[1] * xb[2] - zb[2] * xb[1],
        zb[2] * xb[0] - zb[0] * xb[2],
        zb[0] * xb[1] - zb[1] * xb[0],
    )
    # Rotation matrix with columns xb, yb, zb -> quaternion (Shepperd).
    r00, r01, r02 = xb[0], yb[0], zb[0]
    r10, r11, r12 = xb[1], yb[1], zb[1]
    r20, r21, r22 = xb[2], yb[2], zb[2]
    trace = r00 + r11 + r22
    if trace > 0:
        s = math.sqrt(trace + 1.0) * 2
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    return (w, x, y, z)


class Multirotor:
    """A multirotor and PX4's mode logic; see the module docstring for the API.

    Args:
        params: model and PX4-parameter values.
    """

    def __init__(self, params: VehicleParams | None = None) -> None:
        self._p = params if params is not None else VehicleParams()
        self._t = 0.0
        self._pos = [0.0, 0.0, 0.0]
        self._vel = [0.0, 0.0, 0.0]
        self._acc = [0.0, 0.0, 0.0]
        self._yaw = 0.0
        self._yawspeed = 0.0
        self._armed = False
        self._armed_since: float | None = None
        self._takeoff_time: float | None = None
        self._landed_since: float | None = 0.0
        self._arming_reason = DisarmReason.TRANSITION_TO_STANDBY
        self._disarming_reason = DisarmReason.TRANSITION_TO_STANDBY
        self._nav = NavState.AUTO_LOITER
        self._user = NavState.AUTO_LOITER
        self._nav_since = 0.0
        self._failsafe = False
        self._failsafe_since = 0.0
        self._hb = _Heartbeat()
        self._hb_last: float | None = None
        self._hb_stream_start: float | None = None
        self._sp = _Setpoint()
        self._hold: Vec3 = (0.0, 0.0, 0.0)
        self._hold_yaw = 0.0
        self._takeoff_alt = self._p.takeoff_altitude
        self._messages: list[tuple[float, str]] = []

    # --- reading -----------------------------------------------------------------

    @property
    def params(self) -> VehicleParams:
        """The parameters this model runs with."""
        return self._p

    @property
    def time_s(self) -> float:
        """Model time: the sum of every ``dt`` given to :meth:`step`."""
        return self._t

    @property
    def state(self) -> VehicleState:
        """A snapshot of the vehicle now."""
        force = (self._acc[0], self._acc[1], self._acc[2] - GRAVITY)
        if not self._armed and self._on_ground():
            force = (0.0, 0.0, -GRAVITY)
        return VehicleState(
            time_s=self._t,
            position=(self._pos[0], self._pos[1], self._pos[2]),
            velocity=(self._vel[0], self._vel[1], self._vel[2]),
            acceleration=(self._acc[0], self._acc[1], self._acc[2]),
            yaw=self._yaw,
            yawspeed=self._yawspeed,
            q=_quaternion(force, self._yaw),
            armed=self._armed,
            arming_state=ArmingState.ARMED if self._armed else ArmingState.DISARMED,
            nav_state=self._nav,
            nav_state_user_intention=self._user,
            nav_state_since=self._nav_since,
            landed=self._landed(),
            ground_contact=self._on_ground(),
            failsafe=self._failsafe,
            offboard_signal=self._signal(),
            offboard_available=self._offboard_available(),
            armed_since=self._armed_since,
            takeoff_time=self._takeoff_time,
            latest_arming_reason=self._arming_reason,
            latest_disarming_reason=self._disarming_reason,
        )

    def drain_messages(self) -> list[tuple[float, str]]:
        """Status texts since the last call, oldest first, as ``(time_s, text)``."""
        out, self._messages = self._messages, []
        return out

    # --- offboard inputs -----------------------------------------------------------

    def offboard_heartbeat(
        self,
        *,
        position: bool = False,
        velocity: bool = False,
        acceleration: bool = False,
        attitude: bool = False,
        body_rate: bool = False,
        thrust_and_torque: bool = False,
        direct_actuator: bool = False,
    ) -> None:
        """One ``OffboardControlMode`` sample, received now. All flags false is no signal.

        As in PX4, the lowest-level flag set selects the control mode: acceleration over
        velocity over position. Attitude, rate, thrust and actuator control count as
        proof of life (PX4 accepts them) but this model cannot fly them: with any of
        those flags set it holds position.
        """
        hb = _Heartbeat(
            position=position is True,
            velocity=velocity is True,
            acceleration=acceleration is True,
            other=any(f is True for f in (attitude, body_rate, thrust_and_torque, direct_actuator)),
        )
        if not hb.any:
            return
        gap_limit = _RATE_JITTER / self._p.offboard_min_rate_hz
        if self._hb_last is None or self._t - self._hb_last > gap_limit:
            self._hb_stream_start = self._t
        self._hb_last = self._t
        self._hb = hb

    def set_setpoint(
        self,
        *,
        position: Sequence[float] | None = None,
        velocity: Sequence[float] | None = None,
        acceleration: Sequence[float] | None = None,
        yaw: float = math.nan,
        yawspeed: float = math.nan,
    ) -> None:
        """One ``TrajectorySetpoint``; NaN, inf, None or a malformed value = uncontrolled.

        Used only in offboard mode. Per axis, a position is tracked with the velocity
        as feed-forward; without a position the velocity is tracked; without either, the
        acceleration; with none of them the axis brakes to a stop. Fields the control
        mode does not use (positions under the velocity flag, say) are ignored.
        """
        self._sp = _Setpoint(
            position=_finite3(position),
            velocity=_finite3(velocity),
            acceleration=_finite3(acceleration),
            yaw=_finite(yaw),
            yawspeed=_finite(yawspeed),
        )

    # --- commands ------------------------------------------------------------------

    def arm(self, *, force: bool = False) -> Ack:
        """Arm. Denied in a failsafe, when not on the ground, or when the selected mode
        cannot run (offboard without an established signal). ``force`` skips checks."""
        if self._armed:
            return _accepted("already armed")
        if not force:
            if not self._landed():
                return _denied("Arming denied: vehicle not landed")
            if self._failsafe:
                return _denied("Arming denied: failsafe active")
            if self._user == NavState.OFFBOARD and not self._offboard_available():
                return _denied("Arming denied: no offboard signal")
            if self._user in _PREVENT_ARMING:
                return _denied(f"Arming denied: not allowed in {self._user.name}")
        self._armed = True
        self._armed_since = self._t
        self._takeoff_time = None
        self._landed_since = self._t
        self._arming_reason = DisarmReason.COMMAND_EXTERNAL
        self._set_nav(self._user)
        if self._nav == NavState.AUTO_LOITER:
            self._capture_hold()
        self._say("Armed by external command")
        return _accepted()

    def disarm(self, *, force: bool = False) -> Ack:
        """Disarm. Denied while in the air unless ``force`` (then the vehicle falls)."""
        if not self._armed:
            return _accepted("already disarmed")
        if not force and not self._landed():
            return _denied("Disarming denied: not landed")
        self._do_disarm(DisarmReason.COMMAND_EXTERNAL)
        return _accepted()

    def set_mode(self, nav_state: NavState | int) -> Ack:
        """Select a mode (the user intention). Offboard needs an established signal."""
        try:
            target = NavState(nav_state)
        except ValueError:
            return Ack(CommandResult.UNSUPPORTED, "unknown mode")
        if target not in _SELECTABLE:
            return Ack(CommandResult.UNSUPPORTED, f"{target.name} is not simulated")
        if target == NavState.OFFBOARD and not self._offboard_available():
            return _denied("Switching to OFFBOARD is currently not available")
        if target == NavState.AUTO_TAKEOFF and self._armed and not self._landed():
            # PX4 accepts it and simply holds when already flying; so does the model.
            target = NavState.AUTO_LOITER
        if self._failsafe:
            self._failsafe = False
            self._say("Failsafe cleared by mode change")
        self._user = target
        if target == NavState.AUTO_TAKEOFF:
            self._takeoff_alt = self._p.takeoff_altitude
        self._set_nav(target)
        if target == NavState.AUTO_LOITER:
            self._capture_hold()
        return _accepted()

    def request_offboard(self) -> Ack:
        """Same as ``set_mode(NavState.OFFBOARD)``."""
        return self.set_mode(NavState.OFFBOARD)

    def land(self) -> Ack:
        """Land here; after touchdown the vehicle disarms (``disarm_land_delay``)."""
        return self.set_mode(NavState.AUTO_LAND)

    def return_to_launch(self) -> Ack:
        """Climb to ``return_altitude`` if lower, fly home, land."""
        return self.set_mode(NavState.AUTO_RTL)

    def takeoff(self, altitude: float | None = None) -> Ack:
        """Take off to ``altitude`` metres above home (None: ``takeoff_altitude``)."""
        alt = self._p.takeoff_altitude if altitude is None else _finite(altitude)
        if not math.isfinite(alt) or alt <= 0:
            return _denied("takeoff altitude must be a positive number")
        ack = self.set_mode(NavState.AUTO_TAKEOFF)
        if ack and self._nav == NavState.AUTO_TAKEOFF:
            self._takeoff_alt = alt
        return ack

    def command(self, command: int, params: Sequence[float] = ()) -> Ack:  # noqa: PLR0911
        """Run a MAV_CMD / px4_msgs VehicleCommand by id with up to seven params.

        Supported: COMPONENT_ARM_DISARM (400; param1 1 arm / 0 disarm, param2 21196
        forces), DO_SET_MODE (176; param1 with the custom-mode flag, param2 main mode,
        param3 sub mode), NAV_LAND (21), NAV_TAKEOFF (22; param7 altitude above home,
        NaN = default), NAV_RETURN_TO_LAUNCH (20), NAV_LOITER_UNLIM (17, hold) and PX4's
        SET_NAV_STATE (100001; param1 nav_state). Anything else is UNSUPPORTED.
        """
        p = [math.nan] * 7
        for i, value in enumerate(list(params)[:7]):
            p[i] = _finite(value)
        if command == CMD_COMPONENT_ARM_DISARM:
            force = p[1] == FORCE_MAGIC
            if p[0] == 1.0:
                return self.arm(force=force)
            if p[0] == 0.0:
                return self.disarm(force=force)
            return _denied("param1 must be 0 or 1")
        if command == CMD_DO_SET_MODE:
            if not math.isfinite(p[0]) or not int(p[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return Ack(CommandResult.UNSUPPORTED, "only custom modes are supported")
            main = int(p[1]) if math.isfinite(p[1]) else -1
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            nav = nav_state_for_custom_mode(main, sub)
            if nav is None:
                return Ack(CommandResult.UNSUPPORTED, "unknown custom mode")
            return self.set_mode(nav)
        if command == CMD_NAV_LAND:
            return self.land()
        if command == CMD_NAV_TAKEOFF:
            return self.takeoff(None if math.isnan(p[6]) else p[6])
        if command == CMD_NAV_RETURN_TO_LAUNCH:
            return self.return_to_launch()
        if command == CMD_NAV_LOITER_UNLIM:
            return self.set_mode(NavState.AUTO_LOITER)
        if command == CMD_SET_NAV_STATE:
            if not math.isfinite(p[0]):
                return _denied("param1 must be a nav_state")
            return self.set_mode(int(p[0]))
        return Ack(CommandResult.UNSUPPORTED, f"command {command} not supported")

    # --- time ----------------------------------------------------------------------

    def step(self, dt: float) -> VehicleState:
        """Advance the model by ``dt`` seconds; returns the new state.

        Raises:
            ValueError: ``dt`` is negative or not finite.
        """
        if not isinstance(dt, int | float) or not math.isfinite(dt) or dt < 0:
            raise ValueError("dt must be a finite, non-negative number of seconds")
        remaining = float(dt)
        while remaining > 1e-12:
            h = min(remaining, _MAX_SUBSTEP)
            self._update_modes()
            self._integrate(h)
            self._t += h
            remaining -= h
        self._update_modes()
        return self.state

    # --- mode logic ----------------------------------------------------------------

    def _signal(self) -> bool:
        return (
            self._hb_last is not None
            and self._t - self._hb_last < self._p.offboard_loss_timeout
            and self._hb.any
        )

    def _offboard_available(self) -> bool:
        if not self._signal() or self._hb_stream_start is None:
            return False
        gap_limit = _RATE_JITTER / self._p.offboard_min_rate_hz
        assert self._hb_last is not None
        streaming = self._t - self._hb_last <= gap_limit
        established = self._hb_last - self._hb_stream_start >= self._p.offboard_stream_warmup
        return streaming and established

    def _set_nav(self, nav: NavState) -> None:
        if nav != self._nav:
            self._nav = nav
            self._nav_since = self._t

    def _say(self, text: str) -> None:
        self._messages.append((self._t, text))

    def _on_ground(self) -> bool:
        return self._pos[2] >= -_GROUND_EPS

    def _landed(self) -> bool:
        return self._on_ground() and abs(self._vel[2]) < _LANDED_SPEED

    def _capture_hold(self) -> None:
        """Hold where a maximal brake would stop (PX4 brakes, then holds)."""
        stop = list(self._pos)
        speed_xy = math.hypot(self._vel[0], self._vel[1])
        if speed_xy > 1e-6:
            d = speed_xy * speed_xy / (2.0 * self._p.max_accel_xy)
            stop[0] += self._vel[0] / speed_xy * d
            stop[1] += self._vel[1] / speed_xy * d
        vz = self._vel[2]
        if abs(vz) > 1e-6:
            a = self._p.max_accel_up if vz > 0 else self._p.max_accel_down
            stop[2] += math.copysign(vz * vz / (2.0 * a), vz)
        stop[2] = min(stop[2], 0.0)
        self._hold = (stop[0], stop[1], stop[2])
        self._hold_yaw = self._yaw

    def _do_disarm(self, reason: DisarmReason) -> None:
        self._armed = False
        self._armed_since = None
        self._disarming_reason = reason
        self._say(f"Disarmed ({reason.name.lower()})")
        # PX4 clears failsafes on disarm and shows the user's mode again (which may be
        # Land: arming is then refused until another mode is selected).
        self._failsafe = False
        self._set_nav(self._user)
        self._capture_hold()

    def _update_modes(self) -> None:
        p = self._p
        # Offboard loss: the signal timed out while offboard is in effect.
        # Disarmed, PX4 runs no failsafe: offboard stays selected and arming is refused.
        if self._nav == NavState.OFFBOARD and self._armed and not self._signal():
            self._failsafe = True
            self._failsafe_since = self._t
            self._set_nav(NavState.AUTO_LOITER)
            self._capture_hold()
            self._say("Failsafe activated: no offboard signal (hold)")
        if self._failsafe and self._nav == NavState.AUTO_LOITER:
            action = p.offboard_loss_action
            if action is not OffboardLossAction.HOLD and (
                self._t - self._failsafe_since >= p.failsafe_hold_time
            ):
                nav = (
                    NavState.AUTO_LAND
                    if action is OffboardLossAction.LAND
                    else NavState.AUTO_RTL
                )
                self._set_nav(nav)
                self._say(f"Failsafe: {nav.name}")
        if not self._armed:
            return
        landed = self._landed()
        # Takeoff detection and automatic disarms (COM_DISARM_LAND, COM_DISARM_PRFLT).
        if not landed:
            self._landed_since = None
            if self._takeoff_time is None:
                self._takeoff_time = self._t
        elif self._landed_since is None:
            self._landed_since = self._t
        if landed and self._landed_since is not None:
            if self._takeoff_time is not None:
                if p.disarm_land_delay > 0 and self._t - self._landed_since >= p.disarm_land_delay:
                    self._say("Landing detected")
                    self._do_disarm(DisarmReason.AUTO_DISARM_LAND)
                    return
            elif (
                p.disarm_preflight_delay > 0
                and self._armed_since is not None
                and self._t - self._armed_since >= p.disarm_preflight_delay
            ):
                self._do_disarm(DisarmReason.AUTO_DISARM_PREFLIGHT)
                return
        # Mode completions.
        if self._nav == NavState.AUTO_TAKEOFF and (
            -self._pos[2] >= self._takeoff_alt - _TAKEOFF_DONE_EPS
        ):
            self._user = NavState.AUTO_LOITER
            self._set_nav(NavState.AUTO_LOITER)
            self._hold = (self._pos[0], self._pos[1], -self._takeoff_alt)
            self._hold_yaw = self._yaw

    # --- control and dynamics ------------------------------------------------------

    def _target(self) -> _Target:
        tgt = _Target()
        nav = self._nav
        if nav == NavState.OFFBOARD:
            hb, sp = self._hb, self._sp
            # PX4 derives the control mode from the lowest-level flag that is set
            # (ModeUtil/control_mode.cpp: body_rate, attitude, acceleration, velocity,
            # position); the position controller then uses every finite field.
            if hb.other:
                tgt.position = list(self._hold)  # cannot fly attitude/rates: hold
            elif hb.acceleration:
                tgt.acceleration = list(sp.acceleration)
            elif hb.velocity:
                tgt.velocity = list(sp.velocity)
                tgt.acceleration = list(sp.acceleration)
            else:
                tgt.position = list(sp.position)
                tgt.velocity = list(sp.velocity)
                tgt.acceleration = list(sp.acceleration)
            tgt.yaw, tgt.yawspeed = sp.yaw, sp.yawspeed
            if math.isnan(tgt.yaw) and math.isnan(tgt.yawspeed):
                tgt.yawspeed = 0.0
        elif nav in (NavState.AUTO_LAND, NavState.DESCEND):
            tgt.position = [self._hold[0], self._hold[1], math.nan]
            tgt.velocity = [math.nan, math.nan, self._p.land_speed]
            tgt.max_down = self._p.land_speed
            tgt.yaw = self._hold_yaw
        elif nav == NavState.AUTO_TAKEOFF:
            tgt.position = [self._hold[0], self._hold[1], -self._takeoff_alt]
            tgt.max_up = self._p.takeoff_speed
            tgt.yaw = self._hold_yaw
        elif nav == NavState.AUTO_RTL:
            tgt = self._rtl_target()
        else:  # hold
            tgt.position = list(self._hold)
            tgt.yaw = self._hold_yaw
        return tgt

    def _rtl_target(self) -> _Target:
        tgt = _Target()
        tgt.yaw = self._hold_yaw
        alt = max(self._p.return_altitude, -self._pos[2])
        dist_home = math.hypot(self._pos[0], self._pos[1])
        if dist_home > _RTL_ARRIVE_XY:
            if -self._pos[2] < self._p.return_altitude - _TAKEOFF_DONE_EPS:
                tgt.position = [self._pos[0], self._pos[1], -alt]
                tgt.velocity = [0.0, 0.0, math.nan]
                tgt.position[0] = tgt.position[1] = math.nan
            else:
                tgt.position = [0.0, 0.0, -alt]
        else:
            tgt.position = [0.0, 0.0, math.nan]
            tgt.velocity = [math.nan, math.nan, self._p.land_speed]
            tgt.max_down = self._p.land_speed
        return tgt

    def _integrate(self, h: float) -> None:
        p = self._p
        if not self._armed:
            # No thrust: fall (if in the air) and rest on the ground.
            self._acc = [0.0, 0.0, GRAVITY] if self._pos[2] < 0.0 else [0.0, 0.0, 0.0]
            self._yawspeed = 0.0
            self._move(h)
            return
        tgt = self._target()
        # Velocity command per axis from position (with feed-forward) or velocity.
        vcmd = [0.0, 0.0, 0.0]
        afw = [0.0, 0.0, 0.0]
        ex = tgt.position[0] - self._pos[0]
        ey = tgt.position[1] - self._pos[1]
        vff = [v if math.isfinite(v) else 0.0 for v in tgt.velocity]
        if math.isfinite(ex) and math.isfinite(ey):
            dist = math.hypot(ex, ey)
            speed = min(
                p.position_gain_xy * dist,
                math.sqrt(2.0 * 0.8 * p.max_accel_xy * dist),
            )
            if dist > 1e-9:
                vcmd[0] = ex / dist * speed + vff[0]
                vcmd[1] = ey / dist * speed + vff[1]
            else:
                vcmd[0], vcmd[1] = vff[0], vff[1]
        else:
            for i, e in ((0, ex), (1, ey)):
                if math.isfinite(e):
                    speed = min(
                        p.position_gain_xy * abs(e),
                        math.sqrt(2.0 * 0.8 * p.max_accel_xy * abs(e)),
                    )
                    vcmd[i] = math.copysign(speed, e) + vff[i]
                elif math.isfinite(tgt.velocity[i]):
                    vcmd[i] = tgt.velocity[i]
                elif math.isfinite(tgt.acceleration[i]):
                    vcmd[i] = math.nan  # acceleration-only axis
                    afw[i] = tgt.acceleration[i]
        ez = tgt.position[2] - self._pos[2]
        if math.isfinite(ez):
            brake = p.max_accel_down if ez < 0 else p.max_accel_up
            speed = min(p.position_gain_z * abs(ez), math.sqrt(2.0 * 0.8 * brake * abs(ez)))
            vcmd[2] = math.copysign(speed, ez) + vff[2]
        elif math.isfinite(tgt.velocity[2]):
            vcmd[2] = tgt.velocity[2]
        elif math.isfinite(tgt.acceleration[2]):
            vcmd[2] = math.nan
            afw[2] = tgt.acceleration[2]
        # Speed limits.
        vxy = math.hypot(
            vcmd[0] if math.isfinite(vcmd[0]) else 0.0, vcmd[1] if math.isfinite(vcmd[1]) else 0.0
        )
        if vxy > p.max_speed_xy:
            scale = p.max_speed_xy / vxy
            vcmd[0] *= scale
            vcmd[1] *= scale
        up = p.max_speed_up if tgt.max_up is None else min(p.max_speed_up, tgt.max_up)
        down = p.max_speed_down if tgt.max_down is None else min(p.max_speed_down, tgt.max_down)
        if math.isfinite(vcmd[2]):
            vcmd[2] = _clamp(vcmd[2], -up, down)
        # Acceleration: first-order velocity loop plus feed-forward, then limits.
        tau = p.velocity_time_constant
        acc = [0.0, 0.0, 0.0]
        for i in range(3):
            if math.isfinite(vcmd[i]):
                ff = tgt.acceleration[i] if math.isfinite(tgt.acceleration[i]) else 0.0
                acc[i] = (vcmd[i] - self._vel[i]) / tau + ff
            else:
                acc[i] = afw[i]
        axy = math.hypot(acc[0], acc[1])
        if axy > p.max_accel_xy:
            acc[0] *= p.max_accel_xy / axy
            acc[1] *= p.max_accel_xy / axy
        acc[2] = _clamp(acc[2], -p.max_accel_up, p.max_accel_down)
        # Acceleration-only axes still respect the speed limits.
        self._acc = acc
        self._yaw_step(tgt, h)
        self._move(h)
        speed_xy = math.hypot(self._vel[0], self._vel[1])
        if speed_xy > p.max_speed_xy:
            self._vel[0] *= p.max_speed_xy / speed_xy
            self._vel[1] *= p.max_speed_xy / speed_xy
        self._vel[2] = _clamp(self._vel[2], -p.max_speed_up, p.max_speed_down)

    def _yaw_step(self, tgt: _Target, h: float) -> None:
        p = self._p
        if math.isfinite(tgt.yaw):
            rate = p.yaw_gain * _wrap(tgt.yaw - self._yaw)
            if math.isfinite(tgt.yawspeed):
                rate += tgt.yawspeed
        elif math.isfinite(tgt.yawspeed):
            rate = tgt.yawspeed
        else:
            rate = 0.0
        if self._landed() and self._takeoff_time is None:
            rate = 0.0  # on the ground before takeoff PX4 does not yaw
        rate = _clamp(rate, -p.max_yaw_rate, p.max_yaw_rate)
        self._yawspeed = rate
        self._yaw = _wrap(self._yaw + rate * h)

    def _move(self, h: float) -> None:
        for i in range(3):
            self._vel[i] += self._acc[i] * h
            self._pos[i] += self._vel[i] * h
        if self._pos[2] >= 0.0:
            # Ground contact: no sinking, no bouncing, no sliding on the skids.
            self._pos[2] = 0.0
            self._vel[2] = min(self._vel[2], 0.0)
            if self._acc[2] > 0.0 or not self._armed:
                self._acc[2] = 0.0
            if self._vel[2] >= 0.0:
                self._vel[0] = self._vel[1] = 0.0
                self._acc[0] = self._acc[1] = 0.0
