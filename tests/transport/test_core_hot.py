"""The receive core's one-frame path for a verified stream on an inline route
(``ReceiveCore._hot``), of a stream-authenticated suite and of a per-message-signed one,
against the general path it shortcuts.

Each case runs one random history twice over fresh, identical rigs (the same
envelopes, the same clocks): once as the core is, once with ``_hot`` made to decline
every sample, so that :meth:`ReceiveCore.feed` takes its general path. Every action
and every counter must come out the same. The histories mix genuine samples,
replays, tampered copies, rotations (a new KEY envelope), DATA under a key not
announced yet (held), a second subscription on the same key (fan-out), worker steps,
a revocation and a policy change, the cases where the shortcut must step aside.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skyseal.crypto import Opened, Reason, Receiver, Sender, Suite, suite_by_name
from skyseal.keyring import Fleet
from skyseal.transport import Metrics
from skyseal.transport._core import Action, AskKey, AskSender, Deliver, ReceiveCore, Reject, Route

KE = "fleet/uav1/cmd/setpoint"
STREAM = suite_by_name("ed25519-stream")
SIGNED = suite_by_name("ed25519")
GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]

[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]
"""
NARROW = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/land"]

[[grant]]
role = "uav"
subscribe = ["fleet/${name}/cmd/**"]
"""


class Wall:
    """µs since the epoch, moved only by the history."""

    def __init__(self, us: int) -> None:
        self.us = us

    def __call__(self) -> int:
        return self.us


@dataclass
class World:
    """One fleet, one sender and one core over uav1's receiver."""

    fleet: Fleet
    wall: Wall
    sender: Sender
    core: ReceiveCore
    metrics: Metrics
    inline: int
    now: float = 1000.0


def world(t0: int, suite: Suite = STREAM) -> World:
    fleet = Fleet.create(name="hot-test")
    gcs = fleet.enroll("gcs1", role="gcs")
    uav = fleet.enroll("uav1", role="uav")
    fleet.set_policy(GRANTS)
    wall = Wall(t0)
    receiver = Receiver(trust=fleet.trust, authorize=fleet.authorizer, clock=wall,
                        started_at_us=wall(), decryption_key=uav.decryption_key,
                        suites=("ed25519", "ed25519-stream"))
    metrics = Metrics()
    core = ReceiveCore(receiver, fleet.trust, metrics=metrics, hold_seconds=1.0,
                       key_query_interval=0.25, fanout_seconds=2.5, look_up_senders=False,
                       now=1000.0, inline_rate=20.0)  # a burst of 5: some histories exceed it
    route = Route(id=1, keyexpr=KE, content_type=None, suites=(suite,), queue_size=64,
                  inline=True)
    core.add(route)
    sender = Sender(gcs.signing_key, suite=suite, clock=wall,
                    recipients=[uav.decryption_key.public()])
    return World(fleet, wall, sender, core, metrics, route.id)


def summary(actions: list[Action]) -> list[tuple[object, ...]]:
    out: list[tuple[object, ...]] = []
    for a in actions:
        if isinstance(a, Deliver):
            o: Opened = a.opened
            out.append(("deliver", a.sub, o.payload[:8], len(o.payload), o.seq))
        elif isinstance(a, Reject):
            out.append(("reject", a.sub, a.reason))
        elif isinstance(a, AskKey | AskSender):
            out.append((type(a).__name__,))
        else:  # pragma: no cover - the four actions are all there are
            raise TypeError(a)
    return out


STEPS = st.lists(st.sampled_from([
    "data", "data", "data", "data", "big", "big", "replay", "tamper", "rotate", "unannounced",
    "step", "wait", "second_sub", "drop_second_sub", "revoke", "narrow_policy", "junk",
    "keyless", "magic",
]), min_size=1, max_size=40)


def run(steps: list[str], t0: int, *, hot: bool, monkeypatch: pytest.MonkeyPatch,
        suite: Suite = STREAM) -> tuple[list[tuple[object, ...]], dict[str, object]]:
    with monkeypatch.context() as m:
        if not hot:
            m.setattr(ReceiveCore, "_hot", lambda *args, **kw: None)
        w = world(t0, suite)
        log: list[tuple[object, ...]] = []
        sent: list[bytes] = []
        second: int | None = None

        def feed(data: bytes, sub: int | None = None) -> None:
            w.now += 0.001
            w.wall.us += 1000
            subs = ([w.inline] if second is None else [w.inline, second]) \
                if sub is None else [sub]
            log.extend(("feed", s, *summary(w.core.feed(s, KE, data, w.now))) for s in subs)

        def announce(first: bool) -> None:
            key = w.sender.announce(keyexpr=KE, first=first)
            if key is not None:
                feed(key)

        def drain() -> None:
            while (got := w.core.step(w.now)) is not None:
                log.append(("step", *summary(got)))
                w.core.done()

        actions: dict[str, Callable[[], None]] = {}

        def data(size: int = 0) -> None:
            announce(True)
            env = w.sender.seal(b"sp%d" % len(sent) + bytes(size), keyexpr=KE)
            sent.append(env)
            feed(env)
            announce(False)

        def unannounced() -> None:
            w.sender.rotate()
            env = w.sender.seal(b"early", keyexpr=KE)  # its KEY envelope not put yet
            feed(env)
            announce(True)

        def keyless() -> None:  # a new key whose envelopes carry no key block (held)
            w.sender.rotate()
            env = w.sender.seal(b"keyless", keyexpr=KE, include_key=False)
            sent.append(env)
            feed(env)

        def second_sub() -> None:
            nonlocal second
            if second is None:
                route = Route(id=2, keyexpr="fleet/uav1/cmd/**", content_type=None,
                              suites=(suite,), queue_size=64, inline=True)
                w.core.add(route)
                second = route.id

        def drop_second_sub() -> None:
            nonlocal second
            if second is not None:
                w.core.remove(second)
                second = None

        def wait() -> None:  # the inline budget refills (and samples age)
            w.now += 0.1
            w.wall.us += 100_000

        actions.update(
            data=data,
            # 96 KiB: 1.5 tokens of the inline budget (a setpoint's cost is 1/400 of one)
            big=lambda: data(96 * 1024),
            wait=wait,
            replay=lambda: feed(sent[-1]) if sent else None,
            tamper=lambda: feed(sent[-1][:-1] + bytes([sent[-1][-1] ^ 1])) if sent else None,
            rotate=w.sender.rotate,
            unannounced=unannounced,
            step=drain,
            second_sub=second_sub,
            drop_second_sub=drop_second_sub,
            revoke=lambda: w.fleet.revoke("gcs1"),
            narrow_policy=lambda: w.fleet.set_policy(NARROW),
            junk=lambda: feed(sent[-1][:70] + b"\x00" * 8) if sent else None,
            keyless=keyless,
            magic=lambda: feed(b"SKSM" + sent[-1][4:]) if sent else None,
            first_again=lambda: feed(sent[0]) if sent else None,
        )
        for step in ["data", "step", *steps]:  # a verified stream first: the shortcut's case
            actions[step]()
        drain()
        return log, w.metrics.snapshot()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(steps=STEPS)
def test_the_one_frame_path_gives_what_the_general_path_gives(
        steps: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    t0 = time.time_ns() // 1000 + 1_000_000
    for suite in (STREAM, SIGNED):
        fast = run(steps, t0, hot=True, monkeypatch=monkeypatch, suite=suite)
        slow = run(steps, t0, hot=False, monkeypatch=monkeypatch, suite=suite)
        assert fast == slow, suite.name


@pytest.mark.parametrize("suite", [STREAM, SIGNED], ids=lambda s: s.name)
def test_the_one_frame_path_is_the_one_taken_for_a_verified_stream(
        monkeypatch: pytest.MonkeyPatch, suite: Suite) -> None:
    """The comparison above would pass with a shortcut that never applies: the common
    case, a verified stream's next sample, goes through it (and nothing else is run)."""
    w = world(time.time_ns() // 1000 + 1_000_000, suite)
    taken: list[bool] = []
    real = ReceiveCore._hot

    def spy(self: ReceiveCore, *args: object, **kw: object) -> list[Action] | None:
        got = real(self, *args, **kw)  # type: ignore[arg-type]  # the spy passes them through
        taken.append(got is not None)
        return got

    monkeypatch.setattr(ReceiveCore, "_hot", spy)
    general: list[bool] = []
    real_precheck = Receiver.precheck

    def counting(self: Receiver, *args: object, **kw: object) -> object:
        general.append(True)
        return real_precheck(self, *args, **kw)  # type: ignore[arg-type]  # passed through

    monkeypatch.setattr(Receiver, "precheck", counting)
    for i in range(5):
        key = w.sender.announce(keyexpr=KE, first=True)
        w.wall.us += 1000
        w.now += 0.001
        if key is not None:
            w.core.feed(w.inline, KE, key, w.now)
        got = w.core.feed(w.inline, KE, w.sender.seal(b"%d" % i, keyexpr=KE), w.now)
        while (more := w.core.step(w.now)) is not None:
            got += more
            w.core.done()
        assert [a.opened.payload for a in got if isinstance(a, Deliver)] == [b"%d" % i]
    # the KEY envelope (a stream suite's) and the first sample (which verifies the
    # stream) take the general path; every later sample is the one-frame path's
    assert taken[-4:] == [True] * 4
    assert len(general) == (2 if suite.stream else 1)


def test_the_inline_budget_charges_a_stream_suite_sample_by_its_size() -> None:
    """The inline budget (200 a second, a burst of 50) bounds the time Zenoh's thread
    spends opening one stream. A stream-authenticated setpoint costs a fraction of a
    signature check, so a 1 kHz stream of them is opened where it arrives; 96 KiB
    samples at the same rate cost 1.5 tokens each and go to the worker beyond it."""
    w = world(time.time_ns() // 1000 + 1_000_000)
    # the core's default budget, not world()'s small one
    w.core = ReceiveCore(w.core.receiver, w.fleet.trust, metrics=w.metrics,
                         hold_seconds=1.0, key_query_interval=0.25, fanout_seconds=2.5,
                         look_up_senders=False, now=w.now)
    w.core.add(Route(id=1, keyexpr=KE, content_type=None, suites=(STREAM,),
                     queue_size=1024, inline=True))

    def send(n: int, size: int) -> tuple[int, int]:
        inline = queued = 0
        for i in range(n):
            w.now += 0.001
            w.wall.us += 1000
            key = w.sender.announce(keyexpr=KE, first=True)
            if key is not None:
                w.core.feed(1, KE, key, w.now)
            got = w.core.feed(1, KE, w.sender.seal(bytes(size) + b"%d" % i, keyexpr=KE),
                              w.now)
            inline += sum(isinstance(a, Deliver) for a in got)
            while (more := w.core.step(w.now)) is not None:
                queued += sum(isinstance(a, Deliver) for a in more)
                w.core.done()
        return inline, queued

    send(2, 0)  # the stream verifies (its first sample is the worker's)
    assert send(500, 60) == (500, 0)
    inline, queued = send(200, 96 * 1024)
    assert inline + queued == 200
    assert 30 <= inline <= 60, (inline, queued)


@pytest.mark.parametrize("suite", [STREAM, SIGNED], ids=lambda s: s.name)
def test_copies_cost_the_one_frame_path_what_they_cost_the_general_path(
        monkeypatch: pytest.MonkeyPatch, suite: Suite) -> None:
    """A burst of copies of the last sample, then genuine samples: a signed suite's copies
    are refused by one look-up before the inline budget (feed's pre-gate), so the genuine
    samples after them are still opened inline; the one-frame path must spend what the
    general path spends (a stream suite's copies meet the window in both)."""
    steps = ["data", *(["replay"] * 12), "data", "data", "data"]
    t0 = time.time_ns() // 1000 + 1_000_000
    fast = run(steps, t0, hot=True, monkeypatch=monkeypatch, suite=suite)
    slow = run(steps, t0, hot=False, monkeypatch=monkeypatch, suite=suite)
    assert fast == slow
    delivered_inline = [e for e in fast[0] if e[0] == "feed" and len(e) > 2
                        and e[2][0] == "deliver"]
    assert len(delivered_inline) == 4  # every genuine sample after the first, inline


@pytest.mark.parametrize("suite", [STREAM, SIGNED], ids=lambda s: s.name)
def test_old_copies_past_the_budget_meet_the_filter_as_in_the_general_path(
        monkeypatch: pytest.MonkeyPatch, suite: Suite) -> None:
    """Copies the copy look-up no longer remembers (a flood of older captures), once the
    inline budget is spent: the one-frame path hands them to the filter as the general
    path does, whose replay window refuses them there, none queued for the worker."""
    monkeypatch.setattr("skyseal.transport._core._RECENT", 2)
    steps = [*(["data"] * 6), "step", *(["first_again"] * 12), "data", "step"]
    t0 = time.time_ns() // 1000 + 1_000_000
    fast = run(steps, t0, hot=True, monkeypatch=monkeypatch, suite=suite)
    slow = run(steps, t0, hot=False, monkeypatch=monkeypatch, suite=suite)
    assert fast == slow
    refused = [e for e in fast[0] if e[0] == "feed" and len(e) > 2
               and e[2][0] == "reject" and getattr(e[2][2], "value", None) == "replayed"]
    assert len(refused) == 12  # every copy, where it arrived


@pytest.mark.parametrize("suite", [STREAM, SIGNED], ids=lambda s: s.name)
def test_feed_one_gives_the_opened_envelope_for_the_one_frame_delivery(suite: Suite) -> None:
    """The node's entry: a delivery on the one-frame path is the opened envelope itself;
    everything else is feed's list (feed wraps the former in a Deliver stamped ``now``)."""
    w = world(time.time_ns() // 1000 + 1_000_000, suite)
    outs: list[object] = []
    for i in range(3):
        key = w.sender.announce(keyexpr=KE, first=True)
        w.wall.us += 1000
        w.now += 0.001
        if key is not None:
            assert w.core.feed_one(w.inline, KE, key, w.now) == []
        env = w.sender.seal(b"%d" % i, keyexpr=KE)
        outs.append(w.core.feed_one(w.inline, KE, env, w.now, 123.0))
        while (more := w.core.step(w.now)) is not None:  # the first: the worker's
            outs[-1] = more
            w.core.done()
    first, *later = outs
    assert isinstance(first, list)  # the stream's first sample: the general path's actions
    assert [a.opened.payload for a in first if isinstance(a, Deliver)] == [b"0"]
    assert [o.payload for o in later if isinstance(o, Opened)] == [b"1", b"2"]
    replayed = w.core.feed_one(w.inline, KE, env, w.now)
    assert isinstance(replayed, list)
    assert [(type(a), a.reason) for a in replayed if isinstance(a, Reject)] == \
        [(Reject, Reason.REPLAYED)]
    w.wall.us += 1000
    w.now += 0.001
    via_feed = w.core.feed(w.inline, KE, w.sender.seal(b"3", keyexpr=KE), w.now, 7.0)
    assert [(a.opened.payload, a.received, a.taken, a.source) for a in via_feed
            if isinstance(a, Deliver)] == [(b"3", w.now, w.now, 7.0)]
