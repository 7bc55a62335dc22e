# skyseal copy of PX4 v1.16 px4_msgs/VehicleOdometry (versioned message, version 0).
# Estimated pose and twist, REP 147 style. PX4 publishes /fmu/out/vehicle_odometry.

uint32 MESSAGE_VERSION = 0

uint64 timestamp # [us] since system start
uint64 timestamp_sample # [us] when the underlying data was sampled

uint8 POSE_FRAME_UNKNOWN = 0
uint8 POSE_FRAME_NED     = 1 # earth-fixed NED
uint8 POSE_FRAME_FRD     = 2 # world-fixed FRD, arbitrary heading
uint8 pose_frame # one of POSE_FRAME_*

float32[3] position # [m] in pose_frame, NaN when unknown
float32[4] q # body FRD -> pose_frame rotation (w, x, y, z), q[0] NaN when unknown

uint8 VELOCITY_FRAME_UNKNOWN  = 0
uint8 VELOCITY_FRAME_NED      = 1 # earth-fixed NED
uint8 VELOCITY_FRAME_FRD      = 2 # world-fixed FRD
uint8 VELOCITY_FRAME_BODY_FRD = 3 # body-fixed FRD
uint8 velocity_frame # one of VELOCITY_FRAME_*

float32[3] velocity # [m/s] in velocity_frame, NaN when unknown

float32[3] angular_velocity # [rad/s] body frame, NaN when unknown

float32[3] position_variance
float32[3] orientation_variance
float32[3] velocity_variance

uint8 reset_counter
int8 quality

# TOPICS vehicle_odometry vehicle_mocap_odometry vehicle_visual_odometry
# TOPICS estimator_odometry
