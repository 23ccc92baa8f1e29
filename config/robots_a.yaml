# Experiment A robot set (corr_transfer.sim.experiments.EXPERIMENTS["A"].robot_set(): joint names and limits from the URDFs)
robots:
- {name: base, kind: mobile, state_topic: /base/odom, command_topic: /base/plan}
- name: arm
  kind: manipulator
  state_topic: /arm/joint_states
  command_topic: /arm/joint_trajectory
  joints: [joint1, joint2, joint3, joint4, joint5, joint6]
  joint_limits:
    joint1: [-6.28318530718, 6.28318530718]
    joint2: [-2.059, 2.0944]
    joint3: [-3.927, 0.19198]
    joint4: [-6.28318530718, 6.28318530718]
    joint5: [-1.69297, 3.14159265359]
    joint6: [-6.28318530718, 6.28318530718]
