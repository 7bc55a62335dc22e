"""The router from `skyseal keys zenoh-config` output: mTLS, access control, query/reply, process.

Every test runs a real Zenoh router on 127.0.0.1 (in this process, or as
``python -m skyseal.cli._router``: the ``skyseal router`` command on its own)
with clients opened from the generated configs. Deliveries are awaited on
deadlines. That a sample was *dropped* is shown with a barrier: the same
sender then puts on ``@skyseal/key/`` (open to every node) to the same receiver.
Zenoh keeps one sender's samples to one receiver in order, and a
:class:`Watch` runs its callbacks on Zenoh's own thread (``indirect=False``,
not one Python thread per subscriber), so once the barrier arrives the
dropped sample would have too.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from skyseal.crypto import Family
from skyseal.keyring import Authority, LinkNode, parse_grants, write_zenoh_configs
from skyseal.keyring._zenohcfg import issue_link_certificate, new_link_key
from skyseal.lab import free_port
from skyseal.transport import (
    ConnectError,
    Reply,
    Router,
    Session,
    SessionConfig,
    TlsConfig,
    TransportConfigError,
    TransportError,
)

GRANTS = parse_grants("""
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["fleet/*/telemetry/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**"]
subscribe = ["fleet/${name}/cmd/**"]
""")
NODES = [LinkNode("gcs1", "gcs"), LinkNode("uav1", "uav"), LinkNode("insider", "uav")]
DEADLINE = 10.0


class Inbox:
    """Collects ``(keyexpr, payload)`` from subscriber callbacks; waits on a deadline."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, keyexpr: str, payload: bytes) -> None:
        with self._cond:
            self.items.append((keyexpr, payload))
            self._cond.notify_all()

    def has(self, payload: bytes) -> bool:
        with self._cond:
            return any(p == payload for _, p in self.items)

    def wait_for(self, payload: bytes, timeout: float = DEADLINE) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while not any(p == payload for _, p in self.items):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def payloads(self) -> list[bytes]:
        with self._cond:
            return [p for _, p in self.items]


class Watch:
    """A raw Zenoh client from ``<name>.json5`` whose subscribers keep arrival order.

    Its callbacks run directly on Zenoh's receive thread, one after another in
    the order samples arrive (they only append to an :class:`Inbox`).
    """

    def __init__(self, stack: contextlib.ExitStack, pki: Pki, name: str, *keyexprs: str) -> None:
        self.inbox = Inbox()
        self._z = zenoh.open(zenoh.Config.from_file(str(pki.out / f"{name}.json5")))
        stack.callback(self._z.close)
        for keyexpr in keyexprs:
            self._z.declare_subscriber(keyexpr, zenoh.handlers.Callback(self._on, indirect=False))

    def _on(self, sample: zenoh.Sample) -> None:
        self.inbox(str(sample.key_expr), sample.payload.to_bytes())


def until(action: Callable[[], None], inbox: Inbox, payload: bytes,
          timeout: float = DEADLINE) -> None:
    """Repeat ``action`` until ``payload`` arrives (declarations propagate asynchronously)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        action()
        if inbox.wait_for(payload, timeout=0.1):
            return
    pytest.fail(f"{payload!r} did not arrive within {timeout} s")


@dataclass
class Pki:
    out: Path
    port: int
    authority: Authority
    default_deny: bool

    @property
    def endpoint(self) -> str:
        return f"tls/127.0.0.1:{self.port}"

    def config(self, name: str) -> SessionConfig:
        return SessionConfig.from_file(self.out / f"{name}.toml")

    def router(self) -> Router:
        return Router.from_file(self.out / "router.json5")


def make_pki(tmp_path: Path, *, default_deny: bool, family: Family = Family.ED25519,
             name: str = "zenoh") -> Pki:
    authority = Authority.create(family=family)
    port = free_port()
    out = tmp_path / name
    write_zenoh_configs(authority, out=out, router_listen=[f"tls/127.0.0.1:{port}"],
                        nodes=NODES, grants=GRANTS, default_deny=default_deny)
    return Pki(out, port, authority, default_deny)


@pytest.fixture(params=[True, False], ids=["default-deny", "default-allow"])
def pki(request: pytest.FixtureRequest, tmp_path: Path) -> Pki:
    return make_pki(tmp_path, default_deny=request.param)


@pytest.fixture
def deny_pki(tmp_path: Path) -> Pki:
    return make_pki(tmp_path, default_deny=True, family=Family.P256)


@pytest.fixture
def sessions() -> Iterator[contextlib.ExitStack]:
    with contextlib.ExitStack() as stack:
        yield stack


def open_session(stack: contextlib.ExitStack, config: SessionConfig) -> Session:
    return stack.enter_context(Session(config))


# --- access control through the router ----------------------------------------------


def test_granted_put_arrives_insider_put_is_dropped(pki: Pki,
                                                    sessions: contextlib.ExitStack) -> None:
    sessions.enter_context(pki.router())
    inbox = Watch(sessions, pki, "uav1", "fleet/uav1/cmd/**", "@skyseal/key/probe/**").inbox
    gcs1 = open_session(sessions, pki.config("gcs1"))
    publisher = gcs1.publisher("fleet/uav1/cmd/arm")
    until(lambda: publisher.put(b"gcs1"), inbox, b"gcs1")

    insider = open_session(sessions, pki.config("insider"))
    until(lambda: insider.put("@skyseal/key/probe/insider", b"insider-ready"), inbox,
          b"insider-ready")
    insider.put("fleet/uav1/cmd/arm", b"insider-cmd")
    insider.put("fleet/uav1/cmd/disarm", b"insider-cmd")
    insider.put("@skyseal/key/probe/insider", b"barrier")
    assert inbox.wait_for(b"barrier")
    assert b"insider-cmd" not in inbox.payloads()
    # gcs1 still gets through afterwards.
    until(lambda: gcs1.put("fleet/uav1/cmd/land", b"gcs1-again"), inbox, b"gcs1-again")


@pytest.mark.parametrize("variant", ["acl-off", "insider-told-of-subscribers"])
def test_the_router_is_what_drops_the_insider(deny_pki: Pki, tmp_path: Path,
                                              sessions: contextlib.ExitStack, variant: str
                                              ) -> None:
    """Controls for the test above: it is the router that drops, not the insider's client.

    With access control off, the same insider puts arrive: its client does send
    them. With access control on and the insider told of every subscription
    (``declare_subscriber`` egress on ``**``, so Zenoh's client-side write
    filtering has nothing to filter), they are still dropped.
    """
    doc = json.loads((deny_pki.out / "router.json5").read_text().split("\n", 1)[1])
    acl = doc["access_control"]
    if variant == "acl-off":
        acl["enabled"] = False
    else:
        acl["rules"].append({"id": "tell", "messages": ["declare_subscriber"],
                             "flows": ["egress"], "permission": "allow", "key_exprs": ["**"]})
        (policy,) = [p for p in acl["policies"] if p["subjects"] == ["node/insider"]]
        policy["rules"].append("tell")
    config = tmp_path / f"router-{variant}.json5"
    config.write_text(json.dumps(doc))
    sessions.enter_context(Router.from_file(config))
    inbox = Watch(sessions, deny_pki, "uav1", "fleet/uav1/cmd/**", "@skyseal/key/probe/**").inbox
    insider = open_session(sessions, deny_pki.config("insider"))
    publisher = insider.publisher("fleet/uav1/cmd/arm")
    until(lambda: insider.put("@skyseal/key/probe/insider", b"insider-ready"), inbox,
          b"insider-ready")
    publisher.put(b"insider-cmd")
    insider.put("fleet/uav1/cmd/arm", b"insider-cmd")
    insider.put("fleet/**", b"wild")
    insider.put("@skyseal/key/probe/insider", b"barrier")
    assert inbox.wait_for(b"barrier")
    got = set(inbox.payloads())
    if variant == "acl-off":
        assert {b"insider-cmd", b"wild"} <= got
    else:
        assert not {b"insider-cmd", b"wild"} & got


def test_wildcard_put_only_default_deny_stops(pki: Pki, sessions: contextlib.ExitStack) -> None:
    """Zenoh checks a deny rule by inclusion: ``fleet/**`` is not inside ``fleet/*/cmd/**``.

    So with default allow an insider's wildcard put reaches uav1 (the gateway's
    envelope check still rejects it); with default deny the router drops it.
    This test pins that documented difference (docs/zenoh-hardening.md).
    """
    sessions.enter_context(pki.router())
    inbox = Watch(sessions, pki, "uav1", "fleet/uav1/cmd/**", "@skyseal/key/probe/**").inbox
    insider = open_session(sessions, pki.config("insider"))
    until(lambda: insider.put("@skyseal/key/probe/i", b"ready"), inbox, b"ready")
    insider.put("fleet/**", b"wild")
    insider.put("fleet/*/cmd/**", b"wild")
    insider.put("@skyseal/key/probe/i", b"barrier")
    assert inbox.wait_for(b"barrier")
    if pki.default_deny:
        assert b"wild" not in inbox.payloads()
    else:
        assert b"wild" in inbox.payloads()


def test_subscriptions_beyond_the_grants_get_nothing(deny_pki: Pki,
                                                     sessions: contextlib.ExitStack) -> None:
    sessions.enter_context(deny_pki.router())
    # Not its own commands: the subscription is refused at the router.
    spy = Watch(sessions, deny_pki, "insider", "fleet/uav1/cmd/**", "@skyseal/key/probe/**").inbox
    uav1 = open_session(sessions, deny_pki.config("uav1"))
    own = Inbox()
    uav1.subscribe("fleet/uav1/cmd/**", own)
    gcs1 = open_session(sessions, deny_pki.config("gcs1"))
    until(lambda: gcs1.put("fleet/uav1/cmd/arm", b"cmd"), own, b"cmd")
    until(lambda: gcs1.put("@skyseal/key/probe/g", b"ready"), spy, b"ready")
    gcs1.put("fleet/uav1/cmd/arm", b"cmd2")
    gcs1.put("@skyseal/key/probe/g", b"barrier")
    assert spy.wait_for(b"barrier")
    assert not {b"cmd", b"cmd2"} & set(spy.payloads())


def test_unlisted_certificate_cannot_publish_commands(tmp_path: Path,
                                                      sessions: contextlib.ExitStack) -> None:
    """Default allow: another link certificate of the authority meets the catch-all deny."""
    pki = make_pki(tmp_path, default_deny=False)
    key_pem, public = new_link_key("ed25519")
    cert = issue_link_certificate(pki.authority, public, name="stranger")
    from cryptography.hazmat.primitives.serialization import Encoding  # noqa: PLC0415

    (tmp_path / "stranger.pem").write_bytes(cert.public_bytes(Encoding.PEM))
    key = tmp_path / "stranger.key"
    key.write_bytes(key_pem)
    key.chmod(0o600)
    tls = TlsConfig(root_ca=pki.out / "authority.pem", certificate=tmp_path / "stranger.pem",
                    private_key=key)
    sessions.enter_context(pki.router())
    inbox = Watch(sessions, pki, "uav1", "fleet/uav1/cmd/**", "@skyseal/key/probe/**").inbox
    stranger = open_session(sessions, SessionConfig(mode="client", connect=(pki.endpoint,),
                                                    tls=tls))
    until(lambda: stranger.put("@skyseal/key/probe/s", b"ready"), inbox, b"ready")
    stranger.put("fleet/uav1/cmd/arm", b"stranger-cmd")
    stranger.put("@skyseal/key/probe/s", b"barrier")
    assert inbox.wait_for(b"barrier")
    assert b"stranger-cmd" not in inbox.payloads()


def test_skyseal_query_reply_through_the_router(pki: Pki,
                                                sessions: contextlib.ExitStack) -> None:
    sessions.enter_context(pki.router())
    uav1 = open_session(sessions, pki.config("uav1"))
    uav1.serve("@skyseal/key/uav1/**", lambda q: q.reply(b"stream-key:" + q.payload))
    gcs1 = open_session(sessions, pki.config("gcs1"))
    end = time.monotonic() + DEADLINE
    replies: list[Reply] = []
    while not replies and time.monotonic() < end:
        replies = gcs1.query("@skyseal/key/uav1/epoch/7", payload=b"want", timeout=0.5)
    assert [(r.keyexpr, r.payload) for r in replies] == [
        ("@skyseal/key/uav1/epoch/7", b"stream-key:want")]


def test_generated_json5_client_config_connects(deny_pki: Pki,
                                                sessions: contextlib.ExitStack) -> None:
    router = sessions.enter_context(deny_pki.router())
    uav1 = open_session(sessions, deny_pki.config("uav1"))
    inbox = Inbox()
    uav1.subscribe("fleet/uav1/cmd/**", inbox)
    raw = zenoh.open(zenoh.Config.from_file(str(deny_pki.out / "gcs1.json5")))
    sessions.callback(raw.close)
    until(lambda: raw.put("fleet/uav1/cmd/arm", b"from-json5"), inbox, b"from-json5")
    assert {cn for _, cn in router.links()} == {"uav1", "gcs1"}


# --- who may connect -----------------------------------------------------------------


def test_client_without_certificate_is_refused(deny_pki: Pki,
                                               sessions: contextlib.ExitStack) -> None:
    sessions.enter_context(deny_pki.router())
    tls = TlsConfig(root_ca=deny_pki.out / "authority.pem", mtls=False)
    with pytest.raises(ConnectError):
        Session(SessionConfig(mode="client", connect=(deny_pki.endpoint,), tls=tls))


def test_client_with_foreign_certificate_is_refused(deny_pki: Pki, tmp_path: Path,
                                                    sessions: contextlib.ExitStack) -> None:
    foreign = make_pki(tmp_path, default_deny=True, name="foreign")
    sessions.enter_context(deny_pki.router())
    # Trusts the real router, presents a gcs1 certificate of another authority.
    tls = TlsConfig(root_ca=deny_pki.out / "authority.pem",
                    certificate=foreign.out / "gcs1.pem", private_key=foreign.out / "gcs1.key")
    with pytest.raises(ConnectError):
        Session(SessionConfig(mode="client", connect=(deny_pki.endpoint,), tls=tls))
    # And a client of the other fleet does not trust this router.
    with pytest.raises(ConnectError):
        Session(SessionConfig(mode="client", connect=(deny_pki.endpoint,),
                              tls=foreign.config("gcs1").tls))


def test_envelope_identity_certificate_is_no_link_certificate(
        deny_pki: Pki, tmp_path: Path, sessions: contextlib.ExitStack) -> None:
    """A node's envelope certificate (same authority, same CN) cannot open a TLS link."""
    from skyseal.keyring import NodeIdentity  # noqa: PLC0415

    sessions.enter_context(deny_pki.router())
    ident = NodeIdentity.generate("gcs1", role="gcs")
    cert = deny_pki.authority.issue(ident.request())
    (tmp_path / "gcs1-envelope.pem").write_bytes(cert.to_pem())
    key = tmp_path / "gcs1-envelope.key"
    key.write_bytes(ident.signing_key.to_pem())
    key.chmod(0o600)
    tls = TlsConfig(root_ca=deny_pki.out / "authority.pem",
                    certificate=tmp_path / "gcs1-envelope.pem", private_key=key)
    with pytest.raises(ConnectError):
        Session(SessionConfig(mode="client", connect=(deny_pki.endpoint,), tls=tls))
    # the generated link certificate of the same node does connect
    open_session(sessions, deny_pki.config("gcs1"))


def test_plain_tcp_to_the_tls_port_is_refused(deny_pki: Pki,
                                              sessions: contextlib.ExitStack) -> None:
    sessions.enter_context(deny_pki.router())
    with pytest.raises(ConnectError):
        Session(SessionConfig(mode="client", connect=(f"tcp/127.0.0.1:{deny_pki.port}",)))


# --- the Router object -----------------------------------------------------------------


def test_router_from_session_config(sessions: contextlib.ExitStack) -> None:
    port = free_port()
    router = sessions.enter_context(Router.from_config(
        SessionConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))))
    assert router.endpoints == (f"tcp/127.0.0.1:{port}",)
    assert re.fullmatch(r"[0-9a-f]+", router.zid)
    assert "running" in repr(router)
    a = open_session(sessions, SessionConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
    b = open_session(sessions, SessionConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
    inbox = Inbox()
    a.subscribe("demo/**", inbox)
    until(lambda: b.put("demo/x", b"hello"), inbox, b"hello")
    router.close()
    router.close()
    assert router.closed
    assert "closed" in repr(router)


def test_router_refuses_other_modes() -> None:
    with pytest.raises(TransportConfigError, match="needs mode \"router\""):
        Router.from_config(SessionConfig(mode="peer", listen=("tcp/127.0.0.1:1",)))


def _assert_translated(exc: BaseException) -> None:
    assert isinstance(exc, TransportError)
    assert not isinstance(exc, zenoh.ZError)
    assert "\n" not in str(exc)


def test_router_config_errors_are_translated(deny_pki: Pki, tmp_path: Path) -> None:
    cases: list[tuple[Path, str]] = []
    missing = tmp_path / "missing.json5"
    cases.append((missing, "no such configuration file"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    cases.append((bad, str(bad)))
    client = deny_pki.out / "gcs1.json5"
    cases.append((client, "mode is 'client'"))
    doc = json.loads((deny_pki.out / "router.json5").read_text().split("\n", 1)[1])
    doc["access_control"]["policies"][0]["subjects"] = ["nobody"]
    unknown = tmp_path / "unknown-subject.json5"
    unknown.write_text(json.dumps(doc))
    cases.append((unknown, "Access control"))
    for path, match in cases:
        with pytest.raises(TransportConfigError) as info:
            Router.from_file(path)
        _assert_translated(info.value)
        assert match in str(info.value), str(info.value)


def test_router_refuses_a_readable_private_key(deny_pki: Pki) -> None:
    key = deny_pki.out / "router1.key"
    key.chmod(0o644)
    with pytest.raises(TransportConfigError, match="chmod 600"):
        deny_pki.router()


def test_busy_port_is_a_connect_error(deny_pki: Pki, sessions: contextlib.ExitStack) -> None:
    sessions.enter_context(deny_pki.router())
    with pytest.raises(ConnectError) as info:
        deny_pki.router()
    _assert_translated(info.value)


# --- as a process ---------------------------------------------------------------------


class RouterProcess:
    """``python -m skyseal.cli._router --config CONFIG`` with its stdout read on a thread."""

    def __init__(self, config: Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "skyseal.cli._router", "--config", str(config)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def ready_line(self, timeout: float = 30.0) -> str:
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=min(left, 0.2))
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            if line.startswith("skyseal router:"):
                return line
        pytest.fail(f"router never became ready (rc {self.proc.poll()})")

    def stop(self, sig: int = signal.SIGTERM) -> tuple[int, str]:
        self.proc.send_signal(sig)
        rc = self.proc.wait(timeout=30)
        assert self.proc.stderr is not None
        return rc, self.proc.stderr.read()

    def kill(self) -> None:
        """Kill by pid if still running; close the pipes."""
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)
        self._reader.join(timeout=30)
        for pipe in (self.proc.stdout, self.proc.stderr):
            if pipe is not None:
                pipe.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_router_process_serves_until_signal(deny_pki: Pki, sessions: contextlib.ExitStack,
                                            sig: int) -> None:
    router = RouterProcess(deny_pki.out / "router.json5")
    try:
        line = router.ready_line()
        assert re.fullmatch(
            rf"skyseal router: listening on tls/127\.0\.0\.1:{deny_pki.port} \(zid [0-9a-f]+\)\n",
            line), line
        uav1 = open_session(sessions, deny_pki.config("uav1"))
        inbox = Inbox()
        uav1.subscribe("fleet/uav1/cmd/**", inbox)
        gcs1 = open_session(sessions, deny_pki.config("gcs1"))
        until(lambda: gcs1.put("fleet/uav1/cmd/arm", b"via-process"), inbox, b"via-process")
        sessions.close()
        rc, err = router.stop(sig)
        assert rc == 0, err
    finally:
        router.kill()


def test_router_process_errors_are_one_line(deny_pki: Pki, tmp_path: Path,
                                            sessions: contextlib.ExitStack) -> None:
    sessions.enter_context(deny_pki.router())  # the port is now busy
    for config, match in ((deny_pki.out / "router.json5", "the port is in use"),
                          (deny_pki.out / "uav1.json5", "mode is 'client'"),
                          (tmp_path / "nope.json5", "no such configuration file")):
        result = subprocess.run(
            [sys.executable, "-m", "skyseal.cli._router", "--config", str(config)],
            capture_output=True, text=True, timeout=60, check=False)
        assert result.returncode == 2, (result.stdout, result.stderr)
        err = result.stderr.strip()
        assert err.startswith("skyseal: "), err
        assert "\n" not in err, err
        assert match in err, err


# --- alerts and metrics are not public ------------------------------------------------------

ALERT_GRANTS = parse_grants("""
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["fleet/*/telemetry/**", "@skyseal/alerts/**", "@skyseal/metrics/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**", "@skyseal/alerts/${name}/**",
           "@skyseal/metrics/${name}/**"]
subscribe = ["fleet/${name}/cmd/**"]
""")


def test_alerts_and_metrics_reach_only_granted_readers(tmp_path: Path,
                                                       sessions: contextlib.ExitStack) -> None:
    """Under the generated default-deny ACL a fleet node without a subscribe grant on
    alerts or metrics gets none, and cannot put on another node's alerts."""
    port = free_port()
    out = tmp_path / "zenoh"
    authority = Authority.create(family=Family.P256)
    write_zenoh_configs(authority, out=out, router_listen=[f"tls/127.0.0.1:{port}"],
                        nodes=NODES, grants=ALERT_GRANTS)
    pki = Pki(out, port, authority, default_deny=True)
    sessions.enter_context(pki.router())
    keys = ("@skyseal/alerts/**", "@skyseal/metrics/**", "@skyseal/key/probe/**")
    spy = Watch(sessions, pki, "insider", *keys).inbox
    ground = Watch(sessions, pki, "gcs1", *keys).inbox
    uav1 = open_session(sessions, pki.config("uav1"))
    insider = open_session(sessions, pki.config("insider"))
    until(lambda: uav1.put("@skyseal/alerts/uav1", b"alert"), ground, b"alert")
    until(lambda: uav1.put("@skyseal/key/probe/u", b"ready"), spy, b"ready")
    uav1.put("@skyseal/alerts/uav1/gateway", b"alert2")
    uav1.put("@skyseal/metrics/uav1", b"metrics")
    insider.put("@skyseal/alerts/uav1", b"forged-by-insider")
    insider.put("@skyseal/key/probe/i", b"insider-barrier")
    uav1.put("@skyseal/key/probe/u", b"barrier")
    assert ground.wait_for(b"metrics")
    assert ground.wait_for(b"insider-barrier")
    assert spy.wait_for(b"barrier")
    assert not {b"alert", b"alert2", b"metrics"} & set(spy.payloads())
    assert b"alert2" in ground.payloads()
    assert b"forged-by-insider" not in ground.payloads()
