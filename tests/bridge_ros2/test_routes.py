"""Gateway configuration from TOML: strict keys with line numbers, one-line errors."""

from __future__ import annotations

import pickle
import textwrap
from pathlib import Path

import pytest

from skyseal.bridge_ros2 import (
    GatewayConfig,
    GatewayConfigError,
    HeartbeatConfig,
    Route,
    SafetyConfig,
    message_type,
)
from skyseal.transport import NodeOptions, SessionConfig, TlsConfig

pytestmark = pytest.mark.ros  # message types are resolved from the installed px4_msgs

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "gateway.toml"

SETPOINT_ROUTE = """
[[route]]
direction = "inbound"
keyexpr = "fleet/${name}/cmd/trajectory_setpoint"
topic = "/fmu/in/trajectory_setpoint"
type = "px4_msgs/msg/TrajectorySetpoint"
roles = ["gcs"]
[route.safety]
geofence_min = [-10, -10, -20]
geofence_max = [10, 10, 0]
max_speed = 5
"""

BASE = """\
[node]
keystore = "keys"
name = "uav1"

[session]
mode = "peer"
listen = ["tcp/127.0.0.1:7447"]
""" + SETPOINT_ROUTE


def parse(text: str) -> GatewayConfig:
    return GatewayConfig.from_text(textwrap.dedent(text), source="gw.toml",
                                   base=Path("/etc/skyseal"))


def error(text: str) -> str:
    with pytest.raises(GatewayConfigError) as info:
        parse(text)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_example_file_parses() -> None:
    config = GatewayConfig.from_file(EXAMPLE)
    names = [r.name for r in config.routes]
    assert names == ["setpoint", "command", "odometry", "status"]
    assert config.node is not None
    assert config.node.name == "uav1"
    assert config.node.keystore == EXAMPLE.parent / "../keys/uav1"
    assert config.node.options.max_age_seconds == 1.0
    zenoh_dir = EXAMPLE.parent / "../zenoh"
    assert config.session == SessionConfig(
        mode="client", connect=("tls/127.0.0.1:7447",),
        tls=TlsConfig(root_ca=zenoh_dir / "authority.pem", certificate=zenoh_dir / "uav1.pem",
                      private_key=zenoh_dir / "uav1.key"))
    assert config.warnings() == ()
    command = config.routes[1]
    cmd_cls = message_type("px4_msgs/msg/VehicleCommand").cls
    assert command.allowed_commands["gcs"] == {
        cmd_cls.VEHICLE_CMD_COMPONENT_ARM_DISARM, cmd_cls.VEHICLE_CMD_DO_SET_MODE,
        cmd_cls.VEHICLE_CMD_NAV_LAND, cmd_cls.VEHICLE_CMD_NAV_RETURN_TO_LAUNCH}
    status = config.routes[3]
    assert (status.topic, status.qos, status.rate_limit_hz) == (
        "/fmu/out/vehicle_status_v1", "px4_out", 2.0)


@pytest.mark.parametrize("listen", ["tls/0.0.0.0:7447", "tls/10.0.0.1:7447"])
def test_a_gateway_listening_beyond_loopback_is_refused(listen: str) -> None:
    text = BASE.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["{listen}"]')
    message = error(text)
    assert f"the gateway listens on {listen}" in message
    assert "allow_insecure" in message
    config = parse(text.replace("[session]\n", "[session]\nallow_insecure = true\n"))
    assert config.warnings() == (
        f"listening on {listen} takes links around the router's access control",)


def test_a_loopback_peer_gateway_is_accepted_with_a_plain_tcp_warning() -> None:
    config = parse(BASE)
    (line,) = config.warnings()
    assert line.startswith("tcp/127.0.0.1:7447: no TLS")


def test_session_weaknesses_are_refused_with_their_line() -> None:
    message = error(BASE.replace("[session]\n", "[session]\ngossip = true\n"))
    assert "gossip is on" in message
    assert "gw.toml" in message
    message = error(BASE + '[session.zenoh]\n"adminspace/enabled" = true\n')
    assert "turns on adminspace" in message


def test_defaults() -> None:
    config = parse(BASE)
    (route,) = config.routes
    assert route.name == "fleet/${name}/cmd/trajectory_setpoint"
    assert route.qos == "px4_in"  # from the /fmu/in/ topic
    assert route.kind == "ros"
    assert route.suites is None
    assert route.safety == SafetyConfig(geofence_min=(-10.0, -10.0, -20.0),
                                        geofence_max=(10.0, 10.0, 0.0), max_speed=5.0)
    assert config.heartbeat == HeartbeatConfig(enabled=True,
                                               topic="/fmu/in/offboard_control_mode",
                                               rate_hz=20.0, timeout_ms=100.0)
    assert config.ros.domain_id == 0
    assert config.metrics_period_s == 5.0
    assert config.node is not None
    assert config.node.keystore == Path("/etc/skyseal/keys")
    assert config.node.options == NodeOptions()


def test_name_placeholder_is_bound_to_the_node() -> None:
    (route,) = parse(BASE).routes
    bound = route.bind("uav7")
    assert bound.keyexpr == "fleet/uav7/cmd/trajectory_setpoint"
    assert bound.name == "fleet/uav7/cmd/trajectory_setpoint"
    assert bound.safety == route.safety


def test_outbound_and_command_defaults() -> None:
    config = parse(BASE + """
        [[route]]
        direction = "outbound"
        topic = "/fmu/out/vehicle_odometry"
        keyexpr = "fleet/${name}/telemetry/odom"
        type = "px4_msgs/msg/VehicleOdometry"
        rate_limit_hz = 10

        [[route]]
        direction = "inbound"
        keyexpr = "fleet/${name}/cmd/vehicle_command"
        topic = "/fmu/in/vehicle_command"
        type = "px4_msgs/msg/VehicleCommand"
        senders = ["gcs1"]
        rate_limit_hz = 8
        [route.allowed_commands]
        gcs = [400, "DO_SET_MODE", "VEHICLE_CMD_NAV_LAND"]
    """)
    out, cmd = config.routes[1:]
    assert out.qos == "px4_out"
    assert out.burst == 1
    assert cmd.burst == 2  # a quarter second's worth
    assert cmd.allowed_commands == {"gcs": frozenset({400, 176, 21})}


# --- unknown keys name the key and its line ---------------------------------------------


DOTTED_SAFETY = BASE.replace("[route.safety]\ngeofence_min", "safety.geofence_min").replace(
    "\ngeofence_max", "\nsafety.geofence_max").replace("\nmax_speed", "\nsafety.max_speed")
INLINE_SAFETY = BASE.split("[route.safety]")[0] + (
    "safety = { geofence_min = [-10, -10, -20], geofence_max = [10, 10, 0], max_speed = 5, "
    "oops = 2 }\n")


@pytest.mark.parametrize(("text", "line", "key", "where"), [
    ("bogus = 1\n" + BASE, 1, "bogus", "top level"),
    (BASE.replace('name = "uav1"', 'name = "uav1"\nnmae = "x"'), 4, "nmae", "node"),
    (BASE.replace("[session]", "[session]\nconect = []"), 6, "conect", "session"),
    (BASE + "\n[session.tls]\nroot_ca = 'ca.pem'\nmtsl = false\n", 22, "mtsl", "session tls"),
    (BASE + "\n[node.options]\nmax_age = 1\n", 21, "max_age", "node options"),
    (BASE + "\n[heartbeat]\nrate = 20\n", 21, "rate", "heartbeat"),
    (BASE + "\n[ros]\ndomain = 3\n", 21, "domain", "ros"),
    (BASE + "\n[gateway]\nmetrics_period = 1\n", 21, "metrics_period", "gateway"),
    (BASE + "bogus = 3\n", 19, "bogus", "route #1 safety"),
    (BASE + SETPOINT_ROUTE.replace('roles = ["gcs"]', 'roles = ["gcs"]\nsender = ["a"]'),
     26, "sender", "route #2"),
    (BASE + SETPOINT_ROUTE.replace("max_speed = 5", "max_speed = 5\nmax_sped = 1"),
     30, "max_sped", "route #2 safety"),
    (DOTTED_SAFETY + "safety.bogus = 1\n", 18, "bogus", "route #1 safety"),
    (INLINE_SAFETY, 15, "oops", "route #1 safety"),
])
def test_unknown_key_names_key_and_line(text: str, line: int, key: str, where: str) -> None:
    message = error(text)
    assert message.startswith(f"gw.toml:{line}: unknown key {key!r} in {where} (known: ")


def test_unknown_key_after_multiline_values_and_strings() -> None:
    text = BASE.replace("geofence_min = [-10, -10, -20]", "geofence_min = [\n  -10,\n  -10, -20]")
    text += ('\n[session.zenoh]\n"transport/link/tls/root_ca_certificate" = """\n[route]\n'
             'colour = 1\n"""\n')
    text += "[heartbeat]\nenabled = true\ncolour = 2\n"
    assert error(text).startswith("gw.toml:29: unknown key 'colour' in heartbeat")


# --- bad values -------------------------------------------------------------------------


@pytest.mark.parametrize(("change", "line", "message"), [
    (('direction = "inbound"', 'direction = "sideways"'), 10, "route #1 direction: must be"),
    (('type = "px4_msgs/msg/TrajectorySetpoint"', 'type = "px4_msgs/msg/Nope"'), 13,
     "route #1 type: package 'px4_msgs' has no message 'Nope'"),
    (('type = "px4_msgs/msg/TrajectorySetpoint"', 'type = "nopkg/msg/X"'), 13,
     "not installed"),
    (("max_speed = 5", "max_speed = -1"), 18, "route #1 safety max_speed: must be a positive"),
    (("max_speed = 5", "max_speed = true"), 18, "must be a number"),
    (("geofence_max = [10, 10, 0]", "geofence_max = [10, 10]"), 17, "list of 3 numbers"),
    (("geofence_max = [10, 10, 0]", "geofence_max = [10, -20, 0]"), 16,
     "route #1 safety: geofence_min must be below geofence_max"),
    (("geofence_max = [10, 10, 0]\n", ""), 16, "geofence_min and geofence_max go together"),
    (("max_speed = 5\n", ""), 9, "needs [route.safety] with geofence_min"),
    (('roles = ["gcs"]\n', ""), 9, "names its senders and/or roles"),
    (('roles = ["gcs"]', 'roles = "gcs"'), 14, "must be a list of non-empty strings"),
    (('topic = "/fmu/in/trajectory_setpoint"', 'topic = "fmu/in/x"'), 12,
     "route #1: topic must be an absolute ROS topic"),
    (('keyexpr = "fleet/${name}/cmd/trajectory_setpoint"', 'keyexpr = "fleet//x"'), 11,
     "route #1: keyexpr:"),
    (('roles = ["gcs"]', 'roles = ["gcs"]\nqos = "fast"'), 15, "route #1 qos: must be one of"),
    (('roles = ["gcs"]', 'roles = ["gcs"]\nsuite = "ed25519"'), 15, "suite is for outbound"),
    (('roles = ["gcs"]', 'roles = ["gcs"]\nrate_limit_burst = 3'), 15,
     "rate_limit_burst needs rate_limit_hz"),
    (('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["nowhere"]'), 5,
     "session: endpoint 'nowhere' is not of the form"),
    (('name = "uav1"', 'name = 7'), 3, "node name: must be a non-empty string"),
])
def test_bad_values_name_their_line(change: tuple[str, str], line: int, message: str) -> None:
    old, new = change
    assert old in BASE
    got = error(BASE.replace(old, new, 1))
    assert got.startswith(f"gw.toml:{line}: "), got
    assert message in got


def test_node_option_values_are_checked_where_they_are() -> None:
    got = error(BASE + "\n[node.options]\nalerts = true\nqueue_size = 0\n")
    assert got.startswith("gw.toml:22: node options queue_size: node option queue_size")


def test_heartbeat_limits() -> None:
    assert "rate_hz must be between 10" in error(BASE + "\n[heartbeat]\nrate_hz = 5\n")
    assert "at least one heartbeat period" in error(
        BASE + "\n[heartbeat]\nrate_hz = 10\ntimeout_ms = 50\n")


def test_route_sets_are_checked() -> None:
    twice = BASE + SETPOINT_ROUTE
    assert "two routes are named" in error(twice)
    named = BASE + SETPOINT_ROUTE.replace("[[route]]", '[[route]]\nname = "b"')
    assert len(parse(named).routes) == 2
    loop = BASE + """
        [[route]]
        direction = "outbound"
        topic = "/fmu/in/trajectory_setpoint"
        keyexpr = "fleet/uav1/telemetry/echo"
        type = "px4_msgs/msg/TrajectorySetpoint"
    """
    assert error(loop).startswith("gw.toml:20: route #2: topic /fmu/in/trajectory_setpoint is "
                                  "both inbound and outbound")
    heartbeat = BASE.replace("/fmu/in/trajectory_setpoint", "/fmu/in/offboard_control_mode")
    assert "belongs to the heartbeat" in error(heartbeat)
    assert "no [[route]]" in error("[ros]\ndomain_id = 1\n")


def test_type_specific_rules() -> None:
    cmd = """
        [[route]]
        direction = "inbound"
        keyexpr = "fleet/uav1/cmd/vehicle_command"
        topic = "/fmu/in/vehicle_command"
        type = "px4_msgs/msg/VehicleCommand"
        roles = ["gcs"]
    """
    assert "needs [route.allowed_commands]" in error(cmd)
    assert "not a command id" in error(cmd + "[route.allowed_commands]\ngcs = ['FLY']\n")
    assert "which the route's roles do not accept" in error(
        cmd + "[route.allowed_commands]\nuav = [400]\n")
    string = """
        [[route]]
        direction = "inbound"
        keyexpr = "fleet/uav1/cmd/text"
        topic = "/text"
        type = "std_msgs/msg/String"
        senders = ["gcs1"]
    """
    assert parse(string).routes[0].qos == "default"
    assert "apply to px4_msgs/msg/TrajectorySetpoint routes only" in error(
        string + "[route.safety]\nmax_speed = 1\n")
    assert parse(string + "[route.safety]\nmax_age_ms = 100\n").routes[0].safety == \
        SafetyConfig(max_age_ms=100.0)
    assert "allowed_commands apply to" in error(string + "[route.allowed_commands]\ngcs = [1]\n")
    outbound = """
        [[route]]
        direction = "outbound"
        keyexpr = "fleet/uav1/telemetry/**"
        topic = "/fmu/out/vehicle_odometry"
        type = "px4_msgs/msg/VehicleOdometry"
    """
    assert "contains the wildcard" in error(outbound)
    assert "roles is for inbound routes" in error(
        outbound.replace("/**", "/odom") + 'roles = ["gcs"]\n')


def test_forced_arming_target_component_and_yaw_rate_keys() -> None:
    cmd = """
        [[route]]
        direction = "inbound"
        keyexpr = "fleet/uav1/cmd/vehicle_command"
        topic = "/fmu/in/vehicle_command"
        type = "px4_msgs/msg/VehicleCommand"
        roles = ["gcs", "pilot"]
        target_component = 1
    """
    grants = "[route.allowed_commands]\ngcs = [400, 176]\npilot = [400]\n"
    route = parse(BASE + cmd + 'allow_forced = ["pilot"]\n' + grants).routes[1]
    assert route.allow_forced == ("pilot",)
    assert route.target_component == 1
    assert parse(BASE + cmd + grants).routes[1].allow_forced == ()
    # a forced grant needs the ARM_DISARM grant, and is a list of roles, not a switch
    assert "does not grant VEHICLE_CMD_COMPONENT_ARM_DISARM" in error(
        BASE + cmd + 'allow_forced = ["gcs"]\n[route.allowed_commands]\ngcs = [176]\n')
    assert "must be a list" in error(BASE + cmd + "allow_forced = true\n" + grants)
    assert "target_component must be" in error(
        BASE + cmd.replace("target_component = 1", "target_component = 0") + grants)
    assert "allow_forced applies to inbound" in error(
        BASE.replace('roles = ["gcs"]', 'roles = ["gcs"]\nallow_forced = ["gcs"]'))
    sp = parse(BASE.replace("max_speed = 5", "max_speed = 5\nmax_yawspeed = 1.5"))
    assert sp.routes[0].safety is not None
    assert sp.routes[0].safety.max_yawspeed == 1.5


def test_mavlink_routes() -> None:
    mav = """
        [[route]]
        kind = "mavlink"
        direction = "inbound"
        keyexpr = "fleet/uav1/cmd/mavlink"
        type = "px4_msgs/msg/TrajectorySetpoint"
        url = "udpout:127.0.0.1:14540"
        signing_key_file = "mav.key"
        roles = ["gcs"]
        [route.safety]
        geofence_min = [-1, -1, -1]
        geofence_max = [1, 1, 1]
        max_speed = 1
    """
    route = parse(mav).routes[0]
    assert route.signing_key_file == Path("/etc/skyseal/mav.key")
    assert route.topic is None
    assert route.insecure is False
    assert "needs url" in error(mav.replace('url = "udpout:127.0.0.1:14540"', ""))
    # signed by default: no key and no explicit insecure = true is refused, with the fix
    unsigned = mav.replace('signing_key_file = "mav.key"', "")
    assert "needs signing_key_file (make one with `skyseal keys mavlink-key NAME`), or " \
           "insecure = true" in error(unsigned)
    assert "needs signing_key_file" in error(unsigned.replace("roles", "insecure = false\nroles"))
    insecure = parse(unsigned.replace("roles", "insecure = true\nroles")).routes[0]
    assert insecure.insecure is True
    assert insecure.signing_key_file is None
    assert "exclude each other" in error(mav.replace("roles", "insecure = true\nroles"))
    assert "insecure: must be true or false" in error(
        unsigned.replace("roles", 'insecure = "yes"\nroles'))
    assert "has no topic" in error(mav.replace("[route.safety]", 'topic = "/x"\n[route.safety]'))
    assert "carries px4_msgs/msg/TrajectorySetpoint or px4_msgs/msg/VehicleCommand" in error(
        mav.replace("TrajectorySetpoint", "VehicleOdometry"))
    cmd = mav.replace("TrajectorySetpoint", "VehicleCommand").replace(
        "[route.safety]\n        geofence_min = [-1, -1, -1]\n        geofence_max = [1, 1, 1]\n"
        "        max_speed = 1\n",
        "[route.allowed_commands]\n        gcs = [\"VEHICLE_CMD_COMPONENT_ARM_DISARM\"]\n")
    command_route = parse(cmd).routes[0]
    assert command_route.kind == "mavlink"
    assert command_route.allowed_commands == {"gcs": frozenset({400})}


def test_toml_syntax_and_io_errors_are_one_line(tmp_path: Path) -> None:
    message = error("[route\nx = 1\n")
    assert message.startswith("gw.toml: ")
    assert "line 1" in message
    with pytest.raises(GatewayConfigError, match="cannot read"):
        GatewayConfig.from_file(tmp_path / "missing.toml")


def test_programmatic_routes_are_validated() -> None:
    with pytest.raises(GatewayConfigError, match="inbound route names its senders"):
        Route(name="x", direction="inbound", keyexpr="a/b", type="std_msgs/msg/String",
              topic="/a")
    with pytest.raises(GatewayConfigError, match="geofence_min must be below"):
        SafetyConfig(geofence_min=(0.0, 0.0, 0.0), geofence_max=(1.0, 1.0, float("nan")))
    with pytest.raises(GatewayConfigError, match="no \\[\\[route\\]\\]"):
        GatewayConfig()


def test_max_payload_defaults_to_the_message_type_and_is_inbound_only() -> None:
    config = parse(BASE)
    setpoint = config.routes[0]
    assert setpoint.max_payload is None
    assert setpoint.payload_cap == 4096  # fixed-size fields: a few KiB
    config = parse(BASE.replace('roles = ["gcs"]', 'roles = ["gcs"]\nmax_payload = 512'))
    assert config.routes[0].payload_cap == 512
    strings = Route(name="s", direction="inbound", keyexpr="a/b", type="std_msgs/msg/String",
                    topic="/s", roles=("gcs",))
    assert strings.payload_cap == 1 << 20  # a string: no fixed bound
    assert "max_payload must be" in error(BASE.replace('roles = ["gcs"]',
                                                       'roles = ["gcs"]\nmax_payload = 0'))
    assert "max_payload is for inbound routes" in error(BASE + """
        [[route]]
        direction = "outbound"
        topic = "/fmu/out/vehicle_odometry"
        keyexpr = "fleet/${name}/telemetry/odom"
        type = "px4_msgs/msg/VehicleOdometry"
        max_payload = 100
    """)


def test_priority_and_express_are_outbound_route_keys() -> None:
    config = parse(BASE + """
        [[route]]
        direction = "outbound"
        topic = "/fmu/out/vehicle_odometry"
        keyexpr = "fleet/${name}/telemetry/odom"
        type = "px4_msgs/msg/VehicleOdometry"
        priority = "interactive_high"
        express = false
    """)
    odom = config.routes[1]
    assert (odom.priority, odom.express) == ("interactive_high", False)
    assert (config.routes[0].priority, config.routes[0].express) == (None, True)
    assert "priority must be one of" in error(BASE + """
        [[route]]
        direction = "outbound"
        topic = "/fmu/out/vehicle_odometry"
        keyexpr = "fleet/${name}/telemetry/odom"
        type = "px4_msgs/msg/VehicleOdometry"
        priority = "urgent"
    """)
    assert "for outbound routes" in error(
        BASE.replace('roles = ["gcs"]', 'roles = ["gcs"]\npriority = "real_time"'))


# --- GatewayConfigError.field: the key at fault, and the line found from it ----------------


def test_errors_name_their_field() -> None:
    with pytest.raises(GatewayConfigError) as info:
        Route(name="x", direction="inbound", keyexpr="a/b", type="std_msgs/msg/String",
              topic="/a", roles=("gcs",), qos="fast")
    assert (info.value.field, info.value.index) == ("qos", None)
    assert info.value.detail == "must be one of default, px4_in, px4_out, sensor_data, not 'fast'"
    assert str(info.value) == "qos " + info.value.detail
    with pytest.raises(GatewayConfigError) as info:
        SafetyConfig(max_speed=-1.0)
    assert info.value.field == "max_speed"
    with pytest.raises(GatewayConfigError) as info:
        Route(name="x", direction="inbound", keyexpr="a/b", type="std_msgs/msg/String",
              topic="fmu", roles=("gcs",))
    assert (info.value.field, info.value.detail) == ("topic", None)
    with pytest.raises(GatewayConfigError) as info:
        Route(name="x", direction="inbound", keyexpr="a/b", type="std_msgs/msg/String",
              topic="/a")
    assert info.value.field is None  # the route as a whole: it names no sender
    route = parse(BASE).routes[0]
    with pytest.raises(GatewayConfigError) as info:
        GatewayConfig(routes=(route, route))
    assert (info.value.field, info.value.index) == ("routes", 1)
    assert str(info.value).startswith("route #2: two routes are named")
    again = pickle.loads(pickle.dumps(info.value))  # noqa: S301 - our own bytes
    assert (str(again), again.field, again.index, again.detail) == (
        str(info.value), "routes", 1, info.value.detail)
    with pytest.raises(GatewayConfigError) as info:  # what the parser raises keeps them
        parse(BASE.replace('roles = ["gcs"]', 'roles = ["gcs"]\nqos = "fast"'))
    assert (info.value.field, str(info.value)[:27]) == ("qos", "gw.toml:15: route #1 qos: m")


def test_the_line_comes_from_the_field_not_the_message() -> None:
    # the message starts with "a", the field is the (empty) table's: its line
    cmd = BASE + """
        [[route]]
        direction = "inbound"
        keyexpr = "fleet/uav1/cmd/vehicle_command"
        topic = "/fmu/in/vehicle_command"
        type = "px4_msgs/msg/VehicleCommand"
        roles = ["gcs"]
        [route.allowed_commands]
    """
    assert error(cmd).startswith("gw.toml:26: route #2: a VehicleCommand route needs ")
    # a GatewayConfig rule about [session]: its line, wherever [gateway] is
    exposed = BASE.replace("tcp/127.0.0.1:7447", "tls/10.0.0.1:7447") + (
        "\n[gateway]\nmetrics_period_s = 1\n")
    assert error(exposed).startswith("gw.toml:5: gateway: session: the gateway listens on")


def test_a_message_naming_another_key_first_does_not_move_the_line(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(self: Route) -> None:
        raise GatewayConfigError("topic and keyexpr look fine; qos is the problem", field="qos")

    monkeypatch.setattr(Route, "__post_init__", refuse)
    got = error(BASE.replace('roles = ["gcs"]', 'roles = ["gcs"]\nqos = "px4_in"'))
    assert got.startswith("gw.toml:15: route #1: topic and keyexpr look fine"), got
