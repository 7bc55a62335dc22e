"""ROS 2 for the harness: confined contexts, PX4's QoS, a node spun on its own thread.

Everything here is the gateway's own, so a monitor or a bench sees ROS 2
exactly as the gateway makes it: :func:`ros_context` is
:func:`skyseal.bridge_ros2.ros_context` (DDS discovery confined to this host
before the context is initialised), :func:`ros_qos` is
:func:`skyseal.bridge_ros2.qos_profile` (``px4_in``: PX4's ``/fmu/in``
readers, best effort, volatile, keep last 1), with a depth of the caller's
choosing. :func:`ros_node` makes a context's first node inside
:func:`skyseal.flight.confinement_check`, which fails if its participant
bound anything off loopback. :class:`RosSpinner` is one node on one context,
spun by a ``SingleThreadedExecutor`` on a thread of its own.

rclpy's stubs are partial: its objects stay ``Any`` inside this adapter.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, MutableMapping
from pathlib import Path
from types import TracebackType
from typing import Any, Self

__all__ = ["RosSpinner", "ros_context", "ros_env", "ros_node", "ros_qos"]


def ros_context(domain_id: int) -> Any:
    """An rclpy context on ``domain_id`` whose DDS stays on this host (the gateway's).

    Raises:
        skyseal.bridge_ros2.GatewayError: rclpy refused to initialise it.
        skyseal.flight.DdsConfinementError: DDS cannot be confined in this process.
    """
    from skyseal.bridge_ros2 import ros_context as gateway_context  # noqa: PLC0415 - rclpy

    return gateway_context(domain_id)


def ros_qos(name: str = "px4_in", *, depth: int | None = None) -> Any:
    """The gateway's QoS profile ``name``, with ``depth`` instead of its own if given."""
    from skyseal.bridge_ros2 import qos_profile  # noqa: PLC0415 - loads rclpy

    profile = qos_profile(name)
    if depth is not None:
        profile.depth = depth
    return profile


def ros_node(name: str, context: Any) -> Any:
    """The context's first node (it brings the participant, which must bind loopback only).

    No global ROS arguments, no parameter services, no rosout: a bare node.

    Raises:
        skyseal.flight.DdsConfinementError: the participant bound off loopback.
    """
    from rclpy.node import Node  # noqa: PLC0415

    from skyseal.flight import confinement_check  # noqa: PLC0415

    with confinement_check(name):
        return Node(name, context=context, use_global_arguments=False,
                    start_parameter_services=False, enable_rosout=False)


def ros_env(environ: MutableMapping[str, str], log_dir: Path) -> None:
    """DDS on this host only (the skyseal profile), no inherited ``ROS_DOMAIN_ID``,
    ROS logs in ``log_dir``; for this process (``os.environ``) or a child's environment."""
    from skyseal.bridge_ros2 import confine_discovery  # noqa: PLC0415

    confine_discovery(environ)
    environ.pop("ROS_DOMAIN_ID", None)
    environ["ROS_LOG_DIR"] = str(log_dir)


class RosSpinner:
    """One node on its own confined context, spun on a thread until closed.

    Create it, add subscriptions to :attr:`node` (or with :meth:`subscribe`),
    then :meth:`start`; :meth:`close` (or leaving the ``with`` block) stops the
    thread and shuts node and context down.

    Args:
        name: the node's name (and what a confinement failure calls it).
        domain_id: the DDS domain.
        spin_timeout: the executor's wait per turn, seconds (how soon close is seen).
    """

    def __init__(self, name: str, domain_id: int, *, spin_timeout: float = 0.05) -> None:
        from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415

        self.name = name
        self._timeout = spin_timeout
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.context = ros_context(domain_id)
        try:
            self.node = ros_node(name, self.context)
        except BaseException:
            self.context.try_shutdown()
            raise
        self._executor: Any = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)

    def subscribe(self, msg_type: Any, topic: str, callback: Callable[[Any], None],
                  profile: Any) -> Any:
        """A subscription of the node (before or after :meth:`start`)."""
        return self.node.create_subscription(msg_type, topic, callback, profile)

    def start(self) -> Self:
        """Start spinning on a thread named after the node."""
        self._thread = threading.Thread(target=self._spin, name=f"lab-ros-{self.name}",
                                        daemon=True)
        self._thread.start()
        return self

    def _spin(self) -> None:
        while not self._stop.is_set():
            self._executor.spin_once(timeout_sec=self._timeout)

    def close(self) -> None:
        """Stop the thread, then destroy the node and shut the context down."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
        self._executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

