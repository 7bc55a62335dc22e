"""Envelope v1 test vectors (tests/vectors/envelope-v1.json, see its README)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import pytest

from skyseal.crypto import (
    DecryptionKey,
    EncryptionKey,
    Family,
    Peer,
    Reason,
    Receiver,
    Rejected,
    SigningKey,
    StaticTrust,
    VerifyKey,
)

ROOT = Path(__file__).resolve().parents[2]
DOC: dict[str, Any] = json.loads((ROOT / "tests/vectors/envelope-v1.json").read_text())
BY_NAME = {v["name"]: v for v in DOC["vectors"]}

_spec = importlib.util.spec_from_file_location("make_vectors", ROOT / "scripts/make_vectors.py")
assert _spec is not None
assert _spec.loader is not None
make_vectors = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_vectors)


def _peer(entry: dict[str, Any]) -> Peer:
    fam = Family(entry["family"])
    return Peer(
        name=entry["name"],
        role=entry["role"],
        verify_key=VerifyKey.from_spki_der(bytes.fromhex(entry["signing_spki"])),
        encryption_key=EncryptionKey.from_raw(fam, bytes.fromhex(entry["encryption_public"])),
        revoked=entry.get("revoked", False),
        not_after_us=entry.get("not_after_us", 2**63 - 1),
    )


def _receiver(v: dict[str, Any]) -> Receiver:
    entry = DOC["keys"][v["receiver"]]
    dk = DecryptionKey.generate(Family(entry["family"]),
                                rng=make_vectors.derive(entry["encryption_label"]))
    assert dk.public().raw.hex() == entry["encryption_public"], "key derivation drifted"
    grants = DOC["grants"]
    kw: dict[str, Any] = {}
    if "max_payload" in v:
        kw["max_payload"] = v["max_payload"]
    if "late_checks_burst" in v:
        kw["late_checks_burst"] = v["late_checks_burst"]
    return Receiver(
        trust=StaticTrust(_peer(e) for e in DOC["keys"].values()),
        authorize=lambda peer, ke: ke in grants.get(peer.name, ()),
        clock=lambda: DOC["clock_us"],
        decryption_key=dk,
        suites=v.get("suites", DOC["default_suites"]),
        started_at_us=v.get("started_at_us", DOC["receiver_started_at_us"]),
        max_age_seconds=DOC["max_age_seconds"],
        max_skew_seconds=DOC["max_skew_seconds"],
        **kw,
    )


def test_every_reason_has_a_vector() -> None:
    expected = {v["expect"] for v in DOC["vectors"]} - {"ok"}
    assert expected == {r.value for r in Reason}


def test_signing_keys_rederive_from_labels() -> None:
    for entry in DOC["keys"].values():
        sk = SigningKey.generate(Family(entry["family"]),
                                 rng=make_vectors.derive(entry["signing_label"]))
        assert sk.public().spki_der.hex() == entry["signing_spki"]


@pytest.mark.parametrize("name", list(BY_NAME))
def test_vector(name: str) -> None:
    v = BY_NAME[name]
    rcv = _receiver(v)
    for prior in v.get("before", []):  # each with its own outcome (e.g. late)
        p = BY_NAME[prior]
        if p["expect"] == "ok":
            rcv.open(bytes.fromhex(p["envelope"]), keyexpr=p["keyexpr"])
        else:
            with pytest.raises(Rejected) as prior_info:
                rcv.open(bytes.fromhex(p["envelope"]), keyexpr=p["keyexpr"])
            assert prior_info.value.reason.value == p["expect"]
    data = bytes.fromhex(v["envelope"])
    ct = v.get("content_type")
    if v["expect"] == "ok":
        opened = rcv.open(data, keyexpr=v["keyexpr"], content_type=ct)
        assert opened.payload.hex() == v["payload"]
    else:
        with pytest.raises(Rejected) as info:
            rcv.open(data, keyexpr=v["keyexpr"], content_type=ct)
        assert info.value.reason.value == v["expect"]


def test_generator_reproduces_outcomes(tmp_path: Path) -> None:
    """Re-running the generator yields vectors with the same names and outcomes."""
    fresh = make_vectors.build()
    assert [(v["name"], v["expect"]) for v in fresh["vectors"]] == [
        (v["name"], v["expect"]) for v in DOC["vectors"]]
    det = {v["name"]: v["envelope"] for v in fresh["vectors"]}
    # ed25519 signed-only envelopes involve no HPKE and no hedged signature: byte-exact
    assert det["valid-ed25519-signed"] == BY_NAME["valid-ed25519-signed"]["envelope"]
    assert det["valid-p256-signed"] == BY_NAME["valid-p256-signed"]["envelope"]
    for name in BY_NAME:  # so are the signed-only sequence-jump vectors
        if name.startswith(("seq-jump-", "seq-max-")):
            assert det[name] == BY_NAME[name]["envelope"], name
