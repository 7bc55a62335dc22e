"""Zenoh key expressions: validation, canonical form, ``includes``, ``intersects``.

A key expression is a ``/``-separated list of non-empty *chunks*. Two wildcard
chunks are understood, with Zenoh's meaning:

- ``*`` matches exactly one chunk;
- ``**`` matches zero or more chunks (``a/**`` matches ``a``, ``a/b``, ``a/b/c``).

A chunk that starts with ``@`` is *verbatim*, as in Zenoh: neither wildcard
matches it, only the same chunk does, so ``**`` does not match
``@skyseal/alerts/uav1`` and ``fleet/**`` does not match ``fleet/@x``
(``zenoh.KeyExpr("**").includes("@skyseal/key/x")`` is false).

A key (a key expression without wildcards) always has at least one chunk.
Zenoh's sub-chunk wildcard ``$*`` is deliberately not supported in grants: any
``$`` is refused, so a grant never means more than its author can read off it.
The characters ``#`` and ``?`` are refused as in Zenoh.

``includes(a, b)`` ("every key ``b`` matches is matched by ``a``") and
``intersects(a, b)`` ("some key is matched by both") are decided exactly, on
the languages the two expressions denote, by a breadth-first search over the
product of their subset automata. The alphabet is finite: the literal chunks
that occur in either expression plus one symbol standing for "any other
chunk", which is enough because no expression can tell two unmentioned chunks
apart. Expressions are at most 1024 bytes, so the search is small; results are
cached.
"""

from __future__ import annotations

from collections import deque
from functools import lru_cache
from typing import Final

from skyseal.keyring.errors import KeyExprError

__all__ = ["MAX_KEYEXPR_BYTES", "canonize", "includes", "intersects", "is_wild", "matches",
           "validate_key", "validate_keyexpr"]

MAX_KEYEXPR_BYTES: Final = 1024
"""Longest key expression (UTF-8 bytes), the envelope's limit (envelope-v1 §7)."""

_STAR: Final = "*"
_DSTAR: Final = "**"
_FORBIDDEN: Final = frozenset("#?$")

Chunks = tuple[str, ...]


def _split(expr: object, *, wildcards: bool) -> Chunks:
    if not isinstance(expr, str):
        raise KeyExprError(f"a key expression must be a str, not {type(expr).__name__}")
    what = "key expression" if wildcards else "key"
    if not expr:
        raise KeyExprError(f"empty {what}")
    try:
        size = len(expr.encode("utf-8"))
    except UnicodeEncodeError:
        raise KeyExprError(f"{what} {expr!r} is not valid UTF-8") from None
    if size > MAX_KEYEXPR_BYTES:
        raise KeyExprError(f"{what} is {size} bytes long; at most {MAX_KEYEXPR_BYTES} allowed")
    chunks = tuple(expr.split("/"))
    for chunk in chunks:
        if not chunk:
            raise KeyExprError(
                f"{what} {expr!r} has an empty chunk (leading, trailing or double '/')"
            )
        if chunk in (_STAR, _DSTAR):
            if not wildcards:
                raise KeyExprError(f"key {expr!r} contains the wildcard {chunk!r}")
            continue
        bad = _FORBIDDEN.intersection(chunk)
        if bad:
            hint = " (the sub-chunk wildcard '$*' is not supported)" if "$" in bad else ""
            raise KeyExprError(
                f"{what} {expr!r} contains forbidden character {min(bad)!r}{hint}"
            )
        if "*" in chunk:
            raise KeyExprError(
                f"{what} {expr!r}: '*' and '**' must be whole chunks (chunk {chunk!r})"
            )
    return chunks


def validate_keyexpr(expr: str) -> str:
    """Check that ``expr`` is a key expression skyseal accepts; returns it unchanged.

    Raises:
        KeyExprError: empty, too long, empty chunk, a partial wildcard, ``$``, ``#`` or ``?``.
    """
    _split(expr, wildcards=True)
    return expr


def validate_key(key: str) -> str:
    """Check that ``key`` is a valid key expression without wildcards; returns it.

    Raises:
        KeyExprError: not a valid key expression, or it contains ``*`` or ``**``.
    """
    _split(key, wildcards=False)
    return key


def is_wild(expr: str) -> bool:
    """Whether the (valid) key expression contains ``*`` or ``**``.

    Raises:
        KeyExprError: ``expr`` is not a valid key expression.
    """
    return any(c in (_STAR, _DSTAR) for c in _split(expr, wildcards=True))


def _canon(chunks: Chunks) -> Chunks:
    out: list[str] = []
    stars = 0
    double = False
    for chunk in (*chunks, ""):
        if chunk == _STAR:
            stars += 1
        elif chunk == _DSTAR:
            double = True
        else:
            out.extend([_STAR] * stars)
            if double:
                out.append(_DSTAR)
            stars, double = 0, False
            if chunk:
                out.append(chunk)
    return tuple(out)


def canonize(expr: str) -> str:
    """The canonical form of ``expr`` (Zenoh's rules for ``*`` and ``**``).

    ``**/**`` becomes ``**`` and ``**/*`` becomes ``*/**``, so each run of wildcard
    chunks is written as its ``*`` chunks followed by at most one ``**``.

    Raises:
        KeyExprError: ``expr`` is not a valid key expression.
    """
    return "/".join(_canon(_split(expr, wildcards=True)))


# --- automata ------------------------------------------------------------------
# A pattern of n chunks is an NFA with states 0..n: state i means "the first i
# chunks are matched". "**" at position i loops on any chunk and has an epsilon
# move to i+1; "*" and a literal move to i+1 on any chunk / on that chunk.

_States = frozenset[int]
_OTHER: Final = None  # the symbol for "a chunk that neither expression names"


def _close(p: Chunks, states: set[int]) -> _States:
    stack = list(states)
    while stack:
        i = stack.pop()
        if i < len(p) and p[i] == _DSTAR and i + 1 not in states:
            states.add(i + 1)
            stack.append(i + 1)
    return frozenset(states)


def _step(p: Chunks, states: _States, symbol: str | None) -> _States:
    # a verbatim chunk (starting with "@") is consumed by its own literal only; the
    # symbol for unnamed chunks stands for ordinary ones (an unnamed verbatim chunk
    # is matched by neither expression, so it can tell nothing apart)
    verbatim = symbol is not None and symbol.startswith("@")
    nxt: set[int] = set()
    for i in states:
        if i == len(p):
            continue
        chunk = p[i]
        if chunk == symbol:
            nxt.add(i + 1)
        elif verbatim:
            continue
        elif chunk == _DSTAR:
            nxt.add(i)
        elif chunk == _STAR:
            nxt.add(i + 1)
    return _close(p, nxt)


def _alphabet(a: Chunks, b: Chunks) -> tuple[str | None, ...]:
    lits = sorted({c for c in (*a, *b) if c not in (_STAR, _DSTAR)})
    return (*lits, _OTHER)


@lru_cache(maxsize=8192)
def _includes(a: Chunks, b: Chunks) -> bool:
    sigma = _alphabet(a, b)
    start = (_close(b, {0}), _close(a, {0}))
    seen = {start}
    queue = deque([start])
    while queue:
        sb, sa = queue.popleft()
        for symbol in sigma:
            nb = _step(b, sb, symbol)
            if not nb:
                continue
            na = _step(a, sa, symbol)
            if len(b) in nb and len(a) not in na:
                return False  # a non-empty key matched by b but not by a
            if (nb, na) not in seen:
                seen.add((nb, na))
                queue.append((nb, na))
    return True


@lru_cache(maxsize=8192)
def _intersects(a: Chunks, b: Chunks) -> bool:
    sigma = _alphabet(a, b)
    start = (_close(a, {0}), _close(b, {0}))
    seen = {start}
    queue = deque([start])
    while queue:
        sa, sb = queue.popleft()
        for symbol in sigma:
            na = _step(a, sa, symbol)
            nb = _step(b, sb, symbol)
            if not na or not nb:
                continue
            if len(a) in na and len(b) in nb:
                return True
            if (na, nb) not in seen:
                seen.add((na, nb))
                queue.append((na, nb))
    return False


def _match(p: Chunks, key: Chunks) -> bool:
    states = _close(p, {0})
    for chunk in key:
        states = _step(p, states, chunk)
        if not states:
            return False
    return len(p) in states


def includes(a: str, b: str) -> bool:
    """Whether every key matched by ``b`` is also matched by ``a``.

    For a key ``b`` (no wildcards) this is "``a`` matches ``b``".

    Raises:
        KeyExprError: either argument is not a valid key expression.
    """
    return _includes(_split(a, wildcards=True), _split(b, wildcards=True))


def intersects(a: str, b: str) -> bool:
    """Whether at least one key is matched by both ``a`` and ``b``.

    Raises:
        KeyExprError: either argument is not a valid key expression.
    """
    return _intersects(_split(a, wildcards=True), _split(b, wildcards=True))


def matches(pattern: str, key: str) -> bool:
    """Whether the key expression ``pattern`` matches the key ``key`` (no wildcards).

    Raises:
        KeyExprError: ``pattern`` is not a valid key expression or ``key`` not a valid key.
    """
    return _match(_split(pattern, wildcards=True), _split(key, wildcards=False))
