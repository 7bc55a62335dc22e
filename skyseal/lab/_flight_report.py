"""The flight demo's evaluation: what reached the vehicle, how it flew, and the plot.

Pure functions over what :mod:`skyseal.lab._flight` recorded (mission time in
seconds, NED metres), and :func:`format_flight_report`, the table ``skyseal demo``
prints from the JSON report.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from skyseal.lab._attacks import expected_reason

__all__ = ["failsafe", "format_flight_report", "plot", "rejections", "tracking"]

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


def failsafe(status: list[tuple[float, int, int]], end: float) -> dict[str, Any]:
    """When the vehicle was first in offboard, and how soon it left it after ``end``."""
    offboard = [t for t, nav, _ in status if nav == 14 and t >= 0]
    after = [(t, nav) for t, nav, _ in status if t > end and nav != 14]
    return {"offboard_from_s": offboard[0] if offboard else None,
            "left_offboard_after_stop_s": (after[0][0] - end) if after else None,
            "nav_state_after_stop": after[0][1] if after else None}


def plot(path: Path, cmd: Track, flown: Track, attacks: list[tuple[float, str]]) -> None:
    """Path and altitude, commanded and flown, with the attack attempts; PNG at ``path``."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    if cmd:
        ax1.plot([c[2] for c in cmd], [c[1] for c in cmd], "--", label="commanded")
    if flown:
        ax1.plot([p[2] for p in flown], [p[1] for p in flown], label="flown")
    ax1.set_xlabel("east (m)")
    ax1.set_ylabel("north (m)")
    ax1.set_title("path (attacker setpoints aimed at (666, 666): never flown)")
    ax1.axis("equal")
    ax1.legend()
    if flown:
        ax2.plot([p[0] for p in flown], [-p[3] for p in flown], label="altitude flown (m)")
    if cmd:
        ax2.plot([c[0] for c in cmd], [-c[3] for c in cmd], "--", label="altitude commanded")
    kinds = sorted({k for _, k in attacks})
    for n, kind in enumerate(kinds):
        ts = [t for t, k in attacks if k == kind]
        ax2.plot(ts, [-1.0 - 0.4 * n] * len(ts), "x", markersize=3, label=f"attack: {kind}")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("altitude (m); attack attempts plotted below 0")
    ax2.set_title("altitude and attack attempts (all rejected)")
    ax2.legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
        "",
        f"  legitimate commands sent        {r['legit_sent']}",
        f"  delivered to {to:<19}{r['legit_delivered']}",
        f"  not delivered                   {r['legit_rejected']}",
        f"  attack attempts                 {r['attacks_total']}",
        f"  attacks that reached {to:<11}{r['attacks_accepted']}",
        f"  outsider links without a certificate refused by mTLS   "
        f"{r.get('outsider_links_refused', 0)} of 3",
        f"  end-to-end latency (ground -> {to})   p50 {num(lat['p50'], '.2f')} ms   "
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
        f"  offboard from t = {num(fs['offboard_from_s'], '.1f')} s; after the setpoints "
        f"stopped, left offboard in {num(fs['left_offboard_after_stop_s'], '.2f')} s"
        if to != "MAVLink" else
        f"  vehicle flew offboard: {'yes' if r.get('vehicle_flew_offboard') else 'NO'} "
        f"(its status lines: {r.get('vehicle_log')})",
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
