cmake_minimum_required(VERSION 3.16)
project(px4_msgs)

# Built out of tree and installed into the project's virtualenv by
# scripts/setup.sh; see README.md beside this file.

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)

# Listed one by one (no glob) so that adding a message re-runs cmake.
set(PX4_MSG_FILES
  msg/OffboardControlMode.msg
  msg/TrajectorySetpoint.msg
  msg/VehicleCommand.msg
  msg/VehicleLocalPosition.msg
  msg/VehicleOdometry.msg
  msg/VehicleStatus.msg
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${PX4_MSG_FILES}
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
