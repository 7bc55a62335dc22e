"""An independent reading of docs/envelope-v1.md: the stream-authenticated suites (0x81-0x83).

The receiver below is written from the document alone (§2, §3.1, §3.3, §4, §5, §6, §8, §9,
§10), not from skyseal/crypto/_stream.py or _codec.py. It uses `cryptography` directly and,
from skyseal, only the RFC 9180 unwrap (`DecryptionKey.unwrap`) and `VerifyKey.verify`.
Each vector of tests/vectors/envelope-v1.json whose suite byte is 0x81-0x83 must reach the
outcome the vector names.

Left out on purpose: the replay window (§6; no stream vector depends on it), the late
budget's refill (no clock moves here), the whole-envelope size limit of §7 (step 1) and
epoch keys (§5.1). Freshness is read as far as `started_at`, over age and future go.

Guesses: each is a place where the document did not say, so each is a spec defect.
G0  "Encrypting suite" (§2.1 R >= 1, §9 key id 0, §8 step 8 WRONG_RECIPIENT, §9 body >= 48)
    is defined by the first table only (0x01-0x03). Read: 0x81-0x83 are encrypting for
    R >= 1, key id >= 1 and step 8, but not for the 48-byte body minimum (§2.2 says B = 16+n).
G1  §5 `info`: the width of `suite` is not given. Read as the 1-byte suite id (0x81), and
    rcpt_id as its 8 bytes; sender_id 16, epoch 8, key_id 4 (from §2.1 / the commitment).
G2  §3.3/§5: "the key commitment of the key it announces": read as over the 32-byte content
    key only (not content key ‖ MAC key), with the §5 formula unchanged.
G3  §8 step 4 / §9: a stream DATA body shorter than the 16-byte tag is not listed (§9 lists
    only the encrypting suites' 48). Read as MALFORMED.
G4  §10 "KEY envelopes ... with an empty body" and §9's row "KEY with a body" and §5's
    "KEY envelope (kind = 0x02, empty body)" contradict §3.3 (B = 32). Read §3.3 as winning.
G5  §5 "Key block delivery" says key blocks ride in the first `key_burst` DATA envelopes;
    for stream suites §3.3 forbids that. Read the parenthesis "KEY envelopes only" as winning.
G6  §8 step 11 for an over-age stream KEY envelope: not stated whether it is judged as a
    signed envelope (late budget) or like stream DATA. Read as signed (it has a signature).
G7  An over-age/future stream DATA envelope whose key is held and authenticates: §8 step 11
    says `LATE` or `STALE`; whether the bindings of step 13 (another suite) count as "step
    14's checks" is unstated. Read: every binding/MAC/tag failure is DECRYPT_FAILED first.
G8  What an accepted KEY envelope delivers is not stated. Read: an empty payload (the
    vectors say payload "").
G9  §8 step 13 for a stream KEY envelope whose key is already held: "must bind what the held
    one binds". Read as the same suite, key expression, content type, recipient list AND the
    same commitment in the body (§10 "a key block for a cached key"), no unwrap.
G10 §3.3 "this receiver's MAC (at its position in that list)": position = the first entry
    naming this receiver (§8 step 8), counted in the list, 0-based into `macs`.
G11 §10 derive(label): the counter's encoding is not given. Read as decimal ASCII, one
    stream per label, consumed in order across calls (ed25519: first 32 bytes, ...).
G12 §3.1's low-S rule is done here on `r ‖ s` before VerifyKey (whose own rule is unread).
G13 §8 step 4 lists MALFORMED and TOO_LARGE (body_len > max_payload + 16) without an order.
    Read: every MALFORMED check first (a body_len past the end is a truncation).
Vector gap: only `stream-readdressed` isolates a binding (the recipient list); in
`stream-moved-keyexpr` our MAC fails as well. `test_crafted_data` adds DATA envelopes with
a right MAC and tag and another key expression / content type, judged by both receivers.
"""

from __future__ import annotations

import hashlib
import hmac
import itertools
import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

import skyseal.crypto as sc
from skyseal.crypto import DecryptionKey, Family, VerifyKey

ROOT = Path(__file__).resolve().parents[2]
DOC: dict[str, Any] = json.loads((ROOT / "tests/vectors/envelope-v1.json").read_text())
BY_NAME = {v["name"]: v for v in DOC["vectors"]}
# suite id -> (name, family name, S of the KEY envelope, W), §3 second table
SUITES = {0x81: ("ed25519-stream", "ed25519", 64, 112),
          0x82: ("p256-stream", "p256", 64, 145),
          0x83: ("pq-stream", "pq", 3309, 1200)}
STREAM = [n for n, v in BY_NAME.items() if len(v["envelope"]) >= 12
          and int(v["envelope"][10:12], 16) in SUITES]
P256_N = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551
DATA, KEY, KEYBLOCK = 1, 2, 1


class Refused(Exception):
    """A rejection with the vectors' reason value."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def derive(label: str) -> Callable[[int], bytes]:
    """§10's byte source (G11)."""
    buf, ctr = bytearray(), 0

    def take(n: int) -> bytes:
        nonlocal ctr
        while len(buf) < n:
            buf.extend(hashlib.sha256(f"skyseal/test-vector/{label}/{ctr}".encode()).digest())
            ctr += 1
        out = bytes(buf[:n])
        del buf[:n]
        return out
    return take


def sender_id(spki: bytes) -> bytes:  # §4.1, §10 "Sender id input"
    return hashlib.sha256(b"skyseal/v1/sender-id\x00" + spki).digest()[:16]


def rcpt_id(family: str, public: bytes) -> bytes:  # §4.2, §10 "Suite family names"
    return hashlib.sha256(b"skyseal/v1/recipient-id\x00" + family.encode() + b"\x00"
                          + public).digest()[:8]


def commitment(sid: bytes, epoch: int, key_id: int, content_key: bytes) -> bytes:  # §5, G2
    return hashlib.sha256(b"skyseal/v1/key-commitment\x00" + sid + struct.pack(">QI", epoch,
                          key_id) + content_key).digest()


def keyexpr_ok(raw: bytes) -> bool:  # §2.2, §10 "Key-expression form"
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return False
    if any(c in "*$?#" or ord(c) < 0x20 or ord(c) == 0x7F for c in text):
        return False
    return all(text.split("/"))


class Reader:
    """One receiver (its own decryption key) with the vectors' trust, grants and clock."""

    def __init__(self, v: dict[str, Any]) -> None:
        me = DOC["keys"][v["receiver"]]
        self.family = me["family"]
        self.dk = DecryptionKey.generate(Family(self.family), rng=derive(me["encryption_label"]))
        assert self.dk.public().raw.hex() == me["encryption_public"], "G11 misread"
        self.my_id = rcpt_id(self.family, bytes.fromhex(me["encryption_public"]))
        self.peers = {sender_id(bytes.fromhex(e["signing_spki"])): e
                      for e in DOC["keys"].values()}
        self.accepted = set(v.get("suites", DOC["default_suites"]))
        self.now = DOC["clock_us"]
        self.started_at = v.get("started_at_us", DOC["receiver_started_at_us"])
        self.max_payload = v.get("max_payload", 16 * 2**20)
        self.budget = v.get("late_checks_burst", 256)
        self.cache: dict[tuple[bytes, int, int], dict[str, Any]] = {}

    def open(self, data: bytes, keyexpr: str, content_type: str | None) -> bytes:
        # §8 steps 1-3 (size limit left out)
        if len(data) < 70 or data[0:4] != b"SKSL":
            raise Refused("malformed")
        if data[4] != 1:
            raise Refused("unsupported_version")
        suite = data[5]
        if suite not in SUITES or SUITES[suite][0] not in self.accepted:
            raise Refused("unsupported_suite")
        _, fam, sig_len, wrap_len = SUITES[suite]
        # step 4: structure
        kind, flags, sid = data[6], data[7], data[8:24]
        epoch, seq, ts, key_id = struct.unpack(">QQQI", data[24:52])
        nonce = data[52:64]
        k_len, t_len, r = struct.unpack(">HBB", data[64:68])
        if kind not in (DATA, KEY) or flags & 0xFE or data[68:70] != b"\0\0":
            raise Refused("malformed")
        if not 1 <= k_len <= 1024 or not 1 <= r <= 64:
            raise Refused("malformed")
        pos = 70

        def take(n: int) -> bytes:
            nonlocal pos
            if pos + n > len(data):
                raise Refused("malformed")
            pos += n
            return data[pos - n:pos]

        ke, ctype, rlist = take(k_len), take(t_len), take(8 * r)
        recips = [rlist[i:i + 8] for i in range(0, 8 * r, 8)]
        if any(a >= b for a, b in itertools.pairwise(recips)):
            raise Refused("malformed")
        keyblock = take(wrap_len * r) if flags & KEYBLOCK else b""
        (body_len,) = struct.unpack(">I", take(4))
        body_start = pos
        body = take(body_len)
        if kind == KEY:
            if not flags & KEYBLOCK or body_len != 32:  # G4
                raise Refused("malformed")
            signature, macs = take(sig_len), b""
        else:
            if flags & KEYBLOCK:
                raise Refused("malformed")
            signature, macs = b"", take(16 * r if r >= 2 else 0)
        if pos != len(data):
            raise Refused("malformed")
        if nonce != struct.pack(">IQ", key_id, seq) or key_id == 0 or seq == 0:
            raise Refused("malformed")
        if kind == DATA and body_len < 16:  # G3
            raise Refused("malformed")
        if not keyexpr_ok(ke) or any(c < 0x20 or c > 0x7E for c in ctype):
            raise Refused("malformed")
        if kind == DATA and body_len > self.max_payload + 16:
            raise Refused("too_large")
        # steps 5-8
        if ke != keyexpr.encode():
            raise Refused("wrong_keyexpr")
        if content_type is not None and ctype != content_type.encode():
            raise Refused("wrong_content_type")
        peer = self.peers.get(sid)
        if peer is None:
            raise Refused("unknown_sender")
        if peer.get("revoked", False):
            raise Refused("revoked")
        if not peer.get("not_before_us", 0) <= self.now <= peer.get("not_after_us", 2**63):
            raise Refused("expired")
        if peer["family"] != fam:
            raise Refused("unsupported_suite")
        if self.my_id not in recips:
            raise Refused("wrong_recipient")
        idx = recips.index(self.my_id)  # G10
        # step 9 freshness; step 10 replay window left out; step 11 authorization
        if ts < self.started_at:
            raise Refused("stale")
        over, future = ts < self.now - int(DOC["max_age_seconds"] * 1e6), \
            ts > self.now + int(DOC["max_skew_seconds"] * 1e6)
        if ke.decode() not in DOC["grants"].get(peer["name"], ()):
            raise Refused("not_authorized")
        late = "late" if over else "stale"
        slot = (sid, epoch, key_id)
        held = self.cache.get(slot)
        bound = {"suite": suite, "ke": ke, "ctype": ctype, "recips": rlist}
        if kind == KEY:
            if over or future:  # G6: judged as a signed envelope
                if self.budget == 0:
                    raise Refused("stale")
                self.budget -= 1
            if not self._verify(fam, peer, data[:len(data) - sig_len], signature):
                raise Refused("bad_signature")
            if over or future:
                raise Refused(late)
            if held is not None:  # G9
                if any(held[k] != bound[k] for k in bound) or held["commit"] != body:
                    raise Refused("decrypt_failed")
                return b""
            info = (b"skyseal/v1/stream-key\x00" + bytes([suite]) + sid  # G1
                    + struct.pack(">QI", epoch, key_id) + self.my_id)
            material = self.dk.unwrap(keyblock[idx * wrap_len:(idx + 1) * wrap_len], info, 64)
            if material is None:
                raise Refused("decrypt_failed")
            commit = commitment(sid, epoch, key_id, material[:32])
            if not hmac.compare_digest(commit, body):
                raise Refused("decrypt_failed")
            self.cache[slot] = {**bound, "ck": material[:32], "mk": material[32:],
                                "commit": commit}
            return b""  # G8
        # DATA, steps 13-14
        if held is None:
            raise Refused("stale" if over or future else "unknown_key")
        if any(held[k] != bound[k] for k in bound):
            raise Refused("decrypt_failed")
        if r >= 2:
            d = hashlib.sha256(b"skyseal/v1/receiver-mac\x00" + data[:len(data) - len(macs)])
            mine = hmac.new(held["mk"], d.digest(), hashlib.sha256).digest()[:16]
            if not hmac.compare_digest(mine, macs[16 * idx:16 * idx + 16]):
                raise Refused("decrypt_failed")
        try:
            payload = AESGCM(held["ck"]).decrypt(nonce, body, data[:body_start])
        except InvalidTag:
            raise Refused("decrypt_failed") from None
        if over or future:
            raise Refused(late)
        return payload

    @staticmethod
    def _verify(fam: str, peer: dict[str, Any], signed: bytes, signature: bytes) -> bool:
        if fam == "p256":  # §3.1 one encoding per signature (G12)
            r_, s_ = int.from_bytes(signature[:32]), int.from_bytes(signature[32:])
            if not (0 < r_ < P256_N and 0 < s_ <= P256_N // 2):
                return False
        sig_input = b"skyseal/v1/signature\x00" + hashlib.sha256(signed).digest()
        vk = VerifyKey.from_spki_der(bytes.fromhex(peer["signing_spki"]))
        return vk.verify(signature, sig_input)


def outcome(reader: Reader, v: dict[str, Any]) -> tuple[str, str]:
    try:
        got = reader.open(bytes.fromhex(v["envelope"]), v["keyexpr"], v.get("content_type"))
    except Refused as exc:
        return exc.reason, ""
    return "ok", got.hex()


def test_every_stream_vector_is_read() -> None:
    assert len(STREAM) >= 15, STREAM  # the 15 of the commit that specified §3.3


@pytest.mark.parametrize("name", STREAM)
def test_stream_vector(name: str) -> None:
    v = BY_NAME[name]
    reader = Reader(v)
    for prior in v.get("before", []):
        assert outcome(reader, BY_NAME[prior])[0] == BY_NAME[prior]["expect"], prior
    assert outcome(reader, v) == (v["expect"], v.get("payload", "") if v["expect"] == "ok"
                                  else "")


def _skyseal_receiver(v: dict[str, Any]) -> sc.Receiver:
    """The implementation under test, built from the public API only (as test_vectors does)."""
    me = DOC["keys"][v["receiver"]]
    peers = [sc.Peer(name=e["name"], role=e["role"], revoked=e.get("revoked", False),
                     verify_key=VerifyKey.from_spki_der(bytes.fromhex(e["signing_spki"])),
                     encryption_key=sc.EncryptionKey.from_raw(
                         Family(e["family"]), bytes.fromhex(e["encryption_public"])),
                     not_after_us=e.get("not_after_us", 2**63 - 1))
             for e in DOC["keys"].values()]
    dk = DecryptionKey.generate(Family(me["family"]), rng=derive(me["encryption_label"]))
    return sc.Receiver(trust=sc.StaticTrust(peers), clock=lambda: DOC["clock_us"],
                       authorize=lambda peer, ke: ke in DOC["grants"].get(peer.name, ()),
                       decryption_key=dk, suites=v["suites"],
                       started_at_us=DOC["receiver_started_at_us"])


@pytest.mark.parametrize(("change", "expect"), [
    ({}, "ok"),  # control: the builder below is right
    ({"ke": b"fleet/uav1/cmd/land"}, "decrypt_failed"),  # granted, but not the bound one
    ({"ctype": b"ros2:px4_msgs/msg/VehicleCommand"}, "decrypt_failed"),
    ({"body": b"\0" * 8}, "malformed"),  # G3
    ({"ts": DOC["clock_us"] + 10**6}, "stale"),  # from the future, authentic
])
def test_crafted_data(change: dict[str, Any], expect: str) -> None:
    """DATA with this receiver's right MAC and a right tag under the held stream key."""
    key_v, data_v = BY_NAME["key-stream-two"], BY_NAME["valid-stream-two"]
    ours, theirs = Reader(data_v), _skyseal_receiver(data_v)
    assert outcome(ours, key_v)[0] == "ok"
    key_env = bytes.fromhex(key_v["envelope"])
    theirs.open(key_env, keyexpr=key_v["keyexpr"])
    sid, seq = key_env[8:24], 7
    epoch, key_id = struct.unpack(">QI", key_env[24:32] + key_env[48:52])
    held = ours.cache[(sid, epoch, key_id)]
    f = {"ke": held["ke"], "ctype": held["ctype"], "ts": DOC["clock_us"], "body": None, **change}
    r = len(held["recips"]) // 8
    head = (key_env[:6] + bytes([DATA, 0]) + sid + struct.pack(">QQQI", epoch, seq, f["ts"], key_id)
            + struct.pack(">IQHBB", key_id, seq, len(f["ke"]), len(f["ctype"]), r) + b"\0\0"
            + f["ke"] + f["ctype"] + held["recips"])
    body = f["body"] or AESGCM(held["ck"]).encrypt(struct.pack(">IQ", key_id, seq), b"hi",
                                                   head + struct.pack(">I", 18))
    region = head + struct.pack(">I", len(body)) + body
    d = hashlib.sha256(b"skyseal/v1/receiver-mac\x00" + region).digest()
    macs = [bytes(16)] * r
    macs[[held["recips"][i:i + 8] for i in range(0, 8 * r, 8)].index(ours.my_id)] = hmac.new(
        held["mk"], d, hashlib.sha256).digest()[:16]
    env, ke = region + b"".join(macs), f["ke"].decode()
    assert outcome(ours, {"envelope": env.hex(), "keyexpr": ke}) == (
        expect, "6869" if expect == "ok" else "")
    try:
        theirs_got = theirs.open(env, keyexpr=ke).payload.hex()
    except sc.Rejected as exc:
        theirs_got = exc.reason.value
    assert theirs_got == ("6869" if expect == "ok" else expect)
