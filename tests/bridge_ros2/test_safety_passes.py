"""``SetpointFilter.passes``: the gateway's one-frame fast path of ``check``.

The gateway asks ``passes`` first and, when it says yes, forwards the setpoint
as it came and records it with ``accept``; otherwise it runs ``check``. So
``passes`` must say yes exactly when ``check`` would accept the setpoint
unchanged, and ``accept`` must leave the filter as ``check`` leaves it.
"""

from __future__ import annotations

import math
import random
import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skyseal.bridge_ros2 import SafetyConfig
from skyseal.bridge_ros2._safety import Decision, Setpoint, SetpointFilter

_F32 = struct.Struct("<f")


def _f32(x: float) -> float:
    """As a CDR float32 carries it."""
    return float(_F32.unpack(_F32.pack(x))[0]) if abs(x) < 3e38 or not math.isfinite(x) else x


_RARE = st.sampled_from([math.inf, -math.inf, 2e5, -2e5, 2e3, 3e4, 7.0])


def _value(lo: float, hi: float, nan: int = 1) -> st.SearchStrategy[float]:
    """Mostly ordinary values, NaN (not controlled) about ``nan`` in 6, rarely extremes."""
    return st.one_of(*[st.floats(lo, hi)] * (6 - nan), *[st.just(math.nan)] * nan,
                     _RARE).map(_f32)


_P, _V, _J = _value(-12.0, 12.0), _value(-8.0, 8.0, nan=3), _value(-20.0, 20.0, nan=5)
_FIELDS = st.tuples(_P, _P, _P, _V, _V, _V, _V, _V, _V, _J, _J, _J,
                    _value(-7.0, 7.0), _value(-3.0, 3.0, nan=3))
_LIMIT = st.one_of(st.none(), st.floats(0.5, 20.0))
_CONFIG = st.builds(
    lambda box, speed, acc, implied, yawspeed, action: SafetyConfig(
        geofence_min=(-10.0, -10.0, -20.0) if box else None,
        geofence_max=(10.0, 10.0, 0.0) if box else None,
        max_speed=speed, max_acceleration=acc, max_implied_speed=implied,
        max_yawspeed=yawspeed, action=action),
    st.booleans(), _LIMIT, _LIMIT, _LIMIT, _LIMIT, st.sampled_from(["reject", "clamp"]))


def _setpoint(f: tuple[float, ...]) -> Setpoint:
    return Setpoint(position=(f[0], f[1], f[2]), velocity=(f[3], f[4], f[5]),
                    acceleration=(f[6], f[7], f[8]), jerk=(f[9], f[10], f[11]),
                    yaw=f[12], yawspeed=f[13])


def _same(a: Setpoint | None, b: Setpoint) -> bool:
    if a is None:
        return False
    x = (*a.position, *a.velocity, *a.acceleration, *a.jerk, a.yaw, a.yawspeed)
    y = (*b.position, *b.velocity, *b.acceleration, *b.jerk, b.yaw, b.yawspeed)
    return all(p == q or (math.isnan(p) and math.isnan(q)) for p, q in zip(x, y, strict=True))


def _same_last(a: tuple[tuple[float, ...], int, int] | None,
               b: tuple[tuple[float, ...], int, int] | None) -> bool:
    """The implied-speed state of two filters (NaN equal to NaN)."""
    if a is None or b is None:
        return a is b
    return a[1:] == b[1:] and all(p == q or (math.isnan(p) and math.isnan(q))
                                  for p, q in zip(a[0], b[0], strict=True))


def _compare(config: SafetyConfig, steps: list[tuple[tuple[float, ...], int, int]]) -> int:
    """Feed both filters; assert ``passes`` agrees with ``check``. Returns how often it
    said yes."""
    fast, slow = SetpointFilter(config), SetpointFilter(config)
    sent = arrived = 1_000_000
    yes = 0
    for fields, gap_us, skew_us in steps:
        arrived += gap_us
        sent += gap_us + skew_us
        said = fast.passes(fields, sent, arrived)
        verdict = slow.check(_setpoint(fields), sent_us=sent, arrived_us=arrived)
        unchanged = verdict.decision is Decision.ACCEPTED \
            and _same(verdict.setpoint, _setpoint(fields))
        assert said == unchanged, (config, fields, verdict)
        if said:
            yes += 1
            fast.accept((fields[0], fields[1], fields[2]), sent, arrived)
        else:  # the gateway's general path
            fast.check(_setpoint(fields), sent_us=sent, arrived_us=arrived)
        assert _same_last(fast._last, slow._last)
    return yes


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(config=_CONFIG, steps=st.lists(st.tuples(
    _FIELDS, st.integers(0, 200_000), st.integers(-60_000, 60_000)), min_size=1, max_size=12))
def test_passes_says_yes_exactly_when_check_accepts_unchanged(
        config: SafetyConfig, steps: list[tuple[tuple[float, ...], int, int]]) -> None:
    _compare(config, steps)


def test_passes_agrees_with_check_along_flights_near_every_limit() -> None:
    """Seeded random walks that graze each limit (hypothesis alone rarely lands a
    setpoint within a few percent of a bound)."""
    rng = random.Random(20261222)  # noqa: S311 - a seeded test walk, not a secret
    nan = math.nan
    said = total = 0
    for _ in range(300):
        config = SafetyConfig(
            geofence_min=(-10.0, -10.0, -20.0), geofence_max=(10.0, 10.0, 0.0),
            max_speed=rng.choice([None, 2.0, 5.0]),
            max_acceleration=rng.choice([None, 1.0, 3.0]),
            max_implied_speed=rng.choice([None, 3.0, 10.0]),
            max_yawspeed=rng.choice([None, 0.5, 1.5]),
            action=rng.choice(["reject", "clamp"]))
        pos = [rng.uniform(-9.0, 9.0), rng.uniform(-9.0, 9.0), rng.uniform(-19.0, -1.0)]
        steps = []
        for _ in range(40):
            gap = rng.choice([20_000, 20_000, 5_000, 100_000])
            pos = [p + rng.gauss(0.0, 0.12) for p in pos]  # ~6 m/s steps at 50 Hz: near 3 and 10
            if rng.random() < 0.1:
                pos[rng.randrange(3)] += rng.choice([-1.5, 1.5])  # a jump
            vel = [rng.uniform(-3.5, 3.5) for _ in range(3)]
            acc = [rng.uniform(-2.0, 2.0) if rng.random() < 0.5 else nan for _ in range(3)]
            fields = tuple(_f32(x) for x in (
                *(p if rng.random() < 0.95 else nan for p in pos),
                *(v if rng.random() < 0.6 else nan for v in vel), *acc, nan, nan, nan,
                rng.uniform(-3.0, 3.0), rng.uniform(-2.0, 2.0) if rng.random() < 0.5 else nan))
            steps.append((fields, gap, rng.randint(-30_000, 30_000)))
        said += _compare(config, steps)
        total += len(steps)
    assert 0.05 * total < said < 0.95 * total  # both answers were put to the test


def test_an_ordinary_setpoint_passes_and_a_jump_does_not() -> None:
    f = SetpointFilter(SafetyConfig(geofence_min=(-10.0, -10.0, -20.0),
                                    geofence_max=(10.0, 10.0, 0.0), max_speed=5.0,
                                    max_implied_speed=10.0))
    nan = math.nan
    hover = (1.0, 2.0, -5.0, nan, nan, nan, nan, nan, nan, nan, nan, nan, 0.0, nan)
    assert f.passes(hover, 1_000_000, 1_000_000)
    f.accept(hover[:3], 1_000_000, 1_000_000)
    jump = (9.0, 2.0, -5.0, *hover[3:])  # 8 m in 20 ms: 400 m/s implied
    assert not f.passes(jump, 1_020_000, 1_020_000)
    assert f.check(_setpoint(jump), sent_us=1_020_000,
                   arrived_us=1_020_000).decision is Decision.REJECTED_IMPLIED_SPEED
    assert not f.passes((*hover[:13], math.inf), 1_040_000, 1_040_000)  # malformed
    assert not f.passes((nan,) * 14, 1_040_000, 1_040_000)  # controls nothing
