"""MAVLink 2 signing and the small pure helpers of skyseal.flight._mavlink_common (no sockets).

Covers the receive rules of :class:`LinkSigning` (unsigned, bad signature, our own
frames reflected, far-future timestamps, replay per stream, stale new stream, and
that no refused frame changes state or our own timestamp), interop with pymavlink's own
signing in both directions, what pymavlink's own check does with the same attacks
(why skyseal does not rely on it), PX4 custom_mode encoding, type masks and URLs.
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from skyseal.errors import SkysealError
from skyseal.flight._mavlink_common import (
    FUTURE_WINDOW,
    SIGNING_EPOCH_US,
    VECTOR_IGNORE,
    YAW_IGNORE,
    Channel,
    LinkSigning,
    MavlinkConfigError,
    MavlinkError,
    Verdict,
    decode_custom_mode,
    encode_custom_mode,
    parse_url,
    setpoint_from_type_mask,
    signing_timestamp,
    type_mask_for,
)
from skyseal.flight._model import NavState, px4_custom_mode
from tests.conftest import T0, FakeClock

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
NAN = math.nan
DAY_US = 86_400_000_000


def _arm_msg() -> mavlink.MAVLink_command_long_message:
    return mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)


def _frame(key: bytes | None, clock: FakeClock, *, system_id: int = 255,
           component_id: int = 191, link_id: int = 0) -> bytes:
    signing = LinkSigning(key, link_id=link_id, clock=clock) if key is not None else None
    return Channel(system_id=system_id, component_id=component_id,
                   signing=signing).encode(_arm_msg())


def _stamp(frame: bytes) -> int:
    """The signing timestamp of a signed frame."""
    return int.from_bytes(frame[-12:-6], "little")


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def receiver(clock: FakeClock) -> LinkSigning:
    return LinkSigning(KEY, clock=clock)


class TestReceiveRules:
    def test_correctly_signed_is_accepted(self, clock: FakeClock, receiver: LinkSigning) -> None:
        assert receiver.check(_frame(KEY, clock)) is Verdict.ACCEPTED

    def test_unsigned_mavlink2_is_refused(self, clock: FakeClock, receiver: LinkSigning) -> None:
        assert receiver.check(_frame(None, clock)) is Verdict.UNSIGNED

    def test_mavlink1_is_refused_as_unsigned(self, receiver: LinkSigning) -> None:
        v1 = _arm_msg().pack(mavlink.MAVLink(None, 255, 191), force_mavlink1=True)
        assert v1[0] == 0xFE
        assert receiver.check(v1) is Verdict.UNSIGNED

    def test_short_and_empty_input_is_unsigned(self, receiver: LinkSigning) -> None:
        for junk in (b"", b"\xfd", b"\xfd\x00\x01" + bytes(10)):
            assert receiver.check(junk) is Verdict.UNSIGNED

    def test_wrong_key_is_a_bad_signature(self, clock: FakeClock,
                                          receiver: LinkSigning) -> None:
        assert receiver.check(_frame(OTHER_KEY, clock)) is Verdict.BAD_SIGNATURE

    @pytest.mark.parametrize("index", [1, 5, 10, 20, -14, -12, -1])
    def test_any_flipped_byte_is_refused(self, clock: FakeClock, receiver: LinkSigning,
                                         index: int) -> None:
        frame = bytearray(_frame(KEY, clock))
        frame[index] ^= 0x01
        assert receiver.check(bytes(frame)) is not Verdict.ACCEPTED

    def test_exact_replay_is_refused(self, clock: FakeClock, receiver: LinkSigning) -> None:
        frame = _frame(KEY, clock)
        assert receiver.check(frame) is Verdict.ACCEPTED
        assert receiver.check(frame) is Verdict.REPLAYED

    def test_older_frame_of_a_known_stream_is_refused(self, clock: FakeClock,
                                                      receiver: LinkSigning) -> None:
        sender = Channel(system_id=255, component_id=191,
                         signing=LinkSigning(KEY, clock=clock))
        first, second = sender.encode(_arm_msg()), sender.encode(_arm_msg())
        assert receiver.check(second) is Verdict.ACCEPTED
        assert receiver.check(first) is Verdict.REPLAYED

    def test_streams_are_per_link_system_and_component(self, clock: FakeClock,
                                                       receiver: LinkSigning) -> None:
        a = _frame(KEY, clock, link_id=0)
        b = _frame(KEY, clock, link_id=1)  # same timestamp, another link: another stream
        c = _frame(KEY, clock, system_id=42)
        assert [receiver.check(f) for f in (a, b, c)] == [Verdict.ACCEPTED] * 3

    def test_new_stream_more_than_a_minute_old_is_stale(self, receiver: LinkSigning) -> None:
        old = FakeClock(T0 - 61_000_000)
        assert receiver.check(_frame(KEY, old)) is Verdict.STALE
        recent = FakeClock(T0 - 59_000_000)
        assert receiver.check(_frame(KEY, recent, system_id=7)) is Verdict.ACCEPTED

    def test_restarted_receiver_still_refuses_an_old_capture(self) -> None:
        """A capture replayed to a receiver that just started (empty stream table)."""
        capture = _frame(KEY, FakeClock(T0))
        restarted = LinkSigning(KEY, clock=FakeClock(T0 + 120_000_000))
        assert restarted.check(capture) is Verdict.STALE

    def test_forgery_does_not_poison_the_stream(self, clock: FakeClock,
                                                receiver: LinkSigning) -> None:
        """A wrong-key frame with a far-future timestamp changes nothing."""
        future = FakeClock(T0 + 10**12)
        assert receiver.check(_frame(OTHER_KEY, future)) is Verdict.BAD_SIGNATURE
        assert receiver.timestamp == signing_timestamp(T0)
        assert receiver.check(_frame(KEY, clock)) is Verdict.ACCEPTED

    def test_accepted_frame_does_not_move_the_local_timestamp(self,
                                                              receiver: LinkSigning) -> None:
        """A peer whose clock leads ours (within the bound) never drags our timestamps."""
        frame = _frame(KEY, FakeClock(T0 + 30_000_000))
        assert _stamp(frame) > signing_timestamp(T0 + 30_000_000) - 1
        assert receiver.check(frame) is Verdict.ACCEPTED
        assert receiver.timestamp == signing_timestamp(T0)
        assert receiver.next_timestamp() == signing_timestamp(T0) + 1

    def test_own_frames_are_reflected_on_every_link_and_change_nothing(
            self, clock: FakeClock, receiver: LinkSigning) -> None:
        for link_id in (0, 1, 255):
            ours = _frame(KEY, clock, system_id=1, component_id=1, link_id=link_id)
            assert receiver.check(ours, own=(1, 1)) is Verdict.REFLECTED
            # nothing was recorded: the same frame is new to a check without ``own``
            assert receiver.check(ours) is Verdict.ACCEPTED
        other_component = _frame(KEY, clock, system_id=1, component_id=2)
        assert receiver.check(other_component, own=(1, 1)) is Verdict.ACCEPTED

    def test_signature_is_checked_before_reflection(self, clock: FakeClock,
                                                    receiver: LinkSigning) -> None:
        forged = _frame(OTHER_KEY, clock, system_id=1, component_id=1)
        assert receiver.check(forged, own=(1, 1)) is Verdict.BAD_SIGNATURE
        unsigned = _frame(None, clock, system_id=1, component_id=1)
        assert receiver.check(unsigned, own=(1, 1)) is Verdict.UNSIGNED

    def test_far_future_frame_is_refused_and_changes_nothing(self, clock: FakeClock,
                                                             receiver: LinkSigning) -> None:
        """A key holder whose clock is a day ahead, on the same stream as a correct peer."""
        correct = Channel(system_id=255, component_id=191,
                          signing=LinkSigning(KEY, clock=clock))
        assert receiver.check(correct.encode(_arm_msg())) is Verdict.ACCEPTED
        ahead = _frame(KEY, FakeClock(T0 + DAY_US))
        assert receiver.check(ahead) is Verdict.FUTURE
        assert receiver.timestamp == signing_timestamp(T0)  # our own timestamp not pushed
        assert receiver.next_timestamp() == signing_timestamp(T0) + 1
        assert receiver.check(correct.encode(_arm_msg())) is Verdict.ACCEPTED
        assert receiver.check(_frame(KEY, clock, system_id=9)) is Verdict.ACCEPTED  # new stream

    def test_future_bound_is_one_minute_ahead_of_the_local_clock(self,
                                                                 receiver: LinkSigning) -> None:
        local = signing_timestamp(T0)
        edge = _frame(KEY, FakeClock(T0 + 60_000_000 - 10), system_id=1)
        beyond = _frame(KEY, FakeClock(T0 + 60_000_000), system_id=2)
        assert _stamp(edge) == local + FUTURE_WINDOW
        assert _stamp(beyond) == local + FUTURE_WINDOW + 1
        assert receiver.check(edge) is Verdict.ACCEPTED
        assert receiver.check(beyond) is Verdict.FUTURE

    def test_future_is_judged_by_the_clock_now(self, clock: FakeClock,
                                               receiver: LinkSigning) -> None:
        """Refused while too far ahead, accepted once the receiver's clock has caught up."""
        ahead = _frame(KEY, FakeClock(T0 + 120_000_000))
        assert receiver.check(ahead) is Verdict.FUTURE
        clock.advance(61.0)
        assert receiver.check(ahead) is Verdict.ACCEPTED

    def test_one_streams_high_timestamp_never_affects_another_stream(
            self, clock: FakeClock, receiver: LinkSigning) -> None:
        """Replay and stale state are per (link, system, component) stream."""
        stream_b = Channel(system_id=255, component_id=191,
                           signing=LinkSigning(KEY, clock=clock))
        assert receiver.check(stream_b.encode(_arm_msg())) is Verdict.ACCEPTED
        high_a = _frame(KEY, FakeClock(T0 + 59_000_000), system_id=42, link_id=3)
        assert receiver.check(high_a) is Verdict.ACCEPTED
        # B's next frame is far below A's timestamp: still B's next, not a replay
        assert receiver.check(stream_b.encode(_arm_msg())) is Verdict.ACCEPTED
        # a new stream C whose clock lags ours by 2 s is judged against our clock, not A's
        lagging_c = _frame(KEY, FakeClock(T0 - 2_000_000), system_id=43)
        assert receiver.check(lagging_c) is Verdict.ACCEPTED
        # and A's own replay rule still holds
        assert receiver.check(high_a) is Verdict.REPLAYED

    def test_outgoing_timestamps_follow_the_clock_and_never_repeat(self, clock: FakeClock
                                                                   ) -> None:
        signing = LinkSigning(KEY, clock=clock)
        a, b = signing.next_timestamp(), signing.next_timestamp()
        assert b == a + 1
        clock.advance(1.0)
        assert signing.next_timestamp() == signing_timestamp(clock.now)
        clock.now = T0  # the clock steps back: timestamps do not
        assert signing.next_timestamp() == signing_timestamp(T0 + 1_000_000) + 1

    def test_signing_epoch(self) -> None:
        assert signing_timestamp(SIGNING_EPOCH_US) == 0
        assert signing_timestamp(SIGNING_EPOCH_US + 10) == 1
        assert signing_timestamp(0) == 0


class TestKeys:
    @pytest.mark.parametrize("key", [b"", bytes(31), bytes(33), "x" * 32, None, 32])
    def test_bad_keys_are_refused(self, key: object) -> None:
        with pytest.raises(MavlinkConfigError):
            LinkSigning(key)  # type: ignore[arg-type]  # a wrong type on purpose

    def test_all_zero_key_is_refused(self) -> None:
        """MAVLink reads an all-zero key as "signing off"; skyseal never signs with it."""
        with pytest.raises(MavlinkConfigError, match="all-zero"):
            LinkSigning(bytes(32))

    @pytest.mark.parametrize("link_id", [-1, 256, 1.0])
    def test_bad_link_ids_are_refused(self, link_id: object) -> None:
        with pytest.raises(MavlinkConfigError):
            LinkSigning(KEY, link_id=link_id)  # type: ignore[arg-type]  # a wrong type on purpose

    def test_error_tree(self) -> None:
        assert issubclass(MavlinkConfigError, ValueError)
        assert issubclass(MavlinkConfigError, MavlinkError)
        assert issubclass(MavlinkError, SkysealError)


class TestPymavlinkInterop:
    def test_pymavlink_verifies_what_skyseal_signs(self, clock: FakeClock) -> None:
        parser = mavlink.MAVLink(None)
        parser.signing.secret_key = KEY
        msg = parser.decode(bytearray(_frame(KEY, clock)))
        assert msg.get_type() == "COMMAND_LONG"
        assert msg.get_signed()

    def test_skyseal_verifies_what_pymavlink_signs(self, clock: FakeClock,
                                                   receiver: LinkSigning) -> None:
        mav = mavlink.MAVLink(None, 255, 191)
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 3
        mav.signing.timestamp = signing_timestamp(clock.now)
        assert receiver.check(_arm_msg().pack(mav)) is Verdict.ACCEPTED

    def test_pymavlink_refuses_an_exact_replay(self, clock: FakeClock) -> None:
        """pymavlink's own check does refuse a replayed timestamp (``<=`` per stream)."""
        parser = mavlink.MAVLink(None)
        parser.signing.secret_key = KEY
        frame = _frame(KEY, clock)
        parser.decode(bytearray(frame))
        with pytest.raises(mavlink.MAVError, match="Invalid signature"):
            parser.decode(bytearray(frame))

    def test_pymavlink_own_check_is_poisoned_by_one_forgery(self, clock: FakeClock) -> None:
        """Why skyseal checks signatures itself.

        pymavlink 2.4.x records a stream's timestamp before comparing the
        signature, so a single wrong-key frame with a far-future timestamp makes
        every later genuine frame of that stream fail. :class:`LinkSigning` does
        not (``test_forgery_does_not_poison_the_stream``). If this test starts
        failing, pymavlink has fixed it; the design note in docs/mavlink.md can
        then be revisited.
        """
        parser = mavlink.MAVLink(None)
        parser.signing.secret_key = KEY
        forged = _frame(OTHER_KEY, FakeClock(T0 + 10**12))
        with pytest.raises(mavlink.MAVError):
            parser.decode(bytearray(forged))
        with pytest.raises(mavlink.MAVError, match="Invalid signature"):
            parser.decode(bytearray(_frame(KEY, clock)))

    def test_pymavlink_own_check_is_locked_out_by_a_key_holder_far_ahead(
            self, clock: FakeClock) -> None:
        """Why the far-future rule (``test_far_future_frame_is_refused_and_changes_nothing``).

        pymavlink 2.4.x accepts a validly signed frame a day ahead and lifts its
        own timestamp to it; a correct-clock peer's new stream is then more than
        a minute behind and refused. :class:`LinkSigning` refuses the frame as
        ``FUTURE`` and changes nothing.
        """
        parser = mavlink.MAVLink(None)
        parser.signing.secret_key = KEY
        parser.signing.timestamp = signing_timestamp(clock.now)
        ahead = _frame(KEY, FakeClock(T0 + DAY_US), system_id=77)
        assert parser.decode(bytearray(ahead)).get_type() == "COMMAND_LONG"
        assert parser.signing.timestamp == _stamp(ahead)
        with pytest.raises(mavlink.MAVError, match="Invalid signature"):
            parser.decode(bytearray(_frame(KEY, clock)))

    def test_channel_decode_refuses_its_own_frames(self, clock: FakeClock) -> None:
        signed = Channel(system_id=1, component_id=1, signing=LinkSigning(KEY, clock=clock))
        assert [v for _, v in signed.decode(signed.encode(_arm_msg()))] == [Verdict.REFLECTED]
        unsigned = Channel(system_id=1, component_id=1, signing=None)
        assert [v for _, v in unsigned.decode(unsigned.encode(_arm_msg()))] == [
            Verdict.REFLECTED]

    def test_channel_decode_yields_verdicts(self, clock: FakeClock) -> None:
        channel = Channel(system_id=1, component_id=1, signing=LinkSigning(KEY, clock=clock))
        datagram = _frame(KEY, clock) + _frame(None, clock) + _frame(OTHER_KEY, clock)
        verdicts = [v for _, v in channel.decode(datagram)]
        assert verdicts == [Verdict.ACCEPTED, Verdict.UNSIGNED, Verdict.BAD_SIGNATURE]

    def test_channel_decode_marks_junk_and_never_raises(self, clock: FakeClock) -> None:
        channel = Channel(system_id=1, component_id=1, signing=LinkSigning(KEY, clock=clock))
        good = bytearray(_frame(KEY, clock))
        bad_crc = bytearray(good)
        bad_crc[-14] ^= 0xFF
        for junk in (b"", b"\x00" * 40, bytes(bad_crc), bytes(good[:20]), b"\xfd" * 300):
            for msg, verdict in channel.decode(junk):
                assert verdict is None, msg

    def test_partial_frame_does_not_join_the_next_datagram(self, clock: FakeClock) -> None:
        channel = Channel(system_id=1, component_id=1, signing=LinkSigning(KEY, clock=clock))
        frame = _frame(KEY, clock)
        head = list(channel.decode(frame[:20]))
        assert [(m.get_type(), v) for m, v in head] == [("BAD_DATA", None)]
        assert all(v is None for _, v in channel.decode(frame[20:]))
        assert [v for _, v in channel.decode(frame)] == [Verdict.ACCEPTED]

    def test_unsigned_channel_accepts_well_formed_frames(self, clock: FakeClock) -> None:
        channel = Channel(system_id=1, component_id=1, signing=None)
        assert [v for _, v in channel.decode(_frame(None, clock))] == [Verdict.ACCEPTED]

    def test_bad_ids_are_refused(self) -> None:
        for sysid, compid in ((0, 1), (256, 1), (1, -1), (1, 256)):
            with pytest.raises(MavlinkConfigError):
                Channel(system_id=sysid, component_id=compid, signing=None)


class TestPx4CustomMode:
    @pytest.mark.parametrize(("nav", "value"), [
        (NavState.OFFBOARD, 6 << 16),
        (NavState.AUTO_LOITER, (4 << 16) | (3 << 24)),
        (NavState.AUTO_LAND, (4 << 16) | (6 << 24)),
        (NavState.POSCTL, 3 << 16),
    ])
    def test_encoding_matches_px4_union(self, nav: NavState, value: int) -> None:
        main, sub = px4_custom_mode(nav)
        assert encode_custom_mode(main, sub) == value
        assert decode_custom_mode(value) == (main, sub)
        # union px4_custom_mode {uint16 reserved; uint8 main; uint8 sub} as little-endian u32
        assert value.to_bytes(4, "little")[2:] == bytes([main, sub])


class TestTypeMask:
    def test_position_and_yaw(self) -> None:
        mask, pos, vel, acc, yaw, rate = type_mask_for((1, 2, -3), (NAN,) * 3, (NAN,) * 3,
                                                       0.5, NAN)
        assert mask == 8 | 16 | 32 | 64 | 128 | 256 | 2048
        assert pos == (1.0, 2.0, -3.0)
        assert vel == acc == (0.0, 0.0, 0.0)
        assert (yaw, rate) == (0.5, 0.0)

    def test_per_axis_nan(self) -> None:
        mask, *_ = type_mask_for((1, 2, NAN), (NAN, NAN, 0.5), (NAN,) * 3, NAN, 0.1)
        assert mask == 4 | 8 | 16 | 64 | 128 | 256 | 1024

    def test_round_trip_through_the_receive_side(self) -> None:
        mask, pos, vel, acc, yaw, rate = type_mask_for((1, NAN, -3), (0.2, NAN, NAN),
                                                       (NAN,) * 3, NAN, 0.3)
        fields = setpoint_from_type_mask(mask, (*pos, *vel, *acc, yaw, rate))
        assert fields.position[0] == 1.0
        assert math.isnan(fields.position[1])
        assert fields.velocity[0] == 0.2
        assert math.isnan(fields.velocity[2])
        assert math.isnan(fields.yaw)
        assert fields.yawspeed == pytest.approx(0.3)
        assert fields.controls_something

    @pytest.mark.parametrize("kwargs", [
        {"position": (0, 0)},
        {"position": "abc"},
        {"position": (0, 0, "1")},
        {"yaw": "0"},
        {"yawspeed": None},
    ])
    def test_refused(self, kwargs: dict[str, object]) -> None:
        args: dict[str, object] = {"position": (NAN,) * 3, "velocity": (NAN,) * 3,
                                   "acceleration": (NAN,) * 3, "yaw": NAN, "yawspeed": NAN}
        args.update(kwargs)
        with pytest.raises(MavlinkConfigError):
            type_mask_for(**args)  # type: ignore[arg-type]  # test-only keyword pass-through

    def test_infinite_counts_as_uncontrolled_and_nothing_is_all_bits(self) -> None:
        mask, pos, *_ = type_mask_for((math.inf, 1, -math.inf), (NAN,) * 3, (NAN,) * 3,
                                      math.inf, NAN)
        assert mask & 0b101 == 0b101
        assert not mask & 0b010
        assert pos == (0.0, 1.0, 0.0)
        assert mask & YAW_IGNORE
        mask, *_ = type_mask_for((NAN,) * 3, (NAN,) * 3, (NAN,) * 3, 0.0, 0.0)
        assert mask & VECTOR_IGNORE == VECTOR_IGNORE

    def test_non_finite_wire_values_count_as_ignored(self) -> None:
        fields = setpoint_from_type_mask(0, (math.inf, NAN, 1, 0, 0, 0, 0, 0, 0, 0, 0))
        assert math.isnan(fields.position[0])
        assert math.isnan(fields.position[1])
        assert fields.position[2] == 1.0


class TestUrls:
    @pytest.mark.parametrize(("url", "mode", "host", "port"), [
        ("udpin:127.0.0.1:14580", "udpin", "127.0.0.1", 14580),
        ("udpout:127.0.0.1:14540", "udpout", "127.0.0.1", 14540),
        ("udp:127.0.0.1:0", "udpin", "127.0.0.1", 0),
        ("udpin://127.0.0.1:5", "udpin", "127.0.0.1", 5),
    ])
    def test_accepted(self, url: str, mode: str, host: str, port: int) -> None:
        ep = parse_url(url)
        assert (ep.mode, ep.host, ep.port) == (mode, host, port)

    @pytest.mark.parametrize("url", ["tcp:127.0.0.1:5760", "udpin:127.0.0.1", "127.0.0.1:5",
                                     "udpout:127.0.0.1:0", "udpin:127.0.0.1:70000",
                                     "udpin::5", "udpin:h:x", ""])
    def test_refused(self, url: str) -> None:
        with pytest.raises(MavlinkConfigError):
            parse_url(url)
