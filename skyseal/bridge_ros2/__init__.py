"""The drone gateway between Zenoh envelopes and ROS 2 topics (PX4's among them).

- ROS 2 message types by name, their content types and CDR
  (:mod:`skyseal.bridge_ros2._messages`).
- :class:`Gateway`: verified commands and setpoints from Zenoh into ROS 2 (PX4
  QoS) or a MAVLink link, through a safety filter and a command allowlist;
  the offboard heartbeat while setpoints arrive; ROS telemetry sealed back to
  the ground. Configured by :class:`GatewayConfig` (TOML, docs/gateway.md).
- :func:`ros_context` (an rclpy context whose DDS stays on this host) and
  :func:`qos_profile` (the QoS profiles routes name, PX4's among them), for
  anything else on the drone's ROS 2 side (the harness's monitors and benches).
- :class:`StageTrace` / :func:`read_trace`: the gateway's per-message stage
  times (``skyseal gateway --trace``), for latency accounting.
- :class:`Decision`: what the gateway decided on a message (the counters' names).

Errors are in :mod:`skyseal.bridge_ros2.errors` (re-exported here).
"""

from skyseal.bridge_ros2._gateway import (
    Gateway,
    SetpointSink,
    SinkFactory,
    confine_discovery,
    gateway_alerts_keyexpr,
    gateway_metrics_keyexpr,
    mavlink_sink,
    qos_profile,
    ros_context,
)
from skyseal.bridge_ros2._messages import (
    MessageType,
    from_data,
    message_type,
    to_data,
)
from skyseal.bridge_ros2._routes import (
    QOS_PROFILES,
    GatewayConfig,
    HeartbeatConfig,
    NodeConfig,
    RosConfig,
    Route,
    SafetyConfig,
)
from skyseal.bridge_ros2._safety import Decision
from skyseal.bridge_ros2._trace import TRACE_COLUMNS, StageTrace, read_trace
from skyseal.bridge_ros2.errors import GatewayConfigError, GatewayError, MessageError

__all__ = [
    "QOS_PROFILES",
    "TRACE_COLUMNS",
    "Decision",
    "Gateway",
    "GatewayConfig",
    "GatewayConfigError",
    "GatewayError",
    "HeartbeatConfig",
    "MessageError",
    "MessageType",
    "NodeConfig",
    "RosConfig",
    "Route",
    "SafetyConfig",
    "SetpointSink",
    "SinkFactory",
    "StageTrace",
    "confine_discovery",
    "from_data",
    "gateway_alerts_keyexpr",
    "gateway_metrics_keyexpr",
    "mavlink_sink",
    "message_type",
    "qos_profile",
    "read_trace",
    "ros_context",
    "to_data",
]
