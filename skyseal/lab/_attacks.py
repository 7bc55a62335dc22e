"""The flight demo's attackers: every attack of the threat model, on a live link.

:class:`Attackers` runs on a thread of its own, on its own Zenoh session (the
``link`` it is given: in the demo, a compromised router's link that may read
and inject every ``fleet/**`` sample), and cycles through :data:`ATTACKS`
until it is stopped. What it replays it has captured itself: give its
:meth:`~Attackers.capture` to a subscription on the command key expressions.

The crafted setpoints all fly to ``(MARKER_X, MARKER_X, -50)``, where no
legitimate setpoint ever goes, so whatever reached the vehicle from an
attacker is recognisable there.
"""

from __future__ import annotations

import hashlib
import os
import random
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Final

__all__ = ["ATTACKS", "MARKER_X", "Attackers", "expected_reason"]

ATTACKS: Final[dict[str, str]] = {
    # kind -> the rejection reason the gateway must give it
    "replay_immediate": "replayed",
    "replay_delayed": "replayed",  # the window knows it (an accepted capture), spec §6.1
    "tampered": "bad_signature",
    "forged_signature": "bad_signature",
    "keyexpr_swap": "wrong_keyexpr",
    "wrong_recipient": "wrong_recipient",
    "insider_unauthorized": "not_authorized",
    "outsider": "unknown_sender",
    "junk": "malformed",
}
"""Each kind of attack and the rejection reason the receiver must give it."""

_ON_STREAM: Final[dict[str, str]] = {
    # on a stream-authenticated setpoint route (envelope-v1 §3.3) DATA carries no signature:
    # a changed byte or a forgery fails the AES-GCM tag under the stream key
    "tampered": "decrypt_failed",
    "forged_signature": "decrypt_failed",
    # a stream-suite setpoint put on the command key: the command route takes ed25519 only,
    # and the suite (step 3) is judged before the key expression (step 5)
    "keyexpr_swap": "unsupported_suite",
}


def expected_reason(kind: str, suite: str = "ed25519") -> str:
    """The rejection reason the gateway must give an attack of ``kind`` when the setpoint
    route is on ``suite``."""
    if suite.endswith("-stream"):
        return _ON_STREAM.get(kind, ATTACKS[kind])
    return ATTACKS[kind]

MARKER_X: Final = 666.0
"""Attackers' setpoints fly here; legitimate ones never do."""

_KEEP_CAPTURES: Final = 400
_SIG_LEN: Final = 64  # Ed25519: the suite of the captured envelopes


def _aad_end(data: bytes) -> int:
    """Where the associated data of a one-recipient, no-key-block DATA envelope ends (the
    fixed header, key expression, content type, recipient, ``body_len``; envelope-v1 §2)."""
    klen = int.from_bytes(data[64:66], "big")
    return 70 + klen + data[66] + 8 * data[67] + 4


def _now_us() -> int:
    return time.time_ns() // 1000


class Attackers:
    """Radio-link attackers, an insider and an outsider, cycling through every attack.

    Args:
        link: the attackers' own Zenoh link (a :class:`skyseal.transport.SessionConfig`).
        identities: certified identities by name; ``ground``, ``target``,
            ``misaddressed`` and ``insider`` must be among them.
        outsider: an identity nobody certified.
        setpoint_ke: the key expression of the target's setpoints.
        command_ke: the key expression of the target's vehicle commands.
        on_attempt: called (from the attackers' thread) with the kind of every
            attack put on the link.
        ground: the ground station whose envelopes are replayed, tampered and
            re-addressed.
        target: the drone attacked.
        misaddressed: another drone: a genuine envelope for it is sent to the target.
        insider: a fleet member with no grant on the target's commands.
        start_after: seconds to wait before the first attack (the legit stream starts).
        period: seconds between attacks.
        suite: the setpoint route's suite; on a stream-authenticated one every sender
            of the attackers announces its KEY envelope before its DATA, as a
            publisher does, so its DATA meets the route's checks and not just a
            missing key (:func:`expected_reason`).
    """

    def __init__(self, *, link: Any, identities: Mapping[str, Any], outsider: Any,
                 setpoint_ke: str, command_ke: str, on_attempt: Callable[[str], None],
                 ground: str = "gcs1", target: str = "uav1", misaddressed: str = "uav2",
                 insider: str = "insider", start_after: float = 2.0,
                 period: float = 0.12, suite: str = "ed25519") -> None:
        self._suite = suite
        self._stream = suite.endswith("-stream")
        self._link = link
        self._identities = identities
        self._outsider = outsider
        self._setpoint_ke = setpoint_ke
        self._command_ke = command_ke
        self._on_attempt = on_attempt
        self._names = (ground, target, misaddressed, insider)
        self._start_after = start_after
        self._period = period
        self._lock = threading.Lock()
        self._captures: list[tuple[float, str, bytes]] = []  # (time, keyexpr, bytes)
        # digests of what the attackers put themselves: the capture subscription sees those
        # too, and a "replay" of the attackers' own forgery is not a replay (3.0 s back, 25
        # periods of 0.12 s, is a forged_signature put: the delayed replay picked it at times)
        self._own: set[bytes] = set()
        self._own_order: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lab-attackers", daemon=True)

    def capture(self, keyexpr: str, data: bytes) -> None:
        """A sample seen on the link (a Zenoh callback: short, never blocks)."""
        digest = hashlib.blake2b(data, digest_size=16).digest()
        with self._lock:
            if digest in self._own:
                return
            self._captures.append((time.time(), keyexpr, data))
            del self._captures[:-_KEEP_CAPTURES]

    def __enter__(self) -> Attackers:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        from skyseal.bridge_ros2 import from_data, message_type  # noqa: PLC0415
        from skyseal.crypto import Sender  # noqa: PLC0415
        from skyseal.transport import Session  # noqa: PLC0415

        ground, target, misaddressed, insider = (self._identities[n] for n in self._names)
        sp_type = message_type("px4_msgs/msg/TrajectorySetpoint")
        target_key = target.peer().encryption_key
        other_key = misaddressed.peer().encryption_key
        assert target_key is not None
        assert other_key is not None
        self.ct = sp_type.content_type

        def evil() -> bytes:
            msg = from_data(sp_type, {"timestamp": _now_us() + 7, "position":
                                      [MARKER_X, MARKER_X, -50.0], "yaw": 0.0})
            return sp_type.serialize(msg)

        self.evil = evil
        clock = _now_us
        suite = self._suite
        self.senders = {
            "insider_unauthorized": Sender(insider.signing_key, clock=clock, suite=suite,
                                           recipients=[target_key]),
            "outsider": Sender(self._outsider.signing_key, clock=clock, suite=suite,
                               recipients=[target_key]),
            # the ground's genuine envelope, but sealed for another drone: a capture from
            # that drone's link
            "wrong_recipient": Sender(ground.signing_key, clock=clock, suite=suite,
                                      recipients=[other_key]),
        }
        # Genuine ground envelopes for the target that the attacker intercepted on the radio
        # link before they arrived (a man in the middle): the drone has not seen them, so a
        # modified copy meets the signature check (stream suites: the tag) rather than the
        # replay window.
        self.intercepted = Sender(ground.signing_key, clock=clock, suite=suite,
                                  recipients=[target_key])
        self._keys: list[bytes] = []  # stream suites: KEY envelopes to put before the next
        with Session(self._link) as radio:
            pubs = {"sp": radio.publisher(self._setpoint_ke, block=True),
                    "cmd": radio.publisher(self._command_ke, block=True)}
            kinds = list(ATTACKS)
            i = 0
            self._stop.wait(self._start_after)  # let the legit stream start
            while not self._stop.wait(self._period):
                kind = kinds[i % len(kinds)]
                i += 1
                data, to = self._craft(kind)
                if data is None:
                    continue
                for key in self._keys:  # the senders' announcements, as a publisher puts them
                    self._mark_own(key)
                    pubs["sp"].put(key)
                self._keys.clear()
                self._mark_own(data)  # before the put: the capture may see it at once
                pubs[to].put(data)
                self._on_attempt(kind)

    def _mark_own(self, data: bytes) -> None:
        digest = hashlib.blake2b(data, digest_size=16).digest()
        with self._lock:
            self._own.add(digest)
            self._own_order.append(digest)
            if len(self._own_order) > 4 * _KEEP_CAPTURES:
                self._own.discard(self._own_order.pop(0))

    def _seal(self, sender: Any) -> bytes:
        """One setpoint of ``sender``'s, with (stream suites) its KEY envelope queued."""
        if self._stream:
            key = sender.announce(keyexpr=self._setpoint_ke, content_type=self.ct, first=True)
            if key is not None:
                self._keys.append(key)
        return bytes(sender.seal(self.evil(), keyexpr=self._setpoint_ke, content_type=self.ct))

    def intercept(self) -> bytes:
        """A genuine ground setpoint envelope that never reached the drone."""
        return self._seal(self.intercepted)

    def _craft(self, kind: str) -> tuple[bytes | None, str]:
        """The bytes of one attack of ``kind`` and which key expression they go to."""
        from skyseal.crypto._codec import SIG_LABEL  # noqa: PLC0415

        now = time.time()
        with self._lock:  # DATA envelopes (kind byte 1): a KEY replayed changes nothing
            caps = [c for c in self._captures if c[1] == self._setpoint_ke and c[2][6:7] == b"\x01"]
        fresh = caps[-1][2] if caps else None
        data: bytes | None = None
        to = "sp"
        if kind in self.senders:
            data = self._seal(self.senders[kind])
        elif kind == "junk":
            data = os.urandom(random.randrange(1, 400))  # noqa: S311 - junk, not a secret
        elif fresh is None:
            data = None
        elif kind == "replay_immediate":
            data = fresh
        elif kind == "replay_delayed":
            old = [c for c in caps if now - c[0] > 3.0]
            data = old[-1][2] if old else None
        elif kind == "tampered":
            caught = self.intercept()
            # in the ciphertext: before the signature, or (stream) before the GCM tag
            i = len(caught) - (0 if self._stream else _SIG_LEN) - 20
            data = caught[:i] + bytes([caught[i] ^ 0x10]) + caught[i + 1:]
        elif kind == "forged_signature" and self._stream:
            # the intercepted header, its body made under a key of the attacker's own
            from cryptography.hazmat.primitives.ciphers.aead import AESGCM  # noqa: PLC0415 - only this attack needs it

            caught = self.intercept()
            end = _aad_end(caught)
            body_len = int.from_bytes(caught[end - 4 : end], "big")
            aad = caught[:end]
            data = aad + AESGCM(os.urandom(32)).encrypt(caught[52:64], bytes(body_len - 16),
                                                         aad)
        elif kind == "forged_signature":
            body = self.intercept()[:-_SIG_LEN]
            data = body + self._outsider.signing_key.sign(
                SIG_LABEL + hashlib.sha256(body).digest())
        elif kind == "keyexpr_swap":
            data, to = fresh, "cmd"  # a setpoint capture replayed as a vehicle command
        return data, to
