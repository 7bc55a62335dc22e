"""Seal a command on the ground station and open it on the drone, in one process.

Run: .venv/bin/python examples/quickstart.py
"""

from __future__ import annotations

import time

from skyseal.crypto import Receiver, Rejected, Sender
from skyseal.keyring import Fleet


def clock() -> int:
    """Microseconds since the Unix epoch: what skyseal's clocks return."""
    return time.time_ns() // 1000


def main() -> None:
    fleet = Fleet.create()  # an in-memory authority (skyseal keys … keeps one on disk)
    gcs = fleet.enroll("gcs1", role="gcs")
    uav = fleet.enroll("uav1", role="uav")
    fleet.set_policy('[[grant]]\nrole = "gcs"\npublish = ["fleet/*/cmd/**"]\n')

    uav_peer = fleet.trust.peer(uav.sender_id)
    assert uav_peer is not None
    assert uav_peer.encryption_key is not None
    sender = Sender(gcs.signing_key, clock=clock, recipients=[uav_peer.encryption_key])
    # started_at_us: by default a Receiver refuses what is stamped up to max_skew (0.5 s)
    # after its start, since a sender whose clock runs ahead may have sealed it before a
    # restart (docs/envelope-v1.md §6); here both ends share one process and one clock
    receiver = Receiver(trust=fleet.trust, authorize=fleet.authorizer, clock=clock,
                        decryption_key=uav.decryption_key, started_at_us=clock())

    envelope = sender.seal(b"land now", keyexpr="fleet/uav1/cmd/land")
    opened = receiver.open(envelope, keyexpr="fleet/uav1/cmd/land")
    print(f"uav1 got {opened.payload!r} from {opened.sender.name} (seq {opened.seq})")

    try:
        receiver.open(envelope, keyexpr="fleet/uav1/cmd/land")
    except Rejected as exc:
        print(f"the same envelope again: rejected ({exc.reason.value})")


if __name__ == "__main__":
    main()
