"""Fixtures for tests that talk real ROS 2 (rclpy + rmw_fastrtps_cpp) on this machine.

Every test gets its own DDS domain and keeps discovery on the loopback interface, so
tests neither see each other nor anything else on the network.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator

import pytest
from rclpy.context import Context

from skyseal.flight import confine_dds

# Fast DDS accepts domain ids 0..232. Spread concurrent pytest processes apart by pid,
# then hand out consecutive ids inside this process.
_DOMAIN_BLOCK = 10
_DOMAIN_BASE = 1 + (os.getpid() % 22) * _DOMAIN_BLOCK
_domain_ids = itertools.cycle(range(_DOMAIN_BASE, _DOMAIN_BASE + _DOMAIN_BLOCK))


@pytest.fixture
def ros_env(monkeypatch: pytest.MonkeyPatch, tmp_path_factory: pytest.TempPathFactory) -> None:
    """Confine DDS to this host: the skyseal Fast DDS profile (read at the first participant).

    ``confine_dds`` changes ``os.environ`` for the whole process: Fast DDS reads the
    profile once per process, so it stays named after the test.
    """
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    monkeypatch.setenv("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    confine_dds()
    # ROS log files go to pytest's temp dir instead of ~/.ros/log.
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path_factory.getbasetemp() / "ros_log"))


@pytest.fixture
def ros_domain_id() -> int:
    """A DDS domain id that no other test in this session uses at the same time."""
    return next(_domain_ids)


@pytest.fixture
def ros_context_factory(ros_env: None, ros_domain_id: int) -> Iterator[Callable[[], Context]]:
    """Make initialised rclpy contexts on this test's domain; all are shut down after it.

    Each context is its own DDS participant, so two contexts exercise real discovery
    and transport between them (not an in-process shortcut).
    """
    made: list[Context] = []

    def make() -> Context:
        ctx = Context()
        ctx.init(domain_id=ros_domain_id)
        made.append(ctx)
        return ctx

    try:
        yield make
    finally:
        for ctx in reversed(made):
            ctx.try_shutdown()


@pytest.fixture
def ros_context(ros_context_factory: Callable[[], Context]) -> Context:
    """One initialised rclpy context on this test's domain."""
    return ros_context_factory()
