"""Package boundaries from DESIGN.md: crypto and keyring stay free of I/O stacks."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("skyseal.crypto", ("zenoh", "rclpy", "pymavlink")),
        ("skyseal.keyring", ("zenoh", "rclpy", "pymavlink")),
        ("skyseal.transport", ("rclpy", "pymavlink")),
        ("skyseal.bridge_ros2", ("pymavlink",)),  # the MAVLink sink comes from flight, lazily
    ],
)
def test_packages_import_only_their_middleware(package: str, forbidden: tuple[str, ...]) -> None:
    code = (
        "import sys, importlib, pkgutil\n"
        f"pkg = importlib.import_module({package!r})\n"
        "for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "    importlib.import_module(m.name)\n"
        f"bad = sorted(n for n in sys.modules if n.split('.')[0] in {forbidden!r})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "", f"{package} pulled in {out.stdout.strip()}"


def test_the_check_itself_can_fail() -> None:
    """The probe above detects an import when one happens."""
    code = "import sys, json\nprint(','.join(n for n in sys.modules if n == 'json'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "json"
