"""The messages transfer_node sends its targets' controllers, built from a trajectory: the command
(JointTrajectory points with the trajectory's velocities and accelerations), a controller's part of
it, the one-point hold that stops an arm where it is, the std's Float64MultiArray, the tolerances of a
FollowJointTrajectory goal and a gripper's GripperCommand position.

Jazzy's joint_trajectory_controller rejects an empty trajectory, so a one-point trajectory is how a topic
client stops it (`hold_message`).
"""

from __future__ import annotations

import numpy as np

from corr_transfer.data.bag_writer import std_layout
from corr_transfer.data.trajectory import build_command
from corr_transfer.robots import JOINT_TRAJECTORY_TYPE, Robot

HOLD_TIME = 0.2  # s: a hold trajectory's one point is this far after its receipt (JTC needs > 0 to interpolate)


def gripper_position(robot: Robot, controller, value: float) -> float:
    """The GripperCommand position for the learned value of the controller's joint: the joint's
    joint_limits (else [0, 1]) mapped linearly onto the controller's `position` [at low, at high], clipped."""
    low, high = robot.joint_limits.get(controller.joints[0], (0.0, 1.0))
    share = min(1.0, max(0.0, (float(value) - low) / (high - low)))
    start, end = controller.position
    return start + share * (end - start)


def std_message(robot: Robot, std: np.ndarray):
    """std_msgs/Float64MultiArray of a (points x dimensions) std: dim[0] "points", dim[1] the names."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    dims, data = std_layout(robot, std)  # the arrays are the core's, shared with the bags' std messages
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims]
    msg.data = data.tolist()
    return msg


def controller_part(types, robot: Robot, controller, msg):
    """The controller's joints of a full JointTrajectory (same header, timing, and velocities and
    accelerations where the full one has them)."""
    columns = [robot.joints.index(j) for j in controller.joints]
    empty = types.float_array([])

    def part(values):
        return types.float_array([values[i] for i in columns]) if len(values) else empty

    points = [
        types.JointTrajectoryPoint(
            positions=part(p.positions),
            velocities=part(p.velocities),
            accelerations=part(p.accelerations),
            effort=empty,
            time_from_start=p.time_from_start,
        )
        for p in msg.points
    ]
    return types.JointTrajectory(header=msg.header, joint_names=list(controller.joints), points=points)


def command_message(types, robot: Robot, trajectory, start_seconds: float):
    """build_command's message, its JointTrajectory points carrying the trajectory's velocities and
    accelerations when it has them (a SplicedTrajectory): JTC then interpolates quintically between
    points instead of giving piecewise-constant feed-forward velocities."""
    msg = build_command(types, robot, trajectory, start_seconds)
    velocities = getattr(trajectory, "velocities", None)
    accelerations = getattr(trajectory, "accelerations", None)
    if (
        robot.command_type != JOINT_TRAJECTORY_TYPE
        or velocities is None
        or np.shape(velocities) != np.shape(trajectory.mean)
    ):
        return msg
    for point, v, a in zip(msg.points, np.asarray(velocities).tolist(), np.asarray(accelerations).tolist()):
        point.velocities = types.float_array(v)
        point.accelerations = types.float_array(a)
    return msg


def tolerances(per_joint: dict[str, float], joints) -> list:
    """control_msgs/JointTolerance of each of `joints` the robot set gives a position tolerance (rad); the
    others are left out (the controller's own tolerance applies to them)."""
    from control_msgs.msg import JointTolerance

    return [JointTolerance(name=j, position=float(per_joint[j])) for j in joints if j in per_joint]


def hold_message(types, robot: Robot, position: np.ndarray):
    """One point at `position`, at rest, HOLD_TIME after receipt (stamp 0: JTC starts it on receipt)."""
    from corr_transfer.data.states import split_seconds

    sec, nsec = split_seconds(HOLD_TIME)
    zero = types.float_array([0.0] * len(robot.joints))
    point = types.JointTrajectoryPoint(
        positions=types.float_array([float(x) for x in position]),
        velocities=zero,
        accelerations=zero,
        effort=types.float_array([]),
        time_from_start=types.Duration(sec=sec, nanosec=nsec),
    )
    header = types.Header(stamp=types.Time(sec=0, nanosec=0), frame_id="")
    return types.JointTrajectory(header=header, joint_names=list(robot.joints), points=[point])
