"""``skyseal keys rotate-authority`` and ``retire-authority`` through a real process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from skyseal.keyring import Keystore


def _run(ks: Path, home: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("SKYSEAL_") and k != "XDG_DATA_HOME"}
    env["HOME"] = str(home)
    return subprocess.run([sys.executable, "-m", "skyseal", "keys", *args, "--keystore", str(ks)],
                          capture_output=True, text=True, timeout=60, check=False, env=env)


def test_rotate_then_retire(tmp_path: Path) -> None:
    ks, home = tmp_path / "ks", tmp_path / "home"
    home.mkdir()
    assert _run(ks, home, "init-authority", "--no-passphrase").returncode == 0
    old_pin = Keystore(ks).authority_certificate().pin
    no_rotation = _run(ks, home, "retire-authority")
    assert no_rotation.returncode == 2
    assert "no authority rotation" in no_rotation.stderr
    refused = _run(ks, home, "rotate-authority")  # the old key had none: ask for a choice
    assert refused.returncode == 2
    assert "--no-passphrase" in refused.stderr
    out = _run(ks, home, "rotate-authority", "--no-passphrase", "--window-days", "3")
    assert out.returncode == 0, out.stderr
    assert "next:" in out.stdout
    assert "retire-authority" in out.stdout
    store = Keystore(ks)
    transition = store.transition()
    assert transition is not None
    assert transition.old.pin == old_pin
    assert store.authority_certificate() == transition.new
    again = _run(ks, home, "rotate-authority", "--no-passphrase")
    assert again.returncode != 0
    assert "under way" in again.stderr
    done = _run(ks, home, "retire-authority")
    assert done.returncode == 0, done.stderr
    assert "key deleted" in done.stdout
    assert not (ks / "authority" / "retiring" / "authority.key").exists()
    crl = store.revocations()
    assert crl is not None
    assert crl.is_revoked(transition.backward_serial)


def test_help_says_what_happens() -> None:
    for cmd in ("rotate-authority", "retire-authority"):
        out = subprocess.run([sys.executable, "-m", "skyseal", "keys", cmd, "--help"],
                             capture_output=True, text=True, timeout=60, check=False)
        assert out.returncode == 0
        assert "examples:" in out.stdout
        assert "window" in out.stdout
