"""Each flood kind meets the check it is meant for at a real Receiver."""

from __future__ import annotations

import itertools
import tracemalloc

import pytest

from skyseal.crypto import (
    DecryptionKey,
    Opened,
    Peer,
    Reason,
    Receiver,
    Rejected,
    Sender,
    SigningKey,
    StaticTrust,
    allow_all,
)
from skyseal.lab._junk import KINDS, junk_source

KEY = "fleet/uav1/cmd/trajectory_setpoint"
CT = "ros2:px4_msgs/msg/TrajectorySetpoint"


class FakeClock:
    """µs since the Unix epoch, moving only when told to."""

    def __init__(self) -> None:
        self.now = 1_800_000_000_000_000

    def __call__(self) -> int:
        return self.now


class Node:
    """A fleet member's keys (this package's tests keep their own small fixtures)."""

    def __init__(self, name: str, role: str) -> None:
        self.name, self.role = name, role
        self.signing, self.decryption = SigningKey.generate(), DecryptionKey.generate()

    def peer(self) -> Peer:
        return Peer(name=self.name, role=self.role, verify_key=self.signing.public(),
                    encryption_key=self.decryption.public())


def make_node(name: str, role: str) -> Node:
    return Node(name, role)


def outcome(receiver: Receiver, data: bytes, **kw: object) -> Reason | None:
    try:
        receiver.open(data, keyexpr=KEY, **kw)  # type: ignore[arg-type]  # test-only pass-through
    except Rejected as exc:
        return exc.reason
    return None


@pytest.mark.parametrize(
    ("kind", "reason"),
    [("garbage", Reason.MALFORMED), ("uncertified", Reason.UNKNOWN_SENDER),
     ("random_ids", Reason.UNKNOWN_SENDER), ("bad_signature", Reason.BAD_SIGNATURE),
     ("oversized", Reason.TOO_LARGE), ("replay", Reason.REPLAYED)],
)
def test_each_kind_gets_its_reason(kind: str, reason: Reason) -> None:
    clock = FakeClock()
    gcs, uav = make_node("gcs1", "gcs"), make_node("uav1", "uav")
    receiver = Receiver(trust=StaticTrust([gcs.peer()]), authorize=allow_all, clock=clock,
                        decryption_key=uav.decryption, started_at_us=clock())
    genuine = Sender(gcs.signing, clock=clock, recipients=[uav.decryption.public()])
    captured = [genuine.seal(b"setpoint", keyexpr=KEY, content_type=CT) for _ in range(3)]
    for env in captured:
        assert isinstance(receiver.open(env, keyexpr=KEY), Opened)
    src = junk_source(kind, keyexpr=KEY, content_type=CT, payload=b"setpoint",
                      recipient=uav.decryption.public(), clock=clock,
                      known_sender_id=gcs.peer().sender_id, captures=lambda: captured,
                      oversize=70_000)
    got = {outcome(receiver, src.next(clock()), max_payload=65_536) for _ in range(50)}
    assert got == {reason}
    assert src.sent == 50
    # and the genuine stream still opens afterwards: nothing the junk did moved it
    assert isinstance(receiver.open(genuine.seal(b"next", keyexpr=KEY, content_type=CT),
                                    keyexpr=KEY), Opened)


def test_sequence_jumps_verify_and_cost_nothing_extra() -> None:
    clock = FakeClock()
    insider, uav = make_node("gcs2", "gcs"), make_node("uav1", "uav")
    receiver = Receiver(trust=StaticTrust([insider.peer()]), authorize=allow_all, clock=clock,
                        decryption_key=uav.decryption, started_at_us=clock())
    src = junk_source("seq_jump", keyexpr=KEY, content_type=CT, payload=b"x",
                      recipient=uav.decryption.public(), clock=clock, insider=insider.signing)
    tracemalloc.start()
    try:
        seqs = []
        for _ in range(20):
            opened = receiver.open(src.next(clock()), keyexpr=KEY)
            assert isinstance(opened, Opened)
            seqs.append(opened.seq)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert all(b - a == (1 << 40) + 1 for a, b in itertools.pairwise(seqs))
    assert peak < 1 << 20  # a 2^40 jump each time costs no memory proportional to it


def test_unknown_kind_and_missing_inputs_are_refused() -> None:
    uav = make_node("uav1", "uav")
    common = {"keyexpr": KEY, "content_type": CT, "payload": b"x",
              "recipient": uav.decryption.public(), "clock": FakeClock()}
    with pytest.raises(ValueError, match="unknown attack kind"):
        junk_source("nope", **common)  # type: ignore[arg-type]  # test-only pass-through
    for kind, needs in (("bad_signature", "known_sender_id"), ("replay", "captures"),
                        ("seq_jump", "insider")):
        with pytest.raises(ValueError, match=needs):
            junk_source(kind, **common)  # type: ignore[arg-type]  # test-only pass-through
    assert set(KINDS) == {"garbage", "uncertified", "random_ids", "bad_signature", "oversized",
                          "replay", "seq_jump"}
