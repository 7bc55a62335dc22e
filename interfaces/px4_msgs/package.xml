<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>px4_msgs</name>
  <version>1.16.0</version>
  <description>
    The subset of PX4 v1.16 uORB/ROS 2 message definitions that skyseal uses
    (offboard setpoints, commands, vehicle state), field for field compatible
    with PX4's own px4_msgs so that a real PX4 on the uXRCE-DDS bridge interoperates.
  </description>
  <maintainer email="skyseal-dev@example.org">skyseal developers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
