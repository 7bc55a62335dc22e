"""Whether what the gateway sends reaches anyone, and whether it may send it at all.

A secure publisher seals for the peers the policy lets subscribe to its key
(:meth:`skyseal.keyring.Policy.recipients`); with none it sends nothing and the
gateway counts ``no_recipients``. Receivers check the sender's publish grant,
so an output the gateway node may not publish on is ``not_authorized`` at every
reader. An inbound route whose key the gateway node may not subscribe to gets
nothing either: no ground station seals for it. None of this is an error (a
policy update from the key service can open any of them later), but each is
worth one line at start-up, not a counter at stop.

Pure: the caller hands in the policy, the peers it knows and its own peer.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from skyseal.crypto import Family, Peer
from skyseal.keyring import NAME_PLACEHOLDER, Policy, intersects

__all__ = ["Flow", "unreached"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Flow:
    """One thing the gateway publishes or subscribes to.

    Attributes:
        label: what to call it in a warning (``route 'odometry'``, ``alerts``).
        keyexpr: its key expression, bound to the node's name.
        outbound: published by the gateway (else an inbound route's subscription).
        encrypted: outbound: sealed for recipients (else signed-only: readable by anyone).
        family: outbound, encrypted: the suite family recipients need a key of.
    """

    label: str
    keyexpr: str
    outbound: bool
    encrypted: bool = True
    family: Family | None = None


def _granted(policy: Policy, keyexpr: str) -> str:
    """Who the policy lets read ``keyexpr``: roles, roles for some of their names, nodes."""
    subs = policy.subscribers_of(keyexpr)
    # a template (``fleet/${name}/cmd/**``) is listed whatever the key; it admits some
    # member of its role only if it meets the key with its name chunk as any name
    templated = {role for role, expr in subs.role_templates
                 if intersects("/".join("*" if c == NAME_PLACEHOLDER else c
                                        for c in expr.split("/")), keyexpr)}
    who = [f"role {r}" for r in sorted(subs.roles | templated)]
    who += [f"node {n}" for n in sorted(subs.names)]
    return ", ".join(who)


def _problems(flow: Flow, policy: Policy, peers: Sequence[Peer], me: Peer,
              now_us: int) -> list[str]:
    key = flow.keyexpr
    if not flow.outbound:
        if policy.subscribers_of(key).admits(me):
            return []
        return [f"{me.name} (role {me.role}) may not subscribe to it, so no sender seals "
                "for it: nothing arrives"]
    out = []
    if not policy.may_publish(me, key):
        out.append(f"{me.name} (role {me.role}) may not publish on it: every reader "
                   "rejects it (not_authorized)")
    if flow.encrypted and not policy.recipients(key, peers, now_us=now_us, family=flow.family):
        granted = _granted(policy, key)
        if not granted:
            out.append("no role or node may subscribe to it: nothing is sent (no_recipients)")
        else:
            out.append(f"the policy lets {granted} read it, but none of the {len(peers)} "
                       "nodes this gateway knows is one: nothing is sent until one is known "
                       "(no_recipients)")
    return out


def unreached(flows: Iterable[Flow], *, policy: Policy | None, peers: Iterable[Peer],
              me: Peer, now_us: int) -> tuple[str, ...]:
    """One line per flow that reaches no one or may not be sent, under ``policy``.

    Args:
        flows: what the gateway publishes and subscribes to.
        policy: the current policy (``None``: the node has none yet).
        peers: every peer the node's trust store knows (revoked ones included:
            :meth:`Policy.recipients` leaves them out).
        me: the gateway node as others see it.
        now_us: µs since the Unix epoch, for certificate validity.

    Returns:
        ``"<label> (<keyexpr>): <what is wrong>; ..."`` lines, in ``flows`` order;
        empty when every flow reaches someone.
    """
    known = tuple(peers)
    lines = []
    for flow in flows:
        if policy is None:
            problems = ["no policy yet: nothing is sealed for anyone until the key service "
                        "or the keystore has one (skyseal keys policy)"]
        else:
            problems = _problems(flow, policy, known, me, now_us)
        if problems:
            lines.append(f"{flow.label} ({flow.keyexpr}): {'; '.join(problems)}")
    return tuple(lines)
