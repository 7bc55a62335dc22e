"""``skyseal bench lossy``: a secure 50 Hz stream over an impaired wireless hop.

A ground station (``gcs1``, a client) reaches a router through
:func:`skyseal.lab.proxy_for` (seeded loss, delay, jitter, reorder,
duplication: :meth:`Impairment.lossy_link` by default, both directions); the
drone's node (``uav1``) is on the router's loopback side. For each link
(``udp``, ``tcp``, ``quic``: QUIC with the mutual-TLS configuration ``skyseal
keys zenoh-config`` generates), publisher mode (``drop`` under congestion, or
``block``) and seed, a numbered 50 Hz stream runs for ``seconds`` with the
content key rotated every ``rotate`` seconds. Reported per run: the share
delivered, every rejection by reason (the goal: none, in particular no
``unknown_key`` after a rotation and no ``stale``), latency (arrival minus the
envelope's timestamp, one clock), the samples held for a key and the key
queries sent, and what the proxy dropped.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from skyseal.lab._fleet import write_config
from skyseal.lab._impair import Impairment, proxy_for
from skyseal.lab._net import free_port
from skyseal.lab._stats import pct

__all__ = ["LINKS", "Collected", "LossyOptions", "format_lossy", "mark", "run_lossy", "stream",
           "wireless"]

LINKS: Final = ("udp", "tcp", "quic")
KE: Final = "fleet/uav1/cmd/trajectory_setpoint"
RATE_HZ: Final = 50
_GRANTS: Final = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["fleet/*/telemetry/**", "@skyseal/alerts/*"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**", "@skyseal/alerts/${name}"]
subscribe = ["fleet/${name}/cmd/**"]
"""


@dataclass
class LossyOptions:
    """Options of one run.

    Attributes:
        links: which links, in order.
        modes: publisher modes (``drop``, ``block``).
        seeds: impairment seeds (one run per link, mode and seed).
        seconds: length of each stream.
        rotate: seconds between content-key rotations.
        max_age: the receiver's ``max_age`` (size it above the link's worst delay).
        progress: one line per run.
    """

    links: Sequence[str] = LINKS
    modes: Sequence[str] = ("drop", "block")
    seeds: Sequence[int] = (1, 2, 3)
    seconds: float = 10.0
    rotate: float = 2.0
    max_age: float = 2.0
    progress: Callable[[str], None] = field(default=lambda m: print(m, file=sys.stderr))


@dataclass
class Link:
    """The two nodes of a :func:`wireless` hop and the proxy between them."""

    gcs: Any  # SecureNode
    uav: Any  # SecureNode
    proxy: Any  # UdpImpairment | TcpImpairment


@contextlib.contextmanager
def wireless(fleet: Any, gcs: Any, uav: Any, proto: str, out: Path, *, max_age: float,
             impairment: Impairment | None = None) -> Iterator[Link]:
    """``gcs`` ─(``proto``, through the proxy)─► router ◄─(tcp loopback)─ ``uav``.

    Args:
        fleet: an in-memory :class:`skyseal.keyring.Fleet` that certified both.
        gcs: the ground station's identity; ``uav``: the drone's.
        proto: ``udp``, ``tcp`` or ``quic`` (mutual TLS, generated configs in ``out``).
        out: where generated configurations go.
        max_age: both nodes' ``max_age_seconds``.
        impairment: the proxy's impairment to start with (default: none).
    """
    from skyseal.crypto import Family  # noqa: PLC0415 - heavy import, on first use
    from skyseal.keyring import Authority, LinkNode, parse_grants, write_zenoh_configs  # noqa: PLC0415 - heavy import, on first use
    from skyseal.transport import NodeOptions, Router, SecureNode, Session, SessionConfig  # noqa: PLC0415 - heavy import, on first use

    # both ends share this host's clock: no sender runs ahead, no restart to guard
    options = NodeOptions(static_trust=True, max_age_seconds=max_age, metrics_period=0,
                          start_guard=False)
    with contextlib.ExitStack() as stack:
        wire_port, local = free_port(udp=proto in ("udp", "quic")), free_port()
        proxy = stack.enter_context(proxy_for(proto, wire_port, impairment))
        if proto == "quic":
            # the generated QUIC + mTLS configuration: the router listens on quic/ (the
            # wireless hop) and on loopback tcp for the drone; the ground station's
            # node config connects to the proxy in front of the quic/ listener
            zdir = out / "zenoh"
            write_zenoh_configs(Authority.create(family=Family.P256), out=zdir,
                                router_listen=[f"quic/127.0.0.1:{wire_port}"],
                                router_connect=[proxy.endpoint()],
                                nodes=[LinkNode(gcs.name, "gcs"), LinkNode(uav.name, "uav")],
                                grants=parse_grants(_GRANTS), default_deny=False)
            doc = json.loads((zdir / "router.json5").read_text().split("\n", 1)[1])
            doc["listen"]["endpoints"].append(f"tcp/127.0.0.1:{local}")
            doc["access_control"]["enabled"] = False  # the loopback link has no certificate
            write_config(zdir / "router-bench.json5", json.dumps(doc))
            stack.enter_context(Router.from_file(zdir / "router-bench.json5"))
            gcs_config = SessionConfig.from_file(zdir / f"{gcs.name}.toml")
        else:
            stack.enter_context(Router.from_config(SessionConfig(
                mode="router", listen=(f"{proto}/127.0.0.1:{wire_port}",
                                       f"tcp/127.0.0.1:{local}"))))
            gcs_config = SessionConfig(mode="client", connect=(proxy.endpoint(),))
        gcs_session = stack.enter_context(Session(gcs_config))
        uav_session = stack.enter_context(Session(SessionConfig(
            mode="client", connect=(f"tcp/127.0.0.1:{local}",))))
        uav_node = stack.enter_context(SecureNode(uav_session, uav, fleet.trust,
                                                  fleet.authorizer, policies=fleet.policies,
                                                  options=options))
        gcs_node = stack.enter_context(SecureNode(gcs_session, gcs, fleet.trust,
                                                  fleet.authorizer, policies=fleet.policies,
                                                  options=options))
        yield Link(gcs=gcs_node, uav=uav_node, proxy=proxy)


class Collected:
    """A subscription handler keeping every payload, and the stream's latencies (ms)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.payloads: list[bytes] = []
        self.latency_ms: list[float] = []

    def __call__(self, m: Any) -> None:
        now = time.time()
        with self.lock:
            self.payloads.append(m.payload)
            if m.payload.startswith(b"sp"):
                self.latency_ms.append((now - m.timestamp_us / 1e6) * 1000)

    def has(self, payload: bytes) -> bool:
        with self.lock:
            return payload in self.payloads

    def stream(self) -> list[bytes]:
        with self.lock:
            return [p for p in self.payloads if p.startswith(b"sp")]


def _until(predicate: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def mark(pub: Any, got: Collected, marker: bytes, timeout: float) -> bool:
    """Put ``marker`` until ``got`` has it (declarations propagate asynchronously, and a
    lossy link may eat some); whether it arrived within ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while not got.has(marker) and time.monotonic() < end:
        pub.put(marker)
        _until(lambda: got.has(marker), 0.2)
    return got.has(marker)


def _mark(pub: Any, got: Collected, marker: bytes, timeout: float) -> None:
    if not mark(pub, got, marker, timeout):
        raise RuntimeError(f"the link never delivered {marker!r} within {timeout:.0f} s")


def stream(pub: Any, seconds: float) -> int:
    """``seconds`` of 50 Hz setpoints ``sp00000``, ``sp00001``, ...; how many were put."""
    n = int(seconds * RATE_HZ)
    start = time.monotonic()
    for i in range(n):
        pub.put(b"sp%05d" % i)
        delay = start + (i + 1) / RATE_HZ - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return n


def _one(fleet: Any, gcs: Any, uav: Any, *, proto: str, mode: str, seed: int,
         opts: LossyOptions, out: Path) -> dict[str, Any]:
    with wireless(fleet, gcs, uav, proto, out, max_age=opts.max_age) as link:
        got = Collected()
        link.uav.subscriber("fleet/uav1/cmd/**", got)
        pub = link.gcs.publisher(KE, rotate_after_seconds=opts.rotate, block=mode == "block")
        _mark(pub, got, b"warm", 15.0)  # declarations propagate asynchronously
        before = link.uav.metrics.snapshot()
        link.proxy.set_impairment(Impairment.lossy_link(seed=seed))
        n = stream(pub, opts.seconds)
        stats = link.proxy.stats()
        link.proxy.set_impairment(Impairment())  # a clean link to drain
        _mark(pub, got, b"end", 20.0)
        time.sleep(0.3)  # the proxy's reorder hold-back and key holds settle
        after = link.uav.metrics.snapshot()
    delivered = got.stream()
    rejected = {k: v - before["rejected"].get(k, 0) for k, v in after["rejected"].items()
                if v - before["rejected"].get(k, 0)}
    return {"link": proto, "publisher": mode, "seed": seed, "sent": n,
            "delivered": len(delivered), "duplicates": len(delivered) - len(set(delivered)),
            "delivery_pct": 100.0 * len(set(delivered)) / n if n else 0.0,
            "rejected": rejected,
            "unwraps": after["unwraps"] - before["unwraps"],
            "held": after["held"] - before["held"],
            "key_queries": after["key_queries"] - before["key_queries"],
            "proxy_dropped_loss": stats.upstream.dropped_loss,
            "p50_ms": pct(got.latency_ms, 50), "p99_ms": pct(got.latency_ms, 99),
            "max_ms": max(got.latency_ms) if got.latency_ms else float("nan")}


def run_lossy(opts: LossyOptions, out: Path | None = None) -> dict[str, Any]:
    """Run the series; returns the report."""
    from skyseal.keyring import Fleet  # noqa: PLC0415 - heavy import, on first use

    bad = [x for x in opts.links if x not in LINKS] + \
        [m for m in opts.modes if m not in ("drop", "block")]
    if bad:
        raise ValueError(f"unknown link or publisher mode {bad[0]!r} "
                         f"(links: {', '.join(LINKS)}; modes: drop, block)")
    root = out or Path(tempfile.mkdtemp(prefix="skyseal-lossy-"))
    fleet = Fleet.create()
    gcs = fleet.enroll("gcs1", role="gcs")
    uav = fleet.enroll("uav1", role="uav")
    fleet.set_policy(_GRANTS)
    report: dict[str, Any] = {"bench": "lossy", "load_avg_start": os.getloadavg()[0],
                              "impairment": "Impairment.lossy_link: 20 % loss, 50 ± 20 ms, "
                                            "5 % reorder, 1 % duplicates, both directions",
                              "seconds": opts.seconds, "rotate_s": opts.rotate,
                              "max_age_s": opts.max_age, "runs": []}
    for proto in opts.links:
        for mode in opts.modes:
            for seed in opts.seeds:
                run_dir = root / f"{proto}-{mode}-{seed}"
                run_dir.mkdir(parents=True, exist_ok=True)
                row = _one(fleet, gcs, uav, proto=proto, mode=mode, seed=seed, opts=opts,
                           out=run_dir)
                report["runs"].append(row)
                opts.progress(f"lossy: {proto:<4} {mode:<5} seed {seed}: delivered "
                              f"{row['delivery_pct']:5.1f} %, rejected "
                              f"{row['rejected'] or 'none'}, p99 {row['p99_ms']:.0f} ms")
    report["load_avg_end"] = os.getloadavg()[0]
    return report


def format_lossy(report: dict[str, Any]) -> str:
    """The table printed at the end of the series."""
    lines = ["", f"skyseal bench lossy: 50 Hz, {report['seconds']:.0f} s per run, key rotated "
             f"every {report['rotate_s']:.0f} s, max_age {report['max_age_s']:.0f} s "
             f"(load {report['load_avg_start']:.2f} -> {report['load_avg_end']:.2f})",
             f"  {report['impairment']}", "",
             f"  {'link':<6}{'publisher':<10}{'seed':>5}{'delivered':>11}{'rejected':>22}"
             f"{'held':>6}{'queries':>8}{'p50/p99/max ms':>20}"]
    for r in report["runs"]:
        rej = ", ".join(f"{k} {v}" for k, v in r["rejected"].items()) or "none"
        lat = f"{r['p50_ms']:.0f}/{r['p99_ms']:.0f}/{r['max_ms']:.0f}"
        lines.append(f"  {r['link']:<6}{r['publisher']:<10}{r['seed']:>5}"
                     f"{r['delivery_pct']:>10.1f}%{rej:>22}{r['held']:>6}"
                     f"{r['key_queries']:>8}{lat:>20}")
    false = [r for r in report["runs"] if set(r["rejected"]) - {"late"}]
    lines += ["", "  false rejects (anything but late): "
              + ("none" if not false else f"{len(false)} run(s)")]
    return "\n".join(lines)
