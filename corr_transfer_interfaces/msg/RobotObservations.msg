# One robot's observations to condition a correspondence model on (Condition.srv), in time order.
#
# Each sample is the message the robot's state topic carries, so its header stamp is the
# observation's time: there are no parallel arrays of stamps and states that could disagree.

# The robot's name in the model's robot set.
string robot

# Fill the one that matches the robot's kind; the other stays empty.
# manipulator: positions matched by joint name, never by position in the message (extra joints ignored)
sensor_msgs/JointState[] joint_states
# mobile base: x, y and the yaw of pose.pose (the quaternion must be finite and of unit length)
nav_msgs/Odometry[] odometry

# Optional phases in [0, 1], one per sample, used instead of the header stamps. Empty: each
# sample's phase is (stamp - Condition.start) over the robot's demonstrated duration in the model.
float64[] phases

# Blend weight of this robot's latent when several robots are observed (normalised to sum 1):
# positive for every observed robot, or 0 for every one: shares by observation counts (each robot's
# number of observations conditioned on over all of them). With one robot it is ignored (p = 1, the
# paper's transfer).
float64 weight
