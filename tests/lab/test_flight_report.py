"""The flight demo's evaluation and picture, from recorded data (no processes, no pixels).

The picture is checked through its matplotlib objects: which panels exist and what
they are called, where the failsafe is marked, one attack row per kind with a
marker per rejection reason, legends outside the data, the latency series.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from skyseal.lab._attacks import ATTACKS
from skyseal.lab._flight_report import (
    FlightPicture,
    failsafe,
    figure,
    flew_offboard,
    format_flight_report,
    per_second,
)

KINDS = list(ATTACKS)


def _picture(**over: Any) -> FlightPicture:
    cmd = [(t / 10, 0.0, 0.0, -5.0) for t in range(0, 120)]
    flown = [(t / 10, 0.0, 0.0, -min(5.0, t / 10)) for t in range(0, 150)]
    attacks = [(2.0 + i * 0.1 + n, kind) for n in range(3) for i, kind in enumerate(KINDS)]
    fields: dict[str, Any] = {
        "cmd": cmd, "flown": flown, "attacks": attacks,
        "reasons": dict(ATTACKS), "rejected": {"replayed": 6, "bad_signature": 6},
        "latency": {"skyseal": per_second([(0.5, 3.0), (1.5, 4.0), (1.6, 9.0)]),
                    "relay": per_second([(0.5, 1.0), (1.5, 2.0)]),
                    "rclpy": per_second([(0.5, 0.5)])},
        "stopped_at": 12.0, "failsafe_at": 13.1,
    }
    fields.update(over)
    return FlightPicture(**fields)


def _axes(fig: Any) -> dict[str, Any]:
    by: dict[str, Any] = {}
    for ax in fig.axes:
        title = ax.get_title()
        for key in ("path", "altitude", "attack", "latency"):
            if title.startswith(key):
                by[key] = ax
    return by


def test_the_picture_has_four_panels_with_titles_and_labels() -> None:
    fig = figure(_picture())
    axes = _axes(fig)
    assert set(axes) == {"path", "altitude", "attack", "latency"}, [a.get_title()
                                                                    for a in fig.axes]
    assert axes["path"].get_xlabel() == "east (m)"
    assert axes["altitude"].get_ylabel() == "altitude (m)"
    assert axes["latency"].get_ylabel() == "one-way latency (ms)"
    assert axes["latency"].get_xlabel() == "mission time (s)"
    # the altitude axis holds altitudes only: no attack rows plotted below zero
    for line in axes["altitude"].get_lines():
        ys = [y for y in line.get_ydata() if not math.isnan(y)]
        if line.get_label() in ("commanded", "flown"):
            assert min(ys) >= 0
    assert not any("attack" in str(h.get_label())
                   for h in axes["altitude"].get_legend().legend_handles)


def test_failsafe_and_the_end_of_the_setpoints_are_marked_on_every_time_panel() -> None:
    fig = figure(_picture(stopped_at=12.0, failsafe_at=13.1))
    axes = _axes(fig)
    for key in ("altitude", "attack", "latency"):
        xs = sorted({float(line.get_xdata()[0]) for line in axes[key].get_lines()
                     if len(set(line.get_xdata())) == 1 and len(line.get_xdata()) == 2
                     and list(line.get_ydata()) == [0, 1]})
        assert xs == [12.0, 13.1], (key, xs)
    labels = [t.get_text() for t in axes["altitude"].get_legend().get_texts()]
    assert "failsafe takes over" in labels
    assert "setpoints stop" in labels


def test_no_failsafe_marker_when_none_was_seen() -> None:
    axes = _axes(figure(_picture(failsafe_at=None)))
    labels = [t.get_text() for t in axes["altitude"].get_legend().get_texts()]
    assert "failsafe takes over" not in labels


def test_one_attack_row_per_kind_with_a_marker_per_rejection_reason() -> None:
    pic = _picture()
    ax = _axes(figure(pic))["attack"]
    assert [t.get_text() for t in ax.get_yticklabels()] == KINDS
    markers: dict[str, set[str]] = {}
    for row, kind in enumerate(KINDS):
        lines = [ln for ln in ax.get_lines() if len(ln.get_ydata())
                 and set(ln.get_ydata()) == {row} and ln.get_linestyle() == "None"]
        assert len(lines) == 1, kind
        assert sorted(lines[0].get_xdata()) == sorted(t for t, k in pic.attacks if k == kind)
        markers.setdefault(ATTACKS[kind], set()).add(str(lines[0].get_marker()))
    # one marker per reason, different reasons different markers
    assert all(len(m) == 1 for m in markers.values()), markers
    assert len({next(iter(m)) for m in markers.values()}) == len(markers)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "rejected: replayed (gateway counted 6)" in legend
    assert len(legend) == len(set(ATTACKS.values()))


def test_an_attack_that_got_through_gets_a_row_of_its_own() -> None:
    ax = _axes(figure(_picture(accepted=[(5.0, "setpoint"), (6.0, "setpoint")])))["attack"]
    ticks = [t.get_text() for t in ax.get_yticklabels()]
    assert ticks == [*KINDS, "reached /fmu/in"]
    got = [ln for ln in ax.get_lines() if set(ln.get_ydata()) == {len(KINDS)}]
    assert [list(ln.get_xdata()) for ln in got] == [[5.0, 6.0]]
    assert "2" in ax.get_title().split(";")[1]


def test_latency_panel_shows_skyseal_and_the_baselines_per_second() -> None:
    pic = _picture()
    ax = _axes(figure(pic))["latency"]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    for label in ("skyseal setpoints p50", "skyseal setpoints p99",
                  "plain Zenoh -> rclpy relay p50", "plain rclpy publisher p50"):
        assert label in lines, list(lines)
    assert list(lines["skyseal setpoints p50"].get_ydata()) == [3.0, 9.0]
    assert list(lines["skyseal setpoints p50"].get_xdata()) == [0.5, 1.5]


def test_every_legend_is_outside_its_panel() -> None:
    fig = figure(_picture())
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        legend = ax.get_legend()
        assert legend is not None, ax.get_title()
        box, area = legend.get_window_extent(renderer), ax.get_window_extent(renderer)
        assert not box.overlaps(area), ax.get_title()


def test_per_second_buckets_by_whole_seconds_with_the_report_percentile_rule() -> None:
    rows = [(0.1, 1.0), (0.9, 3.0), (1.0, 10.0), (-0.5, 99.0)]
    assert per_second(rows) == [{"t": 0, "p50": 3.0, "p99": 3.0, "n": 2},
                                {"t": 1, "p50": 10.0, "p99": 10.0, "n": 1}]


def test_failsafe_time_is_when_the_vehicle_left_offboard_after_the_stop() -> None:
    status = [(0.5, 4, 1, False), (1.1, 14, 2, False), (11.0, 14, 2, False),
              (13.1, 4, 2, True), (18.2, 18, 2, True)]
    fs = failsafe(status, 12.0)
    assert fs["offboard_from_s"] == 1.1
    assert fs["setpoints_stopped_at_s"] == 12.0
    assert fs["failsafe_at_s"] == 13.1
    assert fs["left_offboard_after_stop_s"] == pytest.approx(1.1)
    assert fs["nav_state_after_stop"] == 4


def test_flew_offboard_is_true_or_false_with_what_decided_it() -> None:
    flew, why = flew_offboard([(0.5, 4, 1, False), (1.2, 14, 2, False)], "src")
    assert flew is True
    assert why.startswith("src: armed")
    assert "1.20 s" in why
    flew, why = flew_offboard([(0.5, 4, 1, False), (1.2, 14, 1, False)], "src")
    assert (flew, why) == (False, "src: 2 status reports, none armed in OFFBOARD")
    assert flew_offboard([], "src") == (False, "src: no vehicle status received")


def _report(**over: Any) -> dict[str, Any]:
    r: dict[str, Any] = {
        "face": "mavlink", "legit_sent": 10, "legit_delivered": 10, "legit_rejected": 0,
        "attacks_total": 9, "attacks_accepted": 0, "attack_attempts": {},
        "rejected_at_gateway": {}, "out": "/x", "suite": "ed25519",
        "latency_ms": {"p50": 2.5, "p99": 9.0}, "baseline_latency_ms": {"p50": 0.4, "p99": 5.0},
        "relay_latency_ms": {"p50": 1.1, "p99": 8.0},
        "added_latency_ms": {"p50": 1.4, "p99": 1.0, "setpoint_p50": 2.5,
                             "setpoint_p99": 9.0},
        "added_over_rclpy_ms": {"p50": 2.1, "p99": 4.0},
        "tracking_error_m": {"mean": 1.9, "max": 2.1, "samples": 70},
        "failsafe": {"offboard_from_s": 1.1, "setpoints_stopped_at_s": 12.0,
                     "failsafe_at_s": 13.0, "left_offboard_after_stop_s": 1.0},
        "vehicle_flew_offboard": True, "vehicle_flew_offboard_by": "the record: armed",
        "interrupted": False, "stage": "done",
    }
    r.update(over)
    return r


def test_the_table_times_the_mavlink_face_as_the_ros_face() -> None:
    text = format_flight_report(_report())
    assert "n/a" not in text
    assert "tracking error after the climb  mean 1.90 m" in text
    assert "failsafe took over 1.00 s later" in text
    assert "vehicle flew offboard: yes (the record: armed)" in text


def test_the_table_says_when_the_run_was_interrupted() -> None:
    text = format_flight_report(_report(interrupted=True, stage="flying"))
    assert "INTERRUPTED while flying" in text
    assert "INTERRUPTED" not in format_flight_report(_report())
