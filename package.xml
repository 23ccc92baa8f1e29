<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>corr_transfer</name>
  <version>0.1.0</version>
  <description>
    Online cross-robot skill transfer: per-robot CNMP encoders and decoders whose latents are
    blended by a random convex combination (Aktas et al., RA-L 2024), with recorder, trainer,
    transfer and PyBullet bridge nodes.
  </description>
  <maintainer email="maintainers@corr-transfer.dev">corr_transfer maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key below resolves with rosdep for Jazzy (checked against rosdistro's jazzy/distribution.yaml
       and rosdep/python.yaml; test/test_package_xml.py keeps the list and where each came from). The
       build type is ament_python (below), which needs no buildtool key. -->

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <!-- FollowJointTrajectory goals and gripper commands (transfer_node controller_interface: action) -->
  <exec_depend>control_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the typed Condition service, Train action and TransferStatus message (beside this package) -->
  <exec_depend>corr_transfer_interfaces</exec_depend>
  <!-- launch/*.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-pydantic</exec_depend>
  <exec_depend>python3-pybullet-pip</exec_depend>
  <!-- Run dependencies without a rosdep key, installed from requirements-ros.txt into a ROS install
       (requirements.txt on a machine without ROS):
       torch (python3-pytorch-pip is only an end-of-life migration alias), safetensors, rosbags,
       mcap (the recorder writes its bags with it), movement_primitives, optuna; and, for the tests,
       mcap-ros2-support. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
