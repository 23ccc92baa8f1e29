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
from corr_transfer.robots import Robot, RobotSet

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
    """The robot's command message (its kind's command_type): JointTrajectory for arms, Path for mobile bases.

    `values` replaces the mean (e.g. the standard deviation, for the uncertainty topic).
    JointTrajectory's header stamp is the start time and its points carry increasing
    time_from_start; each Path pose carries start time + its time as header stamp.
    """
    values = trajectory.mean if values is None else values
    times = np.asarray(trajectory.times, dtype=np.float64)
    rows = np.asarray(values, dtype=np.float64).tolist()  # Python floats, as float(v) gives them
    return robot.kind_spec.command_message(types, robot, times, rows, start_seconds)


def command_to_arrays(robot: Robot, msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(times from start in seconds, states (T, D)) of the robot's command message (JointTrajectory or Path).

    Joint columns follow the robot set's joint order, whatever the message's order.
    """
    return robot.kind_spec.command_arrays(robot, msg)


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
