"""QUIC + mutual TLS links from ``skyseal keys zenoh-config`` (docs/zenoh-hardening.md, QUIC).

Zenoh 1.x configures ``quic/`` endpoints from the same ``transport/link/tls``
section as ``tls/`` ones, so one certificate set serves both: these tests open
the generated router and node configurations over QUIC on loopback (free UDP
ports, scouting off) and check what the TLS tests check for ``tls/``: the
links carry the certificate's CN, access control drops an insider, a client
without a fleet certificate is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from skyseal.crypto import Family
from skyseal.keyring import Authority, LinkNode, parse_grants, write_zenoh_configs
from skyseal.lab import free_port
from skyseal.transport import ConnectError, Router, Session, SessionConfig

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
    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.items: list[bytes] = []

    def __call__(self, _keyexpr: str, payload: bytes) -> None:
        with self._cond:
            self.items.append(payload)
            self._cond.notify_all()

    def wait_for(self, payload: bytes, timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while payload not in self.items:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


def until(action: Callable[[], None], inbox: Inbox, payload: bytes) -> None:
    """Repeat ``action`` until ``payload`` arrives (declarations propagate asynchronously)."""
    end = time.monotonic() + DEADLINE
    while time.monotonic() < end:
        action()
        if inbox.wait_for(payload, 0.1):
            return
    pytest.fail(f"{payload!r} did not arrive within {DEADLINE} s")


@dataclasses.dataclass
class QuicPki:
    out: Path
    quic: str
    tls: str

    def config(self, name: str, *, via: str | None = None) -> SessionConfig:
        config = SessionConfig.from_file(self.out / f"{name}.toml")
        return config if via is None else dataclasses.replace(config, connect=(via,))


@pytest.fixture
def pki(tmp_path: Path) -> QuicPki:
    quic = f"quic/127.0.0.1:{free_port(udp=True)}"
    tls = f"tls/127.0.0.1:{free_port()}"
    write_zenoh_configs(Authority.create(family=Family.P256), out=tmp_path / "zenoh",
                        router_listen=[quic, tls], router_connect=[quic], nodes=NODES,
                        grants=GRANTS)
    return QuicPki(tmp_path / "zenoh", quic, tls)


@pytest.fixture
def stack() -> Iterator[contextlib.ExitStack]:
    with contextlib.ExitStack() as s:
        yield s


def load_json5(path: Path) -> dict[str, object]:
    doc: dict[str, object] = json.loads(path.read_text().split("\n", 1)[1])
    return doc


def test_generated_files_name_quic_and_share_the_tls_section(pki: QuicPki) -> None:
    router = load_json5(pki.out / "router.json5")
    assert router["listen"] == {"endpoints": [pki.quic, pki.tls]}
    node = load_json5(pki.out / "uav1.json5")
    assert node["connect"]["endpoints"] == [pki.quic]  # type: ignore[index]  # JSON
    tls = node["transport"]["link"]["tls"]  # type: ignore[index]  # JSON document
    assert tls["enable_mtls"] is True
    assert tls["verify_name_on_connect"] is True
    session = pki.config("uav1")
    assert session.connect == (pki.quic,)
    assert session.weaknesses() == ()  # quic/ counts as TLS: nothing to warn about


def test_nodes_talk_over_quic_with_mutual_tls(pki: QuicPki, stack: contextlib.ExitStack) -> None:
    router = stack.enter_context(Router.from_file(pki.out / "router.json5"))
    uav1 = stack.enter_context(Session(pki.config("uav1")))
    gcs1 = stack.enter_context(Session(pki.config("gcs1")))
    inbox = Inbox()
    uav1.subscribe("fleet/uav1/cmd/**", inbox)
    until(lambda: gcs1.put("fleet/uav1/cmd/arm", b"over-quic"), inbox, b"over-quic")
    links = router.links()
    assert {cn for _, cn in links} == {"gcs1", "uav1"}  # the CN of each link certificate
    assert all(ep.startswith("quic/") for ep, _ in links)
    # the same certificates open the router's tls/ listener too
    over_tls = stack.enter_context(Session(pki.config("gcs1", via=pki.tls)))
    until(lambda: over_tls.put("fleet/uav1/cmd/land", b"over-tls"), inbox, b"over-tls")
    assert sorted(ep.partition("/")[0] for ep, _ in router.links()) == ["quic", "quic", "tls"]


def test_access_control_drops_the_insider_on_quic(pki: QuicPki,
                                                 stack: contextlib.ExitStack) -> None:
    stack.enter_context(Router.from_file(pki.out / "router.json5"))
    uav1 = stack.enter_context(Session(pki.config("uav1")))
    inbox = Inbox()
    uav1.subscribe("fleet/uav1/cmd/**", inbox)
    gcs1 = stack.enter_context(Session(pki.config("gcs1")))
    insider = stack.enter_context(Session(pki.config("insider")))
    until(lambda: gcs1.put("fleet/uav1/cmd/arm", b"gcs1-ready"), inbox, b"gcs1-ready")
    insider.put("fleet/uav1/cmd/arm", b"insider-cmd")
    until(lambda: gcs1.put("fleet/uav1/cmd/arm", b"barrier"), inbox, b"barrier")
    assert b"insider-cmd" not in inbox.items


def test_a_client_without_a_fleet_certificate_is_refused_on_quic(
        pki: QuicPki, stack: contextlib.ExitStack) -> None:
    stack.enter_context(Router.from_file(pki.out / "router.json5"))
    config = pki.config("gcs1")
    assert config.tls is not None
    no_cert = dataclasses.replace(config.tls, certificate=None, private_key=None, mtls=False)
    with pytest.raises(ConnectError):
        Session(dataclasses.replace(config, tls=no_cert, allow_insecure=True))


def test_nodes_reconnect_fast_whichever_config_they_use() -> None:
    """The generated JSON5 (plain Zenoh) retries as every skyseal SessionConfig does:
    100, 150, 225, then every 250 ms after a lost link, not Zenoh's 1, 2, 4 s."""
    from skyseal.keyring._zenohcfg import CONNECT_RETRY  # noqa: PLC0415 - imported where the test needs it

    session = SessionConfig(mode="client", connect=("tcp/127.0.0.1:7447",)).to_zenoh()
    assert json.loads(session.get_json("connect/retry")) == CONNECT_RETRY
    assert CONNECT_RETRY == {"period_init_ms": 100, "period_max_ms": 250,
                             "period_increase_factor": 1.5}


def test_the_cli_writes_a_quic_configuration(tmp_path: Path) -> None:
    from skyseal.lab import keystore_fleet  # noqa: PLC0415 - the harness's keystore

    keystore_fleet(tmp_path / "ks", (("gcs1", "gcs"), ("uav1", "uav")), grants="""
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
""")
    quic = f"quic/127.0.0.1:{free_port(udp=True)}"
    r = subprocess.run([sys.executable, "-m", "skyseal", "keys", "zenoh-config", "--keystore",
                        str(tmp_path / "ks"), "--out", str(tmp_path / "zenoh"),
                        "--router-listen", quic], capture_output=True, text=True, timeout=120,
                       check=False)
    assert r.returncode == 0, r.stderr
    assert load_json5(tmp_path / "zenoh" / "router.json5")["listen"] == {"endpoints": [quic]}
    assert SessionConfig.from_file(tmp_path / "zenoh" / "gcs1.toml").connect == (quic,)
    bad = subprocess.run([sys.executable, "-m", "skyseal", "keys", "zenoh-config", "--keystore",
                          str(tmp_path / "ks"), "--out", str(tmp_path / "other"),
                          "--router-listen", "udp/127.0.0.1:7447"], capture_output=True,
                         text=True, timeout=120, check=False)
    assert bad.returncode != 0
    assert "needs a tls/ or quic/ endpoint" in bad.stderr
