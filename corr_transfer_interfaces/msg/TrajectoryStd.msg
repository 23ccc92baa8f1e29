# Standard deviation of a generated trajectory at each of its points, in the robot's units
# (rad or m per joint; m, m and rad for a mobile base's x, y and yaw).
# Published beside a command, never as one: no controller takes this type.

# The stamp of the trajectory it belongs to (its start); frame_id as in that trajectory.
std_msgs/Header header
string robot
# Joint names (manipulator) or "x", "y", "yaw" (mobile base): the columns of `std`.
string[] names
# One per point, increasing, as the trajectory's time_from_start (or pose stamps - header stamp).
builtin_interfaces/Duration[] time_from_start
# Row-major, points x names: std[i * len(names) + j] is column j at point i.
float64[] std
