# skyseal copy of PX4 v1.16 px4_msgs/VehicleLocalPosition (versioned message, version 0).
# EKF local position estimate in NED; origin where the estimator started.
# PX4 publishes /fmu/out/vehicle_local_position.

uint32 MESSAGE_VERSION = 0

uint64 timestamp # [us] since system start
uint64 timestamp_sample # [us] when the underlying data was sampled

# validity flags
bool xy_valid
bool z_valid
bool v_xy_valid
bool v_z_valid

# position [m], NED
float32 x
float32 y
float32 z

# position resets
float32[2] delta_xy # [m] last horizontal reset step
uint8 xy_reset_counter
float32 delta_z # [m] last vertical reset step
uint8 z_reset_counter

# velocity [m/s], NED
float32 vx
float32 vy
float32 vz
float32 z_deriv # [m/s] derivative of z

# velocity resets
float32[2] delta_vxy # [m/s]
uint8 vxy_reset_counter
float32 delta_vz # [m/s]
uint8 vz_reset_counter

# acceleration [m/s^2], NED
float32 ax
float32 ay
float32 az

# heading [rad]
float32 heading
float32 heading_var
float32 unaided_heading # gyro-only heading
float32 delta_heading # last heading reset step
uint8 heading_reset_counter
bool heading_good_for_control

float32 tilt_var

# global reference of the local origin
bool xy_global
bool z_global
uint64 ref_timestamp # [us]
float64 ref_lat # [deg]
float64 ref_lon # [deg]
float32 ref_alt # [m] AMSL

# distance to the ground below
bool dist_bottom_valid
float32 dist_bottom # [m]
float32 dist_bottom_var # [m^2]

float32 delta_dist_bottom # [m] last reset step
uint8 dist_bottom_reset_counter

uint8 dist_bottom_sensor_bitfield # DIST_BOTTOM_SENSOR_* bits
uint8 DIST_BOTTOM_SENSOR_NONE = 0
uint8 DIST_BOTTOM_SENSOR_RANGE = 1 # bit 0
uint8 DIST_BOTTOM_SENSOR_FLOW = 2 # bit 1

# 1-sigma errors
float32 eph # [m]
float32 epv # [m]
float32 evh # [m/s]
float32 evv # [m/s]

bool dead_reckoning

# estimator limits, INFINITY when not limited
float32 vxy_max # [m/s]
float32 vz_max # [m/s]
float32 hagl_min # [m]
float32 hagl_max_z # [m]
float32 hagl_max_xy # [m]

# TOPICS vehicle_local_position vehicle_local_position_groundtruth external_ins_local_position
# TOPICS estimator_local_position
