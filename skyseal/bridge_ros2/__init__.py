"""The drone gateway between Zenoh envelopes and ROS 2 topics (PX4's among them).

So far: ROS 2 message types by name, their content types and CDR
(:mod:`skyseal.bridge_ros2._messages`). The gateway itself comes with the
gateway issue.
"""

from skyseal.bridge_ros2._messages import (
    MessageError,
    MessageType,
    from_data,
    message_type,
    to_data,
)

__all__ = ["MessageError", "MessageType", "from_data", "message_type", "to_data"]
