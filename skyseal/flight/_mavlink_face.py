"""The simulated vehicle's MAVLink face: a :class:`Multirotor` speaking MAVLink 2 like PX4.

:class:`MavlinkVehicle` owns one UDP socket and one thread. The thread steps the
model with the injected clock, answers what arrives and streams telemetry::

    with MavlinkVehicle(Multirotor(), "udpin:127.0.0.1:14580", signing_key=key) as uav:
        ...                      # a ground station / gateway talks to it
        uav.state()              # a VehicleState snapshot, taken under the face's lock
        uav.metrics()            # {"accepted": .., "unsigned_refused": .., ...}

What it speaks (docs/mavlink.md has the table):

- HEARTBEAT 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, ``base_mode`` with
  CUSTOM_MODE_ENABLED, SAFETY_ARMED and PX4's per-mode flags, ``custom_mode``
  the PX4 main/sub mode of the model's nav_state, ``system_status``
  STANDBY / ACTIVE / CRITICAL (failsafe).
- LOCAL_POSITION_NED, ATTITUDE, ATTITUDE_QUATERNION (30 Hz by default),
  SYS_STATUS and EXTENDED_SYS_STATE (landed state) at 2 Hz; each stream's
  interval can be changed with MAV_CMD_SET_MESSAGE_INTERVAL.
- COMMAND_LONG / COMMAND_INT: ARM_DISARM (400), DO_SET_MODE (176), NAV_TAKEOFF,
  NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_LOITER_UNLIM go to the model, whose
  :class:`~skyseal.flight.Ack` becomes the COMMAND_ACK result;
  REQUEST_MESSAGE (512), REQUEST_AUTOPILOT_CAPABILITIES (520) and
  SET_MESSAGE_INTERVAL (511) are answered here; anything else is UNSUPPORTED.
  A PING request is answered.
- SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED or BODY_NED), PX4's way:
  every valid one is an offboard proof-of-life sample (position / velocity /
  acceleration flags from the fields the type_mask keeps); it becomes the
  model's setpoint only while the model is in OFFBOARD. SET_ATTITUDE_TARGET
  is proof of life only (the model cannot fly attitudes). When the stream
  stops, the model's offboard-loss failsafe takes over.

With ``signing_key`` every received frame must carry a valid MAVLink 2
signature with a fresh timestamp (see :class:`LinkSigning`); anything else is
counted and dropped before it is even looked at, so a refused frame never
reaches the model. Everything the face sends is then signed too. A frame from
the face's own system and component id (its own telemetry sent back to it) is
refused as reflected, signed or not, and never makes its sender a peer: only
an accepted frame teaches the ``udpin`` socket an address to stream to.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Final

from skyseal.flight._mavlink_common import (
    VERDICT_COUNTERS,
    Channel,
    Counters,
    LinkSigning,
    MavlinkConfigError,
    MavResult,
    UdpLink,
    Verdict,
    encode_custom_mode,
    mavlink,
    parse_url,
    setpoint_from_type_mask,
    wall_clock_us,
)
from skyseal.flight._model import Multirotor, NavState, VehicleState, px4_custom_mode
from skyseal.flight._record import FlightRecorder

__all__ = ["FACE_COUNTERS", "MavlinkVehicle"]

FACE_COUNTERS: Final = (
    *VERDICT_COUNTERS,   # accepted, unsigned/bad_signature/reflected/replayed/stale/future_refused
    "malformed",         # bytes that were no well-formed frame of a known message
    "not_for_us",        # accepted, but addressed to another system/component
    "commands",          # COMMAND_LONG / COMMAND_INT answered
    "setpoints",         # SET_POSITION_TARGET_LOCAL_NED taken as offboard input
    "setpoint_invalid",  # ... refused: unsupported frame, nothing controlled, force
    "ignored",           # accepted messages the face has no use for
    "sent",              # frames sent
    "internal_error",    # an unexpected error while handling one datagram (a bug)
)
"""The counter names of :meth:`MavlinkVehicle.metrics`."""

# Telemetry streams: message id -> default interval [s]; None = only on request.
_HEARTBEAT = 0
_SYS_STATUS = 1
_ATTITUDE = 30
_ATTITUDE_QUATERNION = 31
_LOCAL_POSITION_NED = 32
_AUTOPILOT_VERSION = 148
_EXTENDED_SYS_STATE = 245

_CMD_SET_MESSAGE_INTERVAL = 511
_CMD_REQUEST_MESSAGE = 512
_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
_MODEL_COMMANDS: Final = frozenset({17, 20, 21, 22, 176, 400})

_MAV_FRAME_LOCAL_NED = 1
_MAV_FRAME_BODY_NED = 8
_FORCE_SET = 512

# PX4 v1.16.0, official release: what this face's interface mirrors.
_FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)
_AUTO_MODES = frozenset({
    NavState.AUTO_MISSION, NavState.AUTO_LOITER, NavState.AUTO_RTL, NavState.AUTO_TAKEOFF,
    NavState.AUTO_LAND, NavState.AUTO_FOLLOW_TARGET, NavState.AUTO_PRECLAND,
    NavState.DESCEND,
})
_LOOP_MAX_WAIT = 0.01  # s: the thread wakes at least this often (stepping, close())


def _rotate(q: tuple[float, float, float, float], v: tuple[float, float, float]
            ) -> tuple[float, float, float]:
    """``v`` (body FRD) rotated into NED by the unit quaternion ``q`` = (w, x, y, z)."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 * (q_vec x v); v' = v + w t + q_vec x t
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def _euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX) of ``q`` = (w, x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


class MavlinkVehicle:
    """A :class:`Multirotor` behind a PX4-like MAVLink 2 endpoint (see the module docstring).

    The face owns the model while it runs: its thread is the only one that
    steps it or feeds it input. Read the vehicle through :meth:`state`.
    """

    def __init__(
        self,
        model: Multirotor,
        url: str = "udpin:127.0.0.1:14580",
        *,
        system_id: int = 1,
        component_id: int = 1,
        signing_key: bytes | None = None,
        link_id: int = 0,
        clock: Callable[[], int] = wall_clock_us,
        telemetry_hz: float = 30.0,
        status_hz: float = 2.0,
        recorder: FlightRecorder | None = None,
    ) -> None:
        """Open the socket and start the thread.

        Args:
            model: the vehicle; the face steps it with ``clock``.
            url: ``udpin:HOST:PORT`` (listen; answer peers whose frames were
                accepted) or ``udpout:HOST:PORT`` (send there).
            system_id: MAVLink system id of the vehicle.
            component_id: its autopilot component id (1 = MAV_COMP_ID_AUTOPILOT1).
            signing_key: 32-byte MAVLink 2 secret; when given, every received
                frame must be validly signed and every sent frame is signed.
            link_id: the signing link id of this face's outgoing frames.
            clock: µs since the Unix epoch; drives the model and signing timestamps.
            telemetry_hz: LOCAL_POSITION_NED / ATTITUDE(_QUATERNION) rate.
            status_hz: SYS_STATUS / EXTENDED_SYS_STATE rate.
            recorder: where to record each accepted setpoint's arrival and the
                vehicle's state (:mod:`skyseal.flight._record`); the face
                flushes it every second and closes it in :meth:`close`.

        Raises:
            MavlinkConfigError: a bad URL, id, key or rate.
            MavlinkError: the socket could not be opened.
        """
        endpoint = parse_url(url)
        for name, hz in (("telemetry_hz", telemetry_hz), ("status_hz", status_hz)):
            if not isinstance(hz, int | float) or not math.isfinite(hz) or hz <= 0:
                raise MavlinkConfigError(f"{name} must be a positive number")
        signing = (LinkSigning(signing_key, link_id=link_id, clock=clock)
                   if signing_key is not None else None)
        self._channel = Channel(system_id=system_id, component_id=component_id,
                                signing=signing)
        self._model = model
        self._clock = clock
        self._counters = Counters(FACE_COUNTERS)
        self._lock = threading.Lock()  # guards the model
        self._intervals: dict[int, float | None] = {
            _HEARTBEAT: 1.0,
            _LOCAL_POSITION_NED: 1.0 / telemetry_hz,
            _ATTITUDE: 1.0 / telemetry_hz,
            _ATTITUDE_QUATERNION: 1.0 / telemetry_hz,
            _SYS_STATUS: 1.0 / status_hz,
            _EXTENDED_SYS_STATE: 1.0 / status_hz,
        }
        self._defaults = dict(self._intervals)
        self._due: dict[int, float] = dict.fromkeys(self._intervals, 0.0)
        self._last_clock = clock()
        self._recorder = recorder
        self._arrived_us = 0  # when the datagram being handled was received (clock µs)
        self._record_due = 0.0
        self._flush_due = 0.0
        self._stop = threading.Event()
        self._link = UdpLink(endpoint)
        self._thread = threading.Thread(target=self._run, name=f"mavlink-face-{endpoint}",
                                        daemon=True)
        self._thread.start()

    # --- public ----------------------------------------------------------------------

    @property
    def local_port(self) -> int:
        """The UDP port the face's socket is bound to."""
        return self._link.local_port

    @property
    def signed(self) -> bool:
        """Whether signing is enforced."""
        return self._channel.signing is not None

    def state(self) -> VehicleState:
        """A snapshot of the model, consistent with the face's thread."""
        with self._lock:
            return self._model.state

    def metrics(self) -> dict[str, int]:
        """Counters by name (:data:`FACE_COUNTERS`)."""
        return self._counters.snapshot()

    def close(self) -> None:
        """Stop the thread and close the socket (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)
        self._link.close()
        if self._recorder is not None:
            self._recorder.close()

    def __enter__(self) -> MavlinkVehicle:
        """Return self."""
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Close; exceptions propagate."""
        self.close()

    # --- thread ----------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            due = [self._due[m] for m, iv in self._intervals.items() if iv is not None]
            wait = min([_LOOP_MAX_WAIT, *(max(0.0, d - now) for d in due)])
            got = self._link.recv(wait)
            self._arrived_us = self._clock()
            self._advance_model()
            if got is not None:
                data, addr = got
                try:
                    self._on_datagram(data, addr)
                except Exception:  # noqa: BLE001  # outermost boundary: count, drop, go on
                    self._counters.add("internal_error")
            self._send_due(time.monotonic())
            if self._recorder is not None:
                self._record(time.monotonic())

    def _record(self, now: float) -> None:
        rec = self._recorder
        assert rec is not None
        if now >= self._record_due:
            self._record_due = max(self._record_due + rec.state_interval, now)
            with self._lock:
                state = self._model.state
            rec.state(self._clock(), state)
        if now >= self._flush_due:
            self._flush_due = now + 1.0
            rec.flush()

    def _advance_model(self) -> None:
        now = self._clock()
        dt = max(0, now - self._last_clock) / 1e6
        self._last_clock = max(self._last_clock, now)
        if dt > 0:
            with self._lock:
                self._model.step(dt)

    def _send(self, msg: Any) -> None:
        if self._link.send(self._channel.encode(msg)):
            self._counters.add("sent")

    # --- receive ---------------------------------------------------------------------

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        for msg, verdict in self._channel.decode(data):
            if verdict is None:
                self._counters.add("malformed")
                continue
            self._counters.add(verdict.value)
            if verdict is not Verdict.ACCEPTED:
                continue  # refused: never looked at, never reaches the model, never a peer
            self._link.note_peer(addr)
            self._dispatch(msg)

    def _for_us(self, msg: Any) -> bool:
        ts, tc = msg.target_system, msg.target_component
        ok = (ts in (0, self._channel.system_id)
              and tc in (0, self._channel.component_id))
        if not ok:
            self._counters.add("not_for_us")
        return ok

    def _dispatch(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            if self._for_us(msg):
                params = (msg.param1, msg.param2, msg.param3, msg.param4,
                          msg.param5, msg.param6, msg.param7)
                self._on_command(msg, msg.command, params)
        elif kind == "COMMAND_INT":
            if self._for_us(msg):
                params = (msg.param1, msg.param2, msg.param3, msg.param4,
                          float(msg.x), float(msg.y), msg.z)
                self._on_command(msg, msg.command, params)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(msg):
                self._on_position_target(msg)
        elif kind == "SET_ATTITUDE_TARGET":
            if self._for_us(msg):
                self._on_attitude_target(msg)
        elif kind == "PING" and msg.target_system == 0 and msg.target_component == 0:
            # A ping request (MAVSDK measures latency with it): answer it, like PX4.
            self._send(mavlink.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))
        else:
            self._counters.add("ignored")

    def _on_command(self, msg: Any, command: int, params: tuple[float, ...]) -> None:
        self._counters.add("commands")
        follow_up: int | None = None
        if command in _MODEL_COMMANDS:
            with self._lock:
                result = MavResult(int(self._model.command(command, params).result))
        elif command == _CMD_REQUEST_MESSAGE:
            result, follow_up = self._request_message(params[0])
        elif command == _CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, follow_up = MavResult.ACCEPTED, _AUTOPILOT_VERSION
        elif command == _CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(params[0], params[1])
        else:
            result = MavResult.UNSUPPORTED
        self._send(mavlink.MAVLink_command_ack_message(
            command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if follow_up is not None:
            self._send_message(follow_up)
        if command in (176, 400) and result is MavResult.ACCEPTED:
            self._due[_HEARTBEAT] = 0.0  # like PX4: report the new mode/arming at once

    def _request_message(self, param: float) -> tuple[MavResult, int | None]:
        if not math.isfinite(param):
            return MavResult.DENIED, None
        msg_id = int(param)
        if msg_id == _AUTOPILOT_VERSION or msg_id in self._intervals:
            return MavResult.ACCEPTED, msg_id
        return MavResult.DENIED, None

    def _set_interval(self, msg_param: float, interval_param: float) -> MavResult:
        if not (math.isfinite(msg_param) and math.isfinite(interval_param)):
            return MavResult.DENIED
        msg_id = int(msg_param)
        if msg_id not in self._intervals:
            return MavResult.DENIED
        interval_us = int(interval_param)
        if interval_us == -1:
            self._intervals[msg_id] = None
        elif interval_us == 0:
            self._intervals[msg_id] = self._defaults[msg_id]
        elif interval_us > 0:
            self._intervals[msg_id] = max(interval_us / 1e6, 0.005)  # at most 200 Hz
        else:
            return MavResult.DENIED
        self._due[msg_id] = 0.0
        return MavResult.ACCEPTED

    def _on_position_target(self, msg: Any) -> None:
        type_mask = int(msg.type_mask)
        target = setpoint_from_type_mask(type_mask, (
            msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz,
            msg.yaw, msg.yaw_rate))
        frame = int(msg.coordinate_frame)
        if frame not in (_MAV_FRAME_LOCAL_NED, _MAV_FRAME_BODY_NED):
            self._counters.add("setpoint_invalid")
            return
        position, velocity, acceleration = target.position, target.velocity, target.acceleration
        with self._lock:
            if frame == _MAV_FRAME_BODY_NED:
                # PX4: body-frame velocity/acceleration rotated by the attitude
                # (an ignored axis counts as 0 unless all three are ignored); no position.
                q = self._model.state.q
                position = (math.nan, math.nan, math.nan)
                velocity = self._body_to_ned(q, velocity)
                acceleration = self._body_to_ned(q, acceleration)
            flags = [any(not math.isnan(v) for v in vec)
                     for vec in (position, velocity, acceleration)]
            if not any(flags) or (flags[2] and type_mask & _FORCE_SET):
                self._counters.add("setpoint_invalid")
                return
            self._counters.add("setpoints")
            if self._recorder is not None:
                self._recorder.setpoint(int(msg.time_boot_ms), self._arrived_us)
            self._model.offboard_heartbeat(position=flags[0], velocity=flags[1],
                                           acceleration=flags[2])
            if self._model.state.nav_state == NavState.OFFBOARD:
                self._model.set_setpoint(position=position, velocity=velocity,
                                         acceleration=acceleration, yaw=target.yaw,
                                         yawspeed=target.yawspeed)

    @staticmethod
    def _body_to_ned(q: tuple[float, float, float, float],
                     vec: tuple[float, float, float]) -> tuple[float, float, float]:
        if all(math.isnan(v) for v in vec):
            return vec
        return _rotate(q, (0.0 if math.isnan(vec[0]) else vec[0],
                           0.0 if math.isnan(vec[1]) else vec[1],
                           0.0 if math.isnan(vec[2]) else vec[2]))

    def _on_attitude_target(self, msg: Any) -> None:
        # type_mask bits 0..2 ignore body rates, bit 7 ignores the attitude (common.xml).
        mask = int(msg.type_mask)
        attitude = not mask & 128
        rates = (mask & 7) != 7
        if not (attitude or rates):
            self._counters.add("setpoint_invalid")
            return
        self._counters.add("setpoints")
        with self._lock:
            self._model.offboard_heartbeat(attitude=attitude, body_rate=rates and not attitude)

    # --- send ------------------------------------------------------------------------

    def _send_due(self, now: float) -> None:
        for msg_id, interval in self._intervals.items():
            if interval is None or now < self._due[msg_id]:
                continue
            # Keep the cadence, but never try to catch up on missed slots.
            self._due[msg_id] = max(self._due[msg_id] + interval, now)
            self._send_message(msg_id)

    def _send_message(self, msg_id: int) -> None:
        with self._lock:
            state = self._model.state
        builder = {
            _HEARTBEAT: self._heartbeat,
            _LOCAL_POSITION_NED: self._local_position,
            _ATTITUDE: self._attitude,
            _ATTITUDE_QUATERNION: self._attitude_quaternion,
            _SYS_STATUS: self._sys_status,
            _EXTENDED_SYS_STATE: self._extended_sys_state,
            _AUTOPILOT_VERSION: self._autopilot_version,
        }[msg_id]
        self._send(builder(state))

    @staticmethod
    def _time_boot_ms(state: VehicleState) -> int:
        return int(state.time_s * 1000) & 0xFFFFFFFF

    def _heartbeat(self, state: VehicleState) -> Any:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if state.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        nav = state.nav_state
        if nav in _AUTO_MODES:
            base |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                     | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        elif nav == NavState.OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        else:
            base |= (mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                     | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        if state.armed:
            status = mavlink.MAV_STATE_CRITICAL if state.failsafe else mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        main, sub = px4_custom_mode(nav)
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
            encode_custom_mode(main, sub), status, 3)

    def _local_position(self, state: VehicleState) -> Any:
        (x, y, z), (vx, vy, vz) = state.position, state.velocity
        return mavlink.MAVLink_local_position_ned_message(
            self._time_boot_ms(state), x, y, z, vx, vy, vz)

    def _attitude(self, state: VehicleState) -> Any:
        roll, pitch, yaw = _euler(state.q)
        return mavlink.MAVLink_attitude_message(
            self._time_boot_ms(state), roll, pitch, yaw, 0.0, 0.0, state.yawspeed)

    def _attitude_quaternion(self, state: VehicleState) -> Any:
        w, x, y, z = state.q
        return mavlink.MAVLink_attitude_quaternion_message(
            self._time_boot_ms(state), w, x, y, z, 0.0, 0.0, state.yawspeed, [0.0] * 4)

    def _sys_status(self, state: VehicleState) -> Any:
        # Present/enabled/healthy: gyro, accel, mag, baro, attitude, z/xy position
        # control, motor outputs (bits 0-3, 12-15 of MAV_SYS_STATUS_SENSOR).
        sensors = 0x0000F00F
        del state
        return mavlink.MAVLink_sys_status_message(
            sensors, sensors, sensors, 0, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self, state: VehicleState) -> Any:
        if not state.armed or state.landed:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif state.nav_state == NavState.AUTO_TAKEOFF:
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif state.nav_state in (NavState.AUTO_LAND, NavState.DESCEND):
            landed = mavlink.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        return mavlink.MAVLink_extended_sys_state_message(
            mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def _autopilot_version(self, state: VehicleState) -> Any:
        del state
        sysid = self._channel.system_id
        return mavlink.MAVLink_autopilot_version_message(
            _CAPABILITIES, _FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
            0, 0, 0x736B_7973_6561_6C00 | sysid)  # uid: b"skyseal" + the system id
