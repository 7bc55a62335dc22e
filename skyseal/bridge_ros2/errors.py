"""Errors of :mod:`skyseal.bridge_ros2`.

::

    SkysealError
    ├── GatewayError               the gateway could not start: ROS 2 refused, a sink is
    │                              unavailable, a secret file is unsafe
    ├── GatewayConfigError         a configuration that cannot be used (also ValueError);
    │                              ``field`` names the key at fault
    └── MessageError               a ROS message type or value that cannot be used
                                   (also ValueError)

What a peer sends is never raised: a verified message the gateway refuses ends
in a :class:`~skyseal.bridge_ros2.Decision` (counted, alerted), an envelope the
node refuses in :class:`skyseal.crypto.Rejected` inside the node.
"""

from __future__ import annotations

from skyseal.errors import SkysealError

__all__ = ["GatewayConfigError", "GatewayError", "MessageError"]


class GatewayError(SkysealError):
    """The gateway could not start: ROS 2 refused, a sink is unavailable, a secret is unsafe."""


class GatewayConfigError(ValueError, SkysealError):
    """A gateway configuration that cannot be used (one line, with file and line when read).

    Args:
        message: the whole message, e.g. ``"topic must be an absolute ROS topic name"``.
        field: the key at fault, as the value object names it (``"topic"``,
            ``"max_speed"``, ``"routes"``); ``None``: the object as a whole.
        index: with ``field = "routes"``: which route (0-based).
        detail: set when the message is about ``field`` (or route ``index``) itself:
            the message without that name in front (``"must be a positive number"``).

    Attributes:
        field: as above. :meth:`~skyseal.bridge_ros2.GatewayConfig.from_text` reports
            the error at the line of this key (else at its table's line); the
            message text plays no part in finding it.
        index: as above.
        detail: as above; the parser then writes the key into the location
            (``route #1 safety max_speed: must be a positive number``).
    """

    def __init__(self, message: str, *, field: str | None = None, index: int | None = None,
                 detail: str | None = None) -> None:
        super().__init__(message)
        self.field = field
        self.index = index
        self.detail = detail

    def __reduce__(self) -> tuple[object, ...]:
        return (_rebuild, (str(self), self.field, self.index, self.detail))


def _rebuild(message: str, field: str | None, index: int | None,
             detail: str | None) -> GatewayConfigError:
    return GatewayConfigError(message, field=field, index=index, detail=detail)


class MessageError(ValueError, SkysealError):
    """A ROS message type or value that cannot be used."""
