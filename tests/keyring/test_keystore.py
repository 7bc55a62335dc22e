"""The on-disk keystore: modes, O_EXCL, passphrases, one-line errors for bad files."""

from __future__ import annotations

import datetime as dt
import os
import stat
from pathlib import Path

import pytest
from keyring_support import GRANTS, NOW

from skyseal.crypto import DecryptionKey, Family, SigningKey
from skyseal.keyring import (
    Authority,
    CorruptFileError,
    ForeignFileError,
    IssueRefusedError,
    KeyPermissionError,
    KeyringValueError,
    Keystore,
    KeystoreError,
    KeystoreExistsError,
    KeystoreNotFoundError,
    NodeIdentity,
    PassphraseError,
    RevocationReason,
    RollbackError,
    default_root,
    parse_grants,
)
from skyseal.keyring._files import read_private, write_new

PASS = b"correct horse battery staple"


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def one_line(exc: pytest.ExceptionInfo[BaseException]) -> str:
    text = str(exc.value)
    assert "\n" not in text
    assert text
    return text


@pytest.fixture
def store(tmp_path: Path) -> Keystore:
    return Keystore(tmp_path / "ks")


@pytest.fixture
def with_authority(store: Keystore, authority: Authority) -> Keystore:
    store.create_authority(authority, unprotected=True, now=NOW)
    return store


def test_default_root_is_read_only_when_asked(tmp_path: Path) -> None:
    assert default_root({"SKYSEAL_KEYSTORE": str(tmp_path)}) == tmp_path
    assert default_root({"XDG_DATA_HOME": "/data"}) == Path("/data/skyseal")
    assert default_root({"XDG_DATA_HOME": "relative"}) == Path.home() / ".local/share/skyseal"
    assert default_root({}) == Path.home() / ".local/share/skyseal"


def test_authority_files_and_modes(with_authority: Keystore, authority: Authority) -> None:
    d = with_authority.authority_dir
    assert mode(d / "authority.key") == 0o600
    assert mode(d) == 0o700
    assert mode(d / "authority.crt") == 0o644
    assert b"PRIVATE KEY" not in (d / "authority.crt").read_bytes()
    loaded = with_authority.load_authority()
    assert loaded.certificate == authority.certificate
    assert loaded.signing_key.public() == authority.signing_key.public()
    crl = with_authority.revocations()
    assert crl is not None
    assert crl.number == 1
    assert not crl.serials


def test_o_excl_never_overwrites(with_authority: Keystore, authority: Authority,
                                 tmp_path: Path) -> None:
    before = (with_authority.authority_dir / "authority.key").read_bytes()
    with pytest.raises(KeystoreExistsError) as info:
        with_authority.create_authority(Authority.create(now=NOW), unprotected=True)
    assert "refusing to overwrite" in one_line(info)
    assert (with_authority.authority_dir / "authority.key").read_bytes() == before
    node = NodeIdentity.generate("uav1", role="uav")
    with_authority.create_node(node)
    with pytest.raises(KeystoreExistsError):
        with_authority.create_node(NodeIdentity.generate("uav1", role="uav"))
    target = tmp_path / "file"
    write_new(target, b"one", mode=0o600)
    with pytest.raises(KeystoreExistsError):
        write_new(target, b"two", mode=0o600)
    assert target.read_bytes() == b"one"


def test_private_key_readable_by_others_is_refused(with_authority: Keystore) -> None:
    key = with_authority.authority_dir / "authority.key"
    for bad in (0o644, 0o640, 0o604, 0o660, 0o602):
        key.chmod(bad)
        with pytest.raises(KeyPermissionError) as info:
            with_authority.load_authority()
        text = one_line(info)
        assert str(key) in text
        assert f"chmod 600 {key}" in text
    key.chmod(0o600)
    with_authority.load_authority()
    key.chmod(0o400)  # read-only for the owner is fine
    with_authority.load_authority()


def test_symlinked_private_key_refused(with_authority: Keystore, tmp_path: Path) -> None:
    key = with_authority.authority_dir / "authority.key"
    real = tmp_path / "real.key"
    key.rename(real)
    key.symlink_to(real)
    with pytest.raises(KeystoreError, match="symbolic link") as info:
        with_authority.load_authority()
    one_line(info)


def test_passphrase_round_trip(store: Keystore, authority: Authority) -> None:
    store.create_authority(authority, passphrase=PASS, now=NOW)
    key_pem = (store.authority_dir / "authority.key").read_bytes()
    assert b"ENCRYPTED PRIVATE KEY" in key_pem
    assert store.load_authority(passphrase=PASS).certificate == authority.certificate
    with pytest.raises(PassphraseError, match="no passphrase was given") as info:
        store.load_authority()
    one_line(info)
    with pytest.raises(PassphraseError, match="wrong passphrase") as info:
        store.load_authority(passphrase=b"wrong")
    one_line(info)
    assert store.authority_key_protected()


def test_authority_key_needs_a_passphrase_unless_opted_out(store: Keystore,
                                                           authority: Authority) -> None:
    for kwargs in ({}, {"passphrase": None}, {"passphrase": b""},
                   {"passphrase": PASS, "unprotected": True}, {"unprotected": 1}):
        with pytest.raises(KeyringValueError) as info:
            store.create_authority(authority, now=NOW, **kwargs)  # type: ignore[arg-type]  # wrong types on purpose
        one_line(info)
        assert not store.authority_dir.exists()  # refused before anything is written
    store.create_authority(authority, unprotected=True, now=NOW)
    assert b"ENCRYPTED" not in (store.authority_dir / "authority.key").read_bytes()
    assert not store.authority_key_protected()


def test_node_passphrase_round_trip_pq(store: Keystore) -> None:
    node = NodeIdentity.generate("uav1", role="uav", family=Family.PQ)
    store.create_node(node, passphrase=PASS)
    loaded = store.load_node("uav1", passphrase=PASS)
    assert loaded.sender_id == node.sender_id
    assert loaded.decryption_key.public() == node.decryption_key.public()
    with pytest.raises(PassphraseError):
        store.load_node("uav1", passphrase=b"nope")


def test_node_files_and_install(with_authority: Keystore, authority: Authority) -> None:
    node = NodeIdentity.generate("uav1", role="uav")
    d = with_authority.create_node(node)
    assert {p.name for p in d.iterdir()} == {"signing.key", "encryption.key", "request.csr"}
    assert mode(d / "signing.key") == mode(d / "encryption.key") == 0o600
    assert mode(d) == mode(with_authority.nodes_dir) == 0o700
    request = with_authority.node_request("uav1")
    cert, path = with_authority.issue(authority, request, role="uav", now=NOW)
    assert path.parent.name == "issued"
    assert path.name == f"uav1-{cert.serial_hex}.crt"
    with_authority.install_certificate(cert)
    loaded = with_authority.load_node("uav1")
    assert loaded.certificate == cert
    assert with_authority.node_names() == ["uav1"]
    trust = with_authority.trust()
    assert trust.peer(node.sender_id) is not None


def test_missing_things_are_one_line_not_found(store: Keystore) -> None:
    for call in (store.authority_certificate, store.load_authority, store.trusted_authority,
                 lambda: store.load_node("uav1")):
        with pytest.raises(KeystoreNotFoundError) as info:
            call()
        one_line(info)
    store.root.mkdir()
    with pytest.raises(KeystoreNotFoundError, match=r"no node 'uav1' in .* \(it holds no node\)"):
        store.load_node("uav1")


def test_a_missing_keystore_is_named_not_a_missing_node(tmp_path: Path) -> None:
    """Issue 12: `--keystore nofleet` was reported as `no node 'uav1' in nofleet`."""
    missing = Keystore(tmp_path / "nofleet")
    for call in (lambda: missing.load_node("uav1"), lambda: missing.node_certificate("uav1"),
                 lambda: missing.node_request("uav1")):
        with pytest.raises(KeystoreNotFoundError) as info:
            call()
        assert str(info.value) == (f"no keystore at {missing.root}: the directory does not exist "
                                   "(check --keystore / $SKYSEAL_KEYSTORE)")
    (tmp_path / "afile").write_text("")
    with pytest.raises(KeystoreError, match="afile is not a directory"):
        Keystore(tmp_path / "afile").load_node("uav1")


# a PEM frame around garbage (split so no scanner mistakes it for a real key)
_FAKE_PEM = b"-----BEGIN " + b"PRIVATE KEY-----\nAAAA\n-----END " + b"PRIVATE KEY-----\n"


@pytest.mark.parametrize("content", [b"", b"garbage", _FAKE_PEM])
def test_corrupt_private_key(with_authority: Keystore, content: bytes) -> None:
    key = with_authority.authority_dir / "authority.key"
    key.unlink()
    write_new(key, content, mode=0o600)
    with pytest.raises(CorruptFileError) as info:
        with_authority.load_authority()
    assert str(key) in one_line(info)


def test_corrupt_certificate(with_authority: Keystore) -> None:
    crt = with_authority.authority_dir / "authority.crt"
    crt.write_bytes(b"-----BEGIN CERTIFICATE-----\nnope\n-----END CERTIFICATE-----\n")
    with pytest.raises(CorruptFileError) as info:
        with_authority.authority_certificate()
    assert str(crt) in one_line(info)


def test_foreign_key_family(store: Keystore) -> None:
    """A P-256 key where the node's certificate request has an Ed25519 key."""
    store.create_node(NodeIdentity.generate("uav1", role="uav"))
    key = store.node_dir("uav1") / "signing.key"
    key.unlink()
    write_new(key, SigningKey.generate(Family.P256).to_pem(), mode=0o600)
    with pytest.raises(ForeignFileError, match=r"holds a p256 key.*an ed25519 key") as info:
        store.load_node("uav1")
    assert str(key) in one_line(info)


def test_foreign_key_same_family(store: Keystore) -> None:
    store.create_node(NodeIdentity.generate("uav1", role="uav"))
    key = store.node_dir("uav1") / "encryption.key"
    key.unlink()
    write_new(key, DecryptionKey.generate().to_pem(), mode=0o600)
    with pytest.raises(ForeignFileError, match="does not belong to node 'uav1'") as info:
        store.load_node("uav1")
    one_line(info)


def test_swapped_key_files(store: Keystore) -> None:
    store.create_node(NodeIdentity.generate("uav1", role="uav"))
    d = store.node_dir("uav1")
    sig, enc = (d / "signing.key").read_bytes(), (d / "encryption.key").read_bytes()
    for name, data in (("signing.key", enc), ("encryption.key", sig)):
        (d / name).unlink()
        write_new(d / name, data, mode=0o600)
    with pytest.raises(ForeignFileError) as info:
        store.load_node("uav1")
    one_line(info)


def test_certificate_from_another_authority(with_authority: Keystore,
                                            other_authority: Authority) -> None:
    node = NodeIdentity.generate("uav1", role="uav")
    with_authority.create_node(node)
    foreign = other_authority.issue(node.request(), now=NOW)
    with pytest.raises(ForeignFileError, match="not issued by authority") as info:
        with_authority.install_certificate(foreign)
    one_line(info)
    with pytest.raises(ForeignFileError):
        with_authority.add_peer(foreign)
    (with_authority.node_dir("uav1") / "node.crt").write_bytes(foreign.to_pem())
    with pytest.raises(ForeignFileError):
        with_authority.load_node("uav1")
    with pytest.raises(ForeignFileError):
        with_authority.trust()


def test_policy_and_revocation_serials(with_authority: Keystore, authority: Authority) -> None:
    node = NodeIdentity.generate("uav1", role="uav")
    cert, _ = with_authority.issue(authority, node.request(), role="uav", now=NOW)
    p1 = with_authority.publish_policy(authority, parse_grants(GRANTS), now=NOW)
    p2 = with_authority.publish_policy(authority, parse_grants(GRANTS), now=NOW)
    assert (p1.serial, p2.serial) == (1, 2)
    crl = with_authority.revoke(authority, [cert.serial], reason=RevocationReason.SUPERSEDED,
                                now=NOW)
    assert crl.number == 2
    assert crl.is_revoked(cert.serial)
    again = with_authority.revoke(authority, [cert.serial], now=NOW)
    assert again.number == 3
    assert again.entries[0].reason is RevocationReason.SUPERSEDED
    peer = with_authority.trust().peer(node.sender_id)
    assert peer is not None
    assert peer.revoked


def test_node_side_import_never_goes_back(tmp_path: Path, authority: Authority) -> None:
    node_store = Keystore(tmp_path / "node")
    node_store.pin_authority(authority.certificate)
    node_store.pin_authority(authority.certificate)  # idempotent
    with pytest.raises(ForeignFileError):
        node_store.pin_authority(Authority.create(now=NOW).certificate)
    grants = parse_grants(GRANTS)
    assert node_store.import_policy(authority.sign_policy(grants, serial=2, now=NOW))
    assert not node_store.import_policy(authority.sign_policy(grants, serial=2, now=NOW))
    with pytest.raises(RollbackError):
        node_store.import_policy(authority.sign_policy(grants, serial=1, now=NOW))
    assert node_store.import_revocations(authority.revocation_list([], number=3, now=NOW))
    with pytest.raises(RollbackError):
        node_store.import_revocations(authority.revocation_list([], number=2, now=NOW))
    assert node_store.policies().current is not None
    assert node_store.policies().current.serial == 2  # type: ignore[union-attr]  # a None here fails the test anyway


def test_read_private_checks_the_open_file(tmp_path: Path) -> None:
    path = tmp_path / "k"
    path.write_bytes(b"x")
    os.chmod(path, 0o666)  # noqa: S103 - the point of the test
    with pytest.raises(KeyPermissionError):
        read_private(path)
    with pytest.raises(KeystoreError, match="not a regular file"):
        read_private(tmp_path)


def test_mavlink_key_is_private_random_hex_and_never_overwritten(store: Keystore,
                                                                 tmp_path: Path) -> None:
    path = store.create_mavlink_key("uav1")
    assert path == store.root / "mavlink" / "uav1.key"
    assert mode(path) == 0o600
    assert mode(path.parent) == 0o700
    text = path.read_bytes()
    assert len(text) == 65
    assert text.endswith(b"\n")
    key = bytes.fromhex(text[:64].decode("ascii"))
    assert any(key)
    other = store.create_mavlink_key("uav2")
    assert other.read_bytes() != text  # fresh randomness per key
    with pytest.raises(KeystoreExistsError, match="refusing to overwrite"):
        store.create_mavlink_key("uav1")
    assert path.read_bytes() == text
    with pytest.raises(KeyringValueError, match="invalid"):
        store.create_mavlink_key("../uav1")
    with pytest.raises(KeyringValueError, match="not all zero"):
        store.create_mavlink_key("zero", rng=bytes)
    assert not store.mavlink_key_path("zero").exists()

    copy = store.copy_mavlink_key("uav1", tmp_path / "vehicle.key")
    assert copy.read_bytes() == text
    assert mode(copy) == 0o600
    with pytest.raises(KeystoreExistsError, match="refusing to overwrite"):
        store.copy_mavlink_key("uav1", copy)
    with pytest.raises(KeystoreNotFoundError):
        store.copy_mavlink_key("ghost", tmp_path / "ghost.key")
    path.chmod(0o644)
    with pytest.raises(KeyPermissionError, match="chmod 600"):
        store.copy_mavlink_key("uav1", tmp_path / "leak.key")
    assert not (tmp_path / "leak.key").exists()


def test_issue_grants_only_the_operators_role(with_authority: Keystore,
                                              authority: Authority) -> None:
    climber = NodeIdentity.generate("uav5", role="gcs")
    with pytest.raises(IssueRefusedError) as info:
        with_authority.issue(authority, climber.request(), role="uav", now=NOW)
    assert "asks for role 'gcs', but the role granted is 'uav'" in one_line(info)
    assert with_authority.issued() == []
    cert, _ = with_authority.issue(authority, climber.request(), role="gcs", now=NOW)
    assert (cert.name, cert.role) == ("uav5", "gcs")


def test_issue_refuses_a_live_name_and_a_replayed_request(with_authority: Keystore,
                                                          authority: Authority) -> None:
    gcs = NodeIdentity.generate("gcs1", role="gcs")
    first, _ = with_authority.issue(authority, gcs.request(), role="gcs", now=NOW)
    impostor = NodeIdentity.generate("gcs1", role="gcs")
    for request in (impostor.request(), gcs.request()):  # an attacker's, and a replay
        with pytest.raises(IssueRefusedError) as info:
            with_authority.issue(authority, request, role="gcs", now=NOW)
        expected = f"'gcs1' already has a valid certificate (serial {first.serial_hex}"
        assert expected in one_line(info)
    assert with_authority.issued() == [first]
    crl = with_authority.revocations()
    assert crl is not None
    assert crl.number == 1  # nothing revoked by a refusal

    # the same key under a second name is refused even as a replacement
    twin = NodeIdentity(name="gcs9", role="gcs", signing_key=gcs.signing_key,
                        decryption_key=gcs.decryption_key)
    for replace in (False, True):
        with pytest.raises(IssueRefusedError, match="already certified as 'gcs1'"):
            with_authority.issue(authority, twin.request(), role="gcs", replace=replace, now=NOW)

    # replace: the old one is revoked (superseded) in the same step; one live certificate
    second, _ = with_authority.issue(authority, impostor.request(), role="gcs", replace=True,
                                     now=NOW)
    crl = with_authority.revocations()
    assert crl is not None
    assert crl.number == 2
    assert [(e.serial, e.reason) for e in crl.entries] == [
        (first.serial, RevocationReason.SUPERSEDED)]
    assert with_authority.live_certificates("gcs1", now=NOW) == [second]

    # a revoked or an expired certificate no longer holds the name
    with_authority.revoke(authority, [second.serial], now=NOW)
    third, _ = with_authority.issue(authority, gcs.request(), role="gcs", now=NOW,
                                    validity=dt.timedelta(days=1))
    later = NOW + dt.timedelta(days=2)
    # ... but revoked keys are never certified again (issue 12), even as a replacement;
    # keys whose certificate was superseded (gcs's first) or expired (third) may be
    for replace in (False, True):
        with pytest.raises(IssueRefusedError, match=r"the keys of this request for 'gcs1' were "
                           rf"revoked \(serial {second.serial_hex}, unspecified\)"):
            with_authority.issue(authority, impostor.request(), role="gcs", now=later,
                                 replace=replace)
    fourth, _ = with_authority.issue(authority, gcs.request(), role="gcs", now=later)
    assert with_authority.live_certificates("gcs1", now=later) == [fourth]
    assert third not in with_authority.live_certificates(now=later)


def test_new_token_refuses_a_live_name(with_authority: Keystore, authority: Authority) -> None:
    uav = NodeIdentity.generate("uav1", role="uav")
    cert, _ = with_authority.issue(authority, uav.request(), role="uav", now=NOW)
    with pytest.raises(IssueRefusedError) as info:
        with_authority.new_token(name="uav1", role="uav", now=NOW)
    assert "'uav1' already has a valid certificate" in one_line(info)
    assert list(with_authority.tokens().records()) == []
    with pytest.raises(KeyringValueError, match="needs this keystore's authority"):
        with_authority.new_token(name="uav1", role="uav", now=NOW, replace=True)
    with pytest.raises(KeyringValueError, match="needs this keystore's authority"):
        with_authority.new_token(name="uav1", role="uav", now=NOW, replace=True,
                                 authority=Authority.create(now=NOW))
    _, record = with_authority.new_token(name="uav1", role="uav", now=NOW, replace=True,
                                         authority=authority)
    assert (record.name, record.role) == ("uav1", "uav")
    crl = with_authority.revocations()
    assert crl is not None
    assert [(e.serial, e.reason) for e in crl.entries] == [
        (cert.serial, RevocationReason.SUPERSEDED)]
    with_authority.new_token(name="uav1", role="uav", now=NOW)  # no live certificate now
