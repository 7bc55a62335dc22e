"""The MAVLink face and sink over real UDP on 127.0.0.1 (free ports, deadlines, no sleeps).

Sink -> face round trip (offboard, arm, setpoints fly the model, stream loss ->
failsafe), signing enforcement at the face (unsigned, wrong key, replayed, stale,
far-future and forged frames are counted and never reach the model; its own frames
reflected back are refused and never make the reflecting address a peer),
telemetry decoded by pymavlink's own signing check, the command answers MAVSDK and
PX4 tools rely on, and the sink's own checks of what the autopilot sends back (its
own frames reflected are refused too).

The vehicle runs on a :class:`FakeClock` that the tests advance, so model time is
deterministic: each setpoint is sent 0.1 s of model time after the previous one.
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from skyseal.flight._mavlink_common import (
    FUTURE_WINDOW,
    Channel,
    LinkSigning,
    MavlinkConfigError,
    MavResult,
    NoAckError,
    Verdict,
    decode_custom_mode,
    signing_timestamp,
)
from skyseal.flight._mavlink_face import FACE_COUNTERS, MavlinkVehicle, _rotate
from skyseal.flight._mavlink_sink import SINK_COUNTERS, MavlinkSetpointSink
from skyseal.flight._model import Ack, Multirotor, NavState
from tests.conftest import T0, FakeClock

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
NAN3 = (math.nan, math.nan, math.nan)
DEADLINE = 5.0  # s: generous upper bound for anything to cross loopback


def wait_until(predicate: Callable[[], bool], timeout: float = DEADLINE) -> bool:
    """Poll ``predicate`` until true or the deadline passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


class RecordingMultirotor(Multirotor):
    """A Multirotor that records every input the face gives it."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def command(self, command: int, params: Sequence[float] = ()) -> Ack:
        self.calls.append(f"command:{command}")
        return super().command(command, params)

    def offboard_heartbeat(self, **flags: bool) -> None:
        self.calls.append("offboard_heartbeat")
        super().offboard_heartbeat(**flags)

    def set_setpoint(self, **fields: Any) -> None:
        self.calls.append("set_setpoint")
        super().set_setpoint(**fields)


class Ground:
    """A raw MAVLink peer: one UDP socket and a Channel (signed with ``key`` unless None)."""

    def __init__(self, port: int, key: bytes | None, clock: Callable[[], int], *,
                 system_id: int = 255, component_id: int = 190, link_id: int = 7,
                 verify_key: bytes | None = KEY) -> None:
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        signing = LinkSigning(key, link_id=link_id, clock=clock) if key is not None else None
        self.tx = Channel(system_id=system_id, component_id=component_id, signing=signing)
        rx_signing = LinkSigning(verify_key, clock=clock) if verify_key is not None else None
        self.rx = Channel(system_id=system_id, component_id=component_id, signing=rx_signing)

    def send(self, msg: Any) -> bytes:
        data = self.tx.encode(msg)
        self.sock.sendto(data, self.addr)
        return data

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def receive(self, predicate: Callable[[Any], bool], timeout: float = DEADLINE) -> Any:
        """The first accepted message matching ``predicate``, or None at the deadline."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select([self.sock], [], [], left)
            if not ready:
                break
            data, _ = self.sock.recvfrom(65_535)
            for msg, verdict in self.rx.decode(data):
                if verdict is Verdict.ACCEPTED and predicate(msg):
                    return msg
        return None

    def anything_within(self, timeout: float) -> bool:
        ready, _, _ = select.select([self.sock], [], [], timeout)
        return bool(ready)

    def close(self) -> None:
        self.sock.close()


def command_long(command: int, *params: float, target: tuple[int, int] = (1, 1)) -> Any:
    p = [*params, *[0.0] * (7 - len(params))]
    return mavlink.MAVLink_command_long_message(*target, command, 0, *p)


def is_ack(command: int) -> Callable[[Any], bool]:
    return lambda m: m.get_type() == "COMMAND_ACK" and m.command == command


def is_signed(msg: Any) -> bool:
    return bool(msg.get_msgbuf()[2] & mavlink.MAVLINK_IFLAG_SIGNED)


ARM = (400, 1.0)
DISARM = (400, 0.0)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def model() -> RecordingMultirotor:
    return RecordingMultirotor()


@pytest.fixture
def face(model: RecordingMultirotor, clock: FakeClock) -> Iterator[MavlinkVehicle]:
    with MavlinkVehicle(model, "udpin:127.0.0.1:0", signing_key=KEY, clock=clock) as uav:
        yield uav


@pytest.fixture
def sink(face: MavlinkVehicle, clock: FakeClock) -> Iterator[MavlinkSetpointSink]:
    with MavlinkSetpointSink(f"udpout:127.0.0.1:{face.local_port}", signing_key=KEY,
                             clock=clock, command_timeout=0.5, command_retries=3) as s:
        yield s


@pytest.fixture
def ground_factory(face: MavlinkVehicle, clock: FakeClock
                   ) -> Iterator[Callable[..., Ground]]:
    made: list[Ground] = []

    def make(key: bytes | None = KEY, **kw: Any) -> Ground:
        g = Ground(face.local_port, key, kw.pop("clock", clock), **kw)
        made.append(g)
        return g

    yield make
    for g in made:
        g.close()


def stream(sink: MavlinkSetpointSink, face: MavlinkVehicle, clock: FakeClock, n: int, *,
           dt: float = 0.1, **setpoint: Any) -> None:
    """Send ``n`` setpoints, ``dt`` of model time apart, each one seen by the face."""
    for _ in range(n):
        clock.advance(dt)
        before = face.metrics()["setpoints"]
        assert sink.send_setpoint(**setpoint)
        assert wait_until(setpoints_above(face, before))


def setpoints_above(face: MavlinkVehicle, n: int) -> Callable[[], bool]:
    return lambda: face.metrics()["setpoints"] > n


def model_time_reached(face: MavlinkVehicle, seconds: float) -> Callable[[], bool]:
    return lambda: face.state().time_s >= seconds - 1e-6


def fly_to(sink: MavlinkSetpointSink, face: MavlinkVehicle, clock: FakeClock,
           target: tuple[float, float, float], *, max_seconds: float = 20.0) -> None:
    for _ in range(int(max_seconds / 0.1)):
        stream(sink, face, clock, 1, position=target, yaw=0.0)
        if math.dist(face.state().position, target) < 0.1:
            return
    pytest.fail(f"did not reach {target}: at {face.state().position}")


def take_off_in_offboard(sink: MavlinkSetpointSink, face: MavlinkVehicle,
                         clock: FakeClock, altitude: float = 5.0) -> None:
    stream(sink, face, clock, 12, position=(0.0, 0.0, -altitude), yaw=0.0)  # > 1 s warm-up
    assert sink.set_offboard() is MavResult.ACCEPTED
    assert sink.arm() is MavResult.ACCEPTED
    fly_to(sink, face, clock, (0.0, 0.0, -altitude))


# --------------------------------------------------------------------------- round trip


def test_sink_flies_the_face_in_offboard(sink: MavlinkSetpointSink, face: MavlinkVehicle,
                                         clock: FakeClock) -> None:
    hb = sink.wait_heartbeat(DEADLINE)
    assert hb is not None
    assert not hb.armed
    assert hb.px4_mode == (4, 3)
    take_off_in_offboard(sink, face, clock)
    state = face.state()
    assert state.armed
    assert state.nav_state == NavState.OFFBOARD
    assert not state.landed
    fly_to(sink, face, clock, (3.0, -2.0, -5.0))
    hb = sink.wait_heartbeat(DEADLINE, predicate=lambda h: h.armed and h.px4_mode == (6, 0))
    assert hb is not None
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    m = face.metrics()
    assert m["unsigned_refused"] == m["bad_signature_refused"] == m["replayed_refused"] == 0
    assert m["internal_error"] == 0
    assert sink.metrics()["internal_error"] == 0
    assert sink.metrics()["acks"] == 2
    assert sink.metrics()["unsigned_refused"] == 0


def test_velocity_setpoints_with_nan_position(sink: MavlinkSetpointSink,
                                              face: MavlinkVehicle, clock: FakeClock) -> None:
    take_off_in_offboard(sink, face, clock, altitude=3.0)
    stream(sink, face, clock, 30, position=(math.nan, math.nan, -3.0),
           velocity=(1.0, 0.0, math.nan), yaw=0.0)
    state = face.state()
    assert state.velocity[0] == pytest.approx(1.0, abs=0.05)
    assert state.position[0] > 1.5
    assert state.position[2] == pytest.approx(-3.0, abs=0.1)


def test_offboard_is_denied_without_a_setpoint_stream(sink: MavlinkSetpointSink,
                                                      face: MavlinkVehicle) -> None:
    assert sink.set_offboard() is MavResult.DENIED
    assert face.state().nav_state == NavState.AUTO_LOITER


def test_setpoints_outside_offboard_are_proof_of_life_only(
        sink: MavlinkSetpointSink, face: MavlinkVehicle, clock: FakeClock,
        model: RecordingMultirotor) -> None:
    """PX4: every valid setpoint publishes OffboardControlMode; the setpoint itself only
    reaches the controller in OFFBOARD."""
    stream(sink, face, clock, 3, position=(0.0, 0.0, -2.0))
    assert model.calls == ["offboard_heartbeat"] * 3
    assert face.state().offboard_signal


def test_stream_loss_triggers_the_offboard_failsafe(sink: MavlinkSetpointSink,
                                                    face: MavlinkVehicle,
                                                    clock: FakeClock) -> None:
    take_off_in_offboard(sink, face, clock, altitude=3.0)
    for _ in range(15):  # 1.5 s of model time without a setpoint (COM_OF_LOSS_T = 1 s)
        clock.advance(0.1)
        assert wait_until(model_time_reached(face, (clock.now - T0) / 1e6))
    state = face.state()
    assert state.failsafe
    assert state.nav_state == NavState.AUTO_LOITER
    assert state.armed
    hb = sink.wait_heartbeat(DEADLINE, predicate=lambda h: h.px4_mode == (4, 3) and h.armed)
    assert hb is not None
    assert hb.system_status == mavlink.MAV_STATE_CRITICAL


def test_invalid_setpoints_are_counted_and_ignored(face: MavlinkVehicle,
                                                   ground_factory: Callable[..., Ground],
                                                   model: RecordingMultirotor) -> None:
    g = ground_factory()
    everything_ignored = 0b0000_1101_1111_1111
    for frame, mask in ((mavlink.MAV_FRAME_LOCAL_NED, everything_ignored),
                        (mavlink.MAV_FRAME_GLOBAL, 0),
                        (mavlink.MAV_FRAME_LOCAL_NED, 0b1100_0011_1111 & ~0x40 | 512)):
        g.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, frame, mask, 0, 0, -1, 0, 0, 0, 1, 0, 0, 0, 0))
    assert wait_until(lambda: face.metrics()["setpoint_invalid"] == 3)
    assert model.calls == []


# --------------------------------------------------------------------------- signing


def test_unsigned_commands_are_refused_and_never_reach_the_model(
        face: MavlinkVehicle, ground_factory: Callable[..., Ground],
        model: RecordingMultirotor) -> None:
    g = ground_factory(key=None)
    g.send(command_long(*ARM))
    g.send(command_long(176, 1.0, 6.0))
    g.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 0b1111_1111_1000, 0, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0))
    v1 = command_long(*ARM).pack(mavlink.MAVLink(None, 255, 190), force_mavlink1=True)
    g.send_raw(v1)
    assert wait_until(lambda: face.metrics()["unsigned_refused"] == 4)
    assert not g.anything_within(0.3)  # udpin: an unverified peer gets nothing back
    assert model.calls == []
    assert not face.state().armed
    assert face.metrics()["accepted"] == 0


def test_wrong_key_commands_are_refused(face: MavlinkVehicle,
                                        ground_factory: Callable[..., Ground],
                                        model: RecordingMultirotor) -> None:
    g = ground_factory(key=OTHER_KEY)
    g.send(command_long(*ARM))
    g.send(command_long(*ARM, 21196.0))
    assert wait_until(lambda: face.metrics()["bad_signature_refused"] == 2)
    assert not g.anything_within(0.3)
    assert model.calls == []
    assert not face.state().armed


def test_correctly_signed_command_is_accepted_and_acked(
        face: MavlinkVehicle, ground_factory: Callable[..., Ground]) -> None:
    g = ground_factory()
    g.send(command_long(*ARM))
    ack = g.receive(is_ack(400))
    assert ack is not None
    assert ack.result == MavResult.ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert is_signed(ack)  # and accepted by Ground's LinkSigning check
    assert face.state().armed


def test_replayed_command_is_refused(face: MavlinkVehicle,
                                     ground_factory: Callable[..., Ground],
                                     model: RecordingMultirotor) -> None:
    g = ground_factory()
    captured_arm = g.send(command_long(*ARM))
    assert g.receive(is_ack(400)) is not None
    g.send(command_long(*DISARM))
    assert wait_until(lambda: not face.state().armed and len(model.calls) == 2)
    g.send_raw(captured_arm)
    assert wait_until(lambda: face.metrics()["replayed_refused"] == 1)
    assert not face.state().armed
    assert model.calls == ["command:400", "command:400"]


def test_stale_capture_from_a_new_stream_is_refused(
        face: MavlinkVehicle, ground_factory: Callable[..., Ground]) -> None:
    old = ground_factory(clock=FakeClock(T0 - 120_000_000))
    old.send(command_long(*ARM))
    assert wait_until(lambda: face.metrics()["stale_refused"] == 1)
    assert not face.state().armed


def test_forged_future_frame_does_not_lock_out_the_sink(
        sink: MavlinkSetpointSink, face: MavlinkVehicle,
        ground_factory: Callable[..., Ground]) -> None:
    """A wrong-key frame claiming the sink's stream with a far-future timestamp."""
    forger = ground_factory(key=OTHER_KEY, clock=FakeClock(T0 + 10**13),
                            system_id=255, component_id=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                            link_id=0)
    forger.send(command_long(*DISARM))
    assert wait_until(lambda: face.metrics()["bad_signature_refused"] == 1)
    assert sink.arm() is MavResult.ACCEPTED


def _stamp(msg: Any) -> int:
    """The signing timestamp of an accepted (signed) message."""
    return int.from_bytes(msg.get_msgbuf()[-12:-6], "little")


def test_reflected_own_frames_are_refused_and_never_make_a_peer(
        face: MavlinkVehicle, ground_factory: Callable[..., Ground],
        model: RecordingMultirotor) -> None:
    """The face's own captured telemetry sent back to it from another address."""
    g = ground_factory()
    g.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # the ground is a peer now
    captured = []
    while len(captured) < 41:
        msg = g.receive(lambda m: True)
        assert msg is not None
        captured.append(bytes(msg.get_msgbuf()))
    accepted = face.metrics()["accepted"]
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        attacker.bind(("127.0.0.1", 0))
        for frame in captured:
            attacker.sendto(frame, ("127.0.0.1", face.local_port))
        assert wait_until(lambda: face.metrics()["reflected_refused"] == 41)
        assert face.metrics()["accepted"] == accepted
        assert model.calls == []
        # Everything the face sends from now on goes to every peer, the ground's
        # datagrams after the attacker's (or before them, one datagram apart): once
        # the ground has the PING answer and three frames more, a peer would have some.
        g.send(mavlink.MAVLink_ping_message(1, 7, 0, 0))
        assert g.receive(lambda m: m.get_type() == "PING" and m.seq == 7) is not None
        for _ in range(3):
            assert g.receive(lambda m: True) is not None
        ready, _, _ = select.select([attacker], [], [], 0)
        assert not ready, "the reflecting address was sent telemetry"
    finally:
        attacker.close()


def test_far_future_frame_from_a_key_holder_does_not_lock_out_the_link(
        sink: MavlinkSetpointSink, face: MavlinkVehicle, clock: FakeClock,
        ground_factory: Callable[..., Ground], model: RecordingMultirotor) -> None:
    """A key holder a day ahead, on the sink's own stream and on a stream of its own."""
    assert sink.wait_heartbeat(DEADLINE) is not None  # the face knows the sink's stream
    day_ahead = FakeClock(T0 + 86_400_000_000)
    on_sink_stream = ground_factory(clock=day_ahead, system_id=255, link_id=0,
                                    component_id=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    on_sink_stream.send(command_long(*DISARM))
    own_stream = ground_factory(clock=day_ahead)
    own_stream.send(command_long(*DISARM))
    assert wait_until(lambda: face.metrics()["future_refused"] == 2)
    assert model.calls == []
    assert sink.arm() is MavResult.ACCEPTED  # the correct-clock sink, right after
    newcomer = ground_factory(system_id=200)  # a new stream on the correct clock
    newcomer.send(command_long(*ARM))
    ack = newcomer.receive(is_ack(400))
    assert ack is not None
    # the face's own timestamps were not pushed ahead by the frames it refused (they
    # run ahead of the frozen test clock only by one per frame sent)
    assert _stamp(ack) < signing_timestamp(clock.now) + FUTURE_WINDOW


def test_sink_refuses_its_own_frames_reflected(clock: FakeClock) -> None:
    """The sink's captured frames sent back to it: refused, counted, never an autopilot."""
    autopilot_addr = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    autopilot_addr.bind(("127.0.0.1", 0))
    port = autopilot_addr.getsockname()[1]
    try:
        with MavlinkSetpointSink(f"udpout:127.0.0.1:{port}", signing_key=KEY,
                                 clock=clock) as sink:
            for _ in range(5):
                assert sink.send_setpoint(position=(0.0, 0.0, -1.0))
            captured = []
            while len(captured) < 6:  # its first HEARTBEAT and the five setpoints
                ready, _, _ = select.select([autopilot_addr], [], [], DEADLINE)
                assert ready
                captured.append(autopilot_addr.recv(65_535))
            for frame in captured:
                autopilot_addr.sendto(frame, ("127.0.0.1", sink.local_port))
            assert wait_until(lambda: sink.metrics()["reflected_refused"] == 6)
            assert sink.metrics()["accepted"] == 0
            assert sink.vehicle_heartbeat is None
    finally:
        autopilot_addr.close()


def test_commands_for_another_system_are_not_answered(
        face: MavlinkVehicle, ground_factory: Callable[..., Ground],
        model: RecordingMultirotor) -> None:
    g = ground_factory()
    g.send(command_long(*ARM, target=(2, 1)))
    g.send(command_long(*ARM, target=(1, 99)))
    assert wait_until(lambda: face.metrics()["not_for_us"] == 2)
    assert model.calls == []


def test_unsigned_face_accepts_unsigned_peers(model: RecordingMultirotor,
                                              clock: FakeClock) -> None:
    with MavlinkVehicle(model, "udpin:127.0.0.1:0", clock=clock) as uav:
        assert not uav.signed
        g = Ground(uav.local_port, None, clock, verify_key=None)
        try:
            g.send(command_long(*ARM))
            ack = g.receive(is_ack(400))
            assert ack is not None
            assert not is_signed(ack)
            assert uav.state().armed
        finally:
            g.close()


def test_insecure_sink_sends_unsigned_only_when_asked(model: RecordingMultirotor) -> None:
    with MavlinkVehicle(model, "udpin:127.0.0.1:0") as uav, \
            MavlinkSetpointSink(f"udpout:127.0.0.1:{uav.local_port}", signing_key=None,
                                insecure=True) as sink:
        assert sink.send_setpoint(position=(0.0, 0.0, -1.0), yaw=0.0)
        assert wait_until(lambda: uav.metrics()["setpoints"] >= 1)
    with MavlinkVehicle(model, "udpin:127.0.0.1:0", signing_key=KEY) as signed, \
            MavlinkSetpointSink(f"udpout:127.0.0.1:{signed.local_port}", signing_key=None,
                                insecure=True) as sink:
        sink.send_setpoint(position=(0.0, 0.0, -1.0), yaw=0.0)
        assert wait_until(lambda: signed.metrics()["unsigned_refused"] >= 1)
        assert signed.metrics()["setpoints"] == 0


# --------------------------------------------------------------------------- telemetry


def test_telemetry_is_signed_and_decodes_with_pymavlink(model: RecordingMultirotor,
                                                        clock: FakeClock) -> None:
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    good = mavlink.MAVLink(None)
    good.signing.secret_key = KEY  # pymavlink's own signature check
    wrong = mavlink.MAVLink(None)
    wrong.signing.secret_key = OTHER_KEY
    wanted = {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION",
              "SYS_STATUS", "EXTENDED_SYS_STATE"}
    seen: dict[str, Any] = {}
    refused = 0
    try:
        with MavlinkVehicle(model, f"udpout:127.0.0.1:{port}", signing_key=KEY,
                            clock=clock, system_id=7):
            deadline = time.monotonic() + DEADLINE
            while not wanted <= seen.keys() and time.monotonic() < deadline:
                ready, _, _ = select.select([listener], [], [], 0.1)
                if not ready:
                    continue
                data = listener.recv(65_535)
                msg = good.decode(bytearray(data))
                assert msg.get_signed()
                assert msg.get_srcSystem() == 7
                seen.setdefault(msg.get_type(), msg)
                with pytest.raises(mavlink.MAVError):
                    wrong.decode(bytearray(data))
                refused += 1
    finally:
        listener.close()
    assert wanted <= seen.keys()
    hb = seen["HEARTBEAT"]
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert decode_custom_mode(hb.custom_mode) == (4, 3)
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    assert hb.mavlink_version == 3
    assert seen["EXTENDED_SYS_STATE"].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    pos = seen["LOCAL_POSITION_NED"]
    assert (pos.x, pos.y, pos.z) == (0.0, 0.0, 0.0)
    assert seen["ATTITUDE_QUATERNION"].q1 == pytest.approx(1.0)
    assert refused == good.signing.goodsig_count


def test_request_message_set_interval_and_ping(face: MavlinkVehicle,
                                               ground_factory: Callable[..., Ground]) -> None:
    g = ground_factory()
    g.send(command_long(512, 148.0))  # REQUEST_MESSAGE AUTOPILOT_VERSION (MAVSDK at connect)
    version = g.receive(lambda m: m.get_type() == "AUTOPILOT_VERSION")
    assert version is not None
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.flight_sw_version >> 24 == 1
    g.send(command_long(520, 1.0))  # REQUEST_AUTOPILOT_CAPABILITIES
    ack = g.receive(is_ack(520))
    assert ack is not None
    assert ack.result == MavResult.ACCEPTED
    g.send(command_long(512, 242.0))  # HOME_POSITION: the face has no global position
    ack = g.receive(is_ack(512))
    assert ack is not None
    assert ack.result == MavResult.DENIED
    g.send(command_long(511, 32.0, -1.0))  # stop LOCAL_POSITION_NED
    ack = g.receive(is_ack(511))
    assert ack is not None
    assert ack.result == MavResult.ACCEPTED
    g.receive(lambda m: False, timeout=0.1)  # drain what was already in flight
    assert g.receive(lambda m: m.get_type() == "LOCAL_POSITION_NED", timeout=0.3) is None
    g.send(command_long(511, 32.0, 0.0))  # back to the default rate
    assert g.receive(lambda m: m.get_type() == "LOCAL_POSITION_NED") is not None
    g.send(command_long(511, 9999.0, 1000.0))
    ack = g.receive(is_ack(511))
    assert ack is not None
    assert ack.result == MavResult.DENIED
    g.send(command_long(31000, 1.0))  # not a command the face knows
    ack = g.receive(is_ack(31000))
    assert ack is not None
    assert ack.result == MavResult.UNSUPPORTED
    g.send(mavlink.MAVLink_ping_message(123456, 9, 0, 0))
    pong = g.receive(lambda m: m.get_type() == "PING")
    assert pong is not None
    assert (pong.time_usec, pong.seq) == (123456, 9)
    assert (pong.target_system, pong.target_component) == (255, 190)


def test_command_int_goes_to_the_model(face: MavlinkVehicle,
                                       ground_factory: Callable[..., Ground]) -> None:
    g = ground_factory()
    g.send(mavlink.MAVLink_command_int_message(1, 1, 0, 400, 0, 0, 1.0, 0, 0, 0, 0, 0, 0))
    ack = g.receive(is_ack(400))
    assert ack is not None
    assert ack.result == MavResult.ACCEPTED
    assert face.state().armed


def test_junk_datagrams_are_counted(face: MavlinkVehicle,
                                    ground_factory: Callable[..., Ground]) -> None:
    g = ground_factory()
    for junk in (b"\x00" * 50, b"\xfd" * 40, bytes(range(256))):
        g.send_raw(junk)
    assert wait_until(lambda: face.metrics()["malformed"] >= 3)
    g.send(command_long(*ARM))  # the face is still fine
    assert g.receive(is_ack(400)) is not None
    assert face.metrics()["internal_error"] == 0


# --------------------------------------------------------------------------- sink


def test_sink_refuses_an_unsigned_autopilot(clock: FakeClock) -> None:
    """The sink trusts nothing unsigned: no heartbeat, and an unsigned ack is no ack."""
    with (MavlinkVehicle(Multirotor(), "udpin:127.0.0.1:0", clock=clock) as uav,
          MavlinkSetpointSink(f"udpout:127.0.0.1:{uav.local_port}", signing_key=KEY,
                              clock=clock, command_timeout=0.2, command_retries=1) as sink):
        assert wait_until(lambda: sink.metrics()["unsigned_refused"] > 0)
        assert sink.vehicle_heartbeat is None
        with pytest.raises(NoAckError):
            sink.arm()
        assert sink.metrics()["acks"] == 0


def test_sink_in_udpin_mode_waits_for_the_autopilot(clock: FakeClock) -> None:
    with MavlinkSetpointSink("udpin:127.0.0.1:0", signing_key=KEY, clock=clock,
                             heartbeat_hz=0) as sink:
        assert sink.send_setpoint(position=(0.0, 0.0, -1.0)) is False
        assert sink.metrics()["unsent"] == 1
        model = RecordingMultirotor()
        with MavlinkVehicle(model, f"udpout:127.0.0.1:{sink.local_port}", signing_key=KEY,
                            clock=clock) as uav:
            assert sink.wait_heartbeat(DEADLINE) is not None
            assert sink.send_setpoint(position=(0.0, 0.0, -1.0)) is True
            assert wait_until(lambda: uav.metrics()["setpoints"] == 1)
            assert model.calls == ["offboard_heartbeat"]


def test_sink_is_thread_safe(sink: MavlinkSetpointSink, face: MavlinkVehicle) -> None:
    def burst() -> None:
        for _ in range(50):
            sink.send_setpoint(position=(0.0, 0.0, -1.0))

    threads = [threading.Thread(target=burst) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=DEADLINE)
    assert wait_until(lambda: face.metrics()["setpoints"] == 200)
    m = face.metrics()
    assert m["replayed_refused"] == m["bad_signature_refused"] == m["malformed"] == 0


@pytest.mark.parametrize("kwargs", [
    {"signing_key": None},                      # unsigned only when asked for
    {"signing_key": None, "insecure": 1},       # ... with a real bool
    {"signing_key": KEY, "insecure": True},     # a key and "unsigned" contradict
    {"signing_key": b"short"},
    {"target_system": 256},
    {"heartbeat_hz": -1},
    {"command_timeout": 0},
    {"command_retries": -1},
])
def test_sink_config_errors(kwargs: dict[str, Any]) -> None:
    args: dict[str, Any] = {"signing_key": KEY, **kwargs}
    with pytest.raises(MavlinkConfigError):
        MavlinkSetpointSink("udpout:127.0.0.1:9", **args)


def test_sink_setpoint_errors(sink: MavlinkSetpointSink, face: MavlinkVehicle) -> None:
    assert sink.send_setpoint() is False  # nothing controlled: PX4 would drop it
    assert sink.send_setpoint(position=(math.inf, math.nan, -math.inf)) is False
    assert sink.metrics()["setpoint_invalid"] == 2
    assert sink.metrics()["setpoints_sent"] == 0
    with pytest.raises(MavlinkConfigError):
        sink.send_setpoint(position=(0.0, 0.0))
    with pytest.raises(MavlinkConfigError):
        sink.send_setpoint(position=(0.0, 0.0, -1.0), yaw="north")  # type: ignore[arg-type]  # a wrong type on purpose
    with pytest.raises(MavlinkConfigError):
        sink.send_setpoint(position=(0.0, 0.0, -1.0), timestamp_us=-5)
    with pytest.raises(MavlinkConfigError):
        sink.send_command(400, range(8))


def test_face_config_errors(model: RecordingMultirotor) -> None:
    for kwargs in ({"signing_key": bytes(32)}, {"telemetry_hz": 0}, {"system_id": 0}):
        with pytest.raises(MavlinkConfigError):
            MavlinkVehicle(model, "udpin:127.0.0.1:0", **kwargs)
    with pytest.raises(MavlinkConfigError):
        MavlinkVehicle(model, "tcp:127.0.0.1:5760")


def test_setup_signing_is_never_acted_on(face: MavlinkVehicle,
                                         ground_factory: Callable[..., Ground]) -> None:
    """Even a correctly signed SETUP_SIGNING cannot change the face's key."""
    g = ground_factory()
    g.send(mavlink.MAVLink_setup_signing_message(1, 1, list(OTHER_KEY), 0))
    assert wait_until(lambda: face.metrics()["ignored"] >= 1)
    rekeyed = ground_factory(key=OTHER_KEY)
    rekeyed.send(command_long(*ARM))
    assert wait_until(lambda: face.metrics()["bad_signature_refused"] == 1)
    assert not face.state().armed


def test_pymavlink_ignore_crc_switch_is_refused(model: RecordingMultirotor,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mavlink, "MAVLINK_IGNORE_CRC", "1")
    with pytest.raises(MavlinkConfigError, match="MAV_IGNORE_CRC"):
        MavlinkVehicle(model, "udpin:127.0.0.1:0")
    with pytest.raises(MavlinkConfigError, match="MAV_IGNORE_CRC"):
        MavlinkSetpointSink("udpout:127.0.0.1:9", signing_key=KEY)


def test_close_is_idempotent_and_ends_the_threads(model: RecordingMultirotor) -> None:
    before = set(threading.enumerate())
    uav = MavlinkVehicle(model, "udpin:127.0.0.1:0")
    sink = MavlinkSetpointSink(f"udpout:127.0.0.1:{uav.local_port}", signing_key=KEY)
    sink.close()
    sink.close()
    uav.close()
    uav.close()
    assert set(threading.enumerate()) <= before


def test_counter_names_are_stable() -> None:
    for names in (FACE_COUNTERS, SINK_COUNTERS):
        assert {"accepted", "unsigned_refused", "bad_signature_refused",
                "replayed_refused", "stale_refused"} <= set(names)


def test_body_frame_rotation() -> None:
    half = math.sqrt(0.5)
    yaw_90 = (half, 0.0, 0.0, half)  # heading east
    assert _rotate(yaw_90, (1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, 0.0))
    assert _rotate((1.0, 0.0, 0.0, 0.0), (1.0, 2.0, 3.0)) == pytest.approx((1.0, 2.0, 3.0))
