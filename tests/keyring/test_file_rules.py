"""One permission rule for every keystore file and directory read; serials unique by construction.

Issue 10: a world-writable keystore root or ``nodes/`` and a symlinked node
directory were accepted; a reused ``serial=`` made one revocation revoke two
nodes. CI runs as root: root passes every access check, but not these mode
checks, so each case below fails the same way for any user.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

import pytest
from keyring_support import NOW

from skyseal.keyring import (
    Authority,
    IssueRefusedError,
    KeyPermissionError,
    KeyringValueError,
    Keystore,
    KeystoreError,
    KeystoreExistsError,
    NodeIdentity,
    PassphraseError,
)
from skyseal.keyring._authority import SERIAL_BITS, new_serial
from skyseal.keyring._files import check_dir, read_passphrase, read_private, read_public


def mode(path: Path) -> int:
    return stat.S_IMODE(path.lstat().st_mode)


def message(exc: pytest.ExceptionInfo[BaseException]) -> str:
    text = str(exc.value)
    assert text
    assert "\n" not in text
    return text


@pytest.fixture
def ks(tmp_path: Path, authority: Authority) -> Keystore:
    """A keystore with the authority, one certified node, a policy, a peer and a MAVLink key."""
    store = Keystore(tmp_path / "ks")
    store.create_authority(authority, unprotected=True, now=NOW)
    node = NodeIdentity.generate("uav1", role="uav")
    store.create_node(node)
    cert, _ = store.issue(authority, node.request(), role="uav", now=NOW)
    store.install_certificate(cert)
    peer = NodeIdentity.generate("gcs1", role="gcs")
    gcs_cert, _ = store.issue(authority, peer.request(), role="gcs", now=NOW)
    store.add_peer(gcs_cert)
    store.publish_policy(authority, [], now=NOW)
    store.create_mavlink_key("uav1")
    store.new_token(name="uav2", role="uav", now=NOW)
    return store


def read_everything(store: Keystore) -> None:
    """What the commands read: node (keys, cert), trust (every cert, CRL), policy, tokens."""
    store.load_node("uav1")
    store.trust()
    store.policies()
    store.load_authority()
    assert list(store.tokens().records())
    store.copy_mavlink_key("uav1", store.root.parent / f"copy-{os.urandom(4).hex()}")


def test_the_fixture_keystore_passes_the_rule(ks: Keystore) -> None:
    """New keystores are made right: 0700 directories, 0600 private and 0644 public files."""
    for d in (ks.root, ks.authority_dir, ks.authority_dir / "tokens", ks.nodes_dir,
              ks.node_dir("uav1"), ks.peers_dir, ks.mavlink_dir, ks.authority_dir / "issued"):
        assert mode(d) == 0o700, d
    for f in (ks.authority_dir / "authority.key", ks.node_dir("uav1") / "signing.key",
              ks.node_dir("uav1") / "encryption.key", ks.mavlink_key_path("uav1")):
        assert mode(f) == 0o600, f
    for f in (ks.authority_dir / "authority.crt", ks.authority_dir / "crl.pem",
              ks.authority_dir / "policy.bin", ks.node_dir("uav1") / "node.crt"):
        assert mode(f) == 0o644, f
    read_everything(ks)


SHARED = ["", "nodes", "peers", "authority/issued"]
PRIVATE = ["authority", "authority/tokens", "nodes/uav1", "mavlink"]


@pytest.mark.parametrize("where", SHARED, ids=lambda w: w or "root")
@pytest.mark.parametrize("bad", [0o777, 0o770, 0o702, 0o1777], ids=oct)
def test_group_or_world_writable_directory_is_refused(ks: Keystore, where: str, bad: int
                                                      ) -> None:
    d = ks.root / where if where else ks.root
    d.chmod(bad)
    try:
        with pytest.raises(KeyPermissionError) as info:
            read_everything(ks)
        text = message(info)
        assert text == (f"{d} is writable by group or others (mode {bad:04o}); "
                        f"fix it with: chmod 700 {d}")
    finally:
        d.chmod(0o700)
    read_everything(ks)


@pytest.mark.parametrize("where", SHARED, ids=lambda w: w or "root")
def test_a_readable_shared_directory_is_accepted(ks: Keystore, where: str) -> None:
    """0755 for the root, nodes/, peers/, issued/: nothing private is exposed by listing them."""
    (ks.root / where if where else ks.root).chmod(0o755)
    read_everything(ks)


@pytest.mark.parametrize("where", PRIVATE)
@pytest.mark.parametrize("bad", [0o750, 0o705, 0o755, 0o770], ids=oct)
def test_private_directory_needs_0700(ks: Keystore, where: str, bad: int) -> None:
    d = ks.root / where
    d.chmod(bad)
    try:
        with pytest.raises(KeyPermissionError) as info:
            read_everything(ks)
        assert message(info) == (f"{d} is accessible by group or others (mode {bad:04o}); "
                                 f"fix it with: chmod 700 {d}")
    finally:
        d.chmod(0o700)


def test_symlinked_node_directory_is_refused(ks: Keystore, tmp_path: Path) -> None:
    real = tmp_path / "elsewhere"
    d = ks.node_dir("uav1")
    d.rename(real)
    d.symlink_to(real, target_is_directory=True)
    assert "uav1" in ks.node_names()  # listed, then refused when read
    for read in (lambda: ks.load_node("uav1"), ks.trust, lambda: ks.node_certificate("uav1")):
        with pytest.raises(KeystoreError) as info:
            read()
        assert message(info) == f"{d} is a symbolic link; a directory must be a real directory"


@pytest.mark.parametrize("where", ["", "nodes", "peers", "authority", "authority/tokens",
                                   "mavlink"], ids=lambda w: w or "root")
def test_any_symlinked_keystore_directory_is_refused(ks: Keystore, tmp_path: Path,
                                                     where: str) -> None:
    d = ks.root / where if where else ks.root
    real = tmp_path / "real"
    d.rename(real)
    d.symlink_to(real, target_is_directory=True)
    with pytest.raises(KeystoreError, match=r"is a symbolic link; a .* must be a real directory"):
        read_everything(ks)


def test_writes_refuse_an_unsafe_directory_too(ks: Keystore) -> None:
    """Nothing is written into a world-writable nodes/ (a key there could be swapped)."""
    ks.nodes_dir.chmod(0o777)
    with pytest.raises(KeyPermissionError, match="chmod 700"):
        ks.create_node(NodeIdentity.generate("uav9", role="uav"))
    assert not (ks.nodes_dir / "uav9" / "signing.key").exists()


@pytest.mark.parametrize("name", ["authority/authority.crt", "authority/crl.pem",
                                  "authority/policy.bin", "nodes/uav1/node.crt",
                                  "nodes/uav1/request.csr"])
def test_group_writable_public_file_is_refused(ks: Keystore, name: str) -> None:
    f = ks.root / name
    f.chmod(0o664)
    with pytest.raises(KeyPermissionError) as info:
        read_everything(ks)
    assert message(info) == (f"{f} is writable by group or others (mode 0664); "
                             f"fix it with: chmod 644 {f}")


def test_symlinked_public_file_is_refused(ks: Keystore, tmp_path: Path) -> None:
    f = ks.node_dir("uav1") / "node.crt"
    real = tmp_path / "node.crt"
    f.rename(real)
    f.symlink_to(real)
    with pytest.raises(KeystoreError) as info:
        ks.load_node("uav1")
    assert message(info) == f"{f} is a symbolic link; a certificate must be a regular file"


def test_token_records_under_the_rule(ks: Keystore) -> None:
    record = next(iter(ks.tokens().records()))
    path = ks.authority_dir / "tokens" / f"{record.id_hex}.json"
    path.chmod(0o644)
    with pytest.raises(KeyPermissionError, match="chmod 600"):
        ks.tokens().get(record.token_id)


def test_file_primitives(tmp_path: Path) -> None:
    public = tmp_path / "p"
    public.write_bytes(b"pub")
    public.chmod(0o644)
    assert read_public(public) == b"pub"
    public.chmod(0o444)
    assert read_public(public) == b"pub"
    for bad in (0o646, 0o664, 0o666):
        public.chmod(bad)
        with pytest.raises(KeyPermissionError, match=re.escape(f"fix it with: chmod 644 {public}")):
            read_public(public)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    for read in (read_public, read_private):  # refused, and the open does not block
        with pytest.raises(KeystoreError, match="is not a regular file"):
            read(fifo)
    with pytest.raises(KeystoreError, match="is not a directory"):
        check_dir(public)
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    check_dir(d, private=True)
    d.chmod(0o711)
    check_dir(d)
    with pytest.raises(KeyPermissionError, match=re.escape(f"fix it with: chmod 700 {d}")):
        check_dir(d, private=True)


def test_passphrase_file_rule(tmp_path: Path) -> None:
    """The one reader of passphrase files: a private file; one trailing newline stripped."""
    f = tmp_path / "pass"
    f.write_bytes(b" two words \r\n")
    f.chmod(0o600)
    assert read_passphrase(f) == b" two words "
    f.write_bytes(b"x\n\n")
    assert read_passphrase(f) == b"x\n"
    f.chmod(0o644)
    with pytest.raises(KeyPermissionError) as info:
        read_passphrase(f)
    assert message(info) == (f"{f} is accessible by group or others (mode 0644); "
                             f"fix it with: chmod 600 {f}")
    f.chmod(0o600)
    link = tmp_path / "link"
    link.symlink_to(f)
    with pytest.raises(KeystoreError) as linked:
        read_passphrase(link)
    assert message(linked) == f"{link} is a symbolic link; a passphrase file must be a regular file"
    f.write_bytes(b"\n")
    with pytest.raises(PassphraseError, match="is empty"):
        read_passphrase(f)


# --- serials -----------------------------------------------------------------------------


def test_default_serials_are_159_random_bits(authority: Authority, uav: NodeIdentity) -> None:
    serials = {authority.issue(uav.request(), now=NOW).serial for _ in range(20)}
    assert len(serials) == 20
    assert all(0 < s < 2**SERIAL_BITS for s in serials)
    assert authority.issued_serials() == serials
    drawn = iter([bytes(20), b"\xff" * 20])
    assert new_serial(lambda n: next(drawn)) == 2**SERIAL_BITS - 1  # a zero draw is redrawn


def test_reused_serial_is_refused_by_the_authority(authority: Authority, uav: NodeIdentity
                                                   ) -> None:
    authority.issue(uav.request(), now=NOW, serial=42)
    other = NodeIdentity.generate("uav2", role="uav")
    with pytest.raises(IssueRefusedError) as info:
        authority.issue(other.request(), now=NOW, serial=42)
    assert "serial 2a was already issued by authority 'test-authority'" in message(info)
    with pytest.raises(KeyringValueError):
        authority.issue(other.request(), now=NOW, serial=True)  # a bool is not a serial
    told = Authority(authority.signing_key, authority.certificate, issued_serials=[7])
    with pytest.raises(IssueRefusedError, match="serial 7 was already issued"):
        told.issue(other.request(), now=NOW, serial=7)


def test_reused_serial_is_refused_by_the_keystore(ks: Keystore, authority: Authority) -> None:
    """Across processes: a freshly loaded authority still cannot reuse a recorded serial."""
    recorded = ks.node_certificate("uav1")
    assert recorded is not None
    loaded = ks.load_authority()
    newcomer = NodeIdentity.generate("uav3", role="uav")
    before = sorted(p.name for p in (ks.authority_dir / "issued").iterdir())
    with pytest.raises(IssueRefusedError) as info:
        ks.issue(loaded, newcomer.request(), role="uav", now=NOW, serial=recorded.serial)
    assert f"serial {recorded.serial_hex} was already issued" in message(info)
    assert sorted(p.name for p in (ks.authority_dir / "issued").iterdir()) == before
    # the key service's path: issue in memory, then record; a second certificate with a
    # recorded serial is not recorded
    twin = loaded.issue(newcomer.request(), now=NOW, serial=recorded.serial)
    with pytest.raises(KeystoreExistsError, match=f"serial {recorded.serial_hex} was already"):
        ks.save_issued(twin)
    cert, _ = ks.issue(loaded, newcomer.request(), role="uav", now=NOW, serial=12345)
    assert cert.serial == 12345
