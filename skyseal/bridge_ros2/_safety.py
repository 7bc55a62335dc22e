"""The gateway's decisions on verified messages: safety filter, command allowlist, rate limit.

Pure: numbers in, a decision out, no ROS, no clock reads (time is passed in).
A setpoint arrives here only after the secure node verified, decrypted and
authorized its envelope; these checks bound what even a legitimate (or
captured) ground station can make the vehicle do. Coordinates are PX4's
local NED frame (x north, y east, z down, metres); NaN means "not controlled"
as in ``px4_msgs/msg/TrajectorySetpoint``.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Final

from skyseal.bridge_ros2._routes import SafetyConfig, Vec3

__all__ = [
    "JITTER_S",
    "CommandFilter",
    "Decision",
    "SenderBuckets",
    "Setpoint",
    "SetpointFilter",
    "TokenBucket",
    "Verdict",
    "is_stale",
    "timestamp_ok",
]

class Decision(enum.StrEnum):
    """What the gateway decided on one message; the value is the counter's name.

    A :class:`enum.StrEnum` (like :class:`skyseal.crypto.Reason`): each member
    equals its string (``Decision.REJECTED_FORCED == "rejected_forced"``), so the
    metrics document, the alerts and :meth:`Gateway.count` keep their names.
    The order is the order of the counters in the metrics document.
    """

    ACCEPTED = "accepted"                            # forwarded unchanged
    CLAMPED = "clamped"                              # forwarded, pulled into the limits
    RATE_LIMITED = "rate_limited"                    # over the route's rate
    WRONG_SENDER = "wrong_sender"                    # verified, not a sender/role of the route
    REJECTED_MALFORMED = "rejected_malformed"        # not the type, inf, or controls nothing
    REJECTED_STALE = "rejected_stale"                # envelope older than max_age_ms
    REJECTED_GEOFENCE = "rejected_geofence"          # position outside the box
    REJECTED_SPEED = "rejected_speed"                # velocity norm or yaw rate over its limit
    REJECTED_ACCELERATION = "rejected_acceleration"  # acceleration norm over the limit
    REJECTED_IMPLIED_SPEED = "rejected_implied_speed"  # position jump faster than the limit
    REJECTED_RANGE = "rejected_range"                # a field past its absolute bound
    REJECTED_COMMAND = "rejected_command"            # VehicleCommand id not allowed for the role
    REJECTED_TARGET = "rejected_target"              # VehicleCommand for another system
    REJECTED_FORCED = "rejected_forced"              # forced arm/disarm (PX4 magic 21196)
    ERROR = "error"                                  # could not publish / send (logged by type)
    NOT_SENT = "not_sent"                            # MAVLink: the sink had nobody to send to
    QUEUE_FULL = "queue_full"                        # MAVLink: the command worker's queue was full
    SENT = "sent"                                    # outbound: sealed and put
    NO_RECIPIENTS = "no_recipients"                  # outbound: the policy names no reader
    HELD = "held"                # waited for the ROS writer to match (then counted again)
    NOT_MATCHED = "not_matched"  # held, then dropped: no reader matched in time

    @property
    def rejected(self) -> bool:
        """A ``rejected_*`` decision (the safety filter or the allowlist refused)."""
        return self.value.startswith("rejected_")


# The members the per-setpoint path returns, bound once: on Python 3.11 a member lookup on
# the class (``Decision.CLAMPED``) costs about 0.2 µs, a module global a tenth of that.
_ACCEPTED: Final = Decision.ACCEPTED
_CLAMPED: Final = Decision.CLAMPED

_MIN_DT_S: Final = 1e-3  # floor on the time between two setpoints for the implied speed
JITTER_S: Final = 0.05
"""Implied speed: how much longer than their arrival interval the sender may say two
setpoints were apart (a queue or the link bunched them), seconds."""

# Absolute bounds on every forwarded number, whatever a route's limits say (or when it
# sets none): finite values no vehicle can mean, which PX4 would otherwise act on.
POSITION_BOUND_M: Final = 1.0e5         # |x|, |y|, |z| in the local frame: 100 km
VELOCITY_BOUND: Final = 1.0e3           # m/s, each component
ACCELERATION_BOUND: Final = 1.0e3       # m/s², each component
JERK_BOUND: Final = 1.0e4               # m/s³, each component
YAW_BOUND: Final = 2.0 * math.pi        # rad: PX4 takes -pi..pi and wraps; one turn either way
YAWSPEED_BOUND: Final = 20.0            # rad/s (1,146 °/s)
PARAM_BOUND: Final = 1.0e7              # VehicleCommand param1..param7 (lat/lon in degrees)
TIMESTAMP_WINDOW_US: Final = 5_000_000  # a PX4 ``timestamp`` this far from the gateway's clock


def is_stale(sent_us: int, now_us: int, max_age_ms: float | None) -> bool:
    """Whether an envelope stamped ``sent_us`` is older than ``max_age_ms`` at ``now_us``."""
    return max_age_ms is not None and now_us - sent_us > max_age_ms * 1000.0


def timestamp_ok(stamp_us: int, now_us: int) -> bool:
    """Whether a PX4 message's own ``timestamp`` may be forwarded: 0 (the gateway fills
    it in) or within :data:`TIMESTAMP_WINDOW_US` of the gateway's clock ``now_us``
    (2^64 - 1 would wrap PX4's age arithmetic)."""
    return stamp_us == 0 or abs(stamp_us - now_us) <= TIMESTAMP_WINDOW_US


@dataclass(frozen=True, slots=True, kw_only=True)
class Setpoint:
    """The fields of a TrajectorySetpoint the filter reads (NaN: not controlled)."""

    position: Vec3
    velocity: Vec3
    acceleration: Vec3
    jerk: Vec3
    yaw: float
    yawspeed: float

    # Unrolled, as the helpers below: the filter runs on every setpoint, at 50 Hz on a
    # CPU that idled in between, where each generator and all()/any() call costs a lot

    @property
    def controls_position(self) -> bool:
        """Any position component controlled."""
        x, y, z = self.position
        return math.isfinite(x) or math.isfinite(y) or math.isfinite(z)

    @property
    def controls_velocity(self) -> bool:
        """Any velocity component controlled."""
        x, y, z = self.velocity
        return math.isfinite(x) or math.isfinite(y) or math.isfinite(z)

    @property
    def controls_acceleration(self) -> bool:
        """Any acceleration component controlled."""
        x, y, z = self.acceleration
        return math.isfinite(x) or math.isfinite(y) or math.isfinite(z)


@dataclass(frozen=True, slots=True)
class Verdict:
    """A decision, and the setpoint to forward (``None`` when rejected)."""

    decision: Decision
    setpoint: Setpoint | None = None


_INF: Final = math.inf


def _finite_or_nan(values: Sequence[float]) -> bool:
    """No infinity among ``values`` (a finite value or NaN each): one containment test in
    C (``inf == inf``; NaN equals nothing)."""
    return _INF not in values and -_INF not in values


def _within(values: Sequence[float], bound: float) -> bool:
    """Every value NaN or at most ``bound`` in magnitude (NaN compares false: in)."""
    for v in values:  # noqa: SIM110 - a loop: no generator per call on the per-setpoint path
        if abs(v) > bound:
            return False
    return True


def _in_range(sp: Setpoint) -> bool:
    return (_within(sp.position, POSITION_BOUND_M) and _within(sp.velocity, VELOCITY_BOUND)
            and _within(sp.acceleration, ACCELERATION_BOUND) and _within(sp.jerk, JERK_BOUND)
            and not abs(sp.yaw) > YAW_BOUND and not abs(sp.yawspeed) > YAWSPEED_BOUND)


def _norm(v: Vec3) -> float:
    """The norm of the finite components (NaN: not controlled, left out)."""
    x, y, z = v
    return math.sqrt((x * x if math.isfinite(x) else 0.0) + (y * y if math.isfinite(y) else 0.0)
                     + (z * z if math.isfinite(z) else 0.0))


def _scaled(v: Vec3, limit: float) -> Vec3:
    n = _norm(v)
    if n <= limit:
        return v
    k = limit / n
    x, y, z = (c * k if math.isfinite(c) else c for c in v)
    return (x, y, z)


class SetpointFilter:
    """Geofence, speed, acceleration, yaw-rate and implied-speed limits on setpoints of
    one route.

    Checks, in order: malformed (an infinity anywhere; nothing of position,
    velocity, acceleration controlled), the absolute bounds (``rejected_range``,
    whatever the route sets: :data:`POSITION_BOUND_M` and the others), geofence on
    the controlled position components, the norm of the controlled velocity
    components, the norm of the controlled acceleration components, the yaw rate,
    and the implied speed between this and the last forwarded position. With
    ``action = "reject"`` the first limit broken rejects; with ``"clamp"`` each
    route limit is pulled in (positions into the box, vectors scaled down to the
    limit, the yaw rate to its limit, a position jump shortened); malformed and
    out-of-range setpoints are rejected either way.

    The implied speed's time is the receiver's: the interval between the two
    setpoints' *arrivals*, to which the senders' timestamps may add at most
    :data:`JITTER_S` (setpoints a queue bunched together keep their spacing; a
    sender's clock cannot stretch the interval to pass a jump).

    Not thread-safe: one route's messages are decided on one thread.
    """

    __slots__ = ("_last", "_safety")

    def __init__(self, safety: SafetyConfig) -> None:
        self._safety = safety
        # last forwarded position, its envelope time and its arrival time (µs)
        self._last: tuple[Vec3, int, int] | None = None

    def check(self, sp: Setpoint, *, sent_us: int,  # noqa: PLR0911 - one return per check
              arrived_us: int) -> Verdict:
        """Decide on ``sp``, sealed at ``sent_us`` (µs since the Unix epoch, the sender's
        clock) and arrived at ``arrived_us`` (µs of this process's monotonic clock).

        Returns:
            ``Verdict(Decision.ACCEPTED, sp)``, ``Verdict(Decision.CLAMPED, clamped)`` or
            ``Verdict(REJECTED_..., None)``.
        """
        s = self._safety
        if not _finite_or_nan((*sp.position, *sp.velocity, *sp.acceleration, *sp.jerk,
                               sp.yaw, sp.yawspeed)):
            return Verdict(Decision.REJECTED_MALFORMED)
        if not (sp.controls_position or sp.controls_velocity or sp.controls_acceleration):
            return Verdict(Decision.REJECTED_MALFORMED)
        if not _in_range(sp):
            return Verdict(Decision.REJECTED_RANGE)
        clamp = s.action == "clamp"
        out = sp
        changed = False
        if s.geofence_min is not None and s.geofence_max is not None:
            (x0, y0, z0), (x1, y1, z1) = s.geofence_min, s.geofence_max
            px, py, pz = sp.position
            # a NaN component is not controlled: inside whatever the box (NaN compares false)
            inside = not (px < x0 or px > x1 or py < y0 or py > y1 or pz < z0 or pz > z1)
            if not inside:
                box = tuple(zip(s.geofence_min, s.geofence_max, strict=True))
                if not clamp:
                    return Verdict(Decision.REJECTED_GEOFENCE)
                x, y, z = (min(max(p, lo), hi) if math.isfinite(p) else p
                           for p, (lo, hi) in zip(sp.position, box, strict=True))
                out, changed = replace(out, position=(x, y, z)), True
        if s.max_speed is not None and _norm(out.velocity) > s.max_speed:
            if not clamp:
                return Verdict(Decision.REJECTED_SPEED)
            out, changed = replace(out, velocity=_scaled(out.velocity, s.max_speed)), True
        if s.max_acceleration is not None and _norm(out.acceleration) > s.max_acceleration:
            if not clamp:
                return Verdict(Decision.REJECTED_ACCELERATION)
            out = replace(out, acceleration=_scaled(out.acceleration, s.max_acceleration))
            changed = True
        if s.max_yawspeed is not None and abs(out.yawspeed) > s.max_yawspeed:
            if not clamp:
                return Verdict(Decision.REJECTED_SPEED)
            out = replace(out, yawspeed=math.copysign(s.max_yawspeed, out.yawspeed))
            changed = True
        if s.max_implied_speed is not None and self._last is not None:
            jumped = self._limit_jump(out, sent_us, arrived_us, s.max_implied_speed)
            if jumped is not out:
                if not clamp:
                    return Verdict(Decision.REJECTED_IMPLIED_SPEED)
                out, changed = jumped, True
        if out.controls_position:
            self._last = (out.position, sent_us, arrived_us)
        return Verdict(_CLAMPED if changed else _ACCEPTED, out)

    def passes(self, f: Sequence[float], sent_us: int,  # noqa: PLR0911 - check()'s checks, in one frame
               arrived_us: int) -> bool:
        """Whether :meth:`check` would accept the setpoint of fields ``f`` as it is
        (``accepted``, nothing clamped), judged in one frame without building a
        :class:`Setpoint`; changes nothing. ``False`` says only "ask :meth:`check`".

        ``f``: position, velocity, acceleration, jerk (three each), yaw, yawspeed, as
        a TrajectorySetpoint's CDR holds them. When it says ``True``, call
        :meth:`accept` to record it as :meth:`check` would have.
        """
        if _INF in f or -_INF in f:
            return False
        px, py, pz, vx, vy, vz, ax, ay, az, jx, jy, jz, yaw, yawspeed = f
        fin = math.isfinite  # NaN: not controlled (the infinities are out above)
        if not (fin(px) or fin(py) or fin(pz) or fin(vx) or fin(vy) or fin(vz)
                or fin(ax) or fin(ay) or fin(az)):
            return False
        if (abs(px) > POSITION_BOUND_M or abs(py) > POSITION_BOUND_M
                or abs(pz) > POSITION_BOUND_M or abs(vx) > VELOCITY_BOUND
                or abs(vy) > VELOCITY_BOUND or abs(vz) > VELOCITY_BOUND
                or abs(ax) > ACCELERATION_BOUND or abs(ay) > ACCELERATION_BOUND
                or abs(az) > ACCELERATION_BOUND or abs(jx) > JERK_BOUND
                or abs(jy) > JERK_BOUND or abs(jz) > JERK_BOUND
                or abs(yaw) > YAW_BOUND or abs(yawspeed) > YAWSPEED_BOUND):
            return False
        s = self._safety
        lo, hi = s.geofence_min, s.geofence_max
        if lo is not None and hi is not None and (
                px < lo[0] or px > hi[0] or py < lo[1] or py > hi[1]
                or pz < lo[2] or pz > hi[2]):
            return False
        limit = s.max_speed
        if limit is not None and math.sqrt(
                (vx * vx if fin(vx) else 0.0) + (vy * vy if fin(vy) else 0.0)
                + (vz * vz if fin(vz) else 0.0)) > limit:
            return False
        limit = s.max_acceleration
        if limit is not None and math.sqrt(
                (ax * ax if fin(ax) else 0.0) + (ay * ay if fin(ay) else 0.0)
                + (az * az if fin(az) else 0.0)) > limit:
            return False
        if s.max_yawspeed is not None and abs(yawspeed) > s.max_yawspeed:
            return False
        limit = s.max_implied_speed
        last = self._last
        if limit is not None and last is not None:
            (lx, ly, lz), last_sent, last_arrived = last
            dist2 = 0.0
            common = False
            for p, q in ((px, lx), (py, ly), (pz, lz)):
                if fin(p) and fin(q):
                    d = p - q
                    dist2 += d * d
                    common = True
            if common:
                dt = max(min((sent_us - last_sent) / 1e6,
                             (arrived_us - last_arrived) / 1e6 + JITTER_S), _MIN_DT_S)
                if math.sqrt(dist2) > limit * dt:
                    return False
        return True

    def accept(self, position: Vec3, sent_us: int, arrived_us: int) -> None:
        """Record a setpoint :meth:`passes` let through, as :meth:`check` records one it
        accepts (the implied speed's last position, when it controls a position)."""
        x, y, z = position
        fin = math.isfinite
        if fin(x) or fin(y) or fin(z):
            self._last = (position, sent_us, arrived_us)

    def _limit_jump(self, sp: Setpoint, sent_us: int, arrived_us: int,
                    limit: float) -> Setpoint:
        """``sp`` itself if its position is within ``limit`` m/s of the last, else shortened."""
        assert self._last is not None
        last, last_sent, last_arrived = self._last
        axes = [i for i in range(3) if math.isfinite(sp.position[i]) and math.isfinite(last[i])]
        if not axes:
            return sp
        diff = [sp.position[i] - last[i] for i in axes]
        dist2 = 0.0
        for d in diff:  # added in order, as passes() does (sum() compensates from 3.12)
            dist2 += d * d
        dist = math.sqrt(dist2)
        arrival_s = (arrived_us - last_arrived) / 1e6
        dt = max(min((sent_us - last_sent) / 1e6, arrival_s + JITTER_S), _MIN_DT_S)
        step = limit * dt
        if dist <= step:
            return sp
        k = step / dist
        pos = list(sp.position)
        for i, d in zip(axes, diff, strict=True):
            pos[i] = last[i] + d * k
        return replace(sp, position=(pos[0], pos[1], pos[2]))


ARM_DISARM: Final = 400  # VehicleCommand.VEHICLE_CMD_COMPONENT_ARM_DISARM
FORCE_MAGIC: Final = 21196.0  # PX4: param2 of ARM_DISARM that skips the checks (disarm in flight)


class CommandFilter:
    """VehicleCommand allowlist: command ids per sender role (default deny), for this
    vehicle only, every parameter finite (or NaN, PX4's "unchanged") and within
    :data:`PARAM_BOUND`, and never PX4's forced arm/disarm unless the sender's role
    is granted it.

    Every command that changes flight state (arm, disarm, mode, land, return,
    termination, ...) is in the allowlist only if a role is granted its id; the
    forced arm/disarm is a grant of its own on top of ARM_DISARM's.

    Args:
        allowed: role -> command ids.
        target_system: the vehicle's MAVLink system id; a command addressed to any
            other (0, "every system", included) is refused.
        target_component: the autopilot's component id; a command for another
            component (0, "every component", included) is refused.
        forced_roles: roles whose ARM_DISARM may carry param2 = 21196 (PX4 then arms
            without its checks, or disarms in flight: the vehicle falls).
    """

    __slots__ = ("_allowed", "_component", "_forced", "_target")

    def __init__(self, allowed: Mapping[str, Iterable[int]], *, target_system: int = 1,
                 target_component: int = 1, forced_roles: Iterable[str] = ()) -> None:
        self._allowed = {role: frozenset(ids) for role, ids in allowed.items()}
        self._target = target_system
        self._component = target_component
        self._forced = frozenset(forced_roles)

    def check(self, command: int, role: str, *,  # noqa: PLR0911 - one return per check
              target_system: int | None = None, target_component: int | None = None,
              params: Sequence[float] = ()) -> Decision:
        """``ACCEPTED``, or ``REJECTED_COMMAND`` (not allowed for ``role``),
        ``REJECTED_TARGET`` (addressed to another system or component),
        ``REJECTED_MALFORMED`` (a parameter infinite), ``REJECTED_RANGE`` (a
        parameter past :data:`PARAM_BOUND`) or ``REJECTED_FORCED``.
        ``target_system``/``target_component`` ``None``: the caller addresses the
        vehicle itself (MAVLink). ``params``: param1, param2, ... as sent."""
        if command not in self._allowed.get(role, frozenset()):
            return Decision.REJECTED_COMMAND
        if target_system is not None and target_system != self._target:
            return Decision.REJECTED_TARGET
        if target_component is not None and target_component != self._component:
            return Decision.REJECTED_TARGET
        if not _finite_or_nan(params):
            return Decision.REJECTED_MALFORMED
        if not _within(params, PARAM_BOUND):
            return Decision.REJECTED_RANGE
        if command == ARM_DISARM and len(params) > 1 and params[1] == FORCE_MAGIC \
                and role not in self._forced:
            return Decision.REJECTED_FORCED
        return Decision.ACCEPTED


class TokenBucket:
    """``rate`` events per second on average, at most ``burst`` at once; thread-safe.

    Args:
        rate: tokens added per second.
        burst: bucket size (and the initial fill).
        clock: monotonic seconds (injected in tests).
    """

    __slots__ = ("_burst", "_clock", "_last", "_lock", "_rate", "_tokens")

    def __init__(self, rate: float, burst: int = 1, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not rate > 0 or burst < 1:
            raise ValueError("rate must be positive and burst at least 1")
        self._rate = float(rate)
        self._burst = float(burst)
        self._clock = clock
        self._tokens = float(burst)
        self._last = clock()
        self._lock = threading.Lock()

    def allow(self) -> bool:
        """Take a token if one is there."""
        with self._lock:
            now = self._clock()
            self._tokens = min(self._burst, self._tokens + (now - self._last) * self._rate)
            self._last = now
            if self._tokens >= 1.0:
                self._tokens -= 1.0
                return True
            return False


class SenderBuckets:
    """A route's rate limit, one :class:`TokenBucket` per verified sender; thread-safe.

    One sender spending its budget (an insider with a valid grant flooding
    genuine envelopes) cannot take another sender's: each sender id has its
    own ``rate`` and ``burst``. Only senders whose envelopes verified reach
    it, so the map is bounded by the fleet; ``max_senders`` bounds it anyway
    (the least recently seen sender's bucket is forgotten, and it starts full
    again when that sender returns).

    Args:
        rate: tokens per second, per sender.
        burst: bucket size per sender.
        max_senders: buckets kept.
        clock: monotonic seconds (injected in tests).
    """

    __slots__ = ("_buckets", "_burst", "_clock", "_lock", "_max", "_rate")

    def __init__(self, rate: float, burst: int = 1, *, max_senders: int = 256,
                 clock: Callable[[], float] = time.monotonic) -> None:
        TokenBucket(rate, burst, clock=clock)  # the same argument checks
        if max_senders < 1:
            raise ValueError("max_senders must be at least 1")
        self._rate, self._burst, self._max, self._clock = rate, burst, max_senders, clock
        self._buckets: OrderedDict[bytes, TokenBucket] = OrderedDict()
        self._lock = threading.Lock()

    def allow(self, sender_id: bytes) -> bool:
        """Take one of ``sender_id``'s tokens if it has one."""
        with self._lock:
            bucket = self._buckets.get(sender_id)
            if bucket is None:
                bucket = self._buckets[sender_id] = TokenBucket(self._rate, self._burst,
                                                                clock=self._clock)
                if len(self._buckets) > self._max:
                    self._buckets.popitem(last=False)
            else:
                self._buckets.move_to_end(sender_id)
        return bucket.allow()
