"""Every script in examples/ runs and says what it should."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_quickstart() -> None:
    out = subprocess.run([sys.executable, str(EXAMPLES / "quickstart.py")], capture_output=True,
                         text=True, timeout=60, check=True)
    assert "uav1 got b'land now' from gcs1 (seq 1)" in out.stdout
    assert "rejected (replayed)" in out.stdout


def test_readme_walkthrough_keys_part(tmp_path: Path) -> None:
    """README "Using it": the commands up to the policy run as printed (the rest needs a router)."""
    readme = (EXAMPLES.parent / "README.md").read_text(encoding="utf-8")
    block = readme.split("## Using it", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    lines = block.splitlines()
    last = max(i for i, line in enumerate(lines) if line.startswith("$S keys policy"))
    script = "\n".join(["set -eu", f"S='{sys.executable} -m skyseal'", *lines[:last + 1]])
    env = {k: v for k, v in os.environ.items() if not k.startswith("SKYSEAL_")}
    env["HOME"] = str(tmp_path)
    run = subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                         timeout=120, check=False, env=env)
    assert run.returncode == 0, run.stderr
    key = (tmp_path / "fleet/authority/authority.key").read_bytes()
    assert b"ENCRYPTED PRIVATE KEY" in key  # the walk-through protects the authority key
    assert "signed policy serial 1" in run.stdout
    assert run.stdout.count("issued certificate for") == 2
