"""``skyseal bench ingress``: the floor of each receive stage a flood goes through, per sample.

A flood is a race between what one sample costs the attacker and what it costs
the receiver; whichever side is cheaper per sample decides where a queue
forms (``skyseal bench flood`` shows it forming ahead of the gateway's Zenoh
callback). This bench measures the per-sample CPU of each side, same run:

- **put**: one Python process putting 200-byte samples as fast as it can
  through zenoh-python (``congestion_control=BLOCK``, so nothing is dropped)
  to a router in the same child process: what an attacker's sample costs it;
- **callback (indirect)**: the receiving process's CPU per sample for a Zenoh
  client session whose Python callback does nothing (zenoh-python's default:
  Zenoh's thread queues the sample for a Python thread);
- **callback (direct)**: the same with ``Callback(indirect=False)`` (Zenoh's
  thread takes the GIL for each sample);
- **callback + copy**: the indirect callback reading the key and copying the
  payload out (what ``Session.subscribe`` does before skyseal sees it);
- **skyseal, per kind**: :meth:`SecureNode._on_sample` (ingress filter, queue or
  inline open, counting) for each junk kind of :mod:`skyseal.lab._junk`, and
  for a genuine setpoint, called in a loop on this thread (no network), on an
  inline subscription with no inline budget (``inline_rate`` unbounded), so
  ``genuine`` and ``seq_jump`` are the full cost of opening a verified
  stream's sample on the callback thread.

Every figure is CPU µs per sample (user + system of the process, or of this
thread for the skyseal rows), medians of ``rounds``.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

from skyseal.lab._net import free_port
from skyseal.lab._stats import median

__all__ = ["IngressOptions", "format_ingress", "run_ingress"]

_KE: Final = "fleet/uav1/cmd/trajectory_setpoint"
_JUNK_KINDS: Final = ("garbage", "uncertified", "random_ids", "bad_signature", "replay",
                      "seq_jump")
_GRANTS: Final = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**", "@skyseal/alerts/${name}"]
[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]
publish = ["@skyseal/alerts/${name}"]
"""


@dataclass
class IngressOptions:
    """Options of one run.

    Attributes:
        samples: samples per Zenoh round.
        calls: calls per skyseal round and kind.
        rounds: rounds of each (medians reported).
        progress: one line per step.
    """

    samples: int = 50_000
    calls: int = 5_000
    rounds: int = 3
    progress: Callable[[str], None] = field(default=lambda m: print(m, file=sys.stderr))


def _cfg(mode: str, **kw: object) -> Any:
    import zenoh  # noqa: PLC0415 - heavy import, on first use

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    for k, v in kw.items():
        c.insert_json5(k, json.dumps(v))
    return c


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _putter(endpoint: str, n: int) -> None:
    """The child: a router on ``endpoint`` and a publisher in one process; prints JSON."""
    import zenoh  # noqa: PLC0415 - heavy import, on first use

    router: Any = zenoh.open(_cfg("router", **{"listen/endpoints": [endpoint]}))
    pub_s: Any = zenoh.open(_cfg("client", **{"connect/endpoints": [endpoint]}))
    pub = pub_s.declare_publisher(_KE, congestion_control=zenoh.CongestionControl.BLOCK)
    pool = [os.urandom(200) for _ in range(64)]
    print("ready", flush=True)
    sys.stdin.readline()  # the subscriber is up
    time.sleep(0.3)
    t0, c0 = time.perf_counter(), time.thread_time()
    for i in range(n):
        pub.put(pool[i & 63])
    wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    print(json.dumps({"rate": n / wall, "put_us": 1e6 * cpu / n}), flush=True)
    sys.stdin.readline()
    pub_s.close()
    router.close()


def _zenoh_round(n: int, *, direct: bool, copy: bool) -> dict[str, float]:
    import zenoh  # noqa: PLC0415 - heavy import, on first use

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    child = subprocess.Popen([sys.executable, "-m", "skyseal.lab.bench.ingress", "--put",  # noqa: S603 - our own module
                              endpoint, str(n)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    assert child.stdin is not None
    assert child.stdout is not None
    try:
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError("the putter did not start")
        got = [0]

        def noop(sample: Any) -> None:
            got[0] += 1

        def copying(sample: Any) -> None:
            payload = sample.payload
            if len(payload) >= 0:
                str(sample.key_expr)
                payload.to_bytes()
            got[0] += 1

        cb: Any = copying if copy else noop
        if direct:
            cb = zenoh.handlers.Callback(cb, indirect=False)
        with zenoh.open(_cfg("client", **{"connect/endpoints": [endpoint]})) as s:
            sub: Any = s.declare_subscriber(_KE, cb)
            time.sleep(0.5)
            c0 = _cpu()
            child.stdin.write("go\n")
            child.stdin.flush()
            put = json.loads(child.stdout.readline())
            deadline = time.monotonic() + 30.0
            while got[0] < n and time.monotonic() < deadline:
                time.sleep(0.01)
            cpu = _cpu() - c0
            sub.undeclare()
        child.stdin.write("done\n")
        child.stdin.flush()
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(5)
    return {"received": got[0], "cb_us": 1e6 * cpu / max(1, got[0]), **put}


def _skyseal_rows(opts: IngressOptions) -> dict[str, float]:
    """µs of this thread per ``SecureNode._on_sample`` call, per junk kind and genuine."""
    from skyseal.crypto import Sender  # noqa: PLC0415 - heavy import, on first use
    from skyseal.keyring import Fleet  # noqa: PLC0415 - heavy import, on first use
    from skyseal.lab._junk import junk_source  # noqa: PLC0415 - heavy import, on first use
    from skyseal.lab._net import on_free_port  # noqa: PLC0415 - heavy import, on first use
    from skyseal.transport import NodeOptions, SecureNode, Session, SessionConfig  # noqa: PLC0415 - heavy import, on first use

    fleet = Fleet.create()
    gcs = fleet.enroll("gcs1", role="gcs")
    uav = fleet.enroll("uav1", role="uav")
    gcs2 = fleet.enroll("gcs2", role="gcs")
    fleet.set_policy(_GRANTS)
    session, _ = on_free_port(lambda ep: Session(SessionConfig(
        mode="peer", listen=(ep,), zenoh={"scouting/delay": 0})))
    out: dict[str, list[float]] = {}
    try:
        node = SecureNode(session, uav, fleet.trust, fleet.authorizer,
                          # no inline budget: the genuine and seq_jump rows are the cost of
                          # opening on the callback thread (with the default budget, a stream
                          # past 200/s only queues there: docs/transport.md §4)
                          options=NodeOptions(metrics_period=0, static_trust=True,
                                              inline_rate=1e9))
        try:
            sub = node.subscriber(_KE, handler=lambda m: None, inline=True)
            # the bench drives the node's Zenoh callback itself, with no network
            st = sub._st
            feed = node._on_sample

            def clock() -> int:
                return time.time_ns() // 1000

            peer = fleet.trust.peer(uav.sender_id)
            assert peer is not None
            assert peer.encryption_key is not None
            key = peer.encryption_key
            payload = bytes(64)
            legit = Sender(gcs.signing_key, clock=clock, recipients=[key])
            caps = [legit.seal(payload, keyexpr=_KE, content_type="raw") for _ in range(64)]
            feed(st, _KE, caps[0])  # the stream has verified: replays meet its window
            sources: dict[str, Callable[[], bytes]] = {}
            for kind in _JUNK_KINDS:
                src = junk_source(kind, keyexpr=_KE, content_type="raw", payload=payload,
                                  recipient=key, clock=clock, known_sender_id=gcs.sender_id,
                                  insider=gcs2.signing_key, captures=lambda: caps)
                sources[kind] = lambda src=src: src.next(clock())  # type: ignore[misc]  # a default binds each loop's source
            sources["genuine"] = lambda: legit.seal(payload, keyexpr=_KE, content_type="raw")
            for _ in range(opts.rounds):
                for kind, make in sources.items():
                    data = [make() for _ in range(min(opts.calls, 2000))]
                    reps = max(1, opts.calls // len(data))
                    c0 = time.thread_time()
                    for _ in range(reps):
                        for d in data:
                            feed(st, _KE, d)
                    out.setdefault(kind, []).append(
                        1e6 * (time.thread_time() - c0) / (reps * len(data)))
        finally:
            node.close()
    finally:
        session.close()
    return {k: median(v) for k, v in out.items()}


def run_ingress(opts: IngressOptions) -> dict[str, Any]:
    """Run the bench; returns the report."""
    say = opts.progress
    report: dict[str, Any] = {"bench": "ingress", "load_avg_start": os.getloadavg()[0],
                              "samples": opts.samples, "rounds": opts.rounds}
    zenoh_rows: dict[str, list[dict[str, float]]] = {}
    for _ in range(opts.rounds):
        for name, direct, copy in (("indirect", False, False), ("direct", True, False),
                                   ("indirect + copy", False, True)):
            say(f"ingress: zenoh callback {name}")
            zenoh_rows.setdefault(name, []).append(
                _zenoh_round(opts.samples, direct=direct, copy=copy))
    report["zenoh"] = {name: {k: median([r[k] for r in rows]) for k in rows[0]}
                       for name, rows in zenoh_rows.items()}
    say("ingress: skyseal's receive path per kind")
    report["skyseal_us"] = _skyseal_rows(opts)
    report["load_avg_end"] = os.getloadavg()[0]
    return report


def format_ingress(report: dict[str, Any]) -> str:
    """The tables printed at the end of the bench."""
    z = report["zenoh"]
    put_us = median([row["put_us"] for row in z.values()])
    rate = median([row["rate"] for row in z.values()])
    lines = ["", "skyseal bench ingress: CPU µs per sample, medians of "
             f"{report['rounds']} rounds (load {report['load_avg_start']:.2f} -> "
             f"{report['load_avg_end']:.2f})", "",
             f"  attacker: one Python process's put          {put_us:7.1f} µs  "
             f"({rate:,.0f} samples/s)",
             "  receiver: zenoh-python's Python callback"]
    for name, row in z.items():
        lines.append(f"    {name:<20}                      {row['cb_us']:7.1f} µs  "
                     f"({row['received']:.0f} of {report['samples']} received)")
    lines.append("  receiver: skyseal's receive path (SecureNode's Zenoh callback, per kind)")
    for kind, us in report["skyseal_us"].items():
        lines.append(f"    {kind:<20}                      {us:7.1f} µs")
    return "\n".join(lines)


if __name__ == "__main__":  # the putter child: python -m skyseal.lab.bench.ingress --put EP N
    if len(sys.argv) == 4 and sys.argv[1] == "--put":
        _putter(sys.argv[2], int(sys.argv[3]))
    else:
        raise SystemExit("usage: python -m skyseal.lab.bench.ingress --put ENDPOINT N")
