# bridge_node parameters: a PyBullet world (corr_transfer.sim) driven over ROS
bridge_node:
  ros__parameters:
    experiment: C             # A, B or C (the paper's three experiments)
    robots: ""                # comma-separated robots to simulate; empty: all of the experiment
    task: ""                  # task instance label, e.g. C-test-00; empty: the first test task
    publish_rate: 30.0        # JointState / Odometry messages per simulated second
    real_time_factor: 1.0     # simulated seconds per wall second (not 1 needs publish_clock); 0: as fast as possible; settable while running
    publish_clock: false      # publish /clock; run the other nodes with use_sim_time:=true
    outcome_rate: 2.0         # ~/outcome messages per wall second
    demo_robots: ""           # ~/play_demo plays the scripted demonstration on these; empty: all
    start_at_demo_pose: true  # after a reset, arms stand where the task's demonstration starts
    pause_when_idle: false    # simulate only while a demonstration or trajectory runs (use with publish_clock)
    settle_time: 2.0          # pause_when_idle: seconds simulated after a trajectory ends
    teleport_to_start: false  # true: an arm that has not moved since the reset starts at its trajectory's first state (hides a start jump)
    controller_rate: 120.0    # Hz of the bridge's clock: each arm's simulated joint_trajectory_controller ticks, publishing ~/<robot>/controller_state
    controllers_from: ""      # robot-set file whose arms' controllers are simulated (e.g. robots_c_ros2_control.yaml); empty: one per arm on its command_topic
    base_input: path          # path: a base follows its nav_msgs/Path; cmd_vel: driven by TwistStamped on /<robot>/cmd_vel
    diagnostics_period: 1.0   # /diagnostics every this many seconds (0: none)
