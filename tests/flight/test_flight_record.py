"""The MAVLink face's flight record: each accepted setpoint's stamp and arrival, the states.

Real UDP on 127.0.0.1 (a free port), deadlines, no sleeps; the reader on its own.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from skyseal.flight._mavlink_face import MavlinkVehicle
from skyseal.flight._mavlink_sink import MavlinkSetpointSink
from skyseal.flight._model import Multirotor
from skyseal.flight._record import FlightRecorder, read_flight_record

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
NAN3 = (float("nan"),) * 3


def wait_until(predicate: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def test_face_records_accepted_setpoints_with_their_stamp_and_arrival(tmp_path: Path) -> None:
    path = tmp_path / "record.jsonl"
    stamps = [1_767_225_600_000_000 + i * 20_000 for i in range(5)]
    with MavlinkVehicle(Multirotor(), "udpin:127.0.0.1:0", signing_key=KEY,
                        recorder=FlightRecorder(path)) as face:
        url = f"udpout:127.0.0.1:{face.local_port}"
        with MavlinkSetpointSink(url, signing_key=OTHER_KEY) as forger:
            # signed with another key: refused at the face, so never recorded
            forger.send_setpoint(position=(9.0, 9.0, -9.0), velocity=NAN3,
                                 acceleration=NAN3, yaw=0.0, yawspeed=float("nan"),
                                 timestamp_us=1_000_000)
            assert wait_until(lambda: face.metrics()["bad_signature_refused"] >= 1)
        with MavlinkSetpointSink(url, signing_key=KEY) as sink:
            before = time.time_ns() // 1000
            for ts in stamps:
                assert sink.send_setpoint(position=(0.0, 0.0, -5.0), velocity=NAN3,
                                          acceleration=NAN3, yaw=0.0,
                                          yawspeed=float("nan"), timestamp_us=ts)
            assert wait_until(lambda: face.metrics()["setpoints"] >= len(stamps))
        after = time.time_ns() // 1000
    record = read_flight_record(path)  # closed with the face: everything is on disk
    assert [tbm for tbm, _ in record.setpoints] == [(ts // 1000) & 0xFFFFFFFF
                                                    for ts in stamps]
    assert all(before <= at <= after for _, at in record.setpoints)
    assert record.states, "the face samples its state while it runs"
    assert record.states[-1].nav_state == int(face.state().nav_state)
    assert record.unreadable == 0


def test_reader_skips_and_counts_lines_it_cannot_read(tmp_path: Path) -> None:
    path = tmp_path / "record.jsonl"
    good_state = {"kind": "state", "at_us": 5, "position": [1, 2, -3], "nav_state": 14,
                  "arming_state": 2, "failsafe": False}
    lines = [json.dumps({"kind": "setpoint", "time_boot_ms": 7, "at_us": 9}),
             json.dumps(good_state), "[1, 2]", "not json", json.dumps({"kind": "other"}),
             json.dumps({"kind": "state", "position": [1, 2]}),
             json.dumps({"kind": "setpoint", "time_boot_ms": "x", "at_us": 1}),
             '{"kind": "setpoint", "time_bo']  # cut short when the vehicle was killed
    path.write_text("\n".join(lines), encoding="utf-8")
    record = read_flight_record(path)
    assert record.setpoints == [(7, 9)]
    assert [s.position for s in record.states] == [(1.0, 2.0, -3.0)]
    assert record.unreadable == 6
    assert read_flight_record(tmp_path / "missing.jsonl").setpoints == []
