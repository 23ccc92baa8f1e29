cmake_minimum_required(VERSION 3.8)
project(corr_transfer_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(action_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(nav_msgs REQUIRED)
find_package(trajectory_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Percentiles.msg"
  "msg/RobotObservations.msg"
  "msg/TrajectoryStd.msg"
  "msg/TargetTrajectory.msg"
  "msg/TransferStatus.msg"
  "srv/Condition.srv"
  "action/Train.action"
  DEPENDENCIES action_msgs builtin_interfaces std_msgs sensor_msgs nav_msgs trajectory_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
