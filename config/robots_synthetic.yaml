# corr_transfer.data.synthetic: a mobile base and two planar arms tracing one path.
robots:
- {name: base, kind: mobile, state_topic: /base/odom, command_topic: /base/plan}
- name: arm2
  kind: manipulator
  state_topic: /arm2/joint_states
  command_topic: /arm2/joint_trajectory
  joints: [shoulder, elbow]
  joint_limits:
    shoulder: [-3.1, 3.1]
    elbow: [-3.1, 3.1]
- name: arm3
  kind: manipulator
  state_topic: /arm3/joint_states
  command_topic: /arm3/joint_trajectory
  joints: [j1, j2, j3]
