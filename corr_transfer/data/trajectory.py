"""Generated trajectories and the command messages that carry them.

A generated trajectory is the model's mean (and standard deviation) of one robot's
state at increasing phases, timed over that robot's demonstrated duration.
The message builders take a `types` namespace so the same code fills rclpy
messages (nodes) and rosbags messages (bags): both share the ROS field names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from corr_transfer.data.bag_writer import STD_TYPE, BagWriter, std_message, std_topic
from corr_transfer.data.bags import BAG_TYPES, LATCHED_QOS
from corr_transfer.data.states import quaternion_from_yaw, split_seconds, yaw_from_quaternion
from corr_transfer.robots import MOBILE, Robot, RobotSet

if TYPE_CHECKING:
    from pathlib import Path
    from types import SimpleNamespace


@dataclass
class GeneratedTrajectory:
    robot: str
    phases: np.ndarray  # (T,) increasing in [0, 1]
    times: np.ndarray  # (T,) seconds from the start, phase * demonstrated duration
    mean: np.ndarray  # (T, D)
    std: np.ndarray  # (T, D)

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0]) if len(self.times) else 0.0


def build_command(
    types: SimpleNamespace,
    robot: Robot,
    trajectory: GeneratedTrajectory,
    start_seconds: float,
    values: np.ndarray | None = None,
) -> Any:
    """The robot's command message: JointTrajectory for arms, Path for mobile bases.

    `values` replaces the mean (e.g. the standard deviation, for the uncertainty topic).
    JointTrajectory's header stamp is the start time and its points carry increasing
    time_from_start; each Path pose carries start time + its time as header stamp.
    """
    values = trajectory.mean if values is None else values
    sec, nsec = split_seconds(start_seconds)
    header = types.Header(
        stamp=types.Time(sec=sec, nanosec=nsec), frame_id=robot.frame_id if robot.kind == MOBILE else ""
    )
    times = np.asarray(trajectory.times, dtype=np.float64)
    rows = np.asarray(values, dtype=np.float64).tolist()  # Python floats, as float(v) gives them
    if robot.kind == MOBILE:
        poses = []
        for (psec, pnsec), (x, y, yaw) in zip(_split_all(start_seconds + times), rows):
            qx, qy, qz, qw = quaternion_from_yaw(yaw)
            poses.append(
                types.PoseStamped(
                    header=types.Header(stamp=types.Time(sec=psec, nanosec=pnsec), frame_id=robot.frame_id),
                    pose=types.Pose(
                        position=types.Point(x=x, y=y, z=0.0), orientation=types.Quaternion(x=qx, y=qy, z=qz, w=qw)
                    ),
                )
            )
        return types.Path(header=header, poses=poses)
    points = []
    empty = types.float_array([])
    for (dsec, dnsec), row in zip(_split_all(times), rows):
        points.append(
            types.JointTrajectoryPoint(
                positions=types.float_array(row),
                velocities=empty,
                accelerations=empty,
                effort=empty,
                time_from_start=types.Duration(sec=dsec, nanosec=dnsec),
            )
        )
    return types.JointTrajectory(header=header, joint_names=list(robot.joints), points=points)


def _split_all(seconds: np.ndarray) -> list[tuple[int, int]]:
    """split_seconds of every element at once: the same integers (round half to even of seconds * 1e9,
    exact for any float64 stamp a builtin_interfaces Time can hold), as Python ints; beyond int64
    nanoseconds, or not finite, element by element as split_seconds does it."""
    seconds = np.asarray(seconds, dtype=np.float64)
    if not (np.all(np.isfinite(seconds)) and np.all(np.abs(seconds) < 9e9)):
        return [split_seconds(float(x)) for x in seconds]
    total = np.rint(seconds * 1e9).astype(np.int64)
    return list(zip((total // 1_000_000_000).tolist(), (total % 1_000_000_000).tolist()))


def command_to_arrays(robot: Robot, msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(times from start in seconds, states (T, D)) of a JointTrajectory or Path message.

    Joint columns follow the robot set's joint order, whatever the message's order.
    """
    if robot.kind == MOBILE:
        if not msg.poses:
            return np.zeros(0), np.zeros((0, 3))
        stamps = np.array([p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in msg.poses])
        poses = []
        for p in msg.poses:
            q = p.pose.orientation
            poses.append([p.pose.position.x, p.pose.position.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)])
        path = np.array(poses)
        path[:, 2] = np.unwrap(path[:, 2])
        return stamps - stamps[0], path
    order = [list(msg.joint_names).index(j) for j in robot.joints]
    times = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points])
    states = np.array([[p.positions[i] for i in order] for p in msg.points]).reshape(len(times), -1)
    return times, states


def write_commands_bag(
    path: str | Path,
    robots: RobotSet,
    trajectories: dict[str, GeneratedTrajectory],
    start_seconds: float,
    overwrite: bool = False,
    std_node: str | None = None,
) -> str | Path:
    """One command message per robot (its command_topic, latched QoS): what transfer_node publishes; with
    `std_node`, also its std on that node's ~/<robot>/std (bag_writer.std_topic), as the node publishes it."""
    stamp_ns = int(round(start_seconds * 1e9))
    with BagWriter(path, overwrite=overwrite) as writer:
        for name, trajectory in trajectories.items():
            robot = robots[name]
            writer.add_topic(robot.command_topic, robot.command_type, LATCHED_QOS)
            writer.write(robot.command_topic, build_command(BAG_TYPES, robot, trajectory, start_seconds), stamp_ns)
            if std_node is not None:
                topic = std_topic(name, std_node)
                writer.add_topic(topic, STD_TYPE, LATCHED_QOS)
                writer.write(topic, std_message(robot, trajectory.std), stamp_ns)
    return path
