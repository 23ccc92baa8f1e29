# One target robot's generated trajectory (Condition.srv's response).

string MANIPULATOR=manipulator
string MOBILE=mobile

string robot
# MANIPULATOR: joint_trajectory is filled; MOBILE: path is filled. The other stays empty.
string kind
trajectory_msgs/JointTrajectory joint_trajectory
nav_msgs/Path path
# The prediction's standard deviation at every point of the trajectory.
TrajectoryStd std
# true: refused (limit_policy 'refuse', or non-finite values): the trajectory fields are empty
# and `note` says why.
bool refused
# What the joint-limit check did (e.g. clipped), or why it refused; empty when nothing was done.
string note
