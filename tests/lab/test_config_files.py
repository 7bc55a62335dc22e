"""The harness writes the configuration files its commands read so they pass the
keystore's file rule under any umask (docs/keystore.md §3)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from skyseal.keyring._files import read_public
from skyseal.lab._fleet import write_config


def test_a_config_written_under_umask_002_is_readable_by_the_commands(tmp_path: Path) -> None:
    """Ubuntu's default umask for users, 002, makes ``write_text`` files 0664, which the
    commands refuse as group-writable: the harness writes 0644 itself."""
    old = os.umask(0o002)
    try:
        path = write_config(tmp_path / "gateway.toml", "[node]\n")
        again = write_config(tmp_path / "gateway.toml", "[node]\nname = 'uav1'\n")
    finally:
        os.umask(old)
    assert path == again
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert read_public(path, what="route file") == b"[node]\nname = 'uav1'\n"
