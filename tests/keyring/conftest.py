"""Fixtures for keyring tests: authorities and nodes per key family, a fleet."""

from __future__ import annotations

import pytest
from keyring_support import GRANTS, NOW

from skyseal.crypto import Family
from skyseal.keyring import Authority, Fleet, NodeIdentity


@pytest.fixture(params=list(Family), ids=lambda f: f.value)
def any_family(request: pytest.FixtureRequest) -> Family:
    return request.param  # type: ignore[no-any-return]  # pytest's param is Any


@pytest.fixture
def authority() -> Authority:
    return Authority.create(name="test-authority", now=NOW)


@pytest.fixture
def other_authority() -> Authority:
    """A second authority with the *same* name: only keys tell them apart."""
    return Authority.create(name="test-authority", now=NOW)


@pytest.fixture
def uav() -> NodeIdentity:
    return NodeIdentity.generate("uav1", role="uav")


@pytest.fixture
def fleet() -> Fleet:
    f = Fleet.create(name="test-authority", now=NOW)
    f.set_policy(GRANTS, now=NOW)
    return f
