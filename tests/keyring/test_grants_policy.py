"""Grants files, the signed policy document, and the never-older policy store."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from keyring_support import GRANTS, NOW

from skyseal.crypto import Family, Peer
from skyseal.keyring import (
    Authority,
    Fleet,
    Grant,
    KeyExprError,
    KeyringError,
    KeyringValueError,
    NodeIdentity,
    Policy,
    PolicyError,
    PolicyStore,
    RollbackError,
    parse_grants,
    read_grants,
)


def peer(name: str, role: str, *, revoked: bool = False) -> Peer:
    node = NodeIdentity.generate(name, role=role)
    return Peer(name=name, role=role, verify_key=node.signing_key.public(),
                encryption_key=node.decryption_key.public(), revoked=revoked)


@pytest.fixture
def policy(authority: Authority) -> Policy:
    return authority.sign_policy(parse_grants(GRANTS), serial=7, now=NOW)


def test_parse_grants() -> None:
    grants = parse_grants(GRANTS)
    assert grants[0] == Grant(role="gcs", publish=("fleet/*/cmd/**",),
                              subscribe=("fleet/*/telemetry/**",))
    assert grants[2].name == "logger"
    assert grants[2].publish == ()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[[grant]\nrole = 'x'", "invalid TOML"),
        ("grants = []", "unknown top-level key"),
        ("grant = 3", "array of tables"),
        ("[[grant]]\npublish = ['a']", "exactly one of 'name' and 'role'"),
        ("[[grant]]\nname = 'a'\nrole = 'b'\npublish = ['a']", "exactly one"),
        ("[[grant]]\nrole = 'uav'", "allows nothing"),
        ("[[grant]]\nrole = 'uav'\npublish = 'a/b'", "list of strings"),
        ("[[grant]]\nrole = 'uav'\npublsh = ['a']", "unknown grant key"),
        ("[[grant]]\nrole = 'uav'\npublish = ['a//b']", "empty chunk"),
        ("[[grant]]\nrole = 'uav'\npublish = ['a/x${name}']", "whole chunk"),
        ("[[grant]]\nrole = 'u v'\npublish = ['a']", "invalid node role"),
    ],
)
def test_bad_grants(text: str, message: str) -> None:
    with pytest.raises(PolicyError, match=message) as info:
        parse_grants(text, source="g.toml")
    assert str(info.value).startswith("g.toml: ")
    assert "\n" not in str(info.value)


def test_read_grants_file(tmp_path: Path) -> None:
    path = tmp_path / "grants.toml"
    path.write_text(GRANTS)
    assert len(read_grants(path)) == 3
    with pytest.raises(PolicyError, match="cannot read"):
        read_grants(tmp_path / "missing.toml")


def test_sign_and_load(authority: Authority, policy: Policy) -> None:
    loaded = Policy.load(policy.to_bytes(), authority=authority.certificate)
    assert loaded.serial == 7
    assert loaded.issued_at == NOW
    assert loaded.grants == policy.grants
    assert loaded.digest == policy.digest
    assert policy.to_bytes()[:5] == b"SKSP\x01"


def test_wrong_signer(authority: Authority, other_authority: Authority, policy: Policy) -> None:
    with pytest.raises(PolicyError, match="another authority"):
        Policy.load(policy.to_bytes(), authority=other_authority.certificate)
    # right pin, wrong key: header copied, signed by another key
    forged = other_authority.sign_policy(policy.grants, serial=8, now=NOW).to_bytes()
    forged = forged[:24] + bytes.fromhex(authority.certificate.pin) + forged[40:]
    with pytest.raises(PolicyError, match="signature is invalid"):
        Policy.load(forged, authority=authority.certificate)


def test_every_byte_flip_is_refused(authority: Authority, policy: Policy) -> None:
    data = policy.to_bytes()
    for i in range(len(data)):
        flipped = bytearray(data)
        flipped[i] ^= 0x01
        with pytest.raises(PolicyError):
            Policy.load(bytes(flipped), authority=authority.certificate)


def test_truncated_and_extended(authority: Authority, policy: Policy) -> None:
    data = policy.to_bytes()
    for bad in (data[:-1], data + b"\0", data[:10], b""):
        with pytest.raises(PolicyError):
            Policy.load(bad, authority=authority.certificate)


def test_unknown_version(authority: Authority, policy: Policy) -> None:
    data = bytearray(policy.to_bytes())
    data[4] = 2
    with pytest.raises(PolicyError, match="unsupported policy document version 2"):
        Policy.load(bytes(data), authority=authority.certificate)


def test_non_canonical_body_refused_even_if_signed(authority: Authority) -> None:
    """A correctly signed document whose body is not the canonical encoding."""
    import hashlib  # noqa: PLC0415

    body = b'{"grants": []}'  # a space: not canonical
    head = struct.pack(">4sB3sQQ16sI", b"SKSP", 1, b"\0\0\0", 1, 0,
                       bytes.fromhex(authority.certificate.pin), len(body))
    sig = authority.signing_key.sign(b"skyseal/v1/policy\x00" + hashlib.sha256(head + body)
                                     .digest())
    with pytest.raises(PolicyError, match="canonical"):
        Policy.load(head + body + sig, authority=authority.certificate)


def test_pq_authority_policy() -> None:
    authority = Authority.create(family=Family.PQ, now=NOW)
    policy = authority.sign_policy(parse_grants(GRANTS), serial=1, now=NOW)
    assert len(policy.to_bytes()) > 3309
    assert Policy.load(policy.to_bytes(), authority=authority.certificate).serial == 1


def test_may_publish_and_subscribe(policy: Policy) -> None:
    gcs, uav1, uav2, logger = (peer("gcs1", "gcs"), peer("uav1", "uav"), peer("uav2", "uav"),
                               peer("logger", "ops"))
    assert policy.may_publish(gcs, "fleet/uav1/cmd/setpoint")
    assert policy.may_publish(gcs, "fleet/uav1/cmd/**")  # every key of it
    assert not policy.may_publish(gcs, "fleet/uav1/telemetry/pos")
    assert not policy.may_publish(gcs, "fleet/uav1")
    assert policy.may_publish(uav1, "fleet/uav1/telemetry/pos")
    assert not policy.may_publish(uav1, "fleet/uav2/telemetry/pos")  # ${name} binds
    assert not policy.may_publish(uav2, "fleet/uav1/telemetry/pos")
    assert policy.may_subscribe(uav1, "fleet/uav1/cmd/**")
    assert not policy.may_subscribe(uav1, "fleet/*/cmd/**")  # wider than its grant
    assert policy.may_subscribe(gcs, "fleet/*/telemetry/**")
    assert policy.may_subscribe(logger, "**")
    assert not policy.may_publish(logger, "fleet/x")
    assert not policy.may_publish(peer("gcs1", "gcs", revoked=True), "fleet/uav1/cmd/x")
    with pytest.raises(KeyExprError):
        policy.may_publish(gcs, "fleet//x")
    with pytest.raises(KeyringValueError):
        policy.may_publish(object(), "fleet/x")  # type: ignore[arg-type]  # a wrong type on purpose


def test_placeholder_cannot_be_widened(policy: Policy, uav: NodeIdentity) -> None:
    """A Peer built with a wildcard 'name' gets nothing from ${name} grants."""
    sneaky = Peer(name="*", role="uav", verify_key=uav.signing_key.public())
    assert not policy.may_publish(sneaky, "fleet/uav1/telemetry/pos")
    assert not policy.may_publish(Peer(name="**", role="uav", verify_key=uav.signing_key
                                       .public()), "fleet/x/y/telemetry/pos")


def test_subscribers_and_recipients(policy: Policy) -> None:
    subs = policy.subscribers_of("fleet/uav1/cmd/setpoint")
    assert subs.names == {"logger"}
    assert subs.roles == set()
    assert subs.role_templates == {("uav", "fleet/${name}/cmd/**")}
    assert subs.admits(peer("uav1", "uav"))
    assert not subs.admits(peer("uav2", "uav"))
    tele = policy.subscribers_of("fleet/uav1/telemetry/pos")
    assert tele.roles == {"gcs"}
    assert tele.names == {"logger"}
    peers = [peer("gcs1", "gcs"), peer("uav1", "uav"), peer("uav2", "uav"),
             peer("logger", "ops"), peer("gcs2", "gcs", revoked=True)]
    got = policy.recipients("fleet/uav1/cmd/setpoint", peers)
    assert sorted(p.name for p in got) == ["logger", "uav1"]
    assert [p.encryption_key.rcpt_id for p in got if p.encryption_key] == sorted(
        p.encryption_key.rcpt_id for p in got if p.encryption_key)
    got = policy.recipients("fleet/uav1/telemetry/pos", peers)
    assert sorted(p.name for p in got) == ["gcs1", "logger"]  # gcs2 is revoked


def test_recipients_is_the_one_filter_publishers_use(policy: Policy) -> None:
    """Family, validity in µs and one peer per recipient id: what a SecurePublisher asks."""
    uav1 = peer("uav1", "uav")
    nist = NodeIdentity.generate("uav1", role="uav", family=Family.P256)
    uav1_nist = Peer(name="uav1", role="uav", verify_key=nist.signing_key.public(),
                     encryption_key=nist.decryption_key.public())
    assert uav1.encryption_key is not None
    twin = Peer(name="uav1", role="uav",  # re-certified signing key, same encryption key
                verify_key=NodeIdentity.generate("uav1", role="uav").signing_key.public(),
                encryption_key=uav1.encryption_key)
    logger = NodeIdentity.generate("logger", role="ops")
    late = Peer(name="logger", role="ops", verify_key=logger.signing_key.public(),
                encryption_key=logger.decryption_key.public(), not_before_us=2_000)
    peers = [uav1, uav1_nist, twin, late]
    key = "fleet/uav1/cmd/setpoint"
    assert {p.name for p in policy.recipients(key, peers)} == {"uav1", "logger"}
    ed = policy.recipients(key, peers, family=Family.ED25519, now_us=1_000)
    assert ed == (uav1,)  # not the NIST key, one per recipient id, logger not yet valid
    assert policy.recipients(key, peers, family=Family.P256) == (uav1_nist,)
    assert {p.name for p in policy.recipients(key, peers, now_us=2_000,
                                                family=Family.ED25519)} == {"uav1", "logger"}


def test_store_never_goes_back(authority: Authority, other_authority: Authority) -> None:
    grants = parse_grants(GRANTS)
    store = PolicyStore(authority.certificate)
    assert store.current is None
    p2 = authority.sign_policy(grants, serial=2, now=NOW)
    assert store.update(p2.to_bytes()) is True
    assert store.update(p2) is False  # the same document again
    with pytest.raises(RollbackError, match="older"):
        store.update(authority.sign_policy(grants, serial=1, now=NOW))
    with pytest.raises(RollbackError, match="conflicts"):
        store.update(authority.sign_policy(grants[:1], serial=2, now=NOW))
    assert store.current is not None
    assert store.current.digest == p2.digest
    p3 = authority.sign_policy(grants[:1], serial=3, now=NOW)
    assert store.update(p3) is True
    assert store.current.serial == 3
    with pytest.raises(PolicyError, match="another authority"):
        store.update(other_authority.sign_policy(grants, serial=9, now=NOW))


def test_bad_serial(authority: Authority) -> None:
    for serial in (0, -1, 2**64):
        with pytest.raises(KeyringValueError):
            authority.sign_policy((), serial=serial, now=NOW)


def test_fleet_set_policy_bumps_serial() -> None:
    fleet = Fleet.create(now=NOW)
    assert fleet.set_policy(GRANTS).serial == 1
    assert fleet.set_policy(GRANTS).serial == 2
    assert fleet.policies.current is not None
    assert fleet.policies.current.serial == 2


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_garbage_policy_raises_policy_error(data: bytes) -> None:
    authority = _AUTH
    with pytest.raises(KeyringError):
        Policy.load(b"SKSP\x01" + data, authority=authority)
    with pytest.raises(KeyringError):
        Policy.load(data, authority=authority)


_AUTH = Authority.create(now=NOW).certificate
