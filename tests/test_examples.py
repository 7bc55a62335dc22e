"""Every script in examples/ runs and says what it should."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_quickstart() -> None:
    out = subprocess.run([sys.executable, str(EXAMPLES / "quickstart.py")], capture_output=True,
                         text=True, timeout=60, check=True)
    assert "uav1 got b'land now' from gcs1 (seq 1)" in out.stdout
    assert "rejected (replayed)" in out.stdout
