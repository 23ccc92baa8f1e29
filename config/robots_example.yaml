# The robot-set example of docs/design.md: a differential-drive base and a 3-joint arm.
robots:
  - name: rover
    kind: mobile                    # state from nav_msgs/Odometry: x, y, yaw
    state_topic: /rover/odom
    command_topic: /rover/plan      # nav_msgs/Path
  - name: arm
    kind: manipulator               # state from sensor_msgs/JointState, by name
    joints: [shoulder, elbow, wrist]
    state_topic: /arm/joint_states
    command_topic: /arm/joint_trajectory   # trajectory_msgs/JointTrajectory
