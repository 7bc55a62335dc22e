#!/usr/bin/env python3
"""Write tests/vectors/envelope-v1.json: envelope v1 test vectors.

Every key, epoch, content key and clock reading comes from a labelled,
deterministic generator, so the file holds no private key: a reader re-derives
a key from its label (``derive(label)`` below; the test does the same). HPKE
draws its ephemeral key inside OpenSSL and ML-DSA signs hedged, so re-running
this script changes the bytes of key blocks and of pq signatures, never the
outcome of a vector. Each invalid vector names the reason it must get.

Usage: python scripts/make_vectors.py [OUT.json]
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from skyseal.crypto import (
    DecryptionKey,
    Family,
    Peer,
    Sender,
    SigningKey,
    suite_by_name,
)
from skyseal.crypto._codec import (
    FIXED_LEN,
    FLAG_KEYBLOCK,
    KIND_DATA,
    SIG_LABEL,
    nonce_for,
    pack_header,
    parse,
)
from skyseal.crypto._stream import _mac_digest, envelope_overhead, receiver_mac
from skyseal.crypto._suites import SUITES

T0 = 1_800_000_000_000_000  # the vectors' clock, µs since the Unix epoch
KE = "fleet/uav1/cmd/setpoint"
CT = "ros2:px4_msgs/msg/TrajectorySetpoint"
P256_ORDER = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551  # n
GRANTS = {"gcs1": ["fleet/uav1/cmd/setpoint", "fleet/uav1/cmd/land"]}


def derive(label: str) -> Callable[[int], bytes]:
    """A deterministic byte source: SHA-256 in counter mode over ``label``."""
    counter = 0

    def rng(n: int) -> bytes:
        nonlocal counter
        out = b""
        while len(out) < n:
            out += hashlib.sha256(f"skyseal/test-vector/{label}/{counter}".encode()).digest()
            counter += 1
        return out[:n]

    return rng


def node_keys(name: str, family: Family) -> tuple[SigningKey, DecryptionKey]:
    return (SigningKey.generate(family, rng=derive(f"{name}/{family.value}/signing")),
            DecryptionKey.generate(family, rng=derive(f"{name}/{family.value}/encryption")))


class Clock:
    def __init__(self) -> None:
        self.now = T0

    def __call__(self) -> int:
        return self.now


def resign(env: bytes, key: SigningKey, sig_len: int) -> bytes:
    """Re-sign a modified envelope (models a malicious but valid sender)."""
    body = env[:-sig_len]
    return body + key.sign(SIG_LABEL + hashlib.sha256(body).digest())


def build() -> dict[str, object]:
    clock = Clock()
    keys: dict[str, dict[str, object]] = {}
    vectors: list[dict[str, object]] = []

    def register(name: str, role: str, family: Family, **extra: object) -> tuple[SigningKey,
                                                                                DecryptionKey]:
        sk, dk = node_keys(name, family)
        keys[f"{name}/{family.value}"] = {
            "name": name, "role": role, "family": family.value,
            "signing_label": f"{name}/{family.value}/signing",
            "encryption_label": f"{name}/{family.value}/encryption",
            "signing_spki": sk.public().spki_der.hex(),
            "encryption_public": dk.public().raw.hex(),
            **extra,
        }
        # the Peer this entry describes must be constructible
        Peer(name=name, role=role, verify_key=sk.public(), encryption_key=dk.public())
        return sk, dk

    def add(name: str, env: bytes, *, expect: str, receiver: str = "uav1/ed25519",
            payload: bytes | None = None, keyexpr: str = KE, content_type: str | None = None,
            suites: list[str] | None = None, before: list[str] | None = None,
            max_payload: int | None = None, started_at_us: int | None = None,
            late_checks_burst: int | None = None, note: str = "") -> None:
        v: dict[str, object] = {"name": name, "receiver": receiver, "keyexpr": keyexpr,
                                "envelope": env.hex(), "expect": expect, "note": note}
        if payload is not None:
            v["payload"] = payload.hex()
        if content_type is not None:
            v["content_type"] = content_type
        if suites is not None:
            v["suites"] = suites
        if before:
            v["before"] = before
        if max_payload is not None:
            v["max_payload"] = max_payload
        if started_at_us is not None:
            v["started_at_us"] = started_at_us
        if late_checks_burst is not None:
            v["late_checks_burst"] = late_checks_burst
        vectors.append(v)

    fams = {f: (register("gcs1", "gcs", f), register("uav1", "uav", f)) for f in Family}
    (gsk, _), (_, udk) = fams[Family.ED25519]
    _, u2dk = register("uav2", "uav", Family.ED25519)
    osk, _ = node_keys("outsider", Family.ED25519)  # not registered: unknown sender
    rsk, _ = register("gcs9", "gcs", Family.ED25519, revoked=True)
    xsk, _ = register("gcs8", "gcs", Family.ED25519, not_after_us=T0 - 1)
    isk, _ = register("insider", "gcs", Family.ED25519)  # valid identity, no grants

    def sender(sk: SigningKey, suite: str = "ed25519", label: str = "s",
               recipients: list[DecryptionKey] | None = None) -> Sender:
        rc = [] if suite.endswith("-signed") else [k.public() for k in (recipients or [udk])]
        return Sender(sk, clock=clock, suite=suite, recipients=rc, rng=derive(label))

    # valid vectors, one per suite
    for fam in Family:
        (sk, _), (_, dk) = fams[fam]
        for suite in (fam.value, f"{fam.value}-signed"):
            s = sender(sk, suite, f"valid/{suite}", [dk])
            payload = f"setpoint via {suite}".encode()
            add(f"valid-{suite}", s.seal(payload, keyexpr=KE, content_type=CT), expect="ok",
                receiver=f"uav1/{fam.value}", payload=payload, content_type=CT, suites=[suite])

    s = sender(gsk, label="main")
    first = s.seal(b"first", keyexpr=KE, content_type=CT)
    add("valid-first", first, expect="ok", payload=b"first", content_type=CT)
    add("replayed", first, expect="replayed", before=["valid-first"],
        note="the same envelope a second time")
    clock.now += 1000
    no_key = s.seal(b"second", keyexpr=KE, content_type=CT, include_key=False)
    add("valid-after-key", no_key, expect="ok", payload=b"second", before=["valid-first"],
        note="no key block: uses the key cached from valid-first")
    add("unknown-key", no_key, expect="unknown_key",
        note="no key block and the receiver never saw the key")
    add("key-announcement", s.key_envelope(keyexpr=KE), expect="ok", payload=b"")
    tagged = s.seal(b"tamper me", keyexpr=KE, include_key=True)
    add("bad-signature-flipped-ciphertext", tagged[:-70] + bytes([tagged[-70] ^ 1]) + tagged[-69:],
        expect="bad_signature")
    other = s.seal(b"other body", keyexpr=KE, include_key=True)
    add("bad-signature-moved", other[:-64] + tagged[-64:], expect="bad_signature",
        note="signature of one envelope attached to another")
    add("wrong-keyexpr", tagged, expect="wrong_keyexpr", keyexpr="fleet/uav1/cmd/land",
        note="captured on .../setpoint, replayed on .../land")
    add("wrong-content-type", s.seal(b"x", keyexpr=KE, content_type="ros2:std_msgs/msg/String",
                                     include_key=True),
        expect="wrong_content_type", content_type=CT)
    add("unsupported-suite-not-accepted", sender(gsk, "ed25519-signed").seal(b"x", keyexpr=KE),
        expect="unsupported_suite", note="signed-only where the route demands encryption")
    add("unsupported-suite-unknown-id", tagged[:5] + b"\x7f" + tagged[6:],
        expect="unsupported_suite")
    add("unsupported-version", tagged[:4] + b"\x02" + tagged[5:], expect="unsupported_version")
    add("malformed-empty", b"", expect="malformed")
    add("malformed-truncated", tagged[:FIXED_LEN + 3], expect="malformed")
    add("malformed-trailing", tagged + b"\x00", expect="malformed")
    add("malformed-magic", b"SKSX" + tagged[4:], expect="malformed")
    add("malformed-nonce", tagged[:52] + bytes(12) + tagged[64:], expect="malformed")
    add("too-large", s.seal(b"x" * 2048, keyexpr=KE, include_key=True), expect="too_large",
        max_payload=1024)
    add("unknown-sender", sender(osk, label="o").seal(b"x", keyexpr=KE), expect="unknown_sender")
    add("revoked", sender(rsk, label="r").seal(b"x", keyexpr=KE), expect="revoked")
    add("expired", sender(xsk, label="x").seal(b"x", keyexpr=KE), expect="expired")
    add("wrong-recipient", sender(gsk, label="w", recipients=[u2dk]).seal(b"x", keyexpr=KE),
        expect="wrong_recipient")
    add("not-authorized-insider", sender(isk, label="i").seal(b"x", keyexpr=KE),
        expect="not_authorized", note="valid identity, no publish grant")
    add("not-authorized-other-keyexpr", s.seal(b"x", keyexpr="fleet/uav1/cmd/arm",
                                               include_key=True),
        expect="not_authorized", keyexpr="fleet/uav1/cmd/arm")
    clock.now = T0 - 3_000_000
    add("stale-old", sender(gsk, label="old").seal(b"x", keyexpr=KE), expect="stale",
        note="3 s old; max_age is 2 s")
    # Late or stale (§6.1): over age, from a receiver that started 10 s earlier
    clock.now = T0 - 3_000_000
    late = sender(gsk, label="late").seal(b"late", keyexpr=KE)
    up = T0 - 10_000_000
    add("late", late, expect="late", started_at_us=up,
        note="3 s old (max_age 2 s), authentic, unknown to the window: verified, LATE")
    add("late-second-copy", late, expect="replayed", started_at_us=up, before=["late"],
        note="the same late envelope again: the window recorded it")
    add("stale-over-age-unchecked", late, expect="stale", started_at_us=up,
        late_checks_burst=0, note="over age with no late budget: STALE, no signature check")
    add("bad-signature-over-age", late[:-1] + bytes([late[-1] ^ 1]), expect="bad_signature",
        started_at_us=up, note="an over-age forgery with a known sender id")
    clock.now = T0 + 1_000_000
    add("stale-future", sender(gsk, label="fut").seal(b"x", keyexpr=KE), expect="stale",
        note="1 s ahead; max_skew is 0.5 s")
    clock.now = T0 - 1
    add("stale-before-receiver-start", sender(gsk, label="pre").seal(b"x", keyexpr=KE),
        expect="stale", note="1 µs before the receiver started (replay after a restart)")
    clock.now = T0
    # ECDSA malleability (§3): the twin (r, n - s) of a valid low-S p256 signature
    (psk, _), _ = fams[Family.P256]
    low = sender(psk, "p256-signed", label="high-s").seal(b"x", keyexpr=KE)
    s_low = int.from_bytes(low[-32:], "big")
    add("p256-high-s", low[:-32] + (P256_ORDER - s_low).to_bytes(32, "big"),
        expect="bad_signature", receiver="uav1/p256", suites=["p256-signed"],
        note="the (r, n - s) twin of a valid low-S signature: verifies in plain ECDSA, "
        "refused here (one encoding per signature)")
    bad = bytearray(sender(gsk, label="mal").seal(b"x", keyexpr=KE))
    bad[FIXED_LEN + len(KE) + 8 + 40] ^= 0xFF
    add("decrypt-failed-wrap", resign(bytes(bad), gsk, 64), expect="decrypt_failed",
        note="validly signed by a member, but its wrapped key is damaged")
    # Key-expression form (§2.2, §10): a member signs an envelope bound to a key that is
    # not concrete and puts it on that very key; MALFORMED whatever it arrived on
    signed_only = sender(gsk, "ed25519-signed", label="kexpr")
    for name, bound in (("wildcard", "fleet/uav*/cmd/setpoint"),
                        ("nul", "fleet/uav1/cmd/setp\x00int"),
                        ("empty-chunk", "fleet/uav1/cmd//etpoint"),
                        ("trailing-slash", "fleet/uav1/cmd/setpoin/")):
        assert len(bound) == len(KE)
        raw = bytearray(signed_only.seal(b"land", keyexpr=KE))
        raw[FIXED_LEN:FIXED_LEN + len(KE)] = bound.encode()
        add(f"malformed-keyexpr-{name}", resign(bytes(raw), gsk, 64), expect="malformed",
            keyexpr=bound, suites=["ed25519-signed"],
            note="validly signed by a member, bound to a key that is not concrete and "
            "put on that very key: MALFORMED even though it equals the arrival key")
    kc = bytearray(sender(gsk, label="kc").seal(b"x", keyexpr=KE))
    kc[len(kc) - 64 - (32 + 1 + 16)] ^= 0x01  # the body's first byte: the key commitment
    add("decrypt-failed-key-commitment", resign(bytes(kc), gsk, 64), expect="decrypt_failed",
        note="validly signed by a member, its key block and ciphertext intact, but the "
        "body's key commitment does not name the key the block wraps (§5)")

    # Sequence jumps (§6, the cost rule): a member that sets seq as it likes, re-signed.
    # Signed-only, so rewriting seq needs no re-encryption; the window is the same.
    def at_seq(env: bytes, seq: int) -> bytes:
        b = bytearray(env)
        b[32:40] = seq.to_bytes(8, "big")
        return resign(bytes(b), gsk, 64)

    top, window = 2**64 - 1, 1024
    signed = ["ed25519-signed"]
    j = sender(gsk, "ed25519-signed", label="jump")
    add("seq-jump-first", j.seal(b"jump", keyexpr=KE), expect="ok", payload=b"jump",
        suites=signed, note="seq 1 of the epoch")
    tmpl = j.seal(b"jump", keyexpr=KE)
    chain = ["seq-jump-first", "seq-jump-to-max"]
    add("seq-jump-to-max", at_seq(tmpl, top), expect="ok", payload=b"jump", suites=signed,
        before=chain[:1], note="seq 1 then 2^64-1: a jump of 2^64-2, O(1), the window resets")
    add("seq-jump-next-in-window", at_seq(tmpl, top - 1), expect="ok", payload=b"jump",
        suites=signed, before=chain, note="2^64-2 after 2^64-1: not seen yet, accepted")
    add("seq-jump-window-lowest", at_seq(tmpl, top - window + 1), expect="ok", payload=b"jump",
        suites=signed, before=chain, note="highest - 1024 + 1: the lowest number in the window")
    add("seq-jump-window-boundary", at_seq(tmpl, top - window), expect="replayed",
        suites=signed, before=chain, note="highest - 1024: outside the window, never seen")
    add("seq-jump-old", at_seq(tmpl, 2), expect="replayed", suites=signed, before=chain,
        note="seq 2 was skipped by the jump and is now far below the window")
    m = sender(gsk, "ed25519-signed", label="jump-max")
    tmpl = m.seal(b"max", keyexpr=KE)
    add("seq-max-first", at_seq(tmpl, top), expect="ok", payload=b"max", suites=signed,
        note="first envelope of its epoch at seq 2^64-1: a jump of 2^64-1 from the empty window")
    add("seq-max-then-next", at_seq(tmpl, top - 1), expect="ok", payload=b"max",
        suites=signed, before=["seq-max-first"], note="then 2^64-2: accepted")

    # Whole-envelope limit (§7, §8 step 1): judged on the length alone, before parsing.
    limit = 1024 + envelope_overhead(suite_by_name("ed25519"))  # 1024 + 7097
    head = s.seal(b"x", keyexpr=KE, include_key=True)
    add("too-large-before-parse", head + bytes(limit + 1 - len(head)), expect="too_large",
        max_payload=1024, note="known sender id, trailing junk, one byte over max_payload + O "
        "(O = 7097 for ed25519): too_large on its length, never parsed or hashed")
    add("malformed-at-size-limit", head + bytes(limit - len(head)), expect="malformed",
        max_payload=1024, note="the same at exactly max_payload + O: parsed, trailing bytes")
    stream_vectors(add, fams, gsk, udk=udk, u2dk=u2dk, clock=clock)
    return {
        "spec": "docs/envelope-v1.md",
        "clock_us": T0,
        "receiver_started_at_us": T0,
        "max_age_seconds": 2.0,
        "max_skew_seconds": 0.5,
        "default_suites": ["ed25519"],
        "grants": GRANTS,
        "keys": keys,
        "vectors": vectors,
    }


def stream_vectors(add: Callable[..., None], fams: dict[Family, Any], gsk: SigningKey, *,
                   udk: DecryptionKey, u2dk: DecryptionKey, clock: Clock) -> None:
    """The stream-authenticated suites (spec §3.3): signed KEY, AEAD-only DATA."""
    clock.now = T0
    for fam in Family:
        (sk, _), (_, dk) = fams[fam]
        suite = f"{fam.value}-stream"
        s = Sender(sk, clock=clock, suite=suite, recipients=[dk.public()],
                   rng=derive(f"valid/{suite}"))
        key = s.announce(keyexpr=KE, content_type=CT, first=True)
        assert key is not None
        payload = f"setpoint via {suite}".encode()
        rcv = f"uav1/{fam.value}"
        add(f"key-{suite}", key, expect="ok", receiver=rcv, payload=b"", suites=[suite],
            note="the signed KEY envelope: key block, and the key commitment as its body")
        add(f"valid-{suite}", s.seal(payload, keyexpr=KE, content_type=CT), expect="ok",
            receiver=rcv, payload=payload, content_type=CT, suites=[suite],
            before=[f"key-{suite}"], note="AES-256-GCM only: no signature, one recipient")
    st = ["ed25519-stream"]
    # two recipients: receiver-specific MACs
    two = Sender(gsk, clock=clock, suite="ed25519-stream",
                 recipients=[udk.public(), u2dk.public()], rng=derive("stream/two"))
    key2 = two.announce(keyexpr=KE, content_type=CT, first=True)
    assert key2 is not None
    add("key-stream-two", key2, expect="ok", payload=b"", suites=st)
    data2 = two.seal(b"to both", keyexpr=KE, content_type=CT)
    add("valid-stream-two", data2, expect="ok", payload=b"to both", content_type=CT,
        suites=st, before=["key-stream-two"], note="two recipients: two 16-byte MACs")
    add("stream-unknown-key", two.seal(b"x", keyexpr=KE, content_type=CT),
        expect="unknown_key", suites=st, note="no KEY envelope seen: nothing authenticated")

    def forge(payload: bytes, *, recipients: bytes | None = None, keyexpr: str = KE,
              seq: int = 50) -> bytes:
        """What uav2, a recipient that holds the stream key and its own MAC key, can make."""
        p = parse(data2, {x.id: x for x in SUITES.values()})
        rc = bytes(data2[p.rcpt_start : p.rcpt_start + 16]) if recipients is None \
            else recipients
        nonce = nonce_for(p.key_id, seq)
        header = pack_header(suite=p.suite, kind=KIND_DATA, flags=0, sender_id=p.sender_id,
                             epoch=p.epoch, seq=seq, timestamp=p.timestamp, key_id=p.key_id,
                             nonce=nonce, keyexpr=keyexpr.encode(), ctype=p.ctype,
                             recipients=rc, rcpt_count=len(rc) // 8, keyblock=b"",
                             body_len=len(payload) + 16)
        aead = two._aead
        assert aead is not None
        body = aead.encrypt(nonce, payload, header)
        if len(rc) == 8:
            return header + body
        digest = _mac_digest(header, body)
        mine = next(i for i in range(2) if rc[8 * i : 8 * i + 8] == u2dk.public().rcpt_id)
        macs = b"".join(receiver_mac(two._mac_keys[i], digest) if i == mine
                        else hashlib.sha256(b"guess").digest()[:16] for i in range(2))
        return header + body + macs

    add("stream-forged-by-recipient", forge(b"land now"), expect="decrypt_failed",
        suites=st, before=["key-stream-two"],
        note="made by the other recipient with the stream key: its own MAC right, ours not")
    add("stream-readdressed", forge(b"land now", recipients=udk.public().rcpt_id),
        expect="decrypt_failed", suites=st, before=["key-stream-two"],
        note="the other recipient drops itself from the list (R = 1, no MACs): the list is "
        "not the one the KEY envelope bound")
    add("stream-moved-keyexpr", forge(b"land", keyexpr="fleet/uav1/cmd/land"),
        expect="decrypt_failed", keyexpr="fleet/uav1/cmd/land", suites=st,
        before=["key-stream-two"], note="valid tag and MACs under the key, on another key "
        "expression than the KEY envelope bound")
    flagged = bytearray(data2)
    flagged[7] = FLAG_KEYBLOCK
    add("stream-keyblock-in-data", bytes(flagged), expect="malformed", suites=st,
        note="a stream DATA envelope may never carry a key block")
    bad_key = bytearray(key2)
    bad_key[-65] ^= 1  # the last byte of the body: the commitment
    add("stream-key-bad-commitment", resign(bytes(bad_key), gsk, 64), expect="decrypt_failed",
        suites=st, note="signed by the sender, but its body is not the commitment of the key "
        "it wraps: nothing is cached")
    clock.now = T0 - 3_000_000
    late = two.seal(b"late", keyexpr=KE, content_type=CT)
    add("stream-late", late, expect="late", suites=st, before=["key-stream-two"],
        late_checks_burst=0, started_at_us=T0 - 10_000_000,
        note="3 s old, authenticated by the held stream key: LATE without a signature "
        "check (no late budget needed)")
    clock.now = T0


def main() -> int:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else (
        Path(__file__).resolve().parent.parent / "tests" / "vectors" / "envelope-v1.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = build()
    out.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {len(doc['vectors'])} vectors to {out}")  # type: ignore[arg-type]  # the document is built above, its vectors a list
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
