"""Fleet keys and trust: authority, node identities, certificates, grants, revocation.

The fleet authority (:class:`Authority`) issues X.509 certificates binding a
node's name, role, signing key and HPKE encryption key (:class:`NodeCertificate`)
from requests the node makes itself (:class:`NodeIdentity`,
:class:`NodeRequest`), so private keys never leave the node. Grants of
publish/subscribe rights on Zenoh key expressions (:class:`Grant`) are signed
into a :class:`Policy`; revocations into an X.509 CRL (:class:`RevocationList`).
:class:`FleetTrust` and :class:`PolicyAuthorizer` are the
:class:`skyseal.crypto.TrustStore` and :data:`skyseal.crypto.Authorizer` a
receiver uses; both read the current state per call. :class:`Keystore` keeps
it all on disk (docs/keystore.md); :class:`Fleet` keeps it in memory for demos
and tests::

    from skyseal.keyring import Fleet
    fleet = Fleet.create()
    gcs = fleet.enroll("gcs1", role="gcs")
    uav = fleet.enroll("uav1", role="uav")
    fleet.set_policy('[[grant]]\\nrole = "gcs"\\npublish = ["fleet/*/cmd/**"]\\n')
    trust, authorize = fleet.trust, fleet.authorizer

Imports neither Zenoh nor ROS.
"""

from skyseal.keyring._authority import (
    DEFAULT_AUTHORITY_NAME,
    DEFAULT_AUTHORITY_VALIDITY,
    DEFAULT_CRL_INTERVAL,
    DEFAULT_NODE_VALIDITY,
    Authority,
    NodeIdentity,
)
from skyseal.keyring._certs import (
    NODE_INFO_OID,
    SKYSEAL_ARC,
    AuthorityCertificate,
    NodeCertificate,
    NodeRequest,
)
from skyseal.keyring._common import parse_duration, validate_name, validate_role
from skyseal.keyring._enroll import (
    DEFAULT_TOKEN_TTL,
    EnrollmentToken,
    MemoryTokenBook,
    ProofCheck,
    TokenBook,
    TokenRecord,
    new_token,
)
from skyseal.keyring._fleet import Fleet
from skyseal.keyring._kem_epoch import (
    EpochChange,
    EpochDirectory,
    EpochKeyring,
    KemEpoch,
    sign_epoch,
    verify_epoch,
)
from skyseal.keyring._keyexpr import (
    canonize,
    includes,
    intersects,
    is_wild,
    matches,
    validate_key,
    validate_keyexpr,
)
from skyseal.keyring._keystore import DiskTokenBook, Keystore, default_root
from skyseal.keyring._policy import (
    NAME_PLACEHOLDER,
    Grant,
    Policy,
    PolicyStore,
    Subscribers,
    parse_grants,
    read_grants,
)
from skyseal.keyring._revocation import (
    Revocation,
    RevocationList,
    RevocationReason,
    RevocationStore,
)
from skyseal.keyring._rotation import (
    DEFAULT_TRANSITION_WINDOW,
    AnchoredPolicyStore,
    AnchoredRevocationStore,
    AuthorityTransition,
    TrustAnchors,
)
from skyseal.keyring._trust import FleetTrust, PolicyAuthorizer
from skyseal.keyring._zenohcfg import (
    LinkNode,
    LinkRequest,
    ZenohConfigSet,
    write_zenoh_configs,
)
from skyseal.keyring.errors import (
    CertificateError,
    CorruptFileError,
    EnrollmentError,
    ForeignFileError,
    IssueRefusedError,
    KeyExprError,
    KeyPermissionError,
    KeyringError,
    KeyringValueError,
    KeystoreError,
    KeystoreExistsError,
    KeystoreNotFoundError,
    PassphraseError,
    PolicyError,
    RevocationError,
    RollbackError,
)

__all__ = [
    "DEFAULT_AUTHORITY_NAME",
    "DEFAULT_AUTHORITY_VALIDITY",
    "DEFAULT_CRL_INTERVAL",
    "DEFAULT_NODE_VALIDITY",
    "DEFAULT_TOKEN_TTL",
    "DEFAULT_TRANSITION_WINDOW",
    "NAME_PLACEHOLDER",
    "NODE_INFO_OID",
    "SKYSEAL_ARC",
    "AnchoredPolicyStore",
    "AnchoredRevocationStore",
    "Authority",
    "AuthorityCertificate",
    "AuthorityTransition",
    "CertificateError",
    "CorruptFileError",
    "DiskTokenBook",
    "EnrollmentError",
    "EnrollmentToken",
    "EpochChange",
    "EpochDirectory",
    "EpochKeyring",
    "Fleet",
    "FleetTrust",
    "ForeignFileError",
    "Grant",
    "IssueRefusedError",
    "KemEpoch",
    "KeyExprError",
    "KeyPermissionError",
    "KeyringError",
    "KeyringValueError",
    "Keystore",
    "KeystoreError",
    "KeystoreExistsError",
    "KeystoreNotFoundError",
    "LinkNode",
    "LinkRequest",
    "MemoryTokenBook",
    "NodeCertificate",
    "NodeIdentity",
    "NodeRequest",
    "PassphraseError",
    "Policy",
    "PolicyAuthorizer",
    "PolicyError",
    "PolicyStore",
    "ProofCheck",
    "Revocation",
    "RevocationError",
    "RevocationList",
    "RevocationReason",
    "RevocationStore",
    "RollbackError",
    "Subscribers",
    "TokenBook",
    "TokenRecord",
    "TrustAnchors",
    "ZenohConfigSet",
    "canonize",
    "default_root",
    "includes",
    "intersects",
    "is_wild",
    "matches",
    "new_token",
    "parse_duration",
    "parse_grants",
    "read_grants",
    "sign_epoch",
    "validate_key",
    "validate_keyexpr",
    "validate_name",
    "validate_role",
    "verify_epoch",
    "write_zenoh_configs",
]
