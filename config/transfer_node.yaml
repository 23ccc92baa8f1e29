# transfer_node parameters (ros2 run corr_transfer transfer_node --ros-args --params-file transfer_node.yaml)
transfer_node:
  ros__parameters:
    model: ""                 # model file (.safetensors), or several comma-separated (their average); its robot set is the node's
    source: base              # the robot being watched (experiment C: base or grasp_arm)
    sources: ""               # several robots watched at once (of 3 or more), e.g. "arm,rover"; source "" or among them
    source_weights: ""        # their blend weights, e.g. "arm=0.7,rover=0.3"; "": by observation counts
    robots: ""                # robot-set file matching the model's, adding controllers, cmd_vel_topic, limits
                              # (e.g. robots_c_ros2_control.yaml); empty: the model's own robot set
    autostart: true           # configure and activate at start-up; false: wait for lifecycle transitions
    online: false             # true: re-condition and republish as observations arrive
    points: 100               # points per published trajectory
    decode_knots: 0           # 0: decode every point; e.g. 32: decode 32 phases, spline the rest (faster)
    online_rate: 20.0         # online: most re-conditionings per second
    min_observations: 1       # online: observations before the first publication
    online_min_phase: 0.0     # online: publish once the source has reached this phase
    online_start: first_publication   # online: trajectories start at the first publication, or first_observation
    max_conditioning: 100     # most observations given to the model (spread evenly)
    condition_phases: ""      # e.g. "0,0.25,0.5": condition at the nearest observations only
    queue_depth: 50           # source queue (sensor-data QoS) absorbing conditioning pauses
    buffer_size: 20000        # most observations held per source (then every second one is dropped)
    max_phase: 1.5            # observations past this phase are skipped until ~/reset
    start_delay: 0.0          # ~/condition: seconds from now to the trajectories' start
    publish_std: true         # also publish ~/<robot>/std (std_msgs/Float64MultiArray: points x dimensions)
    limit_policy: clip        # generated values past the robot set's joint_limits: clip, or refuse that robot
    max_stamp_age: 60.0       # skip observations stamped this many seconds before the clock (0: off)
    max_stamp_lead: 1.0       # skip observations stamped this many seconds after the clock (0: off)
    approach_time: 1.0        # s from a target's current state to the generated trajectory (0: start at its start)
    lead_time: 0.1            # s from publishing a trajectory to its first point (spliced onto the last one sent)
    require_current_state: true    # refuse a target's trajectory while its current state is unknown
    max_state_age: 1.0        # a target state older than this (s, node clock) counts as unknown (0: any age)
    controller_interface: topic    # with controllers: topic (<controller>/joint_trajectory) or action
                                   # (FollowJointTrajectory; needs control_msgs, else the topic)
    control_rate: 20.0        # path tracker: TwistStamped commands per second on a base's cmd_vel_topic
    odom_timeout: 1.0         # path tracker: stop the base after this long without odometry (s)
    lookahead_time: 0.8       # path tracker: steer to the path this many seconds ahead
    goal_tolerance: 0.03      # path tracker: stop within this distance of the path's end (m)
    diagnostics_period: 1.0   # /diagnostics every this many seconds (0: none)
    threads: 1                # torch CPU threads for inference
    device: auto              # where inference runs: auto (CUDA if torch sees one, else CPU), cpu or cuda
    status_rate: 1.0          # ~/status messages per second (0: none)
    model_topic: ""           # follow models announced by trainer_node, e.g. /trainer_node/model
