"""The gateway's stage trace file: what it writes is what it reads, and nothing else."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from skyseal.bridge_ros2 import TRACE_COLUMNS, StageTrace, read_trace
from skyseal.transport import Message, Stamps


def message(stamps: Stamps | None) -> Message:
    return Message(payload=b"secret setpoint", keyexpr="fleet/uav1/cmd/x", sender="gcs1",
                   role="gcs", sender_id=b"\1" * 16, seq=7, epoch=1,
                   timestamp_us=1_800_000_000_123_456, content_type="px4", suite="ed25519",
                   stamps=stamps)


def test_rows_round_trip_without_the_payload(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    trace = StageTrace(path)
    trace.row("setpoint", 42, message(Stamps(1.8e9 + 0.2, 1.8e9 + 0.3, 1.8e9 + 0.4,
                                             1.8e9 + 0.5)), 1.8e9 + 0.6)
    trace.row("command", 0, message(None), 1.8e9 + 1)
    trace.close()
    trace.close()  # idempotent
    trace.row("late", 1, message(None), 0.0)  # after close: ignored, no error
    assert b"secret" not in path.read_bytes()
    rows = read_trace(path)
    assert [r["route"] for r in rows] == ["setpoint", "command"]
    first = rows[0]
    assert (first["stamp_us"], first["sender"], first["seq"]) == (42, "gcs1", 7)
    assert first["sealed"] == pytest.approx(1_800_000_000.123456)
    for name, want in zip(TRACE_COLUMNS[5:], (0.2, 0.3, 0.4, 0.5, 0.6), strict=True):
        assert first[name] == pytest.approx(1.8e9 + want, abs=2e-6)
    assert all(math.isnan(float(rows[1][n])) for n in ("source", "received", "handed"))


def test_other_files_are_refused_with_their_line(tmp_path: Path) -> None:
    other = tmp_path / "other.csv"
    other.write_text("a,b,c\n1,2,3\n", encoding="ascii")
    with pytest.raises(ValueError, match="not a skyseal gateway trace"):
        read_trace(other)
    bad = tmp_path / "bad.csv"
    bad.write_text(",".join(TRACE_COLUMNS) + "\nsetpoint,x,gcs1,1," + "1," * 5 + "1\n",
                   encoding="ascii")
    with pytest.raises(ValueError, match=r"bad.csv:2: not a trace line"):
        read_trace(bad)
    cut = tmp_path / "cut.csv"
    good = "setpoint,5,gcs1,1," + ",".join(["1.0"] * 6)
    cut.write_text(",".join(TRACE_COLUMNS) + f"\n{good}\n{good}\nsetpoint,6,gc",
                   encoding="ascii")
    assert [r["stamp_us"] for r in read_trace(cut)] == [5, 5]  # a cut-off last line
