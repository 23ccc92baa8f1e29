"""Robots whose state is joint positions from sensor_msgs/JointState (by joint name) and whose command
is a trajectory_msgs/JointTrajectory: JointSpaceKind, and the manipulator kind built on it."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from corr_transfer.robots.kinds import RobotKind, RobotSetError, register_kind
from corr_transfer.robots.messages import StateError, joint_positions, split_all_seconds, split_seconds

if TYPE_CHECKING:
    from types import SimpleNamespace

    from corr_transfer.robots.robot_set import Robot

MANIPULATOR = "manipulator"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"


class JointSpaceKind(RobotKind):
    """State: the robot set's `joints`, read by name; command: a JointTrajectory of them (no frame)."""

    state_type: ClassVar[str] = JOINT_STATE_TYPE
    command_type: ClassVar[str] = JOINT_TRAJECTORY_TYPE
    unit: ClassVar[str] = "rad"
    limits_joint_velocities: ClassVar[bool] = True
    joint_count: ClassVar[int | None] = None  # how many joints the kind has; None: any (at least one)

    def read_joints(self, entry: Mapping[str, Any], where: str) -> tuple[str, ...]:
        raw = entry.get("joints")
        if not isinstance(raw, list) or not raw or not all(isinstance(j, str) for j in raw):
            raise RobotSetError(f"{where}: field 'joints' must be a non-empty list of names")
        if len(set(raw)) != len(raw):
            raise RobotSetError(f"{where}: field 'joints' repeats a name")
        if self.joint_count is not None and len(raw) != self.joint_count:
            raise RobotSetError(f"{where}: a '{self.name}' robot has {self.joint_count} joint(s), got {raw}")
        return tuple(raw)

    def dimensions(self, robot: Robot) -> tuple[str, ...]:
        return robot.joints

    def read_state(self, robot: Robot, msg: Any) -> np.ndarray:
        if not hasattr(msg, "name") or not hasattr(msg, "position"):
            raise StateError(f"expected sensor_msgs/JointState for robot '{robot.name}'", "wrong message type")
        return joint_positions(list(msg.name), list(msg.position), robot.joints)

    def state_message(
        self, types: SimpleNamespace, robot: Robot, stamp: float, state: np.ndarray, joint_order: list[str] | None
    ) -> Any:
        sec, nsec = split_seconds(stamp)
        order = joint_order or list(robot.joints)
        values = dict(zip(robot.joints, np.asarray(state, dtype=np.float64).tolist()))
        return types.JointState(
            header=types.Header(stamp=types.Time(sec=sec, nanosec=nsec), frame_id=""),
            name=list(order),
            position=types.float_array([values[j] for j in order]),
            velocity=types.float_array([]),
            effort=types.float_array([]),
        )

    def command_message(
        self, types: SimpleNamespace, robot: Robot, times: np.ndarray, rows: list[list[float]], start_seconds: float
    ) -> Any:
        """The header stamp is the start time; the points carry increasing time_from_start."""
        sec, nsec = split_seconds(start_seconds)
        points = []
        empty = types.float_array([])
        for (dsec, dnsec), row in zip(split_all_seconds(times), rows):
            points.append(
                types.JointTrajectoryPoint(
                    positions=types.float_array(row),
                    velocities=empty,
                    accelerations=empty,
                    effort=empty,
                    time_from_start=types.Duration(sec=dsec, nanosec=dnsec),
                )
            )
        header = types.Header(stamp=types.Time(sec=sec, nanosec=nsec), frame_id="")
        return types.JointTrajectory(header=header, joint_names=list(robot.joints), points=points)

    def command_arrays(self, robot: Robot, msg: Any) -> tuple[np.ndarray, np.ndarray]:
        """Joint columns follow the robot set's joint order, whatever the message's order."""
        order = [list(msg.joint_names).index(j) for j in robot.joints]
        times = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points])
        states = np.array([[p.positions[i] for i in order] for p in msg.points]).reshape(len(times), -1)
        return times, states


@register_kind
class ManipulatorKind(JointSpaceKind):
    """An arm driven by ros2_control joint_trajectory_controllers (and gripper_action_controllers)."""

    name: ClassVar[str] = MANIPULATOR
    fields: ClassVar[tuple[str, ...]] = (
        "controllers",
        "joint_state_topic",
        "path_tolerance",
        "goal_tolerance",
        "goal_time_tolerance",
    )
