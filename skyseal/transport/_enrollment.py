"""Enrollment over Zenoh, node side: a token and locally generated keys in, a certificate out.

The node's private keys never leave it: only its certificate request (signed
by its own key) is sent, with a proof of token possession (a signature by the
token's proof key) that does not reveal the token's secret. The reply is
accepted only if the authority certificate in it is the one the token pins,
it is signed by that authority for this very request, the node certificate
verifies against that authority and is for the node's own keys, name and
role, and policy and CRL verify too. Protocol: docs/keyservice.md,
"Enrollment".
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import hashlib
import hmac
import os
import time
from pathlib import Path
from typing import Final

from skyseal.crypto import Random
from skyseal.keyring import (
    AuthorityCertificate,
    CertificateError,
    EnrollmentToken,
    Keystore,
    NodeCertificate,
    NodeIdentity,
    Policy,
    PolicyError,
    RevocationError,
    RevocationList,
    RollbackError,
)
from skyseal.transport._ksproto import (
    KE_ENROLL,
    BadReplyError,
    EnrollmentRefusedError,
    EnrollStatus,
    KeyServiceError,
    NoReplyError,
    PinMismatchError,
    ProtocolError,
    decode_reply,
    encode_request,
    iter_replies,
)
from skyseal.transport._session import Session

__all__ = ["Enrollment", "enroll"]

_BACKOFF_START: Final = 0.1
_BACKOFF_MAX: Final = 1.0

_REFUSAL_TEXT: Final = {
    EnrollStatus.REFUSED: "the key service refused the token (unknown token or wrong secret)",
    EnrollStatus.USED: "the enrollment token was already used",
    EnrollStatus.EXPIRED: "the enrollment token has expired",
    EnrollStatus.MISMATCH: ("the token is for another node name or role, or that name already "
                            "has a valid certificate"),
    EnrollStatus.MALFORMED: "the key service could not parse the request",
    EnrollStatus.BUSY: "the key service is rate limiting enrollment; try again later",
    EnrollStatus.UNAVAILABLE: "the key service cannot enroll nodes",
}
_FINAL: Final = frozenset(EnrollStatus) - {EnrollStatus.OK, EnrollStatus.BUSY}


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Enrollment:
    """What a successful enrollment brought back, all verified.

    Attributes:
        identity: the node's identity, now with its certificate.
        authority: the fleet authority (its pin is the token's).
        policy: the fleet's current policy, if it has one.
        revocations: the fleet's current CRL, if it has one.
    """

    identity: NodeIdentity
    authority: AuthorityCertificate
    policy: Policy | None
    revocations: RevocationList | None

    @property
    def certificate(self) -> NodeCertificate:
        """The node's new certificate."""
        cert = self.identity.certificate
        assert cert is not None
        return cert

    def save(self, keystore: Keystore) -> Path:
        """Record it in the node's keystore, which already holds the node's keys.

        Pins the authority, installs the certificate as ``nodes/<name>/node.crt``,
        imports policy and CRL (a newer one already there is kept).

        Returns:
            The installed certificate file.

        Raises:
            ForeignFileError: the keystore trusts another authority, or holds other
                keys for this node.
            KeystoreNotFoundError: the node's keys are not in the keystore.
        """
        keystore.pin_authority(self.authority)
        path = keystore.install_certificate(self.certificate)
        if self.policy is not None:
            with contextlib.suppress(RollbackError):  # a newer one there already: keep it
                keystore.import_policy(self.policy)
        if self.revocations is not None:
            with contextlib.suppress(RollbackError):
                keystore.import_revocations(self.revocations)
        return path


def _check_reply(data: bytes, *, request: bytes, token: EnrollmentToken,
                 identity: NodeIdentity, now: dt.datetime | None) -> Enrollment:
    """The node side of docs/keyservice.md, "Enrollment", steps N1-N6.

    Raises:
        EnrollmentRefusedError, PinMismatchError, BadReplyError.
    """
    # N1: structure
    try:
        reply = decode_reply(data)
    except ProtocolError:
        raise BadReplyError("the key service sent a malformed enrollment reply") from None
    if reply.status is not EnrollStatus.OK:
        raise EnrollmentRefusedError(_REFUSAL_TEXT[reply.status], status=reply.status)
    # N2: the authority is the one the token pins (raw DER: nothing parsed yet)
    pin = hashlib.sha256(reply.authority_der).hexdigest()[:32]
    if not hmac.compare_digest(pin, token.authority_pin):
        raise PinMismatchError(
            f"the answering key service's authority (pin {pin}) is not the one the token "
            f"pins ({token.authority_pin}); refusing it"
        )
    # N3: the authority certificate parses, and signed this reply for this request
    try:
        authority = AuthorityCertificate.from_pem(reply.authority_der)
    except CertificateError as exc:
        raise BadReplyError(f"the authority certificate does not verify: {exc}") from None
    if not reply.signature_ok(authority.verify_key, request):
        raise BadReplyError("the enrollment reply failed authentication (not signed by the "
                            "authority for this request)")
    # N4: the node certificate is the authority's, valid now, for our own keys, name, role
    try:
        cert = NodeCertificate.from_pem(reply.cert_der)
        authority.verify(cert, now=now)
        certified = identity.with_certificate(cert)
    except CertificateError as exc:
        raise BadReplyError(f"the issued certificate does not verify: {exc}") from None
    # N5: policy and CRL are the authority's too
    try:
        policy = Policy.load(reply.policy, authority=authority) if reply.policy else None
        crl = RevocationList.load(reply.crl_der, authority=authority) if reply.crl_der else None
    except (PolicyError, RevocationError) as exc:
        raise BadReplyError(f"the fleet policy or CRL does not verify: {exc}") from None
    # N6: not born revoked
    if crl is not None and crl.is_revoked(cert.serial):
        raise BadReplyError(f"the issued certificate (serial {cert.serial_hex}) is revoked")
    return Enrollment(identity=certified, authority=authority, policy=policy, revocations=crl)


_PRECEDENCE: Final = (PinMismatchError, BadReplyError, EnrollmentRefusedError)


def _worst(errors: list[KeyServiceError]) -> KeyServiceError | None:
    for kind in _PRECEDENCE:
        for err in errors:
            if isinstance(err, kind) and not (
                isinstance(err, EnrollmentRefusedError) and err.status is EnrollStatus.BUSY
            ):
                return err
    return next(iter(errors), None)


def enroll(
    session: Session,
    identity: NodeIdentity,
    token: EnrollmentToken,
    *,
    timeout: float = 10.0,
    attempt_timeout: float = 2.0,
    now: dt.datetime | None = None,
    rng: Random | None = None,
) -> Enrollment:
    """Enroll ``identity`` with the key service using a one-time ``token``.

    Sends ``identity``'s certificate request and a proof of the token to
    ``@skyseal/ks/enroll/<token id>``, retrying (with a fresh nonce, the same
    request) until ``timeout`` while nobody answers or the service is busy. A
    retry after a lost reply gets the same certificate again. Every reply is
    checked; the first one that verifies wins, so a rogue responder cannot hide
    the real service's answer. Blocking: never call it from a Zenoh callback.

    Args:
        session: a Zenoh session that reaches the key service.
        identity: the node's identity, keys generated on the node.
        token: the enrollment token (``EnrollmentToken.parse(text)``).
        timeout: overall deadline in seconds.
        attempt_timeout: how long one query may take.
        now: the time to check the new certificate's validity at (default: now).
        rng: randomness for the nonces (tests only).

    Returns:
        The verified :class:`Enrollment`; :meth:`Enrollment.save` records it.

    Raises:
        NoReplyError: no key service answered before the deadline.
        EnrollmentRefusedError: the service refused (token unknown, used, expired, ...).
        PinMismatchError: the answering authority is not the one the token pins.
        BadReplyError: a reply did not verify.
    """
    csr = identity.request().to_der()
    proof_key = token.proof_key
    random = rng or os.urandom
    selector = f"{KE_ENROLL}/{token.id_hex}"
    deadline = time.monotonic() + timeout
    backoff = _BACKOFF_START
    last: KeyServiceError = NoReplyError(
        f"no key service answered on {selector} within {timeout:g} s"
    )
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise last
        request = encode_request(token_id=token.token_id, proof_key=proof_key,
                                 nonce=random(16), csr_der=csr)
        errors: list[KeyServiceError] = []
        for data in iter_replies(session, selector, payload=request,
                                 timeout=min(attempt_timeout, remaining)):
            try:
                return _check_reply(data, request=request, token=token, identity=identity,
                                    now=now)
            except KeyServiceError as exc:
                errors.append(exc)
        worst = _worst(errors)
        if worst is not None:
            if not (isinstance(worst, EnrollmentRefusedError)
                    and worst.status not in _FINAL):
                raise worst
            last = worst  # busy: try again after a pause
        time.sleep(min(backoff, max(0.0, deadline - time.monotonic())))
        backoff = min(backoff * 2, _BACKOFF_MAX)
