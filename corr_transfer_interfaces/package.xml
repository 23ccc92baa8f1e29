<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>corr_transfer_interfaces</name>
  <version>0.1.0</version>
  <description>
    Typed ROS 2 interfaces of corr_transfer: the transfer node's Condition service (observations in
    the request, every target robot's trajectory and its standard deviation in the response), its
    TransferStatus message, and the trainer node's Train action (feedback and cancel).
  </description>
  <maintainer email="maintainers@corr-transfer.dev">corr_transfer maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>action_msgs</depend>
  <depend>builtin_interfaces</depend>
  <depend>std_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>nav_msgs</depend>
  <depend>trajectory_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
