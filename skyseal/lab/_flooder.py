"""One attacker process: put one kind of junk on one key expression as fast as it can.

Run as ``python -m skyseal.lab._flooder --kind KIND --session FILE --keystore DIR
--keyexpr KE --target uav1 --seconds S`` (the flood bench starts one per kind).
It opens its own Zenoh session (a link the attacker holds, e.g. the demo's
compromised-router link), builds a :class:`~skyseal.lab._junk.JunkSource` from
the keystore's public certificates (and, for ``seq_jump``, an insider's own
keys; for ``replay``, what it captures on the key expression), prints
``ready`` on stdout, waits for a line on stdin (``go``) or starts at once
with ``--now``, floods for ``--seconds`` (``--rate`` paces it instead), and
prints one JSON line: ``{"kind", "sent", "seconds", "rate"}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path

from skyseal.lab._junk import KINDS, junk_source

__all__ = ["main"]

def _now_us() -> int:
    return time.time_ns() // 1000


def _setpoint() -> tuple[bytes, str]:
    """A TrajectorySetpoint far outside any geofence (never a valid command): CDR and the
    content type the gateway's route binds, so forged envelopes meet the checks after it."""
    from skyseal.bridge_ros2 import from_data, message_type  # noqa: PLC0415 - loads rclpy

    t = message_type("px4_msgs/msg/TrajectorySetpoint")
    nan = float("nan")
    cdr = bytes(t.serialize(from_data(t, {"timestamp": _now_us(),
                                          "position": [666.0, 666.0, -50.0],
                                          "velocity": [nan] * 3, "yaw": 0.0})))
    return cdr, t.content_type


def main(argv: Sequence[str] | None = None) -> int:
    """The attacker process (module docstring); exit 0 after its summary line."""
    p = argparse.ArgumentParser(prog="python -m skyseal.lab._flooder")
    p.add_argument("--kind", choices=KINDS, required=True)
    p.add_argument("--session", type=Path, required=True, help="session TOML of the link")
    p.add_argument("--keystore", type=Path, required=True, help="a keystore with the fleet's "
                   "certificates (and the insider's keys for seq_jump)")
    p.add_argument("--keyexpr", required=True)
    p.add_argument("--target", required=True, help="the node the junk is sealed for")
    p.add_argument("--forge-as", default="gcs1", help="whose sender id to forge")
    p.add_argument("--insider", default="gcs2", help="the insider's node name (seq_jump)")
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--rate", type=float, default=0.0, help="samples/s (0: as fast as possible)")
    p.add_argument("--now", action="store_true", help="start at once, not on a stdin line")
    args = p.parse_args(argv)

    from skyseal.keyring import Keystore  # noqa: PLC0415
    from skyseal.transport import Session, SessionConfig  # noqa: PLC0415

    ks = Keystore(args.keystore)
    target = ks.node_certificate(args.target)
    forged = ks.node_certificate(args.forge_as)
    if target is None or forged is None:
        print(f"flooder: no certificate for {args.target!r} or {args.forge_as!r} in "
              f"{args.keystore}", file=sys.stderr)
        return 2
    recipient = target.encryption_key
    insider = (ks.load_node(args.insider).signing_key if args.kind == "seq_jump" else None)
    captured: deque[bytes] = deque(maxlen=256)
    with Session(SessionConfig.from_file(args.session)) as session:
        tap = None
        if args.kind == "replay":
            tap = session.subscribe(args.keyexpr, lambda _k, data: captured.append(data))
        payload, content_type = _setpoint()
        source = junk_source(args.kind, keyexpr=args.keyexpr, content_type=content_type,
                             payload=payload, recipient=recipient, clock=_now_us,
                             known_sender_id=forged.sender_id, insider=insider,
                             captures=lambda: tuple(captured))
        pub = session.publisher(args.keyexpr)
        print("ready", flush=True)
        if not args.now:
            sys.stdin.readline()
        stop = threading.Event()
        threading.Timer(args.seconds, stop.set).start()
        start = time.monotonic()
        period = 1.0 / args.rate if args.rate > 0 else 0.0
        next_at = start
        while not stop.is_set():
            data = source.next(_now_us())
            if data:
                pub.put(data)
            if period:
                next_at += period
                delay = next_at - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        elapsed = time.monotonic() - start
        if tap is not None:
            tap.close()
        pub.close()
    print(json.dumps({"kind": args.kind, "sent": source.sent, "seconds": round(elapsed, 3),
                      "rate": round(source.sent / elapsed, 1) if elapsed else 0.0}), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover - run as a process by the flood bench
    raise SystemExit(main())
