"""The vehicle model and its PX4 mode rules, with injected time (no ROS, no clock)."""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import pytest

from skyseal.flight import (
    Ack,
    ArmingState,
    CommandResult,
    DisarmReason,
    Multirotor,
    NavState,
    OffboardLossAction,
    VehicleParams,
    VehicleState,
    nav_state_for_custom_mode,
    px4_custom_mode,
)

NAN3 = (math.nan, math.nan, math.nan)
DT = 0.02  # s, the step used by these tests (50 Hz)


def _fly(
    uav: Multirotor,
    seconds: float,
    *,
    heartbeat: dict[str, bool] | None = None,
    setpoint: dict[str, object] | None = None,
    hb_period: float = DT,
) -> list[VehicleState]:
    """Step for ``seconds``; stream a heartbeat every ``hb_period`` and the setpoint."""
    states = []
    next_hb = uav.time_s
    end = uav.time_s + seconds - 1e-9
    while uav.time_s < end:
        if heartbeat is not None and uav.time_s >= next_hb - 1e-9:
            uav.offboard_heartbeat(**heartbeat)
            next_hb += hb_period
            if setpoint is not None:
                uav.set_setpoint(**setpoint)  # type: ignore[arg-type]  # test-only keyword pass-through
        states.append(uav.step(DT))
    return states


def _nav(uav: Multirotor) -> NavState:
    return uav.state.nav_state


def _airborne_in_offboard(
    params: VehicleParams | None = None, target: tuple[float, float, float] = (0.0, 0.0, -5.0)
) -> Multirotor:
    uav = Multirotor(params)
    hb = {"position": True}
    sp = {"position": target, "yaw": 0.0}
    _fly(uav, 0.6, heartbeat=hb, setpoint=sp)
    assert uav.request_offboard()
    assert uav.arm()
    _fly(uav, 8.0, heartbeat=hb, setpoint=sp)
    s = uav.state
    assert s.nav_state == NavState.OFFBOARD
    assert math.dist(s.position, target) < 0.1
    return uav


# --- parameters and snapshot ------------------------------------------------------------


def test_defaults_are_px4_defaults() -> None:
    p = VehicleParams()
    assert p.offboard_loss_timeout == 1.0  # COM_OF_LOSS_T
    assert p.max_speed_xy == 12.0  # MPC_XY_VEL_MAX
    assert p.max_speed_up == 3.0  # MPC_Z_VEL_MAX_UP
    assert p.max_speed_down == 1.5  # MPC_Z_VEL_MAX_DN
    assert p.land_speed == 0.7  # MPC_LAND_SPEED
    assert p.disarm_land_delay == 2.0  # COM_DISARM_LAND
    assert p.offboard_loss_action is OffboardLossAction.LAND


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("max_speed_xy", 0.0),
        ("max_speed_xy", -1.0),
        ("offboard_loss_timeout", math.nan),
        ("max_accel_up", math.inf),
        ("failsafe_hold_time", math.nan),
        ("velocity_time_constant", "0.2"),
    ],
)
def test_bad_params_are_rejected(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=name):
        VehicleParams(**{name: value})  # type: ignore[arg-type]  # test-only keyword pass-through


def test_initial_state_is_on_the_ground_disarmed_in_hold() -> None:
    s = Multirotor().state
    assert s.position == (0.0, 0.0, 0.0)
    assert not s.armed
    assert s.arming_state is ArmingState.DISARMED
    assert s.nav_state is NavState.AUTO_LOITER
    assert s.landed
    assert s.ground_contact
    assert not s.failsafe
    assert s.q == pytest.approx((1.0, 0.0, 0.0, 0.0))


def test_nav_state_values_are_px4s() -> None:
    assert int(NavState.OFFBOARD) == 14
    assert int(NavState.AUTO_LOITER) == 4
    assert int(NavState.AUTO_LAND) == 18
    assert int(NavState.AUTO_TAKEOFF) == 17
    assert int(NavState.AUTO_RTL) == 5
    assert int(ArmingState.ARMED) == 2
    assert int(CommandResult.DENIED) == 2


def test_step_rejects_bad_dt() -> None:
    uav = Multirotor()
    for dt in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="dt"):
            uav.step(dt)


def test_model_module_imports_no_middleware() -> None:
    code = (
        "import sys, skyseal.flight, skyseal.flight._model\n"
        "print(','.join(sorted(n for n in sys.modules "
        "if n.split('.')[0] in ('rclpy', 'zenoh', 'pymavlink'))))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == ""


# --- offboard entry -----------------------------------------------------------------------


def test_offboard_refused_without_heartbeat() -> None:
    uav = Multirotor()
    ack = uav.request_offboard()
    assert ack.result is CommandResult.DENIED
    assert not ack
    assert uav.state.nav_state is NavState.AUTO_LOITER


def test_offboard_refused_with_a_single_heartbeat() -> None:
    uav = Multirotor()
    uav.offboard_heartbeat(position=True)
    uav.step(DT)
    assert uav.state.offboard_signal
    assert not uav.request_offboard()


def test_offboard_refused_below_2_hz() -> None:
    uav = Multirotor()
    # 1.6 Hz for 3 s: every sample is recent enough for COM_OF_LOSS_T, but the stream is
    # not at 2 Hz or more.
    _fly(uav, 3.0, heartbeat={"position": True}, hb_period=0.625)
    assert uav.state.offboard_signal
    assert not uav.state.offboard_available
    assert uav.request_offboard().result is CommandResult.DENIED


def test_offboard_refused_with_no_flag_set() -> None:
    uav = Multirotor()
    _fly(uav, 1.0, heartbeat={})
    assert not uav.state.offboard_signal
    assert not uav.request_offboard()


def test_offboard_accepted_after_a_2_hz_stream() -> None:
    uav = Multirotor()
    _fly(uav, 0.6, heartbeat={"position": True}, hb_period=0.5)  # samples at 0.0 and 0.5
    assert uav.state.offboard_available
    ack = uav.request_offboard()
    assert ack
    assert ack == Ack(CommandResult.ACCEPTED)
    assert uav.state.nav_state is NavState.OFFBOARD
    assert uav.state.nav_state_user_intention is NavState.OFFBOARD


def test_stream_warmup_is_configurable() -> None:
    uav = Multirotor(VehicleParams(offboard_stream_warmup=1.0))
    _fly(uav, 0.9, heartbeat={"position": True})
    assert not uav.request_offboard()
    _fly(uav, 0.3, heartbeat={"position": True})
    assert uav.request_offboard()


def test_set_mode_via_do_set_mode_and_set_nav_state() -> None:
    uav = Multirotor()
    _fly(uav, 0.6, heartbeat={"position": True})
    # VEHICLE_CMD_DO_SET_MODE, param1 = 1 (custom), param2 = 6 (PX4 main mode OFFBOARD)
    assert uav.command(176, [1.0, 6.0])
    assert _nav(uav) is NavState.OFFBOARD
    assert uav.command(176, [1.0, 4.0, 3.0])  # AUTO.LOITER
    assert _nav(uav) is NavState.AUTO_LOITER
    assert uav.command(100001, [14.0])  # VEHICLE_CMD_SET_NAV_STATE
    assert _nav(uav) is NavState.OFFBOARD
    assert uav.command(176, [0.0, 6.0]).result is CommandResult.UNSUPPORTED  # no custom flag
    assert uav.command(176, [1.0, 99.0]).result is CommandResult.UNSUPPORTED
    assert uav.command(176, [1.0, 3.0]).result is CommandResult.UNSUPPORTED  # POSCTL: no RC
    assert uav.command(12345, []).result is CommandResult.UNSUPPORTED
    junk: list[Any] = [math.nan, math.inf, object()]
    assert uav.command(176, junk).result is CommandResult.UNSUPPORTED


def test_px4_custom_mode_round_trip() -> None:
    for nav in (
        NavState.OFFBOARD,
        NavState.AUTO_LOITER,
        NavState.AUTO_LAND,
        NavState.AUTO_TAKEOFF,
        NavState.AUTO_RTL,
        NavState.POSCTL,
    ):
        assert nav_state_for_custom_mode(*px4_custom_mode(nav)) is nav
    assert px4_custom_mode(NavState.OFFBOARD) == (6, 0)
    assert px4_custom_mode(NavState.AUTO_LOITER) == (4, 3)
    assert nav_state_for_custom_mode(42, 0) is None


# --- arming -------------------------------------------------------------------------------


def test_arming_accepted_in_hold_on_the_ground() -> None:
    uav = Multirotor()
    assert uav.arm()
    s = uav.state
    assert s.armed
    assert s.arming_state is ArmingState.ARMED
    assert s.latest_arming_reason is DisarmReason.COMMAND_EXTERNAL
    assert uav.arm() == Ack(CommandResult.ACCEPTED, "already armed")
    assert uav.command(400, [0.0])  # disarm on the ground
    assert not uav.state.armed


def test_arming_refused_when_offboard_selected_without_signal() -> None:
    uav = Multirotor()
    _fly(uav, 0.6, heartbeat={"position": True})
    assert uav.request_offboard()
    _fly(uav, 2.0)  # the stream stops while disarmed: offboard stays selected, no failsafe
    assert uav.state.nav_state is NavState.OFFBOARD
    assert not uav.state.failsafe
    ack = uav.arm()
    assert ack.result is CommandResult.DENIED
    assert "offboard" in ack.reason
    _fly(uav, 0.6, heartbeat={"position": True})  # the stream is back: arming allowed
    assert uav.arm()
    assert uav.state.nav_state is NavState.OFFBOARD


def test_px4_ros_com_sequence_set_mode_then_arm() -> None:
    """px4_ros_com offboard_control: 10 setpoints at 10 Hz, then DO_SET_MODE and ARM."""
    uav = Multirotor()
    hb = {"position": True}
    sp = {"position": (0.0, 0.0, -5.0), "yaw": -3.14}
    _fly(uav, 1.0, heartbeat=hb, setpoint=sp, hb_period=0.1)
    assert uav.command(176, [1.0, 6.0])
    assert uav.command(400, [1.0])
    states = _fly(uav, 6.0, heartbeat=hb, setpoint=sp, hb_period=0.1)
    assert states[-1].nav_state is NavState.OFFBOARD
    assert states[-1].position[2] == pytest.approx(-5.0, abs=0.1)


def test_arming_refused_in_land_mode_and_forced_arm() -> None:
    uav = Multirotor()
    assert uav.land()
    ack = uav.arm()
    assert ack.result is CommandResult.DENIED
    assert "LAND" in ack.reason
    assert uav.command(400, [1.0, 21196.0])  # forced arm skips the checks
    assert uav.state.armed


def test_disarm_refused_in_the_air_unless_forced() -> None:
    uav = _airborne_in_offboard()
    ack = uav.disarm()
    assert ack.result is CommandResult.DENIED
    assert uav.state.armed
    assert uav.command(400, [0.0, 21196.0])
    assert not uav.state.armed
    states = _fly(uav, 2.0)
    assert states[-1].position[2] == 0.0  # fell to the ground and stays there
    assert states[-1].velocity == (0.0, 0.0, 0.0)
    assert max(s.velocity[2] for s in states) > 5.0  # free fall, not a descent


def test_arming_refused_in_the_air() -> None:
    uav = _airborne_in_offboard()
    uav.command(400, [0.0, 21196.0])
    uav.step(0.1)
    assert uav.arm().result is CommandResult.DENIED


def test_auto_disarm_before_takeoff() -> None:
    uav = Multirotor(VehicleParams(disarm_preflight_delay=3.0))
    assert uav.arm()
    _fly(uav, 2.9)
    assert uav.state.armed
    _fly(uav, 0.2)
    assert not uav.state.armed
    assert uav.state.latest_disarming_reason is DisarmReason.AUTO_DISARM_PREFLIGHT


def test_bad_arm_param_denied() -> None:
    assert Multirotor().command(400, [0.5]).result is CommandResult.DENIED


# --- tracking -------------------------------------------------------------------------------


def test_takeoff_to_position_setpoint_converges_and_respects_limits() -> None:
    params = VehicleParams()
    uav = Multirotor(params)
    target = (20.0, -10.0, -8.0)
    hb = {"position": True}
    sp = {"position": target, "yaw": 1.0}
    _fly(uav, 0.6, heartbeat=hb, setpoint=sp)
    assert uav.request_offboard()
    assert uav.arm()
    states = _fly(uav, 15.0, heartbeat=hb, setpoint=sp)
    final = states[-1]
    assert math.dist(final.position, target) < 0.05
    assert math.hypot(*final.velocity) < 0.05
    assert final.yaw == pytest.approx(1.0, abs=0.01)
    assert not final.landed
    assert final.takeoff_time is not None
    for s in states:
        assert math.hypot(s.velocity[0], s.velocity[1]) <= params.max_speed_xy + 1e-9
        assert -params.max_speed_up - 1e-9 <= s.velocity[2] <= params.max_speed_down + 1e-9
        assert abs(s.yawspeed) <= params.max_yaw_rate + 1e-9
        assert math.hypot(s.acceleration[0], s.acceleration[1]) <= params.max_accel_xy + 1e-9
        assert math.isclose(math.hypot(*s.q), 1.0, rel_tol=1e-9)
    # Climbs at up to MPC_Z_VEL_MAX_UP: 8 m cannot take less than 8/3 s.
    reached = next(s.time_s for s in states if s.position[2] < -7.9)
    assert reached > 8.0 / params.max_speed_up
    # Overshoot stays small (braking profile within the acceleration limit).
    assert min(s.position[2] for s in states) > target[2] - 0.2
    assert max(s.position[0] for s in states) < target[0] + 0.2


def test_max_speed_is_reached_on_a_long_leg() -> None:
    params = VehicleParams(max_speed_xy=5.0)
    uav = _airborne_in_offboard(params)
    hb = {"position": True}
    states = _fly(uav, 20.0, heartbeat=hb, setpoint={"position": (80.0, 0.0, -5.0)})
    top = max(math.hypot(s.velocity[0], s.velocity[1]) for s in states)
    assert top == pytest.approx(5.0, abs=0.01)
    assert states[-1].position[0] == pytest.approx(80.0, abs=0.1)


def test_tilt_follows_acceleration() -> None:
    uav = _airborne_in_offboard()
    states = _fly(uav, 0.5, heartbeat={"position": True},
                  setpoint={"position": (30.0, 0.0, -5.0), "yaw": 0.0})
    w, x, y, z = states[-1].q
    # Accelerating north: nose down, a negative pitch (rotation about body y).
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    assert pitch < -0.2


def test_nan_position_with_velocity_tracks_velocity() -> None:
    uav = _airborne_in_offboard()
    vel = (2.0, -1.0, -0.5)
    states = _fly(
        uav,
        4.0,
        heartbeat={"position": True},
        setpoint={"position": NAN3, "velocity": vel, "yaw": math.nan},
    )
    assert states[-1].velocity == pytest.approx(vel, abs=0.02)
    assert states[-1].position[0] > states[0].position[0] + 5.0


def test_velocity_flag_ignores_position_fields() -> None:
    uav = _airborne_in_offboard()
    states = _fly(
        uav,
        3.0,
        heartbeat={"velocity": True},
        setpoint={"position": (0.0, 0.0, -5.0), "velocity": (1.0, 0.0, 0.0)},
    )
    assert states[-1].velocity[0] == pytest.approx(1.0, abs=0.02)


def test_per_axis_mix_position_z_velocity_xy() -> None:
    uav = _airborne_in_offboard()
    states = _fly(
        uav,
        6.0,
        heartbeat={"position": True},
        setpoint={"position": (math.nan, math.nan, -10.0), "velocity": (0.0, 1.5, math.nan)},
    )
    assert states[-1].position[2] == pytest.approx(-10.0, abs=0.05)
    assert states[-1].velocity[1] == pytest.approx(1.5, abs=0.02)


def test_all_nan_setpoint_brakes_and_holds_altitude() -> None:
    uav = _airborne_in_offboard()
    _fly(uav, 2.0, heartbeat={"position": True},
         setpoint={"position": NAN3, "velocity": (3.0, 0.0, 0.0)})
    states = _fly(uav, 3.0, heartbeat={"position": True}, setpoint={"position": NAN3})
    assert math.hypot(*states[-1].velocity) < 0.02


def test_acceleration_setpoint_is_respected_and_limited() -> None:
    params = VehicleParams()
    uav = _airborne_in_offboard(params)
    states = _fly(uav, 0.5, heartbeat={"acceleration": True},
                  setpoint={"acceleration": (100.0, 0.0, 0.0)})
    assert states[-1].acceleration[0] == pytest.approx(params.max_accel_xy)


def test_yawspeed_setpoint() -> None:
    uav = _airborne_in_offboard()
    states = _fly(uav, 1.0, heartbeat={"position": True},
                  setpoint={"position": (0.0, 0.0, -5.0), "yaw": math.nan, "yawspeed": 0.5})
    assert states[-1].yawspeed == pytest.approx(0.5)
    assert states[-1].yaw == pytest.approx(0.5, abs=0.03)


@pytest.mark.parametrize(
    "bad",
    [
        {"position": (math.inf, -math.inf, math.nan)},
        {"position": (1.0, 2.0)},
        {"position": "abc"},
        {"position": None, "velocity": (object(), "1", None)},
        {"position": 5},
        {"yaw": "north"},
        {"yaw": math.inf, "yawspeed": True},
    ],
)
def test_malformed_setpoints_are_uncontrolled_not_errors(bad: dict[str, object]) -> None:
    uav = _airborne_in_offboard()
    here = uav.state.position
    states = _fly(uav, 2.0, heartbeat={"position": True}, setpoint=bad)
    for s in states:
        assert all(math.isfinite(v) for v in (*s.position, *s.velocity, s.yaw, *s.q))
    assert math.dist(states[-1].position, here) < 0.5


def test_ground_contact() -> None:
    uav = _airborne_in_offboard()
    states = _fly(uav, 8.0, heartbeat={"position": True},
                  setpoint={"position": (0.0, 0.0, 5.0)})  # below ground
    assert all(s.position[2] <= 0.0 for s in states)
    assert any(s.ground_contact for s in states)


# --- failsafe and landing ---------------------------------------------------------------------


def test_offboard_loss_hold_then_land_then_disarm_timeline() -> None:
    params = VehicleParams(offboard_loss_timeout=1.0, failsafe_hold_time=3.0,
                           disarm_land_delay=2.0)
    uav = _airborne_in_offboard(params)
    t_last = uav.time_s  # no heartbeat from here on
    uav.drain_messages()
    states = _fly(uav, 20.0)

    def first(pred: object) -> VehicleState:
        return next(s for s in states if pred(s))  # type: ignore[operator]  # the predicate returns a bool-like value

    hold = first(lambda s: s.failsafe)
    assert hold.nav_state is NavState.AUTO_LOITER
    assert hold.nav_state_user_intention is NavState.OFFBOARD
    assert hold.time_s - t_last == pytest.approx(1.0, abs=DT + 1e-6)
    land = first(lambda s: s.nav_state is NavState.AUTO_LAND)
    assert land.time_s - hold.time_s == pytest.approx(3.0, abs=DT + 1e-6)
    assert land.failsafe
    # While holding, the vehicle stays where it was.
    during_hold = [s for s in states if hold.time_s <= s.time_s < land.time_s]
    assert all(abs(s.position[2] + 5.0) < 0.05 for s in during_hold)
    # It descends at MPC_LAND_SPEED, touches down, disarms COM_DISARM_LAND later.
    assert max(s.velocity[2] for s in states) == pytest.approx(params.land_speed, abs=0.01)
    touchdown = first(lambda s: s.time_s > land.time_s and s.landed)
    disarmed = first(lambda s: not s.armed)
    assert touchdown.time_s - land.time_s == pytest.approx(5.0 / params.land_speed, abs=0.5)
    assert disarmed.time_s - touchdown.time_s == pytest.approx(2.0, abs=DT + 1e-6)
    assert disarmed.latest_disarming_reason is DisarmReason.AUTO_DISARM_LAND
    assert not disarmed.failsafe
    assert disarmed.nav_state is NavState.OFFBOARD  # the user's mode, shown again
    assert disarmed.position[2] == 0.0
    texts = [t for _, t in uav.drain_messages()]
    assert any("Failsafe activated" in t for t in texts)


def test_offboard_loss_timeout_is_configurable() -> None:
    uav = _airborne_in_offboard(VehicleParams(offboard_loss_timeout=0.3))
    t_last = uav.time_s
    states = _fly(uav, 1.0)
    hold = next(s for s in states if s.failsafe)
    assert hold.time_s - t_last == pytest.approx(0.3, abs=DT + 1e-6)


def test_slow_heartbeat_within_timeout_keeps_offboard() -> None:
    """Gaps shorter than COM_OF_LOSS_T do not trigger the failsafe once in offboard."""
    uav = _airborne_in_offboard()
    states = _fly(uav, 5.0, heartbeat={"position": True}, hb_period=0.8,
                  setpoint={"position": (0.0, 0.0, -5.0)})
    assert all(s.nav_state is NavState.OFFBOARD and not s.failsafe for s in states)


def test_failsafe_hold_action_holds_forever() -> None:
    uav = _airborne_in_offboard(VehicleParams(offboard_loss_action=OffboardLossAction.HOLD,
                                              failsafe_hold_time=1.0))
    states = _fly(uav, 10.0)
    assert states[-1].nav_state is NavState.AUTO_LOITER
    assert states[-1].failsafe
    assert states[-1].position[2] == pytest.approx(-5.0, abs=0.05)


def test_failsafe_return_action_flies_home_and_lands() -> None:
    params = VehicleParams(offboard_loss_action=OffboardLossAction.RETURN,
                           failsafe_hold_time=0.0, return_altitude=8.0, land_speed=1.5)
    uav = _airborne_in_offboard(params, target=(15.0, 5.0, -5.0))
    states = _fly(uav, 40.0)
    assert any(s.nav_state is NavState.AUTO_RTL for s in states)
    assert min(s.position[2] for s in states) == pytest.approx(-8.0, abs=0.2)
    final = states[-1]
    assert not final.armed
    assert math.hypot(final.position[0], final.position[1]) < 0.6


def test_heartbeat_returning_does_not_resume_offboard_but_a_mode_change_does() -> None:
    uav = _airborne_in_offboard(VehicleParams(failsafe_hold_time=10.0))
    _fly(uav, 1.5)
    assert uav.state.failsafe
    _fly(uav, 1.0, heartbeat={"position": True}, setpoint={"position": (0.0, 0.0, -5.0)})
    assert uav.state.nav_state is NavState.AUTO_LOITER
    assert uav.state.failsafe
    assert uav.request_offboard()  # user takeover by mode switch clears the failsafe
    assert not uav.state.failsafe
    assert uav.state.nav_state is NavState.OFFBOARD


def test_land_command_lands_and_disarms() -> None:
    uav = _airborne_in_offboard()
    assert uav.command(21, [])  # VEHICLE_CMD_NAV_LAND
    assert uav.state.nav_state is NavState.AUTO_LAND
    states = _fly(uav, 12.0, heartbeat={"position": True},
                  setpoint={"position": (0.0, 0.0, -5.0)})  # setpoints ignored: not offboard
    assert not states[-1].armed
    assert states[-1].landed
    assert states[-1].latest_disarming_reason is DisarmReason.AUTO_DISARM_LAND
    assert states[-1].nav_state is NavState.AUTO_LAND  # still selected: arming refused
    assert uav.arm().result is CommandResult.DENIED
    assert uav.set_mode(NavState.AUTO_LOITER)
    assert uav.arm()


def test_takeoff_command_climbs_to_altitude_then_holds() -> None:
    uav = Multirotor()
    assert uav.arm()
    assert uav.command(22, [math.nan] * 6 + [4.0])  # NAV_TAKEOFF, param7 = altitude
    states = _fly(uav, 8.0)
    assert states[-1].nav_state is NavState.AUTO_LOITER
    assert states[-1].position[2] == pytest.approx(-4.0, abs=0.2)
    assert max(-s.velocity[2] for s in states) <= VehicleParams().takeoff_speed + 1e-9


def test_run_is_fast() -> None:
    """A minute of flight at 100 Hz costs well under a second of CPU."""
    import time  # noqa: PLC0415

    uav = _airborne_in_offboard()
    start = time.process_time()
    for _ in range(6000):
        uav.offboard_heartbeat(position=True)
        uav.set_setpoint(position=(10.0, 10.0, -5.0))
        uav.step(0.01)
    assert time.process_time() - start < 2.0
