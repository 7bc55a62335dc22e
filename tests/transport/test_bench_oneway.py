"""``skyseal bench transport``'s one-way series: every candidate and stage is measured
on one clock (no timing asserted; the figures come from docs/performance.md runs)."""

from __future__ import annotations

import itertools
import math

from skyseal.lab.bench import transport as bt


def test_oneway_rows_and_stages_are_in_path_order() -> None:
    rep = bt.run(candidates=["zenoh", "ed25519", "ed25519+inline"], payloads=["text-3888B"],
                 pings={"text-3888B": 2}, ping_block=4, seconds=0.05, rounds=1,
                 recipient_rounds=0, oneway=8)
    rows = {r.candidate: r for r in rep.oneway}
    assert list(rows) == ["zenoh", *bt.FLOORS, "ed25519", "ed25519+inline"]
    assert rep.config["oneway"] == {"payload": "text-3888B", "samples": 8}
    for r in rows.values():
        assert r.samples + r.lost == 8
        assert r.samples > 0
        assert 0 < r.p50_us <= r.p99_us
        assert not math.isnan(r.b2b_p50_us)
    assert rows["zenoh"].added_p50_us == 0
    assert set(rows["zenoh"].stages) == {"put", "deliver"}
    assert set(rows["zenoh+sign"].stages) == {"seal", "put", "callback", "open", "deliver"}
    for name in ("ed25519", "ed25519+inline"):
        st = rows[name].stages
        assert set(st) == set(bt.STAGES)
        # p50s of the same samples: each stage is reached after the one before it
        p50 = [st[k][0] for k in bt.STAGES]
        assert all(0 < a <= b for a, b in itertools.pairwise(p50)), p50
        assert st["deliver"][0] == rows[name].p50_us
    table = bt.format_report(rep)
    assert "one-way latency" in table
    assert "one-way stages" in table
    names = [t[0] for t in bt.targets(rep)]
    assert sum("bare sign+verify floor" in n for n in names) == 2
    assert rep.as_dict()["oneway"][0]["candidate"] == "zenoh"
