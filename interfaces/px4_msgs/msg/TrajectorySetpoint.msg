# skyseal copy of PX4 v1.16 px4_msgs/TrajectorySetpoint (versioned message, version 0).
# Position-controller setpoint in the local NED frame. NaN in a field leaves that
# quantity uncontrolled. PX4 reads it on /fmu/in/trajectory_setpoint.

uint32 MESSAGE_VERSION = 0

uint64 timestamp # [us] since system start

# local NED frame
float32[3] position # [m]
float32[3] velocity # [m/s]
float32[3] acceleration # [m/s^2]
float32[3] jerk # [m/s^3], logged only

float32 yaw # [rad] heading, -pi..pi
float32 yawspeed # [rad/s] about NED z
