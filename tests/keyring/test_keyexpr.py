"""Zenoh key-expression matching: a table of cases and a brute-force cross-check."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skyseal.keyring import (
    KeyExprError,
    KeyringValueError,
    canonize,
    includes,
    intersects,
    is_wild,
    matches,
    validate_key,
    validate_keyexpr,
)

# (pattern, key, matches?)
MATCH_TABLE = [
    ("a", "a", True),
    ("a", "b", False),
    ("a/b", "a/b", True),
    ("a/b", "a", False),
    ("*", "a", True),
    ("*", "a/b", False),
    ("a/*", "a", False),  # '*' is exactly one chunk
    ("a/*", "a/b", True),
    ("a/*", "a/b/c", False),
    ("**", "a", True),
    ("**", "a/b/c", True),
    ("a/**", "a", True),  # '**' matches zero chunks
    ("a/**", "a/b/c", True),
    ("a/**", "ab", False),  # chunks, not characters
    ("a/**", "b/a", False),
    ("**/a", "a", True),
    ("**/a", "x/y/a", True),
    ("**/a", "a/x", False),
    ("a/**/b", "a/b", True),
    ("a/**/b", "a/x/y/b", True),
    ("a/**/b", "a/x/y", False),
    ("a/*/**", "a", False),
    ("a/*/**", "a/x", True),
    ("**/x/**", "x", True),
    ("**/x/**", "a/x/b/c", True),
    ("**/x/**", "a/y/b", False),
    ("fleet/*/cmd/**", "fleet/uav1/cmd/setpoint", True),
    ("fleet/*/cmd/**", "fleet/uav1/telemetry/pos", False),
]

# (a, b, a includes b?, a intersects b?)
PAIR_TABLE = [
    ("**", "a/b", True, True),
    ("a/b", "**", False, True),
    ("*/**", "**", True, True),  # every key has at least one chunk
    ("**", "*/**", True, True),
    ("*/*/**", "**", False, True),
    ("x/*/**", "x/**/z", True, True),  # naive chunk alignment gets this wrong
    ("a/**/b", "a/b", True, True),
    ("a/*/b", "a/**/b", False, True),
    ("**/a", "**/a/**/a", True, True),
    ("a/*", "*/b", False, True),
    ("a/**", "b/**", False, False),
    ("**/a", "a/**", False, True),  # both match "a"
    ("*", "a/b", False, False),
    ("a/**/b", "**/c/**", False, True),  # a/c/b
    ("fleet/*/cmd/**", "fleet/uav1/cmd/**", True, True),
    ("fleet/uav1/cmd/**", "fleet/*/cmd/**", False, True),
    ("fleet/*/telemetry/**", "fleet/*/cmd/**", False, False),
]


@pytest.mark.parametrize(("pattern", "key", "expected"), MATCH_TABLE)
def test_matches_table(pattern: str, key: str, expected: bool) -> None:
    assert matches(pattern, key) is expected
    assert includes(pattern, key) is expected  # includes on an exact key == matches
    assert intersects(pattern, key) is expected


@pytest.mark.parametrize(("a", "b", "inc", "inter"), PAIR_TABLE)
def test_pair_table(a: str, b: str, inc: bool, inter: bool) -> None:
    assert includes(a, b) is inc
    assert intersects(a, b) is inter
    assert intersects(b, a) is inter


@pytest.mark.parametrize(
    "bad",
    ["", "/a", "a/", "a//b", "a*", "a/**b", "a/b*/c", "a$*", "a/$*", "a#b", "a?b", "x" * 1025,
     "a/\ud800"],
)
def test_invalid_expressions(bad: str) -> None:
    with pytest.raises(KeyExprError) as info:
        validate_keyexpr(bad)
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, KeyringValueError)
    assert "\n" not in str(info.value)


def test_non_str_refused() -> None:
    with pytest.raises(KeyExprError):
        validate_keyexpr(object())  # type: ignore[arg-type]  # a wrong type on purpose
    with pytest.raises(KeyExprError):
        includes(b"a", "a")  # type: ignore[arg-type]  # a wrong type on purpose


def test_dollar_hint() -> None:
    with pytest.raises(KeyExprError, match=r"\$\*.*not supported"):
        validate_keyexpr("a/b$*")


def test_keys_have_no_wildcards() -> None:
    assert validate_key("fleet/uav1/cmd") == "fleet/uav1/cmd"
    for wild in ("fleet/*/cmd", "fleet/**"):
        with pytest.raises(KeyExprError):
            validate_key(wild)
        with pytest.raises(KeyExprError):
            matches("**", wild)
    assert is_wild("a/*")
    assert is_wild("**")
    assert not is_wild("a/b")


@pytest.mark.parametrize(
    ("expr", "canon"),
    [
        ("**/**", "**"),
        ("a/**/**/b", "a/**/b"),
        ("**/*", "*/**"),
        ("**/*/**", "*/**"),
        ("a/**/*/*/b", "a/*/*/**/b"),
        ("a/b", "a/b"),
    ],
)
def test_canonize(expr: str, canon: str) -> None:
    assert canonize(expr) == canon
    for key in ("a", "a/b", "a/x/b", "a/x/y/b", "x/y/z"):
        assert matches(expr, key) == matches(canon, key)


# --- brute-force cross-check ------------------------------------------------------------

KEY_ALPHABET = ("a", "b", "c")  # "c" never appears in patterns: the "any other chunk" case
KEYS = [
    "/".join(k) for n in range(1, 7) for k in itertools.product(KEY_ALPHABET, repeat=n)
]


def ref_match(p: tuple[str, ...], k: tuple[str, ...]) -> bool:
    """An independent, obviously-correct (exponential) matcher."""
    if not p:
        return not k
    if p[0] == "**":
        return ref_match(p[1:], k) or (bool(k) and ref_match(p, k[1:]))
    if not k:
        return False
    return p[0] in ("*", k[0]) and ref_match(p[1:], k[1:])


patterns = st.lists(st.sampled_from(["a", "b", "*", "**"]), min_size=1, max_size=3).map("/".join)


@settings(max_examples=150, deadline=None)
@given(patterns, patterns)
def test_against_brute_force(p: str, q: str) -> None:
    pc, qc = tuple(p.split("/")), tuple(q.split("/"))
    in_p = {k for k in KEYS if ref_match(pc, tuple(k.split("/")))}
    in_q = {k for k in KEYS if ref_match(qc, tuple(k.split("/")))}
    assert intersects(p, q) == bool(in_p & in_q)
    assert includes(p, q) == in_q.issubset(in_p)
    assert canonize(p) == canonize(canonize(p))
    for k in KEYS[:120]:
        assert matches(p, k) == (k in in_p)


@given(st.text(max_size=40))
def test_any_text_validates_or_raises_keyexprerror(text: str) -> None:
    try:
        validate_keyexpr(text)
    except KeyExprError:
        return
    assert includes(text, text)


# --- verbatim chunks ------------------------------------------------------------------

VERBATIM_KEYS = ["/".join(k) for n in range(1, 5)
                 for k in itertools.product(("a", "c", "@v", "@w", "@x"), repeat=n)]
"""Keys over ordinary and verbatim chunks ("c" and "@x" never appear in patterns)."""


def ref_match_verbatim(p: tuple[str, ...], k: tuple[str, ...]) -> bool:
    """The brute-force matcher with Zenoh's rule: a wildcard never takes an @ chunk."""
    if not p:
        return not k
    if p[0] == "**":
        return ref_match_verbatim(p[1:], k) or (
            bool(k) and not k[0].startswith("@") and ref_match_verbatim(p, k[1:]))
    if not k:
        return False
    ok = p[0] == k[0] or (p[0] == "*" and not k[0].startswith("@"))
    return ok and ref_match_verbatim(p[1:], k[1:])


verbatim_patterns = st.lists(st.sampled_from(["a", "@v", "@w", "*", "**"]),
                             min_size=1, max_size=3).map("/".join)


@settings(max_examples=200, deadline=None)
@given(verbatim_patterns, verbatim_patterns)
def test_verbatim_chunks_against_brute_force_and_zenoh(p: str, q: str) -> None:
    """A chunk starting with ``@`` is matched by no wildcard, only by itself (``**`` is
    not a grant on skyseal's own ``@skyseal/...`` keys, as the router's ACL has it): the
    brute-force matcher decides includes/intersects, and zenoh-python's ``KeyExpr``
    decides every concrete key (its ``includes`` of two wildcard expressions is not
    exact, e.g. ``*/**`` vs ``**``, so it is asked about keys only)."""
    import zenoh  # noqa: PLC0415 - the reference, only here

    pc, qc = tuple(p.split("/")), tuple(q.split("/"))
    in_p = {k for k in VERBATIM_KEYS if ref_match_verbatim(pc, tuple(k.split("/")))}
    in_q = {k for k in VERBATIM_KEYS if ref_match_verbatim(qc, tuple(k.split("/")))}
    assert intersects(p, q) == bool(in_p & in_q), (p, q)
    assert includes(p, q) == in_q.issubset(in_p), (p, q)
    zp = zenoh.KeyExpr.autocanonize(p)
    for k in VERBATIM_KEYS:
        assert matches(p, k) == (k in in_p) == zp.includes(zenoh.KeyExpr(k)), (p, k)


@pytest.mark.parametrize(("pattern", "key", "expected"), [
    ("**", "@skyseal/alerts/uav1", False),
    ("*/alerts/uav1", "@skyseal/alerts/uav1", False),
    ("@skyseal/**", "@skyseal/alerts/uav1", True),
    ("@skyseal/alerts/*", "@skyseal/alerts/uav1", True),
    ("fleet/**", "fleet/@x/y", False),
    ("fleet/@x/**", "fleet/@x/y", True),
])
def test_verbatim_table(pattern: str, key: str, expected: bool) -> None:
    assert matches(pattern, key) is expected
