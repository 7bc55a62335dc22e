"""Opening a session that cannot be opened is one line naming the endpoint and what to check.

Zenoh's own message for every failed connect is ``Unable to connect to any of
[Single(EP)]! at .../orchestrator.rs:447`` whatever the cause; these tests open
real sessions on 127.0.0.1 against each cause and check the line skyseal gives.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from skyseal.keyring import Authority, LinkNode, parse_grants, write_zenoh_configs
from skyseal.lab import free_port
from skyseal.transport import (
    ConnectError,
    Router,
    Session,
    SessionConfig,
    TransportConfigError,
    TransportError,
)
from skyseal.transport._zenoh import explain_connect, translate

GRANTS = parse_grants('[[grant]]\nrole = "gcs"\npublish = ["fleet/**"]\n')


def _one_line(exc: BaseException, endpoint: str) -> str:
    text = str(exc)
    assert isinstance(exc, TransportError)
    assert "\n" not in text, text
    assert ".rs:" not in text, text
    assert "Unable to connect" not in text, text
    assert endpoint in text, text
    return text


@pytest.fixture
def listener() -> Iterator[int]:
    """A TCP port where something accepts each connection and closes it at once."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            conn.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    yield srv.getsockname()[1]
    stop.set()
    srv.close()
    t.join(timeout=5)


@pytest.fixture
def busy() -> Iterator[int]:
    """A TCP port bound and listening (nobody accepts)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


@pytest.fixture
def tls_client(tmp_path: Path) -> Path:
    """gcs1's session TOML: a tls/ client with a link certificate of a fresh authority."""
    out = tmp_path / "zenoh"
    write_zenoh_configs(Authority.create(), out=out,
                        router_listen=[f"tls/127.0.0.1:{free_port()}"],
                        nodes=[LinkNode("gcs1", "gcs")], grants=GRANTS)
    return out / "gcs1.toml"


def _client(endpoint: str, base: SessionConfig | None = None) -> SessionConfig:
    if base is None:
        return SessionConfig(mode="client", connect=(endpoint,))
    return SessionConfig(mode="client", connect=(endpoint,), tls=base.tls)


def test_nothing_listening_is_named() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(ConnectError) as info:
        Session(_client(ep))
    text = _one_line(info.value, ep)
    assert text == (f"cannot connect to {ep}: nothing is listening there (is the router "
                    "running? is this its address?)")


def test_tls_without_certificates_says_so() -> None:
    # (a quic/ connect without TLS gives the same line, after Zenoh's 10 s QUIC timeout)
    ep = f"tls/127.0.0.1:{free_port()}"
    with pytest.raises(ConnectError) as info:
        Session(_client(ep))
    assert "no TLS configured" in _one_line(info.value, ep)


def test_tls_with_certificates_and_nothing_listening(tls_client: Path) -> None:
    ep = f"tls/127.0.0.1:{free_port()}"
    with pytest.raises(ConnectError) as info:
        Session(_client(ep, SessionConfig.from_file(tls_client)))
    assert "nothing is listening there" in _one_line(info.value, ep)


def test_tls_refused_by_what_listens(tls_client: Path, listener: int) -> None:
    ep = f"tls/127.0.0.1:{listener}"
    with pytest.raises(ConnectError) as info:
        Session(_client(ep, SessionConfig.from_file(tls_client)))
    assert "the TLS link was refused" in _one_line(info.value, ep)


def test_malformed_connect_endpoints() -> None:
    for ep, why in (("tcp/127.0.0.1", "no port"), ("tcp/127.0.0.1:99999", "not a port"),
                    ("bogus/127.0.0.1:1", "unknown protocol 'bogus'")):
        with pytest.raises(ConnectError) as info:
            Session(_client(ep))
        assert why in _one_line(info.value, ep)


def test_listen_failures(busy: int) -> None:
    cases: list[tuple[str, type[TransportError], str]] = [
        (f"tcp/127.0.0.1:{busy}", ConnectError, "the port is in use"),
        (f"tls/127.0.0.1:{free_port()}", TransportConfigError, "no TLS certificate"),
        (f"quic/127.0.0.1:{free_port()}", TransportConfigError, "no TLS certificate"),
        ("tcp/127.0.0.1", TransportConfigError, "no port"),
        ("tcp/127.0.0.1:70000", TransportConfigError, "not a port"),
        ("bogus/127.0.0.1:1", TransportConfigError, "unknown protocol"),
    ]
    for ep, cls, why in cases:
        with pytest.raises(cls) as info:
            Session(SessionConfig(mode="peer", listen=(ep,)))
        assert why in _one_line(info.value, f"listen on {ep}" if "in use" in why
                                or "TLS" in why else ep)


def test_the_router_names_its_busy_endpoint(busy: int) -> None:
    ep = f"tcp/127.0.0.1:{busy}"
    with pytest.raises(ConnectError) as info:
        Router.from_config(SessionConfig(mode="router", listen=(ep,)))
    assert _one_line(info.value, ep) == (f"router: cannot listen on {ep}: the port is in use "
                                         "(another router or skyseal process? pick a free port)")


def test_several_endpoints_each_get_a_reason() -> None:
    a, b = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    text = explain_connect([a, b], tls=False)
    assert text.startswith(f"cannot connect to any of {a}: nothing is listening")
    assert f"; {b}: no TLS configured" in text


def test_other_zenoh_messages_lose_their_source_locations() -> None:
    err = translate(zenoh.ZError("something new at /root/.cargo/x/y/z.rs:12. at /a/b.rs:3."))
    assert type(err) is TransportError
    assert str(err) == "zenoh: something new"
