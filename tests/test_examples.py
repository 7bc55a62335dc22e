"""Every script in examples/ runs and says what it should."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from skyseal.keyring import parse_grants

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_quickstart() -> None:
    out = subprocess.run([sys.executable, str(EXAMPLES / "quickstart.py")], capture_output=True,
                         text=True, timeout=60, check=True)
    assert "uav1 got b'land now' from gcs1 (seq 1)" in out.stdout
    assert "rejected (replayed)" in out.stdout


def test_the_docs_show_the_example_grants() -> None:
    """README's walk-through and docs/gateway.md grant what examples/grants.toml does.

    (The walk-through itself runs in tests/test_doc_commands.py; examples/grants.toml
    against examples/gateway.toml's routes in tests/bridge_ros2/test_reach.py.)
    """
    expected = parse_grants((EXAMPLES / "grants.toml").read_text(encoding="utf-8"))
    readme = (EXAMPLES.parent / "README.md").read_text(encoding="utf-8")
    walk = readme.split("cat > grants.toml <<'EOF'", 1)[1].split("\n", 1)[1].split("\nEOF\n")[0]
    assert parse_grants(walk) == expected
    gateway = (EXAMPLES.parent / "docs/gateway.md").read_text(encoding="utf-8")
    shown = gateway.split("examples/grants.toml:\n\n  ```text\n", 1)[1].split("  ```", 1)[0]
    assert parse_grants(textwrap.dedent(shown)) == expected
