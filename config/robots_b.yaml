# Experiment B robot set (corr_transfer.sim.experiments.EXPERIMENTS["B"].robot_set(): joint names and limits from the URDFs)
robots:
- {name: base, kind: mobile, state_topic: /base/odom, command_topic: /base/plan}
- name: hook_arm
  kind: manipulator
  state_topic: /hook_arm/joint_states
  command_topic: /hook_arm/joint_trajectory
  joints: [joint1, joint2, joint3, joint4, joint5, joint6]
  joint_limits:
    joint1: [-6.28318530718, 6.28318530718]
    joint2: [-2.059, 2.0944]
    joint3: [-3.927, 0.19198]
    joint4: [-6.28318530718, 6.28318530718]
    joint5: [-1.69297, 3.14159265359]
    joint6: [-6.28318530718, 6.28318530718]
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
- name: kuka
  kind: manipulator
  state_topic: /kuka/joint_states
  command_topic: /kuka/joint_trajectory
  joints: [lbr_iiwa_joint_1, lbr_iiwa_joint_2, lbr_iiwa_joint_3, lbr_iiwa_joint_4,
    lbr_iiwa_joint_5, lbr_iiwa_joint_6, lbr_iiwa_joint_7, gripper]
  joint_limits:
    lbr_iiwa_joint_1: [-2.96705972839, 2.96705972839]
    lbr_iiwa_joint_2: [-2.09439510239, 2.09439510239]
    lbr_iiwa_joint_3: [-2.96705972839, 2.96705972839]
    lbr_iiwa_joint_4: [-2.09439510239, 2.09439510239]
    lbr_iiwa_joint_5: [-2.96705972839, 2.96705972839]
    lbr_iiwa_joint_6: [-2.09439510239, 2.09439510239]
    lbr_iiwa_joint_7: [-3.05432619099, 3.05432619099]
    gripper: [0.0, 1.0]
