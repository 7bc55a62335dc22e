"""Package boundaries from DESIGN.md: crypto and keyring stay free of I/O stacks, the
harness never imports the CLI, and the CLI stays thin argument handling."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import skyseal.cli


def _imported(package: str, forbidden: tuple[str, ...]) -> list[str]:
    """The modules named by ``forbidden`` (or below them) that importing every module of
    ``package`` pulls in, in a fresh interpreter."""
    code = (
        "import sys, importlib, pkgutil\n"
        f"pkg = importlib.import_module({package!r})\n"
        "for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "    importlib.import_module(m.name)\n"
        f"bad = sorted(n for n in sys.modules if any(n == f or n.startswith(f + '.')\n"
        f"                                           for f in {forbidden!r}))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    return [n for n in out.stdout.strip().split(",") if n]


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("skyseal.crypto", ("zenoh", "rclpy", "pymavlink")),
        ("skyseal.keyring", ("zenoh", "rclpy", "pymavlink")),
        ("skyseal.transport", ("rclpy", "pymavlink")),
        ("skyseal.bridge_ros2", ("pymavlink",)),  # the MAVLink sink comes from flight, lazily
        # the harness may use every package but the CLI, which is thin and calls into it
        ("skyseal.lab", ("skyseal.cli",)),
    ],
)
def test_packages_import_only_their_middleware(package: str, forbidden: tuple[str, ...]) -> None:
    bad = _imported(package, forbidden)
    assert bad == [], f"{package} pulled in {','.join(bad)}"


def test_the_check_itself_can_fail() -> None:
    """The probe above detects an import when one happens, a dotted name included."""
    code = "import sys, json\nprint(','.join(n for n in sys.modules if n == 'json'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "json"
    assert "skyseal.transport" in _imported("skyseal.bridge_ros2", ("skyseal.transport",))


CLI_LINE_BUDGET = 400
"""Lines a ``skyseal/cli`` module may have: parse arguments, call the packages, print."""

CLI_EXEMPT = {
    # it holds eleven `skyseal keys` subcommands (init-authority, new-node, issue, policy,
    # revoke, list, show, export-public, enroll-token, mavlink-key, import; zenoh-config
    # is _zenoh_config.py's, rotate-authority and retire-authority _keys_rotation.py's),
    # each a short handler over skyseal.keyring with its parser, help text and examples;
    # its size is the count of subcommands, not logic. It has its own, larger ceiling.
    "_keys.py": 1000,
}


def test_cli_modules_are_thin() -> None:
    """Demo, benches and other harness code live in skyseal.lab, not in the CLI."""
    root = Path(skyseal.cli.__file__).parent
    sizes = {p.name: len(p.read_text(encoding="utf-8").splitlines())
             for p in sorted(root.glob("*.py"))}
    over = {name: n for name, n in sizes.items() if n > CLI_EXEMPT.get(name, CLI_LINE_BUDGET)}
    assert over == {}, f"skyseal/cli modules over their line budget: {over}"
    assert set(CLI_EXEMPT) <= set(sizes), "an exemption names a module that is gone"
