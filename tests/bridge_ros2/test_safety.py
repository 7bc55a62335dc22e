"""The safety filter, the command allowlist and the rate limiter, as pure functions."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from skyseal.bridge_ros2 import SafetyConfig
from skyseal.bridge_ros2._safety import (
    CommandFilter,
    Decision,
    SenderBuckets,
    Setpoint,
    SetpointFilter,
    TokenBucket,
    is_stale,
    timestamp_ok,
)

NAN = math.nan
NONE3 = (NAN, NAN, NAN)
BOX = {"geofence_min": (-10.0, -10.0, -20.0), "geofence_max": (10.0, 10.0, 0.0)}


def sp(position: tuple[float, float, float] = NONE3,
       velocity: tuple[float, float, float] = NONE3,
       acceleration: tuple[float, float, float] = NONE3, yaw: float = NAN) -> Setpoint:
    return Setpoint(position=position, velocity=velocity, acceleration=acceleration,
                    jerk=NONE3, yaw=yaw, yawspeed=NAN)


def flt(action: str = "reject", **limits: object) -> SetpointFilter:
    return SetpointFilter(SafetyConfig(**{**BOX, "max_speed": 5.0, "action": action,  # type: ignore[arg-type]  # test-only keyword pass-through
                                          **limits}))


def same(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return all((math.isnan(x) and math.isnan(y)) or x == pytest.approx(y) for x, y in
               zip(a, b, strict=True))


T = 1_800_000_000_000_000


def at(t: int) -> dict[str, int]:
    """A setpoint sealed at ``t`` and arriving ``t`` µs into the receiver's clock."""
    return {"sent_us": t, "arrived_us": t}


# --- reject -------------------------------------------------------------------------------


@pytest.mark.parametrize(("setpoint", "decision"), [
    (sp(position=(1.0, 2.0, -3.0)), Decision.ACCEPTED),
    (sp(position=(10.0, -10.0, 0.0)), Decision.ACCEPTED),            # on the fence is inside
    (sp(position=(NAN, NAN, -19.0)), Decision.ACCEPTED),             # altitude only
    (sp(position=(10.5, 0.0, -3.0)), Decision.REJECTED_GEOFENCE),
    (sp(position=(NAN, NAN, -25.0)), Decision.REJECTED_GEOFENCE),    # too high (NED: z down)
    (sp(position=(0.0, 0.0, 1.0)), Decision.REJECTED_GEOFENCE),      # below ground
    (sp(velocity=(3.0, 4.0, 0.0)), Decision.ACCEPTED),               # norm 5: at the limit
    (sp(velocity=(3.0, 4.0, 0.1)), Decision.REJECTED_SPEED),
    (sp(velocity=(NAN, 5.5, NAN)), Decision.REJECTED_SPEED),         # norm over controlled parts
    (sp(position=(0.0, 0.0, -1.0), velocity=(6.0, 0.0, 0.0)), Decision.REJECTED_SPEED),
    (sp(acceleration=(0.0, 0.0, 1.0)), Decision.ACCEPTED),
    (sp(position=(0.0, math.inf, -1.0)), Decision.REJECTED_MALFORMED),
    (sp(position=(0.0, 0.0, -1.0), yaw=-math.inf), Decision.REJECTED_MALFORMED),
    (sp(yaw=1.0), Decision.REJECTED_MALFORMED),                      # controls nothing
])
def test_reject(setpoint: Setpoint, decision: str) -> None:
    verdict = flt().check(setpoint, **at(T))
    assert verdict.decision == decision
    assert (verdict.setpoint is None) == decision.startswith("rejected_")
    if decision == Decision.ACCEPTED:
        assert verdict.setpoint is setpoint


def test_acceleration_limit() -> None:
    f = flt(max_acceleration=2.0)
    assert f.check(sp(acceleration=(2.0, 0.0, 0.0)), **at(T)).decision == Decision.ACCEPTED
    assert f.check(sp(acceleration=(0.0, 2.0, 1.0)),
                   **at(T)).decision == Decision.REJECTED_ACCELERATION
    clamped = flt("clamp", max_acceleration=2.0).check(sp(acceleration=(0.0, 3.0, 4.0)),
                                                      **at(T))
    assert clamped.decision == Decision.CLAMPED
    assert clamped.setpoint is not None
    assert same(clamped.setpoint.acceleration, (0.0, 1.2, 1.6))


# --- clamp ----------------------------------------------------------------------------------


def test_clamp_pulls_position_into_the_box_and_scales_velocity() -> None:
    v = flt("clamp").check(sp(position=(50.0, -50.0, NAN), velocity=(6.0, 8.0, NAN), yaw=1.0),
                           **at(T))
    assert v.decision == Decision.CLAMPED
    assert v.setpoint is not None
    assert same(v.setpoint.position, (10.0, -10.0, NAN))
    assert same(v.setpoint.velocity, (3.0, 4.0, NAN))
    assert v.setpoint.yaw == 1.0


def test_clamp_still_rejects_malformed() -> None:
    assert flt("clamp").check(sp(velocity=(NAN, math.inf, 0.0)), **at(T)).decision == \
        Decision.REJECTED_MALFORMED


def test_clamp_leaves_good_setpoints_alone() -> None:
    s = sp(position=(1.0, 1.0, -1.0))
    v = flt("clamp").check(s, **at(T))
    assert v.decision == Decision.ACCEPTED
    assert v.setpoint is s


# --- implied speed --------------------------------------------------------------------------


def test_implied_speed_between_consecutive_positions() -> None:
    f = flt(max_implied_speed=2.0)
    assert f.check(sp(position=(0.0, 0.0, -5.0)), **at(T)).decision == Decision.ACCEPTED
    # 1 m in 0.5 s: 2 m/s, at the limit
    assert f.check(sp(position=(1.0, 0.0, -5.0)), **at(T + 500_000)).decision == Decision.ACCEPTED
    # 3 m in 0.5 s: 6 m/s
    assert f.check(sp(position=(4.0, 0.0, -5.0)), **at(T + 1_000_000)).decision == \
        Decision.REJECTED_IMPLIED_SPEED
    # the rejected one did not move the reference: 3 m in 1.5 s from (1, 0)
    assert f.check(sp(position=(4.0, 0.0, -5.0)), **at(T + 2_000_000)).decision == Decision.ACCEPTED
    # same timestamp: a floor of 1 ms, so any real jump is too fast
    assert f.check(sp(position=(4.1, 0.0, -5.0)), **at(T + 2_000_000)).decision == \
        Decision.REJECTED_IMPLIED_SPEED


def test_implied_speed_clamp_shortens_the_jump() -> None:
    f = flt("clamp", max_implied_speed=2.0)
    f.check(sp(position=(0.0, 0.0, -5.0)), **at(T))
    v = f.check(sp(position=(6.0, 8.0, -5.0)), **at(T + 1_000_000))  # 10 m in 1 s
    assert v.decision == Decision.CLAMPED
    assert v.setpoint is not None
    assert same(v.setpoint.position, (1.2, 1.6, -5.0))
    v = f.check(sp(position=(6.0, 8.0, -5.0)), **at(T + 2_000_000))  # from the clamped one
    assert v.setpoint is not None
    assert same(v.setpoint.position, (2.4, 3.2, -5.0))


def test_implied_speed_ignores_uncontrolled_axes() -> None:
    f = flt(max_implied_speed=1.0)
    f.check(sp(position=(0.0, 0.0, -5.0)), **at(T))
    assert f.check(sp(position=(NAN, NAN, -5.5)), **at(T + 1_000_000)).decision == Decision.ACCEPTED
    assert f.check(sp(velocity=(1.0, 0.0, 0.0)), **at(T + 1_000_001)).decision == Decision.ACCEPTED


def test_implied_speed_runs_on_arrival_time_not_the_senders_clock() -> None:
    """The review's attack: A stamped now - 0.3 s, B stamped now + 0.49 s, B arriving
    51 ms after A with an 8 m jump. Over the timestamps that is 10 m/s; over the
    arrivals (plus the 50 ms the sender may claim) 80 m/s."""
    f = flt(max_implied_speed=10.0)
    now = T
    assert f.check(sp(position=(0.0, 0.0, -5.0)), sent_us=now - 300_000,
                   arrived_us=0).decision == Decision.ACCEPTED
    assert f.check(sp(position=(8.0, 0.0, -5.0)), sent_us=now + 490_000,
                   arrived_us=51_000).decision == Decision.REJECTED_IMPLIED_SPEED
    # clamp: shortened to what the receiver's time allows, 10 m/s x (51 + 50) ms
    c = flt("clamp", max_implied_speed=10.0)
    c.check(sp(position=(0.0, 0.0, -5.0)), sent_us=now - 300_000, arrived_us=0)
    v = c.check(sp(position=(8.0, 0.0, -5.0)), sent_us=now + 490_000, arrived_us=51_000)
    assert v.decision == Decision.CLAMPED
    assert v.setpoint is not None
    assert v.setpoint.position[0] == pytest.approx(1.01)


def test_implied_speed_keeps_the_spacing_of_setpoints_a_queue_bunched() -> None:
    """50 Hz setpoints 0.15 m apart (7.5 m/s) that a queue delivered 1 ms apart: the
    senders' 20 ms spacing counts (it is within the jitter allowance), nothing is lost."""
    f = flt(max_implied_speed=10.0)
    for i in range(10):
        v = f.check(sp(position=(0.15 * i, 0.0, -5.0)), sent_us=T + 20_000 * i,
                    arrived_us=1_000 * i)
        assert v.decision == Decision.ACCEPTED, i
    # but a sender claiming less time than the arrivals show is held to its own claim
    assert f.check(sp(position=(3.0, 0.0, -5.0)), sent_us=T + 180_000 + 1_000,
                   arrived_us=500_000).decision == Decision.REJECTED_IMPLIED_SPEED


@pytest.mark.parametrize(("setpoint", "decision"), [
    (Setpoint(position=(0.0, 0.0, -1.0), velocity=NONE3, acceleration=NONE3, jerk=NONE3,
              yaw=0.0, yawspeed=3e38), Decision.REJECTED_RANGE),
    (Setpoint(position=(0.0, 0.0, -1.0), velocity=NONE3, acceleration=NONE3, jerk=NONE3,
              yaw=7.0, yawspeed=NAN), Decision.REJECTED_RANGE),
    (Setpoint(position=(0.0, 0.0, -1.0), velocity=NONE3, acceleration=NONE3,
              jerk=(0.0, 2e4, 0.0), yaw=0.0, yawspeed=NAN), Decision.REJECTED_RANGE),
    (Setpoint(position=(0.0, 0.0, -1.0), velocity=NONE3, acceleration=(0.0, 0.0, -2e3),
              jerk=NONE3, yaw=0.0, yawspeed=NAN), Decision.REJECTED_RANGE),
    (Setpoint(position=(0.0, 0.0, -1.0), velocity=NONE3, acceleration=NONE3, jerk=NONE3,
              yaw=-3.0, yawspeed=19.0), Decision.ACCEPTED),
])
def test_absurd_finite_values_are_out_of_range(setpoint: Setpoint, decision: str) -> None:
    """Whatever the route's limits (here none on acceleration, jerk or yaw), a finite
    value no vehicle can mean is refused, in clamp mode too."""
    assert flt().check(setpoint, **at(T)).decision == decision
    assert flt("clamp").check(setpoint, **at(T)).decision == decision


def test_yaw_rate_limit() -> None:
    fast = Setpoint(position=(0.0, 0.0, -1.0), velocity=NONE3, acceleration=NONE3,
                    jerk=NONE3, yaw=NAN, yawspeed=-2.0)
    assert flt(max_yawspeed=1.5).check(fast, **at(T)).decision == Decision.REJECTED_SPEED
    v = flt("clamp", max_yawspeed=1.5).check(fast, **at(T))
    assert v.decision == Decision.CLAMPED
    assert v.setpoint is not None
    assert v.setpoint.yawspeed == -1.5


def test_px4_timestamp_window() -> None:
    assert timestamp_ok(0, T)                                    # the gateway fills it in
    assert timestamp_ok(T - 5_000_000, T)
    assert timestamp_ok(T + 5_000_000, T)
    assert not timestamp_ok(T + 5_000_001, T)
    assert not timestamp_ok(2**64 - 1, T)
    assert not timestamp_ok(1, T)


# --- properties -----------------------------------------------------------------------------

component = st.one_of(st.just(NAN), st.floats(-1e6, 1e6))
vec = st.tuples(component, component, component)


@given(vec, vec, vec)
def test_clamped_setpoints_are_within_every_limit(p: tuple[float, float, float],
                                                  v: tuple[float, float, float],
                                                  a: tuple[float, float, float]) -> None:
    verdict = flt("clamp", max_acceleration=3.0).check(sp(p, v, a), **at(T))
    if verdict.setpoint is None:
        assert verdict.decision in (Decision.REJECTED_MALFORMED, Decision.REJECTED_RANGE)
        if verdict.decision == Decision.REJECTED_RANGE:
            assert any(abs(c) > 1e5 for c in p) or any(abs(c) > 1e3 for c in (*v, *a)), \
                "only an absurd value is out of range"
        return
    out = verdict.setpoint
    for x, (lo, hi) in zip(out.position, zip(BOX["geofence_min"], BOX["geofence_max"],
                                             strict=True), strict=True):
        assert math.isnan(x) or lo <= x <= hi
    for vector, limit in ((out.velocity, 5.0), (out.acceleration, 3.0)):
        norm = math.sqrt(sum(c * c for c in vector if not math.isnan(c)))
        assert norm <= limit * (1 + 1e-9)
    # uncontrolled stays uncontrolled
    for before, after in ((p, out.position), (v, out.velocity), (a, out.acceleration)):
        assert [math.isnan(c) for c in before] == [math.isnan(c) for c in after]


@given(vec, vec, vec)
def test_reject_forwards_only_what_is_within_every_limit(
        p: tuple[float, float, float], v: tuple[float, float, float],
        a: tuple[float, float, float]) -> None:
    s = sp(p, v, a)
    verdict = flt().check(s, **at(T))
    assert verdict.setpoint in (None, s)
    if verdict.setpoint is not None:
        assert all(math.isnan(x) or -20.0 <= x <= 10.0 for x in p)


# --- commands, staleness, rate ----------------------------------------------------------------


def test_command_allowlist_per_role() -> None:
    f = CommandFilter({"gcs": [400, 176], "observer": []})
    assert f.check(400, "gcs") == Decision.ACCEPTED
    assert f.check(185, "gcs") == Decision.REJECTED_COMMAND
    assert f.check(400, "observer") == Decision.REJECTED_COMMAND
    assert f.check(400, "uav") == Decision.REJECTED_COMMAND  # roles not named: nothing allowed


def test_commands_for_another_system_or_forced_are_refused() -> None:
    """PX4 disarms in flight on ARM_DISARM with param1 = 0, param2 = 21196; a command
    addressed to another system or component (or to all, 0) is not this vehicle's to take."""
    f = CommandFilter({"gcs": [400, 176], "pilot": [400]}, target_system=1,
                      forced_roles=["pilot"])
    assert f.check(400, "gcs", target_system=1, target_component=1,
                   params=(0.0, 0.0)) == Decision.ACCEPTED
    assert f.check(400, "gcs", target_system=99) == Decision.REJECTED_TARGET
    assert f.check(400, "gcs", target_system=0) == Decision.REJECTED_TARGET
    assert f.check(400, "gcs", target_system=1, target_component=0) == Decision.REJECTED_TARGET
    assert f.check(400, "gcs", target_system=1, target_component=2) == Decision.REJECTED_TARGET
    assert f.check(400, "gcs", target_system=1, params=(0.0, 21196.0)) == Decision.REJECTED_FORCED
    assert f.check(400, "pilot", target_system=1, params=(0.0, 21196.0)) == Decision.ACCEPTED
    # not ARM_DISARM
    assert f.check(176, "gcs", target_system=1, params=(1.0, 21196.0)) == Decision.ACCEPTED
    assert f.check(185, "gcs", target_system=99) == Decision.REJECTED_COMMAND  # the allowlist first
    assert CommandFilter({"gcs": [400]}, target_system=7).check(
        400, "gcs", target_system=7) == Decision.ACCEPTED


@pytest.mark.parametrize(("params", "decision"), [
    ((1.0, 0.0, math.nan, math.nan, 47.4, 8.5, 500.0), Decision.ACCEPTED),  # NaN: "unchanged"
    ((1.0, math.inf), Decision.REJECTED_MALFORMED),
    ((1.0, 0.0, 0.0, 0.0, -math.inf), Decision.REJECTED_MALFORMED),
    ((1.0, 0.0, 0.0, 3e38), Decision.REJECTED_RANGE),
    ((1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0e8), Decision.REJECTED_RANGE),
    ((1.0e7, -1.0e7), Decision.ACCEPTED),                                    # on the bound is in
])
def test_command_parameters_are_bounded(params: tuple[float, ...], decision: str) -> None:
    assert CommandFilter({"gcs": [176]}).check(176, "gcs", target_system=1,
                                               params=params) == decision


def test_staleness() -> None:
    assert not is_stale(T, T + 300_000, 300)
    assert is_stale(T, T + 300_001, 300)
    assert not is_stale(T, T + 10**9, None)


def test_token_bucket() -> None:
    now = [0.0]
    bucket = TokenBucket(10.0, 2, clock=lambda: now[0])
    assert [bucket.allow() for _ in range(3)] == [True, True, False]
    now[0] += 0.1
    assert [bucket.allow() for _ in range(2)] == [True, False]
    now[0] += 10.0  # refills to the burst, not beyond
    assert [bucket.allow() for _ in range(3)] == [True, True, False]
    with pytest.raises(ValueError, match="rate"):
        TokenBucket(0.0)


def test_sender_buckets_keep_one_senders_flood_from_another() -> None:
    now = [0.0]
    buckets = SenderBuckets(10.0, 2, max_senders=2, clock=lambda: now[0])
    insider, gcs = b"i" * 16, b"g" * 16
    assert [buckets.allow(insider) for _ in range(50)].count(True) == 2  # its burst only
    assert [buckets.allow(gcs) for _ in range(2)] == [True, True]  # untouched by the flood
    now[0] += 0.1
    assert buckets.allow(gcs)
    assert not buckets.allow(gcs)
    buckets.allow(b"x" * 16)  # a third sender: the least recently seen (the insider) forgotten
    buckets.allow(gcs)
    assert len(buckets._buckets) == 2
    assert insider not in buckets._buckets
    with pytest.raises(ValueError, match="rate"):
        SenderBuckets(0.0)
    with pytest.raises(ValueError, match="max_senders"):
        SenderBuckets(1.0, max_senders=0)
