"""SessionConfig refuses what weakens a session unless told to accept it, then warns."""

from __future__ import annotations

from pathlib import Path

import pytest

from skyseal.transport import SessionConfig, TransportConfigError, endpoint_host, is_loopback

LOCAL = ("tcp/127.0.0.1:7447",)


@pytest.mark.parametrize(
    ("kwargs", "says"),
    [
        ({"mode": "peer", "listen": ("tcp/0.0.0.0:7447",)},
         "listen endpoint tcp/0.0.0.0:7447 is tcp/ without TLS on a non-loopback address"),
        ({"mode": "client", "connect": ("udp/10.0.0.1:7447",)},
         "connect endpoint udp/10.0.0.1:7447 is udp/ without TLS"),
        ({"mode": "peer", "listen": ("tcp/[::]:7447",)}, "tcp/[::]:7447 is tcp/ without TLS"),
        ({"connect": LOCAL, "mode": "client", "multicast_scouting": True},
         "multicast scouting is on"),
        ({"connect": LOCAL, "mode": "client", "gossip": True}, "gossip is on"),
        ({"connect": LOCAL, "mode": "client", "zenoh": {"adminspace/enabled": True}},
         "turns on adminspace"),
        ({"connect": LOCAL, "mode": "client", "zenoh": {"scouting/multicast/enabled": True}},
         "turns on scouting"),
        ({"connect": LOCAL, "mode": "client", "zenoh": {"scouting/gossip/enabled": True}},
         "turns on scouting"),
        ({"connect": LOCAL, "mode": "client",
          "zenoh": {"listen/endpoints": ["tcp/0.0.0.0:7448"]}},
         "listen endpoint tcp/0.0.0.0:7448 is tcp/ without TLS"),
        ({"connect": LOCAL, "mode": "client", "zenoh": {"listen/endpoints": {"peer": []}}},
         "names endpoints skyseal cannot check"),
        ({"connect": LOCAL, "mode": "client",
          "zenoh": {"transport/link/tls/enable_mtls": False}},
         "turns off transport/link/tls/enable_mtls"),
        ({"connect": LOCAL, "mode": "client",
          "zenoh": {"transport/link/tls/verify_name_on_connect": False}},
         "turns off transport/link/tls/verify_name_on_connect"),
    ],
)
def test_a_weakness_is_refused_then_accepted_with_a_warning(kwargs: dict[str, object],
                                                           says: str) -> None:
    with pytest.raises(TransportConfigError, match="allow_insecure") as err:
        SessionConfig(**kwargs)  # type: ignore[arg-type]  # parametrized keyword arguments
    assert says in str(err.value)
    accepted = SessionConfig(**kwargs, allow_insecure=True)  # type: ignore[arg-type]  # parametrized keywords
    assert any(says in w for w in accepted.warnings())


def test_hardened_sessions_have_no_weakness_and_no_warning() -> None:
    tls = SessionConfig(mode="client", connect=("tls/10.0.0.1:7447", "quic/10.0.0.1:7448"),
                        zenoh={"transport/shared_memory/enabled": False, "scouting/delay": 0,
                               "adminspace/enabled": False})
    assert tls.weaknesses() == ()
    assert tls.warnings() == ()


def test_plain_loopback_is_allowed_and_named_in_one_warning_line() -> None:
    conf = SessionConfig(mode="peer", listen=("tcp/127.0.0.1:7447",),
                         connect=("tcp/localhost:7448",))
    assert conf.weaknesses() == ()
    (line,) = conf.warnings()
    assert "tcp/127.0.0.1:7447, tcp/localhost:7448: no TLS" in line


def test_defaults_are_gossip_and_multicast_off() -> None:
    conf = SessionConfig(mode="client", connect=LOCAL)
    assert (conf.gossip, conf.multicast_scouting, conf.allow_insecure) == (False, False, False)
    assert SessionConfig.from_dict({"mode": "client", "connect": list(LOCAL)}).gossip is False


def test_endpoint_tuning_overrides_are_not_endpoints() -> None:
    conf = SessionConfig(mode="client", connect=LOCAL,
                         zenoh={"connect/retry": {"period_init_ms": 50}, "connect/timeout_ms": 500})
    assert conf.weaknesses() == ()
    with pytest.raises(TransportConfigError, match=r"connect endpoint tcp/10\.0\.0\.1:1"):
        SessionConfig(mode="client", connect=LOCAL,
                      zenoh={"connect": {"endpoints": ["tcp/10.0.0.1:1"]}})


def test_unknown_override_key_is_one_clear_error() -> None:
    with pytest.raises(TransportConfigError) as err:
        SessionConfig(mode="client", connect=LOCAL, zenoh={"invented/key": 1})
    assert str(err.value) == "zenoh override 'invented/key': unknown key"


def test_from_file_names_the_weakness_and_accepts_allow_insecure(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text('[session]\nmode = "peer"\nlisten = ["tcp/0.0.0.0:7447"]\n',
                    encoding="utf-8")
    with pytest.raises(TransportConfigError, match=r"s\.toml: listen endpoint"):
        SessionConfig.from_file(path)
    path.write_text('[session]\nmode = "peer"\nlisten = ["tcp/0.0.0.0:7447"]\n'
                    "allow_insecure = true\n", encoding="utf-8")
    assert SessionConfig.from_file(path).allow_insecure is True
    path.write_text('[session]\nmode = "peer"\ngossip = "yes"\n', encoding="utf-8")
    with pytest.raises(TransportConfigError, match="gossip must be true or false"):
        SessionConfig.from_file(path)


@pytest.mark.parametrize(
    ("endpoint", "proto", "host", "loopback"),
    [
        ("tcp/127.0.0.1:7447", "tcp", "127.0.0.1", True),
        ("tls/[::1]:7447", "tls", "::1", True),
        ("tcp/localhost:7447", "tcp", "localhost", True),
        ("udp/10.0.0.1:7447#iface=eth0", "udp", "10.0.0.1", False),
        ("tls/drone.example:7447?x=1", "tls", "drone.example", False),
        ("tcp/0.0.0.0:7447", "tcp", "0.0.0.0", False),  # noqa: S104 - parsed, never bound
    ],
)
def test_endpoint_host_and_loopback(endpoint: str, proto: str, host: str,
                                    loopback: bool) -> None:
    assert endpoint_host(endpoint) == (proto, host)
    assert is_loopback(host) is loopback
