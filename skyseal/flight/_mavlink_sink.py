"""The MAVLink setpoint sink: verified setpoints out to an autopilot over signed MAVLink 2.

A gateway route of kind "mavlink" ends here (docs/mavlink.md). The sink turns
each verified PX4 TrajectorySetpoint into one SET_POSITION_TARGET_LOCAL_NED
(NaN fields become type_mask ignore bits), sends commands with the MAVLink
command protocol (COMMAND_LONG, retransmitted until a COMMAND_ACK), and signs
every frame it sends. What it receives from the autopilot must be validly
signed too; anything else is counted and dropped. A frame from the sink's own
system and component id (its own frames sent back to it) is refused as
reflected; only an accepted frame from ``target_system``/``target_component``
teaches a ``udpin`` sink an address. Unsigned operation (for an
autopilot without MAVLink signing) must be asked for with ``insecure=True``::

    with MavlinkSetpointSink("udpout:127.0.0.1:14580", signing_key=key) as sink:
        sink.wait_heartbeat(timeout=5.0)
        sink.send_setpoint(position=(0.0, 0.0, -5.0), yaw=0.0, timestamp_us=t)
        sink.set_offboard()          # -> MavResult.ACCEPTED / DENIED / ...
        sink.arm()

A background thread receives (acks, the autopilot's heartbeat) and sends the
sink's own HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) once a second. Sending is
thread-safe: the gateway may call :meth:`send_setpoint` from any thread.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final

from skyseal.flight._mavlink_common import (
    NAN3,
    PX4_MAIN_MODE,
    VECTOR_IGNORE,
    VERDICT_COUNTERS,
    Channel,
    Counters,
    LinkSigning,
    MavlinkConfigError,
    MavResult,
    NoAckError,
    UdpLink,
    Verdict,
    decode_custom_mode,
    mavlink,
    parse_url,
    type_mask_for,
    wall_clock_us,
)

__all__ = ["SINK_COUNTERS", "MavlinkSetpointSink", "VehicleHeartbeat", "time_boot_ms"]

def time_boot_ms(timestamp_us: int) -> int:
    """The ``time_boot_ms`` a setpoint stamped ``timestamp_us`` goes out with (it wraps)."""
    return (timestamp_us // 1000) & 0xFFFFFFFF


SINK_COUNTERS: Final = (
    *VERDICT_COUNTERS,   # received: accepted, unsigned/bad_signature/reflected/...(_refused)
    "malformed",         # received bytes that were no well-formed frame
    "setpoints_sent",    # SET_POSITION_TARGET_LOCAL_NED sent
    "setpoint_invalid",  # setpoints not sent: nothing controlled (all NaN / non-finite)
    "commands_sent",     # COMMAND_LONG sent (retransmissions included)
    "acks",              # COMMAND_ACK received for this sink
    "unsent",            # frames not sent: udpin and no autopilot heard from yet
    "internal_error",    # an unexpected error in the receive thread (a bug)
)
"""The counter names of :meth:`MavlinkSetpointSink.metrics`."""

_MAV_CMD_COMPONENT_ARM_DISARM = 400
_MAV_CMD_DO_SET_MODE = 176
_FORCE_MAGIC = 21196
_MAV_FRAME_LOCAL_NED = 1


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleHeartbeat:
    """The last verified HEARTBEAT of the target system's autopilot."""

    base_mode: int
    custom_mode: int
    system_status: int
    received_monotonic: float

    @property
    def armed(self) -> bool:
        """MAV_MODE_FLAG_SAFETY_ARMED."""
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def px4_mode(self) -> tuple[int, int]:
        """``(main_mode, sub_mode)`` of a PX4 ``custom_mode``."""
        return decode_custom_mode(self.custom_mode)


class MavlinkSetpointSink:
    """Signed MAVLink 2 setpoints and commands to one autopilot (see the module docstring)."""

    def __init__(
        self,
        url: str,
        *,
        signing_key: bytes | None,
        insecure: bool = False,
        system_id: int = 255,
        component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int = 1,
        target_component: int = 1,
        link_id: int = 0,
        clock: Callable[[], int] = wall_clock_us,
        heartbeat_hz: float = 1.0,
        command_timeout: float = 0.5,
        command_retries: int = 3,
    ) -> None:
        """Open the link and start the receive/heartbeat thread.

        Args:
            url: ``udpout:HOST:PORT`` (send to the autopilot there) or
                ``udpin:HOST:PORT`` (wait for the autopilot to send first, as
                PX4 SITL does to port 14540).
            signing_key: the 32-byte MAVLink 2 secret shared with the autopilot.
                ``None`` only together with ``insecure=True``.
            insecure: send unsigned and accept anything the autopilot end
                sends (for an autopilot without MAVLink signing); must be
                asked for explicitly, and excludes ``signing_key``.
            system_id: this sink's MAVLink system id.
            component_id: this sink's component id (191 = onboard computer).
            target_system: the autopilot's system id.
            target_component: the autopilot's component id.
            link_id: signing link id of this sink's frames (each sink that
                shares a key and ids with another should use its own).
            clock: µs since the Unix epoch (signing timestamps, default
                setpoint times).
            heartbeat_hz: rate of the sink's own HEARTBEAT; 0 sends none.
            command_timeout: seconds to wait for a COMMAND_ACK per attempt.
            command_retries: retransmissions after the first attempt.

        Raises:
            MavlinkConfigError: bad URL, key, ids or options.
            MavlinkError: the socket could not be opened.
        """
        if not isinstance(insecure, bool):
            raise MavlinkConfigError("insecure must be a bool")
        if signing_key is None and not insecure:
            raise MavlinkConfigError("the MAVLink sink signs: give signing_key (or insecure=True "
                                     "to send unsigned)")
        if signing_key is not None and insecure:
            raise MavlinkConfigError("signing_key and insecure=True exclude each other")
        endpoint = parse_url(url)
        for name, value in (("target_system", target_system),
                            ("target_component", target_component)):
            if not isinstance(value, int) or not 0 <= value <= 255:
                raise MavlinkConfigError(f"{name} must be an int in 0..255")
        if not isinstance(heartbeat_hz, int | float) or not 0 <= heartbeat_hz < math.inf:
            raise MavlinkConfigError("heartbeat_hz must be a finite number >= 0")
        if not (isinstance(command_timeout, int | float) and 0 < command_timeout < math.inf):
            raise MavlinkConfigError("command_timeout must be a positive number")
        if not isinstance(command_retries, int) or command_retries < 0:
            raise MavlinkConfigError("command_retries must be an int >= 0")
        signing = (None if signing_key is None
                   else LinkSigning(signing_key, link_id=link_id, clock=clock))
        self._channel = Channel(system_id=system_id, component_id=component_id,
                                signing=signing)
        self._target = (target_system, target_component)
        self._clock = clock
        self._boot_us = clock()
        self._heartbeat_interval = 1.0 / heartbeat_hz if heartbeat_hz > 0 else None
        self._command_timeout = float(command_timeout)
        self._command_retries = command_retries
        self._counters = Counters(SINK_COUNTERS)
        self._cond = threading.Condition()
        self._acks: dict[int, tuple[int, int]] = {}  # command -> (result, ack serial)
        self._ack_serial = 0
        self._command_lock = threading.Lock()  # one command exchange at a time
        self._send_lock = threading.Lock()
        self._heartbeat: VehicleHeartbeat | None = None
        self._stop = threading.Event()
        self._link = UdpLink(endpoint)
        self._thread = threading.Thread(target=self._run, name=f"mavlink-sink-{endpoint}",
                                        daemon=True)
        self._thread.start()

    # --- setpoints ---------------------------------------------------------------------

    def send_setpoint(
        self,
        *,
        position: Sequence[float] = NAN3,
        velocity: Sequence[float] = NAN3,
        acceleration: Sequence[float] = NAN3,
        yaw: float = math.nan,
        yawspeed: float = math.nan,
        timestamp_us: int | None = None,
    ) -> bool:
        """Send one SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED).

        The fields are PX4 TrajectorySetpoint's: NED metres, m/s, m/s², radians;
        NaN (or any non-finite value) = uncontrolled, its type_mask ignore bit
        set. The stream of these is also PX4's offboard proof of life. A
        setpoint that controls no position, velocity or acceleration is not
        sent (PX4 drops it as invalid): counted as ``setpoint_invalid``.

        Args:
            position: x, y, z [m].
            velocity: vx, vy, vz [m/s].
            acceleration: ax, ay, az [m/s²].
            yaw: heading [rad].
            yawspeed: yaw rate [rad/s].
            timestamp_us: the setpoint's time in µs (goes out as ``time_boot_ms``,
                modulo 2**32); None = time since this sink started.

        Returns:
            ``False`` if not sent: nothing controlled, or nobody to send to yet
            (``udpin`` before the autopilot was heard); else ``True`` (UDP:
            sent, not necessarily received).

        Raises:
            MavlinkConfigError: a field is not a number (or three numbers), or
                ``timestamp_us`` is not a non-negative int.
        """
        mask, pos, vel, acc, yaw_w, rate_w = type_mask_for(
            position, velocity, acceleration, yaw, yawspeed)
        if mask & VECTOR_IGNORE == VECTOR_IGNORE:
            self._counters.add("setpoint_invalid")  # PX4 would drop it: nothing to control
            return False
        if timestamp_us is None:
            timestamp_us = self._clock() - self._boot_us
        if not isinstance(timestamp_us, int) or timestamp_us < 0:
            raise MavlinkConfigError("timestamp_us must be a non-negative int")
        msg = mavlink.MAVLink_set_position_target_local_ned_message(
            time_boot_ms(timestamp_us), *self._target, _MAV_FRAME_LOCAL_NED, mask,
            *pos, *vel, *acc, yaw_w, rate_w)
        sent = self._send(msg)
        if sent:
            self._counters.add("setpoints_sent")
        return sent

    # --- commands ------------------------------------------------------------------------

    def send_command(self, command: int, params: Sequence[float] = (), *,
                     timeout: float | None = None, retries: int | None = None) -> MavResult:
        """Send a COMMAND_LONG and wait for its COMMAND_ACK (MAVLink command protocol).

        Each retransmission increments ``confirmation``. An IN_PROGRESS ack
        keeps waiting for the final one.

        Args:
            command: the MAV_CMD id.
            params: up to seven parameters (missing ones are 0).
            timeout: seconds per attempt (default: the sink's ``command_timeout``).
            retries: retransmissions (default: the sink's ``command_retries``).

        Returns:
            The acknowledged :class:`MavResult` (DENIED etc. are results, not errors).

        Raises:
            MavlinkConfigError: more than seven params, or a non-numeric one.
            NoAckError: no final ack after every attempt.
        """
        values = [float(p) for p in params]
        if len(values) > 7:
            raise MavlinkConfigError("a COMMAND_LONG has at most seven params")
        values += [0.0] * (7 - len(values))
        per_try = self._command_timeout if timeout is None else float(timeout)
        tries = 1 + (self._command_retries if retries is None else int(retries))
        with self._command_lock:
            with self._cond:
                serial = self._ack_serial
            for confirmation in range(tries):
                msg = mavlink.MAVLink_command_long_message(
                    *self._target, command, min(confirmation, 255), *values)
                if self._send(msg):
                    self._counters.add("commands_sent")
                deadline = time.monotonic() + per_try
                with self._cond:
                    while True:
                        got = self._acks.get(command)
                        if got is not None and got[1] > serial:
                            serial = got[1]
                            if got[0] != MavResult.IN_PROGRESS:
                                return MavResult(got[0])
                            deadline = time.monotonic() + per_try  # still working on it
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        self._cond.wait(left)
        raise NoAckError(f"no COMMAND_ACK for command {command} after {tries} attempts")

    def arm(self, *, force: bool = False) -> MavResult:
        """MAV_CMD_COMPONENT_ARM_DISARM(1); ``force`` adds PX4's 21196 magic.

        Raises:
            NoAckError: no ack.
        """
        return self.send_command(_MAV_CMD_COMPONENT_ARM_DISARM,
                                 (1.0, float(_FORCE_MAGIC) if force else 0.0))

    def disarm(self, *, force: bool = False) -> MavResult:
        """MAV_CMD_COMPONENT_ARM_DISARM(0).

        Raises:
            NoAckError: no ack.
        """
        return self.send_command(_MAV_CMD_COMPONENT_ARM_DISARM,
                                 (0.0, float(_FORCE_MAGIC) if force else 0.0))

    def set_mode(self, main_mode: int, sub_mode: int = 0) -> MavResult:
        """MAV_CMD_DO_SET_MODE with a PX4 custom main/sub mode.

        Raises:
            NoAckError: no ack.
        """
        return self.send_command(_MAV_CMD_DO_SET_MODE, (
            float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main_mode),
            float(sub_mode)))

    def set_offboard(self) -> MavResult:
        """Switch to PX4 OFFBOARD (main mode 6). PX4 needs setpoints streaming first.

        Raises:
            NoAckError: no ack.
        """
        return self.set_mode(PX4_MAIN_MODE["OFFBOARD"])

    # --- state ---------------------------------------------------------------------------

    @property
    def vehicle_heartbeat(self) -> VehicleHeartbeat | None:
        """The target's last verified HEARTBEAT, or None."""
        with self._cond:
            return self._heartbeat

    def wait_heartbeat(self, timeout: float, *,
                       predicate: Callable[[VehicleHeartbeat], bool] | None = None
                       ) -> VehicleHeartbeat | None:
        """Wait up to ``timeout`` s for a verified target HEARTBEAT (matching ``predicate``).

        Returns:
            The heartbeat, or None on timeout.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                hb = self._heartbeat
                if hb is not None and (predicate is None or predicate(hb)):
                    return hb
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def metrics(self) -> dict[str, int]:
        """Counters by name (:data:`SINK_COUNTERS`)."""
        return self._counters.snapshot()

    @property
    def local_port(self) -> int:
        """The UDP port this sink's socket is bound to."""
        return self._link.local_port

    def close(self) -> None:
        """Stop the thread and close the socket (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)
        self._link.close()

    def __enter__(self) -> MavlinkSetpointSink:
        """Return self."""
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Close; exceptions propagate."""
        self.close()

    # --- internals -----------------------------------------------------------------------

    def _send(self, msg: Any) -> bool:
        # Encode and send under one lock: signing timestamps must leave in the order
        # they were given, or the receiver refuses the overtaken frame as a replay.
        with self._send_lock:
            sent = self._link.send(self._channel.encode(msg))
        if not sent:
            self._counters.add("unsent")
        return sent

    def _run(self) -> None:
        next_hb = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if self._heartbeat_interval is not None and now >= next_hb:
                next_hb = max(next_hb + self._heartbeat_interval, now)
                self._send(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavlink.MAV_STATE_ACTIVE, 3))
            wait = 0.05 if self._heartbeat_interval is None else max(
                0.0, min(0.05, next_hb - time.monotonic()))
            got = self._link.recv(wait)
            if got is None:
                continue
            try:
                self._on_datagram(*got)
            except Exception:  # noqa: BLE001  # outermost boundary: count, drop, go on
                self._counters.add("internal_error")

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        for msg, verdict in self._channel.decode(data):
            if verdict is None:
                self._counters.add("malformed")
                continue
            self._counters.add(verdict.value)
            if verdict is not Verdict.ACCEPTED:
                continue
            if (msg.get_srcSystem(), msg.get_srcComponent()) != self._target:
                continue
            self._link.note_peer(addr)
            kind = msg.get_type()
            if kind == "COMMAND_ACK":
                self._on_ack(msg)
            elif kind == "HEARTBEAT":
                with self._cond:
                    self._heartbeat = VehicleHeartbeat(
                        base_mode=int(msg.base_mode), custom_mode=int(msg.custom_mode),
                        system_status=int(msg.system_status),
                        received_monotonic=time.monotonic())
                    self._cond.notify_all()

    def _on_ack(self, msg: Any) -> None:
        target = (int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0)))
        me = (self._channel.system_id, self._channel.component_id)
        if target[0] not in (0, me[0]) or target[1] not in (0, me[1]):
            return
        self._counters.add("acks")
        with self._cond:
            self._ack_serial += 1
            self._acks[int(msg.command)] = (int(msg.result), self._ack_serial)
            self._cond.notify_all()
