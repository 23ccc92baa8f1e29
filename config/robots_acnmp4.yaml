# ACNMP experiment 4 (corr_transfer/datasets/acnmp_experiment4): planar 3- and 4-joint arms.
robots:
- name: arm3
  kind: manipulator
  state_topic: /arm3/joint_states
  command_topic: /arm3/joint_trajectory
  joints:
  - joint1
  - joint2
  - joint3
- name: arm4
  kind: manipulator
  state_topic: /arm4/joint_states
  command_topic: /arm4/joint_trajectory
  joints:
  - joint1
  - joint2
  - joint3
  - joint4
