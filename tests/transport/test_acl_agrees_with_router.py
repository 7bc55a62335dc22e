"""``skyseal pub``'s reading of the router ACL agrees with a real Zenoh router.

:func:`skyseal.cli._pubsub_checks.acl_allows_put` decides, from the ``router.json5``
that ``write_zenoh_configs`` generates, whether the router drops a link's put. Here
one real Zenoh router runs that file (default deny, mTLS on 127.0.0.1, multicast
scouting off), each sender is a client from its generated config, and for every
case of :data:`CASES` the evaluator's answer is compared with what the router did.

The receiver is the link ``monitor``, whose role subscribes to ``fleet/**`` and
``@skyseal/**``: its ``declare_subscriber`` ingress and ``put`` egress rules
include every probe key, so no rule of the receiving side can drop a probe. It
also subscribes on the expressions every link's ``declare_subscriber`` egress
rules name (key recovery, key service updates, KEM documents), so every sender
learns of a matching subscriber and sends its put; what is left is the sender's
``put`` ingress, the one rule the evaluator reads.

That a put was *dropped* is shown with a barrier, as in test_keyservice_acl.py:
after the probe the sender puts on a key recovery key (``@skyseal/key/**``, which
every link may put on), to the same receiver, whose callbacks run on Zenoh's own
thread in arrival order; once the barrier arrives the probe would have too.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import pytest
import zenoh

from skyseal.cli._pubsub_checks import _acl_of, acl_allows_put
from skyseal.keyring import Fleet, LinkNode, includes, parse_grants, write_zenoh_configs
from skyseal.lab import free_port
from skyseal.transport import Router

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**", "@skyseal/alerts/${name}/**", "@skyseal/metrics/${name}/**"]
subscribe = ["fleet/*/telemetry/**", "@skyseal/alerts/**", "@skyseal/metrics/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**", "@skyseal/alerts/${name}/**"]
subscribe = ["fleet/${name}/cmd/**"]

[[grant]]
role = "ops"
publish = ["**"]

[[grant]]
role = "monitor"
subscribe = ["fleet/**", "@skyseal/**"]
"""
NODES = [LinkNode("gcs1", "gcs"), LinkNode("uav1", "uav"), LinkNode("uav2", "uav"),
         LinkNode("ops1", "ops"), LinkNode("keyservice", "keyservice"),
         LinkNode("monitor", "monitor")]
RECEIVER = "monitor"
# The last one declared is the barrier's: once a sender's barrier arrives, the
# router has told it of every earlier declaration of the receiver too.
RECEIVER_SUBSCRIPTIONS = ("fleet/**", "@skyseal/**", "@skyseal/ks/updates/**",
                          "@skyseal/kem/**", "@skyseal/key/**")
DEADLINE = 10.0

CASES: list[tuple[str, str]] = [
    # granted publishes
    ("gcs1", "fleet/uav1/cmd/land"),
    ("gcs1", "fleet/*/cmd/land"),  # a wildcard put inside the grant
    ("uav1", "fleet/uav1/telemetry/pos"),  # its own ${name} key
    ("ops1", "fleet/uav1/cmd/land"),  # ops publishes on **
    # ungranted ones
    ("gcs1", "fleet/**"),  # a wildcard put wider than the grant
    ("uav1", "fleet/uav1/telemetry/**/x"),
    ("uav1", "status/uav1"),
    # another node's ${name} key
    ("uav1", "fleet/uav2/telemetry/pos"),
    # a key only a different role (gcs) may put on
    ("uav1", "fleet/uav1/cmd/land"),
    ("uav2", "fleet/uav2/cmd/arm"),
    # alerts and metrics: only the grants open them, each node its own
    ("uav1", "@skyseal/alerts/uav1"),
    ("uav1", "@skyseal/alerts/uav1/gateway"),
    ("uav1", "@skyseal/alerts/uav2"),
    ("uav1", "@skyseal/metrics/uav1"),  # uav has no metrics grant
    ("gcs1", "@skyseal/metrics/gcs1"),
    ("gcs1", "@skyseal/metrics/uav1"),
    # key recovery: every node
    ("uav1", "@skyseal/key/fleet/uav1/telemetry/pos"),
    ("gcs1", "@skyseal/key/fleet/uav1/cmd/land"),
    # the key service's: only its link puts updates, nobody anything else there
    ("keyservice", "@skyseal/ks/updates/crl"),
    ("uav1", "@skyseal/ks/updates/crl"),
    ("gcs1", "@skyseal/ks/updates/policy"),
    ("gcs1", "@skyseal/ks/enroll/x"),
    ("keyservice", "@skyseal/ks/enroll/x"),
    # KEM documents: each node its own
    ("uav1", "@skyseal/kem/uav1"),
    ("uav1", "@skyseal/kem/uav2"),
    ("uav1", "@skyseal/**"),
    # ops's ** does not reach into @-chunks (Zenoh's verbatim chunks): no wildcard
    # matches a chunk that starts with @. (For alerts, ops1's declare_subscriber egress
    # ** does not pass the receiver's @skyseal/** either, so ops1 may not even send:
    # the router's ACL drops it at one rule or the other.)
    ("ops1", "@skyseal/alerts/ops1"),
    ("ops1", "@skyseal/ks/updates/crl"),
    ("ops1", "@skyseal/key/x"),  # the shared rule, not **, lets this one in
]
SENDERS = sorted({name for name, _ in CASES})


def wait_for(predicate: Callable[[], object], what: str) -> None:
    deadline = time.monotonic() + DEADLINE
    while not predicate():
        if time.monotonic() >= deadline:
            raise AssertionError(f"{what}: not within {DEADLINE} s")
        time.sleep(0.01)


class Inbox:
    """The payloads of every sample, as they arrive."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._payloads: set[bytes] = set()

    def on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._payloads.add(sample.payload.to_bytes())

    def __contains__(self, payload: bytes) -> bool:
        with self._lock:
            return payload in self._payloads


@dataclass
class Rig:
    acl: Mapping[str, Any]
    inbox: Inbox
    senders: dict[str, zenoh.Session]


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    fleet = Fleet.create()
    out = tmp_path_factory.mktemp("acl") / "zenoh"
    write_zenoh_configs(fleet.authority, out=out, router_listen=[f"tls/127.0.0.1:{free_port()}"],
                        nodes=NODES, grants=parse_grants(GRANTS), default_deny=True)
    acl = _acl_of(out / "router.json5")  # as router_acl_drop reads it
    assert acl is not None
    with contextlib.ExitStack() as stack:
        stack.enter_context(Router.from_file(out / "router.json5"))

        def client(name: str) -> zenoh.Session:
            z = zenoh.open(zenoh.Config.from_file(str(out / f"{name}.json5")))
            stack.callback(z.close)
            return z

        inbox = Inbox()
        receiver = client(RECEIVER)
        for k in RECEIVER_SUBSCRIPTIONS:
            receiver.declare_subscriber(k, zenoh.handlers.Callback(inbox.on, indirect=False))
        senders = {name: client(name) for name in SENDERS}
        for name, z in senders.items():  # each link is up and knows of the receiver
            ready = f"ready/{name}".encode()
            end = time.monotonic() + DEADLINE
            while ready not in inbox:
                assert time.monotonic() < end, f"{name}'s barrier put never arrived"
                z.put(f"@skyseal/key/barrier/{name}", ready)
                time.sleep(0.05)
        yield Rig(dict(acl), inbox, senders)


def delivered(rig: Rig, name: str, keyexpr: str) -> bool:
    """Whether ``name``'s put on ``keyexpr`` reaches the receiver."""
    probe = f"probe {name} {keyexpr}".encode()
    barrier = f"barrier {name} {keyexpr}".encode()
    z = rig.senders[name]
    z.put(keyexpr, probe)
    z.put(f"@skyseal/key/barrier/{name}", barrier)
    wait_for(lambda: barrier in rig.inbox, f"{name}'s barrier after {keyexpr}")
    return probe in rig.inbox


@pytest.mark.parametrize(("name", "keyexpr"), CASES, ids=[f"{n}:{k}" for n, k in CASES])
def test_the_evaluator_agrees_with_the_router(rig: Rig, name: str, keyexpr: str) -> None:
    expected = acl_allows_put(rig.acl, name, keyexpr)
    assert expected is not None
    assert delivered(rig, name, keyexpr) is expected


def test_both_outcomes_occur(rig: Rig) -> None:
    """The table is no vacuous agreement: the router lets some probes in, drops others."""
    assert {acl_allows_put(rig.acl, name, keyexpr) for name, keyexpr in CASES} == {True, False}


def test_the_inclusion_is_zenohs(rig: Rig) -> None:
    """The evaluator's inclusion is Zenoh's on every rule expression of the generated ACL
    and every probe key, plus @-chunks elsewhere than first (which no receiver here can
    subscribe to, so the router cases leave them out)."""
    rules = sorted({e for r in rig.acl["rules"] for e in r["key_exprs"]})
    extra = ["fleet/@uav1/cmd/land", "fleet/*/@x", "fleet/@x/**", "@a/@b", "@a/**/@b",
             "@a/*/@b/c", "**/@a", "@a", "a/**"]
    keys = sorted({k for _, k in CASES} | set(extra))
    for rule in [*rules, *extra]:
        for key in keys:
            zenohs = zenoh.KeyExpr(rule).includes(zenoh.KeyExpr(key))
            assert includes(rule, key) is zenohs, (rule, key)
