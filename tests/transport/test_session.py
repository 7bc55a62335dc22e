"""Session queries over a real Zenoh router on 127.0.0.1 (multicast scouting off)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import pytest

from skyseal.transport import PRIORITIES, ClosedError, Reply, TransportConfigError

if TYPE_CHECKING:
    from conftest import Net


def test_query_asks_every_queryable_and_keeps_every_reply(net: Net) -> None:
    """Through a router Zenoh's default query would reach one of two queryables."""
    _router, endpoint = net.listener(mode="router")
    a = net.connector(endpoint, mode="client")
    b = net.connector(endpoint, mode="client")
    asker = net.connector(endpoint, mode="client")
    key = "@skyseal/test/answer"
    a.serve(key, lambda q: q.reply(b"from a"))
    b.serve(key, lambda q: q.reply(b"from b:" + q.payload))
    deadline = time.monotonic() + 5.0
    got: list[Reply] = []
    while len(got) < 2 and time.monotonic() < deadline:
        got = asker.query(key, payload=b"?", timeout=0.5)
    assert sorted((r.keyexpr, r.payload) for r in got) == [(key, b"from a"), (key, b"from b:?")]
    # the streaming form gives the same replies, as they come
    assert sorted(r.payload for r in asker.replies(key, payload=b"!", timeout=0.5)) == [
        b"from a", b"from b:!"]


def test_replies_of_a_closed_session_raise(net: Net) -> None:
    s, _endpoint = net.listener()
    s.close()
    with pytest.raises(ClosedError):
        next(s.replies("@skyseal/test/x"))
    with pytest.raises(ClosedError):
        s.query("@skyseal/test/x")


def _sample_qos(net: Net, **publisher_kw: object) -> tuple[object, bool]:
    """Publish once through ``Session.publisher(**publisher_kw)``; the (priority, express)
    a plain Zenoh subscriber on the other session sees on the sample."""
    import zenoh  # noqa: PLC0415 - only to read the sample's QoS, which Session hides

    a, endpoint = net.listener()
    raw = zenoh.open(net.connector(endpoint).config.to_zenoh())
    got: list[tuple[object, bool]] = []
    sub = raw.declare_subscriber("demo/qos", lambda s: got.append((s.priority, s.express)))
    try:
        pub = a.publisher("demo/qos", **publisher_kw)  # type: ignore[arg-type]  # test-only pass-through
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            pub.put(b"x")
            time.sleep(0.02)
        pub.close()
        assert got, "nothing arrived"
        return got[0]
    finally:
        sub.undeclare()
        raw.close()


def test_publisher_priority_and_express_reach_the_sample(net: Net) -> None:
    import zenoh  # noqa: PLC0415 - imported where the test needs it

    assert _sample_qos(net, priority="real_time") == (zenoh.Priority.REAL_TIME, True)
    assert _sample_qos(net) == (zenoh.Priority.DATA, True)  # Zenoh's default priority
    assert _sample_qos(net, priority="background", express=False) == (
        zenoh.Priority.BACKGROUND, False)


def test_unknown_priorities_are_refused(net: Net) -> None:
    s, _endpoint = net.listener()
    for bad in ("urgent", 1, None):
        with pytest.raises(TransportConfigError, match="priority must be one of"):
            s.publisher("demo/x", priority=bad)  # type: ignore[arg-type]  # wrong on purpose
    with pytest.raises(TransportConfigError, match="express"):
        s.publisher("demo/x", express="yes")  # type: ignore[arg-type]  # wrong on purpose
    assert PRIORITIES[0] == "real_time"
