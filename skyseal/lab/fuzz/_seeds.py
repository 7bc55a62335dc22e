"""The seed corpus: valid inputs each target's harness reaches deep with, plus edge cases.

``skyseal fuzz --write-seeds DIR`` writes ``DIR/<target>/<name>`` (the
repository keeps the result under tests/fuzz/corpus/). Everything is made by
the code itself with the throwaway fixture keys (:mod:`._fixtures`), or
taken from tests/vectors/envelope-v1.json: envelopes, certificates, requests,
signed policies and CRLs, enrollment messages, CDR and route files. No file
holds a private key; the one token string has an all-zero secret.

HPKE draws its ephemeral key inside OpenSSL and ML-DSA signs hedged, so a
re-run changes some bytes (key blocks, pq signatures) but not what a seed
reaches.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from skyseal.lab.fuzz._targets import (
    _ANY_CTYPE,
    _OWN_KEYEXPR,
    _PRECHECK,
    _RESIGN,
    _SEQUENCE,
    CDR_TYPES,
    PLANTED,
    TARGETS,
    pack_chunks,
)

if TYPE_CHECKING:
    from skyseal.crypto import SigningKey
    from skyseal.keyring import AuthorityCertificate

__all__ = ["seeds", "write_seeds"]

_REPO = Path(__file__).resolve().parents[3]
VECTORS = _REPO / "tests" / "vectors" / "envelope-v1.json"
EXAMPLE_ROUTES = _REPO / "examples" / "gateway.toml"

Seed = tuple[str, bytes]


def _vectors() -> list[dict[str, object]]:
    doc = json.loads(VECTORS.read_text())
    out: list[dict[str, object]] = doc["vectors"]
    return out


def _envelope_seeds() -> Iterator[Seed]:
    for v in _vectors():
        yield str(v["name"]), bytes.fromhex(str(v["envelope"]))


def _receive_seeds() -> Iterator[Seed]:
    vectors = {str(v["name"]): v for v in _vectors()}
    for name, v in vectors.items():
        env = bytes.fromhex(str(v["envelope"]))
        names = v.get("before")
        before = [bytes.fromhex(str(vectors[str(b)]["envelope"]))
                  for b in (names if isinstance(names, list) else [])]
        if before:
            yield name, bytes([_SEQUENCE | _PRECHECK]) + pack_chunks([*before, env])
        else:
            yield name, bytes([_PRECHECK | _OWN_KEYEXPR]) + env
    yield "valid-ed25519-resigned", bytes([_RESIGN | _PRECHECK | _ANY_CTYPE]) + \
        bytes.fromhex(str(vectors["valid-ed25519-signed"]["envelope"]))


def _key_seeds() -> Iterator[Seed]:
    from skyseal.crypto import Sender  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.lab.fuzz._fixtures import CT, KE, T0, derive, fleet  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.lab.fuzz._targets import key_stream_sender  # noqa: PLC0415 - seeds are made on demand, not at import

    sender = key_stream_sender(Sender, derive, fleet(), T0)
    # seq 1 is the sample the harness holds; the KEY envelope is seq 2 of the same stream
    sender.seal(b"held for its key", keyexpr=KE, content_type=CT, include_key=False)
    key = sender.key_envelope(keyexpr=KE, content_type=CT)
    yield "key-reply", bytes([0]) + key
    yield "key-reply-and-sample", bytes([_OWN_KEYEXPR]) + key
    yield "key-reply-inline", bytes([_ANY_CTYPE]) + key
    yield "key-reply-resigned", bytes([_RESIGN]) + key
    yield "junk-then-key", bytes([_SEQUENCE]) + pack_chunks([key[:80], key[:-1] + b"\0", key])
    data = sender.seal(b"next", keyexpr=KE, content_type=CT)  # a data envelope with its key
    yield "data-with-key-block", bytes([_OWN_KEYEXPR]) + data


def _keyring() -> tuple[AuthorityCertificate, SigningKey]:
    from skyseal.keyring import AuthorityCertificate  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.lab.fuzz._fixtures import keyring_fleet  # noqa: PLC0415 - seeds are made on demand, not at import

    kf = keyring_fleet()
    return AuthorityCertificate(kf.certificate), kf.key


_GRANTS_TOML = """\
[[grant]]
role = "gcs"
publish = ["fleet/*/cmd/**"]
subscribe = ["fleet/*/telemetry/**", "@skyseal/alerts/**"]

[[grant]]
role = "uav"
publish = ["fleet/${name}/telemetry/**"]
subscribe = ["fleet/${name}/cmd/**"]

[[grant]]
name = "gcs1"
publish = ["fleet/uav1/cmd/setpoint"]
"""


def _policy_seeds() -> Iterator[Seed]:
    from skyseal.keyring import Policy, parse_grants  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.lab.fuzz._fixtures import T0_DT  # noqa: PLC0415 - seeds are made on demand, not at import

    authority, key = _keyring()
    grants = parse_grants(_GRANTS_TOML)
    doc = Policy.sign(grants, authority=authority, key=key, serial=7,
                      now=T0_DT).to_bytes()
    yield "policy", bytes([0]) + doc
    yield "policy-signed-part", bytes([0x07]) + doc[:-64]
    empty = Policy.sign((), authority=authority, key=key, serial=1, now=T0_DT)
    yield "policy-empty-signed-part", bytes([0x07]) + empty.to_bytes()[:-64]
    yield "grants", bytes([0x80]) + _GRANTS_TOML.encode()
    yield "grants-empty", bytes([0x80])


def _crl_seeds() -> Iterator[Seed]:
    from skyseal.keyring import Revocation, RevocationList, RevocationReason  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.lab.fuzz._fixtures import T0_DT  # noqa: PLC0415 - seeds are made on demand, not at import

    authority, key = _keyring()
    entries = [Revocation(serial=s, revoked_at=T0_DT, reason=r)
               for s, r in ((0x1234, RevocationReason.KEY_COMPROMISE),
                            (2**158 + 5, RevocationReason.UNSPECIFIED))]
    crl = RevocationList.sign(entries, authority=authority, key=key, number=3,
                              now=T0_DT, next_update=dt.timedelta(days=1))
    yield "crl-der", bytes([0]) + crl.to_der()
    yield "crl-pem", bytes([0]) + crl.to_pem()
    empty = RevocationList.sign((), authority=authority, key=key, number=1,
                                now=T0_DT, next_update=dt.timedelta(hours=1))
    yield "crl-empty-der", bytes([0]) + empty.to_der()
    # built from fields: flags, dates, number, entries (see the crl harness)
    stamp = (int((T0_DT - dt.datetime(1950, 1, 1, tzinfo=dt.UTC)).total_seconds()) // 2)
    when = stamp.to_bytes(4, "big")
    yield "crl-built", bytes([1, 0]) + when + (stamp + 3600).to_bytes(4, "big") + \
        bytes([2]) + (9).to_bytes(2, "big") + bytes([2]) + \
        bytes([1]) + bytes([0x42]) + when + bytes([1]) + \
        bytes([3]) + b"\x01\x02\x03" + when + bytes([255])


def _cert_seeds() -> Iterator[Seed]:
    from cryptography.hazmat.primitives import serialization  # noqa: PLC0415 - seeds are made on demand, not at import

    from skyseal.crypto import Family  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.keyring import NodeRequest  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.keyring._certs import build_node_certificate  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.keyring._der import encode_node_info  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.lab.fuzz._fixtures import T0_DT, fleet  # noqa: PLC0415 - seeds are made on demand, not at import

    authority, key = _keyring()
    f = fleet()
    for fam in Family:
        req = NodeRequest.create(name="uav1", role="uav", signing_key=f.signing["uav1", fam],
                                 encryption_key=f.decryption["uav1", fam].public())
        cert = build_node_certificate(req, authority=authority, key=key,
                                      validity=dt.timedelta(days=30), now=T0_DT, serial=0x77)
        der = cert.public_bytes(serialization.Encoding.DER)
        yield f"node-cert-{fam.value}", bytes([0]) + der
        yield f"request-{fam.value}", bytes([2]) + req.to_der()
        info = encode_node_info(role="uav", family=fam.value,
                                encryption_key=f.decryption["uav1", fam].public().raw)
        yield f"node-info-{fam.value}", bytes([3]) + info
        if fam is Family.ED25519:
            yield "node-cert-pem", bytes([0]) + cert.public_bytes(serialization.Encoding.PEM)
            yield "request-built", bytes([4]) + pack_chunks([b"uav1", info])
    yield "authority-der", bytes([1]) + authority.to_der()
    yield "authority-pem", bytes([1]) + authority.to_pem()


def _enroll_seeds() -> Iterator[Seed]:
    from skyseal.crypto import Family  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.keyring import EnrollmentToken, NodeRequest, TokenRecord  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.lab.fuzz._fixtures import T0_DT, fleet  # noqa: PLC0415 - seeds are made on demand, not at import
    from skyseal.transport._ksproto import (  # noqa: PLC0415 - seeds are made on demand, not at import
        EnrollStatus,
        encode_reply,
        encode_request,
        encode_status,
    )

    authority, key = _keyring()
    f = fleet()
    token = EnrollmentToken(token_id=bytes(range(16)), secret=bytes(32),
                            authority_pin=authority.pin)
    req = NodeRequest.create(name="uav1", role="uav",
                             signing_key=f.signing["uav1", Family.ED25519],
                             encryption_key=f.decryption["uav1", Family.ED25519].public())
    request = encode_request(token_id=token.token_id, proof_key=token.proof_key,
                             nonce=bytes(16), csr_der=req.to_der())
    yield "request", bytes([0]) + request
    reply = encode_reply(authority_key=key, request=request, cert_der=b"\x30\x03\x02\x01\x01",
                         authority_der=authority.to_der(), policy=b"", crl_der=b"")
    yield "reply-ok", bytes([1]) + reply
    yield "reply-busy", bytes([1]) + encode_status(EnrollStatus.BUSY)
    yield "token", bytes([2]) + token.to_string().encode()
    record = TokenRecord(token_id=token.token_id, proof_public=token.proof_public, name="uav1",
                         role="uav", created_at=T0_DT, expires_at=T0_DT + dt.timedelta(hours=1))
    yield "record", bytes([3]) + record.to_json()


def _cdr_seeds() -> Iterator[Seed]:
    from rclpy.serialization import serialize_message  # noqa: PLC0415 - seeds are made on demand, not at import

    from skyseal.bridge_ros2._messages import from_data, message_type  # noqa: PLC0415 - seeds are made on demand, not at import

    filled: dict[str, dict[str, object]] = {
        "px4_msgs/msg/TrajectorySetpoint": {
            "timestamp": 1_700_000_000, "position": [1.0, -2.0, -10.0],
            "velocity": [0.5, 0.0, float("nan")], "yaw": 1.5},
        "px4_msgs/msg/VehicleCommand": {
            "command": 400, "param1": 1.0, "param2": 21196.0, "target_system": 1,
            "target_component": 1, "from_external": True},
    }
    for i, name in enumerate(CDR_TYPES):
        mtype = message_type(name)
        short = name.rsplit("/", 1)[-1]
        yield f"{short}-default", bytes([i]) + bytes(serialize_message(mtype.cls()))
        if name in filled:
            msg = from_data(mtype, filled[name])
            yield f"{short}-filled", bytes([i]) + bytes(serialize_message(msg))
    yield "setpoint-big-endian", bytes([0]) + b"\x00\x00\x00\x00" + bytes(64)


def _routes_seeds() -> Iterator[Seed]:
    text = EXAMPLE_ROUTES.read_text()
    yield "example-gateway", text.encode()
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    yield "example-gateway-bare", "\n".join(lines).encode()
    yield "one-route", b"""\
[[route]]
name = "cmd"
direction = "inbound"
keyexpr = "fleet/${name}/cmd/land"
topic = "/fmu/in/vehicle_command"
type = "px4_msgs/msg/VehicleCommand"
roles = ["gcs"]
[route.allowed_commands]
gcs = ["VEHICLE_CMD_NAV_LAND"]
"""


def _planted_seeds() -> Iterator[Seed]:
    yield "near", PLANTED[:-1] + b"?"


_BY_TARGET = {
    "envelope": _envelope_seeds,
    "receive": _receive_seeds,
    "key": _key_seeds,
    "policy": _policy_seeds,
    "crl": _crl_seeds,
    "cert": _cert_seeds,
    "enroll": _enroll_seeds,
    "cdr": _cdr_seeds,
    "routes": _routes_seeds,
    "planted": _planted_seeds,
}
assert set(_BY_TARGET) == set(TARGETS)


def seeds(target: str) -> list[Seed]:
    """The seeds of ``target``: ``(file name, bytes)``."""
    return list(_BY_TARGET[target]())


def write_seeds(directory: Path, targets: list[str] | None = None) -> dict[str, int]:
    """Write each target's seeds to ``directory/<target>/`` (replacing files of the same
    name; others are left); returns the number written per target."""
    out: dict[str, int] = {}
    for name in targets or list(TARGETS):
        d = directory / name
        d.mkdir(parents=True, exist_ok=True)
        items = seeds(name)
        for fname, data in items:
            (d / fname).write_bytes(data)
        out[name] = len(items)
    return out
