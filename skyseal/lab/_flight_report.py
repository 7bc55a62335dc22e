"""The flight demo's evaluation: what reached the vehicle, how it flew, and the plot.

Pure functions over what :mod:`skyseal.lab._flight` recorded (mission time in
seconds, NED metres), and :func:`format_flight_report`, the table ``skyseal demo``
prints from the JSON report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skyseal.lab._attacks import expected_reason
from skyseal.lab._stats import pct

__all__ = ["LATENCY_SERIES", "FlightPicture", "failsafe", "figure", "flew_offboard",
           "format_flight_report", "per_second", "plot", "rejections", "tracking"]

Track = list[tuple[float, float, float, float]]
"""Rows of (time, x, y, z)."""


def rejections(metrics: dict[str, Any]) -> dict[str, int]:
    """The non-zero rejection counters of a node's metrics document, by reason."""
    rejected = metrics.get("rejected") or metrics.get("node", {}).get("rejected") or {}
    return {str(k): int(v) for k, v in rejected.items() if int(v)}


def tracking(cmd: Track, flown: Track) -> dict[str, float | None]:
    """Distance between flown and commanded position after the climb (t > 8 s)."""
    if not cmd or not flown:
        return {"mean": None, "max": None, "samples": 0}
    errs = []
    j = 0
    for t, x, y, z in flown:
        if t < 8.0 or t > cmd[-1][0]:
            continue
        while j + 1 < len(cmd) and cmd[j + 1][0] <= t:
            j += 1
        _, cx, cy, cz = cmd[j]
        errs.append(math.dist((x, y, z), (cx, cy, cz)))
    if not errs:
        return {"mean": None, "max": None, "samples": 0}
    return {"mean": sum(errs) / len(errs), "max": max(errs), "samples": len(errs)}


def failsafe(status: list[tuple[float, int, int, bool]], end: float) -> dict[str, Any]:
    """When the vehicle was first in offboard, and when it left it after the setpoints
    stopped at ``end`` (its offboard-loss failsafe taking over).

    ``status`` rows are (mission time s, nav_state, arming_state, failsafe flag).
    """
    offboard = [t for t, nav, *_ in status if nav == 14 and t >= 0]
    after = [(t, nav) for t, nav, *_ in status if t > end and nav != 14]
    return {"offboard_from_s": offboard[0] if offboard else None,
            "setpoints_stopped_at_s": end,
            "failsafe_at_s": after[0][0] if after else None,
            "left_offboard_after_stop_s": (after[0][0] - end) if after else None,
            "nav_state_after_stop": after[0][1] if after else None}


def flew_offboard(status: list[tuple[float, int, int, bool]], source: str
                  ) -> tuple[bool, str]:
    """Whether the vehicle reported itself armed (arming_state 2) in OFFBOARD (nav_state
    14), and what decided it (``source``: where the status rows came from)."""
    for t, nav, arming, *_ in status:
        if nav == 14 and arming == 2:
            return True, f"{source}: armed (arming_state 2) in OFFBOARD (nav_state 14) at " \
                         f"t = {t:.2f} s"
    if not status:
        return False, f"{source}: no vehicle status received"
    return False, f"{source}: {len(status)} status reports, none armed in OFFBOARD"


def per_second(rows: list[tuple[float, float]]) -> list[dict[str, float | int]]:
    """Latency rows (mission time sent s, ms) as one entry per whole second of mission time:
    ``{"t": second, "p50": ms, "p99": ms, "n": samples}`` (the report's percentile rule:
    a sample, never interpolated); rows before t = 0 are left out."""
    buckets: dict[int, list[float]] = {}
    for t, ms in rows:
        if t >= 0:
            buckets.setdefault(int(t), []).append(ms)
    return [{"t": sec, "p50": pct(xs, 50, rule="floor"), "p99": pct(xs, 99, rule="floor"),
             "n": len(xs)} for sec, xs in sorted(buckets.items())]


@dataclass(frozen=True, slots=True, kw_only=True)
class FlightPicture:
    """What flight.png shows (mission time in s, NED metres)."""

    cmd: Track
    flown: Track
    attacks: list[tuple[float, str]]
    """(time, kind) of every attack attempt."""
    reasons: dict[str, str]
    """Each attack kind's rejection reason (the one the gateway must give it)."""
    rejected: dict[str, int] = field(default_factory=dict)
    """The gateway's rejection counters by reason."""
    accepted: list[tuple[float, str]] = field(default_factory=list)
    """(time, message kind) of messages at the vehicle that the ground station did not
    send (an attack that got through; drawn on a row of their own)."""
    latency: dict[str, list[dict[str, float | int]]] = field(default_factory=dict)
    """Series name -> :func:`per_second` rows."""
    stopped_at: float | None = None
    failsafe_at: float | None = None
    to: str = "/fmu/in"


_REASON_MARKERS = ("o", "s", "^", "D", "v", "P", "*", "X", "<", ">")
LATENCY_SERIES = {"skyseal": "skyseal setpoints", "relay": "plain Zenoh -> rclpy relay",
                  "rclpy": "plain rclpy publisher"}
"""The latency panel's series (report keys -> labels)."""


def figure(pic: FlightPicture) -> Any:
    """The flight picture as a matplotlib Figure (the caller saves and closes it).

    Left: the path seen from above. Right, on one mission-time axis: altitude
    (commanded and flown), the attack attempts (one row per kind, the marker
    says the rejection reason) and the latency per second (p50 solid, p99
    dotted) of skyseal's setpoints and of the baselines. The moment the
    setpoints stopped and the moment the failsafe took over are vertical lines
    on each time panel. Every legend is outside its panel's data area.
    """
    # no pyplot: no global figure state, no GUI backend; drawn by Agg
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415 - lazy: keep start-up light
    from matplotlib.figure import Figure  # noqa: PLC0415 - lazy: keep start-up light

    fig = Figure(figsize=(16, 10), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.0, 1.9), height_ratios=(1.0, 1.1, 1.0))
    path = fig.add_subplot(grid[:, 0])
    alt = fig.add_subplot(grid[0, 1])
    atk = fig.add_subplot(grid[1, 1], sharex=alt)
    lat = fig.add_subplot(grid[2, 1], sharex=alt)
    fig.suptitle(f"skyseal demo: a sealed flight under attack (to {pic.to})")

    if pic.cmd:
        path.plot([c[2] for c in pic.cmd], [c[1] for c in pic.cmd], "--", label="commanded")
    if pic.flown:
        path.plot([p[2] for p in pic.flown], [p[1] for p in pic.flown], label="flown")
    path.set_xlabel("east (m)")
    path.set_ylabel("north (m)")
    path.set_title("path from above\n(attackers' setpoints aim at (666, 666): never flown)")
    path.set_aspect("equal", adjustable="box", anchor="N")  # square, at the top
    path.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)  # below the label

    if pic.cmd:
        alt.plot([c[0] for c in pic.cmd], [-c[3] for c in pic.cmd], "--", label="commanded")
    if pic.flown:
        alt.plot([p[0] for p in pic.flown], [-p[3] for p in pic.flown], label="flown")
    alt.set_ylabel("altitude (m)")
    alt.set_title("altitude")

    kinds = list(dict.fromkeys(pic.reasons)) or sorted({k for _, k in pic.attacks})
    reasons = list(dict.fromkeys(pic.reasons.get(k, "?") for k in kinds))
    marker = {r: _REASON_MARKERS[i % len(_REASON_MARKERS)] for i, r in enumerate(reasons)}
    color = {r: f"C{i % 10}" for i, r in enumerate(reasons)}
    labelled: set[str] = set()
    for row, kind in enumerate(kinds):
        ts = [t for t, k in pic.attacks if k == kind]
        reason = pic.reasons.get(kind, "?")
        label = None
        if reason not in labelled:
            labelled.add(reason)
            label = f"rejected: {reason} (gateway counted {pic.rejected.get(reason, 0)})"
        atk.plot(ts, [row] * len(ts), linestyle="none", marker=marker[reason],
                 color=color[reason], markersize=4, label=label)
    ticks = list(kinds)
    if pic.accepted:  # one more row: what reached the vehicle that nobody legitimate sent
        ticks.append(f"reached {pic.to}")
        atk.plot([t for t, _ in pic.accepted], [len(kinds)] * len(pic.accepted),
                 linestyle="none", marker="X", color="red", markersize=9,
                 label=f"not sent by the ground station, reached {pic.to}: "
                       f"{len(pic.accepted)}")
    atk.set_yticks(range(len(ticks)), ticks)
    atk.set_ylim(-0.7, max(len(ticks), 1) - 0.3)
    atk.invert_yaxis()
    atk.set_title(f"attack attempts by kind ({len(pic.attacks)}; {len(pic.accepted)} reached "
                  f"{pic.to})")

    styles = {"skyseal": "C0", "relay": "C1", "rclpy": "C2"}
    for name, rows_ in pic.latency.items():
        if not rows_:
            continue
        ts = [r["t"] + 0.5 for r in rows_]
        col = styles.get(name, "C3")
        dots = "." if len(rows_) < 3 else ""  # a line of one or two seconds is hard to see
        lat.plot(ts, [r["p50"] for r in rows_], dots + "-", color=col,
                 label=f"{LATENCY_SERIES.get(name, name)} p50")
        lat.plot(ts, [r["p99"] for r in rows_], dots + ":", color=col,
                 label=f"{LATENCY_SERIES.get(name, name)} p99")
    lat.set_ylabel("one-way latency (ms)")
    lat.set_xlabel("mission time (s)")
    lat.set_title(f"latency to {pic.to}, per second sent (ground station's stamp to arrival)")
    lat.set_ylim(bottom=0)

    for ax in (alt, atk, lat):
        if pic.stopped_at is not None:
            ax.axvline(pic.stopped_at, color="0.3", linestyle="--", linewidth=1,
                       label="setpoints stop" if ax is alt else None)
        if pic.failsafe_at is not None:
            ax.axvline(pic.failsafe_at, color="red", linewidth=1.2,
                       label="failsafe takes over" if ax is alt else None)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
                  borderaxespad=0.0)
    return fig


def plot(path: Path, pic: FlightPicture) -> None:
    """Draw :func:`figure` into a PNG at ``path``."""
    fig = figure(pic)
    fig.savefig(path, dpi=100)


def format_flight_report(r: dict[str, Any]) -> str:
    """The table printed at the end of the demo."""
    lat, trk, fs = r["latency_ms"], r["tracking_error_m"], r["failsafe"]
    added, base = r["added_latency_ms"], r["baseline_latency_ms"]
    relay = r.get("relay_latency_ms") or {"p50": None, "p99": None}
    over_rclpy = r.get("added_over_rclpy_ms") or {"p50": None, "p99": None}

    def num(v: object, fmt: str) -> str:
        return format(v, fmt) if isinstance(v, int | float) else "n/a"

    to = "/fmu/in" if r.get("face") != "mavlink" else "MAVLink"
    lines = [
        "",
        "skyseal demo: a sealed flight under attack"
        + (" (MAVLink face, signed MAVLink 2)" if to == "MAVLink" else " (ROS 2 / px4_msgs)"),
        *([f"  INTERRUPTED while {r.get('stage', '?')}: what was measured until then"]
          if r.get("interrupted") else []),
        "",
        f"  legitimate commands sent        {r['legit_sent']}",
        f"  delivered to {to:<19}{r['legit_delivered']}",
        f"  not delivered                   {r['legit_rejected']}",
        f"  attack attempts                 {r['attacks_total']}",
        f"  attacks that reached {to:<11}{r['attacks_accepted']}",
        f"  outsider links without a certificate refused by mTLS   "
        f"{r.get('outsider_links_refused', 0)} of 3",
        f"  end-to-end latency (ground -> {to}{'' if to == '/fmu/in' else ' face'})   p50 "
        f"{num(lat['p50'], '.2f')} ms   "
        f"p99 {num(lat['p99'], '.2f')} ms",
        f"  added over a plain Zenoh -> rclpy relay (setpoints, suite {r.get('suite', '?')}; "
        f"difference of percentiles)   p50 {num(added['p50'], '.2f')} ms   p99 "
        f"{num(added['p99'], '.2f')} ms",
        f"    (skyseal setpoints p50 {num(added['setpoint_p50'], '.2f')} ms, p99 "
        f"{num(added['setpoint_p99'], '.2f')} ms; plain relay, same router, p50 "
        f"{num(relay['p50'], '.2f')} ms, p99 {num(relay['p99'], '.2f')} ms)",
        f"  added over plain rclpy (no Zenoh hop; information)   p50 "
        f"{num(over_rclpy['p50'], '.2f')} ms   p99 {num(over_rclpy['p99'], '.2f')} ms   "
        f"(plain rclpy publisher p50 {num(base['p50'], '.2f')} ms, p99 "
        f"{num(base['p99'], '.2f')} ms)",
        f"  tracking error after the climb  mean {num(trk['mean'], '.2f')} m   "
        f"max {num(trk['max'], '.2f')} m",
        f"  vehicle flew offboard: {'yes' if r.get('vehicle_flew_offboard') else 'NO'} "
        f"({r.get('vehicle_flew_offboard_by', '?')})",
        f"  offboard from t = {num(fs['offboard_from_s'], '.1f')} s; setpoints stopped at "
        f"t = {num(fs.get('setpoints_stopped_at_s'), '.1f')} s, failsafe took over "
        f"{num(fs['left_offboard_after_stop_s'], '.2f')} s later",
        "",
        f"  {'attack':<22}{'attempts':>9}   expected reason",
    ]
    for kind, n in r["attack_attempts"].items():
        lines.append(f"  {kind:<22}{n:>9}   {expected_reason(kind, r.get('suite', 'ed25519'))}")
    lines.append("")
    lines.append("  rejected at the gateway, by reason:")
    for reason, n in sorted(r["rejected_at_gateway"].items()):
        lines.append(f"    {reason:<20}{n:>7}")
    lines.append("")
    lines.append(f"  report {r['out']}/report.json" + (f", plot {r['plot']}" if r.get("plot")
                                                         else ""))
    return "\n".join(lines)
