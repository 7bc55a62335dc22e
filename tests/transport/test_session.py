"""Session queries over a real Zenoh router on 127.0.0.1 (multicast scouting off)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import pytest

from skyseal.transport import ClosedError, Reply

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
