"""What every ``skyseal`` command shares, run as the installed console script.

Connect and listen failures are one line naming the endpoint (never Zenoh's
Rust source locations); Ctrl-C while the command modules are still being
imported is ``skyseal: interrupted`` and status 130; ``--version``; help text
that speaks of the product.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import time
import weakref
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path

import pytest

from skyseal.cli import _parser
from skyseal.lab import free_port, keystore_fleet

SKYSEAL = str(Path(sys.executable).with_name("skyseal"))
"""The console script pip made from ``[project.scripts]`` (what a user runs)."""

GRANTS = """
[[grant]]
role = "gcs"
publish = ["fleet/**"]

[[grant]]
role = "uav"
subscribe = ["fleet/**"]
"""


def env(**extra: str) -> dict[str, str]:
    e = {k: v for k, v in os.environ.items()
         if k not in ("SKYSEAL_KEYSTORE", "SKYSEAL_PASSPHRASE")}
    e.update(PYTHONUNBUFFERED="1", **extra)
    return e


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([SKYSEAL, *args], capture_output=True, text=True, timeout=90,
                          env=env(), check=False)


def one_line_error(r: subprocess.CompletedProcess[str], *needles: str) -> str:
    """The single stderr line of a failed command, holding every needle."""
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert len(err.splitlines()) == 1, err
    assert err.startswith("skyseal: "), err
    for raw in (".rs:", "Traceback", "Unable to connect"):
        assert raw not in err, err
    for needle in needles:
        assert needle in err, err
    return err


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("global") / "fleet"
    return keystore_fleet(root, (("gcs1", "gcs"), ("uav1", "uav")), grants=GRANTS).root


@pytest.fixture
def busy() -> Iterator[str]:
    """A loopback TCP endpoint that is bound and listening (its port is in use)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield f"tcp/127.0.0.1:{s.getsockname()[1]}"
    s.close()


def node(fleet: Path, name: str) -> tuple[str, ...]:
    return ("--keystore", str(fleet), "--node", name, "--static-trust")


# --- connect and listen failures ---------------------------------------------------------


def test_nothing_listening(fleet: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = run("echo", "fleet/**", *node(fleet, "uav1"), "--connect", ep)
    assert one_line_error(r) == (f"skyseal: cannot connect to {ep}: nothing is listening there "
                                 "(is the router running? is this its address?)")
    r = run("pub", "fleet/uav1/cmd/x", "hi", *node(fleet, "gcs1"), "--connect", ep)
    one_line_error(r, f"cannot connect to {ep}: nothing is listening there")


def test_tls_endpoint_without_certificates(fleet: Path) -> None:
    ep = f"tls/127.0.0.1:{free_port()}"
    r = run("pub", "fleet/uav1/cmd/x", "hi", *node(fleet, "gcs1"), "--connect", ep)
    one_line_error(r, f"cannot connect to {ep}: no TLS configured")
    r = run("echo", "fleet/**", *node(fleet, "uav1"), "--listen", ep)
    one_line_error(r, f"cannot listen on {ep}: no TLS certificate and private key")
    ep = f"quic/127.0.0.1:{free_port()}"
    r = run("echo", "fleet/**", *node(fleet, "uav1"), "--listen", ep)
    one_line_error(r, f"cannot listen on {ep}: no TLS certificate and private key")


def test_busy_listen_port(fleet: Path, busy: str) -> None:
    r = run("echo", "fleet/**", *node(fleet, "uav1"), "--listen", busy)
    one_line_error(r, f"cannot listen on {busy}: the port is in use")
    r = run("router", "--listen", busy)
    one_line_error(r, f"cannot listen on {busy}: the port is in use")


def test_malformed_endpoints(fleet: Path) -> None:
    r = run("pub", "fleet/uav1/cmd/x", "hi", *node(fleet, "gcs1"), "--connect", "tcp/127.0.0.1")
    one_line_error(r, "tcp/127.0.0.1: no port")
    r = run("echo", "fleet/**", *node(fleet, "uav1"), "--listen", "bogus/127.0.0.1:1")
    one_line_error(r, "bogus/127.0.0.1:1: unknown protocol 'bogus'")
    r = run("router", "--listen", "tcp/127.0.0.1:70000")
    one_line_error(r, "tcp/127.0.0.1:70000: '70000' is not a port")


def test_router_tls_listen_needs_a_config() -> None:
    ep = f"tls/127.0.0.1:{free_port()}"
    err = one_line_error(run("router", "--listen", ep), f"--listen {ep}", "--config FILE")
    hint = re.search(r"`(skyseal [^`]+)`", err)
    assert hint is not None, err
    assert run(*hint.group(1).split()[1:]).returncode == 0  # the hint runs as printed


def test_keyservice_client_with_nothing_listening(fleet: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = run("keyservice", "--keystore", str(fleet), "--mode", "client", "--connect", ep)
    one_line_error(r, f"cannot connect to {ep}: nothing is listening there")


def test_gateway_with_nothing_listening(fleet: Path, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    config = tmp_path / "gateway.toml"
    config.write_text(f"""
[node]
keystore = "{fleet}"
name = "uav1"
[session]
mode = "client"
connect = ["{ep}"]
[ros]
domain_id = 0
[[route]]
name = "cmd"
direction = "inbound"
keyexpr = "fleet/${{name}}/cmd/vehicle_command"
topic = "/fmu/in/vehicle_command"
type = "px4_msgs/msg/VehicleCommand"
roles = ["gcs"]
[route.allowed_commands]
gcs = ["VEHICLE_CMD_NAV_LAND"]
""")
    r = run("gateway", "--config", str(config))
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert all(line.startswith("skyseal gateway: warning: ") for line in err[:-1]), err
    assert err[-1] == (f"skyseal: cannot connect to {ep}: nothing is listening there "
                       "(is the router running? is this its address?)"), err


# --- early Ctrl-C ------------------------------------------------------------------------


def _interrupt_after(lines_after_main: int | None, delay: float) -> tuple[int, list[str]]:
    """Start ``skyseal keys list`` on a missing keystore (status 2 once it ran), send
    SIGINT once ``lines_after_main`` modules have been imported after ``main`` began
    importing the command modules (``None``: after the first), then ``delay`` seconds more.

    ``PYTHONPROFILEIMPORTTIME`` makes Python print one stderr line per import as it
    finishes: the command modules are imported by ``main`` only, so the first
    ``skyseal.cli._`` line says main is running. Returns the status and the stderr lines
    that are not import-time lines."""
    proc = subprocess.Popen([SKYSEAL, "keys", "list", "--keystore", "/nonexistent/skyseal"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env(PYTHONPROFILEIMPORTTIME="1"))
    assert proc.stderr is not None
    seen: list[str] = []
    counted = -1  # imports since main began; -1: not yet
    while True:
        line = proc.stderr.readline()
        if not line:
            break
        seen.append(line)
        if counted < 0 and re.search(r"\|\s+skyseal\.cli\._", line):
            counted = 0
        elif counted >= 0:
            counted += 1
        if counted >= (lines_after_main or 0):
            time.sleep(delay)
            proc.send_signal(signal.SIGINT)
            break
    out, rest = proc.communicate(timeout=90)
    del out
    lines = [ln for ln in (*seen, *rest.splitlines()) if ln.strip()
             and not ln.startswith("import time:")]
    return proc.returncode, [ln.rstrip("\n") for ln in lines]


@pytest.mark.parametrize(("after", "delay"), [(None, 0.0), (20, 0.0), (100, 0.0),
                                              (None, 0.05), (None, 0.15)])
def test_ctrl_c_while_the_command_modules_import(after: int | None, delay: float) -> None:
    """The first case lands while ``main`` imports the command modules (they take a few
    hundred ms), so it is an interruption; a later one may find the command done
    (status 2, its own one-line error): never a traceback."""
    rc, lines = _interrupt_after(after, delay)
    assert not any("Traceback" in ln or "KeyboardInterrupt" in ln for ln in lines), lines
    if after is None and delay == 0.0:
        assert (rc, lines) == (130, ["skyseal: interrupted"])
    else:
        assert (rc, lines) == (130, ["skyseal: interrupted"]) or (
            rc == 2 and len(lines) == 1 and lines[0].startswith("skyseal: ")), (rc, lines)


def test_ctrl_c_inside_an_import_callback_still_interrupts(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """A Ctrl-C that lands inside one of importlib's callbacks while the command modules
    import (a weakref callback here, as CI once caught it): raised there, Python prints
    it as "Exception ignored" and drops it, and the command runs on. Noted instead, it
    ends the command as an interruption once the imports are done."""
    from skyseal import cli  # noqa: PLC0415 - the module under test, patched below

    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    real = cli._parser

    class Token:
        pass

    def parser_hit_in_a_callback() -> argparse.ArgumentParser:
        token = Token()
        ref = weakref.ref(token, lambda _r: signal.raise_signal(signal.SIGINT))
        del token  # the callback runs now, and Ctrl-C arrives inside it
        assert ref() is None
        return real()

    monkeypatch.setattr(cli, "_parser", parser_hit_in_a_callback)
    assert cli.main(["keys", "list", "--keystore", "/nonexistent/skyseal"]) == 130
    assert capsys.readouterr().err == "skyseal: interrupted\n"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


# --- version and help ----------------------------------------------------------------------


def test_version_is_the_installed_distributions() -> None:
    r = run("--version")
    assert (r.returncode, r.stdout, r.stderr) == (0, f"skyseal {metadata.version('skyseal')}\n",
                                                  "")


def _helps(parser: argparse.ArgumentParser, path: str) -> Iterator[tuple[str, str]]:
    yield path, parser.format_help()
    for action in parser._actions:  # argparse keeps its sub-parsers only here
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _helps(sub, f"{path} {name}")


def test_help_speaks_of_the_product_not_of_issues() -> None:
    """Every ``--help`` of every command and sub-command: no "issue 11", "the transport
    issue", "issue's" (``keys issue`` and "issues certificates" are the product)."""
    issue = re.compile(r"\bissue\s+\d+|\bissue's|\b(?:the|first|foundation|transport|gateway)"
                       r"\s+issue\b(?!\s+(?:a|certificates?)\b)", re.IGNORECASE)
    found = [(path, m.group(0)) for path, text in _helps(_parser(), "skyseal")
             if (m := issue.search(" ".join(text.split()))) is not None]
    assert found == []
    assert issue.search("exit 1 when a target of the foundation issue is missed")  # can fail


def test_a_list_of_suites_is_suites_everywhere() -> None:
    """``echo --suites`` and ``bench crypto --suites`` take lists; so does ``bench gateway``
    (its old ``--suite`` spelling, in earlier docs, still works)."""
    parser = _parser()
    for flag in ("--suites", "--suite"):
        args = parser.parse_args(["bench", "gateway", flag, "ed25519,ed25519-stream"])
        assert args.suite == "ed25519,ed25519-stream"


def _actions(parser: argparse.ArgumentParser, path: str) -> Iterator[tuple[str, argparse.Action]]:
    for action in parser._actions:  # argparse has no public walk
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _actions(sub, f"{path} {name}")
        else:
            yield path, action


def test_one_flag_name_per_idea() -> None:
    """A shown ``--json`` is a switch that prints JSON (no argument) in every command;
    a file a command writes is ``--out`` (``keys issue -o`` and ``--output`` too)."""
    shown = [(path, a) for path, a in _actions(_parser(), "skyseal")
             if a.help != argparse.SUPPRESS]
    json_flags = [(path, a.nargs) for path, a in shown if "--json" in a.option_strings]
    assert json_flags
    assert all(nargs == 0 for _, nargs in json_flags), json_flags
    outputs = [(path, a.option_strings) for path, a in shown
               if {"--output", "-o"} & set(a.option_strings)]
    assert outputs
    assert all("--out" in opts for _, opts in outputs), outputs
    # the old spelling of attack's report file still parses
    args = _parser().parse_args(["attack", "--json", "r.json"])
    assert args.json == "r.json"


# --- pipes and insecure endpoints --------------------------------------------------------


def test_a_reader_that_went_away_ends_the_command_quietly(fleet: Path) -> None:
    """`skyseal keys list | head -0`: no `[Errno 32] Broken pipe` line, no traceback,
    the status a shell gives a command its pipe closed on."""
    p = subprocess.Popen([SKYSEAL, "keys", "list", "--keystore", str(fleet)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env())
    assert p.stdout is not None
    assert p.stderr is not None
    p.stdout.close()  # the reader is gone before the first write
    with p.stderr:
        err = p.stderr.read().decode()
    assert p.wait(timeout=90) == 141, err
    assert err == ""


def test_an_insecure_listen_says_where_allow_insecure_goes(fleet: Path) -> None:
    r = run("keyservice", "--keystore", str(fleet), "--listen", "tcp/0.0.0.0:7447")
    one_line_error(r, "allow_insecure = true", "--config FILE")


def test_a_peer_key_service_does_not_claim_a_connection_it_lacks(fleet: Path) -> None:
    """A Zenoh peer opens whether or not its connect endpoint answers (it retries in the
    background): its ready line says it is connecting, not that it is connected."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([SKYSEAL, "keyservice", "--keystore", str(fleet), "--connect", ep],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        assert p.stdout is not None
        ready = ""
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "ready:" not in ready:
            ready = p.stdout.readline()
            assert ready or p.poll() is None, "the key service ended before it was ready"
        assert f"connecting to {ep}" in ready, ready
        assert "connected to" not in ready, ready
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
