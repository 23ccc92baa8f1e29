# Experiment C's robots (robots_c.yaml) as real robots would be driven: the arm's six joints by a
# ros2_control joint_trajectory_controller, its gripper by a controller of its own, the base by
# velocity commands (geometry_msgs/TwistStamped) from transfer_node's path tracker. The extra keys
# are deployment only: a model trained on robots_c.yaml takes this file as transfer_node's `robots`.
robots:
- name: base
  kind: mobile
  state_topic: /base/odom
  command_topic: /base/plan            # the timed nav_msgs/Path, as before
  cmd_vel_topic: /base/cmd_vel         # the tracker's velocity commands (bridge_node base_input: cmd_vel)
  velocity_limits: {linear: 0.5, angular: 1.2}         # m/s, rad/s (the simulated Husky: 0.6, 1.5)
  acceleration_limits: {linear: 1.0, angular: 2.5}     # m/s^2, rad/s^2
  max_start_jump: 0.5                  # m: refuse a path starting further than this from the odometry
  # base_frame: base_link              # the TwistStamped frame_id (the Path and odometry are in frame_id: odom)
- name: grasp_arm
  kind: manipulator
  state_topic: /grasp_arm/joint_states
  command_topic: /grasp_arm/joint_trajectory
  joints: [joint1, joint2, joint3, joint4, joint5, joint6, gripper]
  joint_limits:
    joint1: [-6.28318530718, 6.28318530718]
    joint2: [-2.059, 2.0944]
    joint3: [-3.927, 0.19198]
    joint4: [-6.28318530718, 6.28318530718]
    joint5: [-1.69297, 3.14159265359]
    joint6: [-6.28318530718, 6.28318530718]
    gripper: [0.0, 1.0]
  controllers:
    /grasp_arm/arm_controller: [joint1, joint2, joint3, joint4, joint5, joint6]
    /grasp_arm/gripper_controller: [gripper]
  velocity_limits: {joint1: 2.0, joint2: 2.0, joint3: 2.0, joint4: 2.0, joint5: 2.0, joint6: 2.0}   # rad/s
  max_start_jump: 0.5                  # rad, any joint
  # On a ros2_control robot whose joint_state_broadcaster publishes /joint_states (by joint name):
  # joint_state_topic: /joint_states
  # FollowJointTrajectory goals (controller_interface: action) carry these, per joint (rad) and s:
  # path_tolerance: {joint1: 0.2, joint2: 0.2, joint3: 0.2}
  # goal_tolerance: {joint1: 0.01, joint2: 0.01, joint3: 0.01}
  # goal_time_tolerance: 0.5
