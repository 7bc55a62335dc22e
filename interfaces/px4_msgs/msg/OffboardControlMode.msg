# skyseal copy of PX4 v1.16 px4_msgs/OffboardControlMode (not versioned in v1.16).
# Offboard heartbeat: which setpoint level the companion computer controls.
# PX4 reads it on /fmu/in/offboard_control_mode and must see it at >= 2 Hz.

uint64 timestamp # [us] since system start

bool position
bool velocity
bool acceleration
bool attitude
bool body_rate
bool thrust_and_torque
bool direct_actuator
