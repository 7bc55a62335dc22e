"""What ``skyseal pub``/``echo`` check so nothing is dropped without a word.

- :func:`publish_refusal`: why receivers would reject what this node publishes on a key
  (revoked, no policy, no grant), from the node's own trust and policy stores
  (:class:`~skyseal.keyring.PolicyAuthorizer`, the receivers' own check).
- :func:`read_warning`: why this node would receive nothing (or not all) of a key
  expression (:meth:`~skyseal.keyring.Policy.may_subscribe`, and
  :meth:`~skyseal.keyring.Policy.subscribers_of` for a partial grant).
- :func:`router_acl_drop`: whether the router config generated next to the session
  config (``skyseal keys zenoh-config``'s ``router.json5``) drops the node's ``put``.
- :class:`RejectWatch`: the node's rejections as they happen, with the sender each
  rejected envelope names.
"""

from __future__ import annotations

import collections
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from skyseal.keyring import KeyExprError, KeyringError, PolicyAuthorizer, PolicyStore, includes

__all__ = ["RejectWatch", "publish_refusal", "read_warning",
           "router_acl_drop"]


def _own_peer(trust: Any, identity: Any) -> Any:
    return trust.peer(identity.sender_id)


def publish_refusal(trust: Any, policies: PolicyStore, identity: Any, keyexpr: str) -> str | None:
    """Why every receiver would reject ``identity`` publishing on ``keyexpr``, or ``None``.

    Asked of the node's current trust (its CRL) and policy, with the receivers' own
    authorizer, so it says what a receiver with the same policy decides.
    """
    name = identity.name
    peer = _own_peer(trust, identity)
    if peer is None:
        return f"node {name!r}: its own certificate is not among the keystore's trusted ones"
    if peer.revoked:
        return f"node {name!r} is revoked: every receiver rejects what it sends (revoked)"
    if policies.current is None:
        return ("no policy is installed: every receiver rejects everything (see: skyseal keys "
                "policy --help)")
    if not PolicyAuthorizer(policies)(peer, keyexpr):
        return (f"node {name!r} (role {peer.role}) has no grant to publish on {keyexpr}: "
                "every receiver rejects it (not_authorized)")
    return None


def read_warning(trust: Any, policies: PolicyStore, identity: Any, keyexpr: str) -> str | None:
    """Why ``identity`` would not receive (all of) ``keyexpr``, or ``None``."""
    name = identity.name
    peer = _own_peer(trust, identity)
    policy = policies.current
    if peer is None or policy is None:
        return (f"node {name!r} has no policy or trusted certificate here: publishers do not "
                f"seal {keyexpr} for it")
    if peer.revoked:
        return f"node {name!r} is revoked: publishers no longer seal anything for it"
    try:
        if policy.may_subscribe(peer, keyexpr):
            return None
        some = policy.subscribers_of(keyexpr).admits(peer)
    except KeyringError:
        return None  # the subscriber refuses the key expression itself, in one line
    if some:
        return (f"node {name!r} (role {peer.role}) may read only some keys of {keyexpr}: "
                "publishers of the others do not seal for it (wrong_recipient)")
    return (f"node {name!r} (role {peer.role}) has no grant to read {keyexpr}: publishers do "
            "not seal for it, nothing will be delivered (wrong_recipient)")


# --- the router's access control ------------------------------------------------------


def _acl_of(path: Path) -> Mapping[str, Any] | None:
    """``access_control`` of a generated ``router.json5`` (JSON after ``//`` lines)."""
    from skyseal.keyring import KeystoreError  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.keyring._files import read_public  # noqa: PLC0415 - the file rule

    try:
        text = read_public(path, what="router configuration").decode("utf-8")
        doc = json.loads("\n".join(ln for ln in text.splitlines()
                                   if not ln.lstrip().startswith("//")))
    except (KeystoreError, UnicodeDecodeError, ValueError):
        return None
    acl = doc.get("access_control") if isinstance(doc, dict) else None
    return acl if isinstance(acl, dict) and acl.get("enabled") else None


def _link_name(tls: Any, default: str) -> str:
    """The CN of the session's link certificate (what the router's ACL keys on)."""
    if tls is None or tls.certificate is None:
        return default
    from cryptography import x509  # noqa: PLC0415 - lazy: keep start-up light
    from cryptography.x509.oid import NameOID  # noqa: PLC0415 - lazy: keep start-up light

    try:
        cert = x509.load_pem_x509_certificate(Path(tls.certificate).read_bytes())
        cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    except (OSError, ValueError):
        return default
    return str(cns[0].value) if cns else default


def acl_allows_put(acl: Mapping[str, Any], cn: str, keyexpr: str) -> bool | None:
    """Whether Zenoh's access control ``acl`` lets a link with certificate CN ``cn``
    put on ``keyexpr`` (ingress), as skyseal's generated configs are checked
    (docs/zenoh-hardening.md): a rule applies when one of its key expressions
    includes ``keyexpr`` (:func:`~skyseal.keyring.includes`: no wildcard matches an
    ``@`` chunk, as in Zenoh); within one subject a deny wins, then an allow, else the default
    permission; across the subjects the link matches, any allow wins.

    Returns ``None`` when the ACL uses what this does not evaluate (subjects by
    interface or user name, malformed entries).
    """
    try:
        rules = {r["id"]: r for r in acl.get("rules", [])}
        default = bool(acl.get("default_permission", "deny") == "allow")
        matched = []
        for s in acl.get("subjects", []):
            if set(s) - {"id", "cert_common_names"}:
                return None
            if "cert_common_names" not in s or cn in s["cert_common_names"]:
                matched.append(s["id"])
        if not matched:
            return default
        verdicts = []
        for sid in matched:
            said = set()
            for pol in acl.get("policies", []):
                if sid not in pol.get("subjects", []):
                    continue
                for rid in pol.get("rules", []):
                    r = rules[rid]
                    if "put" in r["messages"] and "ingress" in r["flows"] \
                            and any(includes(e, keyexpr) for e in r["key_exprs"]):
                        said.add(r["permission"])
            verdicts.append("deny" not in said and ("allow" in said or default))
    except (KeyError, TypeError, AttributeError, KeyExprError):
        return None
    return any(verdicts)


def router_acl_drop(config_file: Path, config: Any, node: str, keyexpr: str) -> str | None:
    """A one-line warning when the router config generated with ``config_file`` drops
    ``node``'s put on ``keyexpr``; ``None`` when it lets it through or there is none to read.

    Looked for as ``router.json5`` next to the session config and next to its TLS
    root certificate (``skyseal keys zenoh-config`` writes them into one directory).
    """
    places = [config_file.parent / "router.json5"]
    if config.tls is not None:
        places.append(Path(config.tls.root_ca).parent / "router.json5")
    for path in dict.fromkeys(p.absolute() for p in places):
        if not path.is_file():
            continue
        acl = _acl_of(path)
        if acl is None:
            return None
        cn = _link_name(config.tls, node)
        if acl_allows_put(acl, cn, keyexpr) is False:
            return (f"the router configured by {path} drops {cn}'s put on {keyexpr} (its "
                    "access control predates the grant? to regenerate it, see: skyseal keys "
                    "zenoh-config --help)")
        return None
    return None


# --- rejections as they happen ----------------------------------------------------------


class RejectWatch:
    """Turns a node's rejections into lines, as soon as they happen: one line per reason
    per poll, with whom the envelopes named as their sender.

    The node reports each rejection with the sender id its header gives
    (:meth:`~skyseal.transport.SecureNode.watch_rejections`); an envelope that failed
    its checks proves nothing, so that sender is a claim, and is printed as one.

    Args:
        node: the :class:`~skyseal.transport.SecureNode`.
        trust: its trust store, to name the sender ids (an unknown one by its id).
    """

    _SHOWN = 3  # senders named per line; more are counted

    def __init__(self, node: Any, trust: Any) -> None:
        self._node = node
        self._trust = trust
        self._noted: collections.deque[tuple[str, str, bytes | None]] = \
            collections.deque(maxlen=1024)  # appended on the node's threads: thread-safe
        self.counts: dict[str, int] = {}
        self.extra: collections.Counter[str] = collections.Counter()
        self.poll()  # what happened before the subscription is not this echo's to report
        node.watch_rejections(self._note)

    def _note(self, reason: Any, keyexpr: str, sender_id: bytes | None) -> None:
        self._noted.append((str(reason.value), keyexpr, sender_id))

    def _who(self, sender_id: bytes | None) -> str:
        if sender_id is None:
            return "no readable sender"
        peer = self._trust.peer(sender_id)
        if peer is None:
            return f"unknown sender id {sender_id.hex()[:16]}"
        return f"{peer.name} ({peer.role})"

    def poll(self) -> list[str]:
        """Lines for the rejections since the last poll (one per reason)."""
        now = dict(self._node.metrics.snapshot().get("rejected", {}))
        named: dict[str, dict[str, None]] = collections.defaultdict(dict)
        while self._noted:
            reason, keyexpr, sid = self._noted.popleft()
            named[reason][f"{self._who(sid)} on {keyexpr}"] = None
        lines = []
        for reason, n in sorted(now.items()):
            grown = n - self.counts.get(reason, 0)
            if grown <= 0:
                continue
            line = f"skyseal echo: rejected {grown} {reason}"
            who = list(named.get(reason, ()))
            if who:
                more = f" and {len(who) - self._SHOWN} more" if len(who) > self._SHOWN else ""
                line += f": sent as {', '.join(who[:self._SHOWN])}{more}"
                if reason == "not_authorized":
                    line += ", which may not publish there"
            lines.append(line)
        self.counts = now
        return lines

    def summary(self) -> str:
        """``reason count, ...`` of everything rejected (``none``)."""
        total = collections.Counter(self.counts) + self.extra
        return ", ".join(f"{k} {v}" for k, v in sorted(total.items()) if v) or "none"
