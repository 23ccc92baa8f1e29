"""Mobile bases: state (x, y, yaw) from nav_msgs/Odometry, command a nav_msgs/Path."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from corr_transfer.robots.kinds import RobotKind, RobotSetError, register_kind
from corr_transfer.robots.messages import (
    StateError,
    check_quaternion,
    quaternion_from_yaw,
    split_all_seconds,
    split_seconds,
    yaw_from_quaternion,
)

if TYPE_CHECKING:
    from types import SimpleNamespace

    from corr_transfer.robots.robot_set import Robot

MOBILE = "mobile"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
PATH_TYPE = "nav_msgs/msg/Path"
MOBILE_DIMENSIONS = ("x", "y", "yaw")
BASE_LIMIT_KEYS = ("linear", "angular")
YAW = 2  # index of yaw in a mobile robot's state (x, y, yaw)


@register_kind
class MobileKind(RobotKind):
    """A base on the plane; its Path is in the robot's frame_id, its jump the x-y distance."""

    name: ClassVar[str] = MOBILE
    state_type: ClassVar[str] = ODOMETRY_TYPE
    command_type: ClassVar[str] = PATH_TYPE
    unit: ClassVar[str] = "m"
    fields: ClassVar[tuple[str, ...]] = ("cmd_vel_topic", "acceleration_limits", "base_frame")
    velocity_keys: ClassVar[tuple[str, ...]] = BASE_LIMIT_KEYS

    def read_joints(self, entry: Mapping[str, Any], where: str) -> tuple[str, ...]:
        if "joints" in entry:
            raise RobotSetError(f"{where}: field 'joints' is not for kind '{MOBILE}' (its state is x, y, yaw)")
        return ()

    def dimensions(self, robot: Robot) -> tuple[str, ...]:
        return MOBILE_DIMENSIONS

    def angle_dimensions(self, robot: Robot) -> tuple[int, ...]:
        return (YAW,)

    def start_jump(self, robot: Robot, offset: np.ndarray) -> tuple[float, str]:
        return float(math.hypot(offset[0], offset[1])), "x, y"

    def read_state(self, robot: Robot, msg: Any) -> np.ndarray:
        if not hasattr(msg, "pose") or not hasattr(msg.pose, "pose"):
            raise StateError(f"expected nav_msgs/Odometry for robot '{robot.name}'", "wrong message type")
        p = msg.pose.pose.position
        q = msg.pose.pose.orientation
        check_quaternion(q.x, q.y, q.z, q.w, robot.name)
        return np.array([p.x, p.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)], dtype=np.float64)

    def state_message(
        self, types: SimpleNamespace, robot: Robot, stamp: float, state: np.ndarray, joint_order: list[str] | None
    ) -> Any:
        sec, nsec = split_seconds(stamp)
        header = types.Header(stamp=types.Time(sec=sec, nanosec=nsec), frame_id=robot.frame_id)
        qx, qy, qz, qw = quaternion_from_yaw(float(state[2]))
        pose = types.Pose(
            position=types.Point(x=float(state[0]), y=float(state[1]), z=0.0),
            orientation=types.Quaternion(x=qx, y=qy, z=qz, w=qw),
        )
        still = types.Twist(linear=types.Vector3(x=0.0, y=0.0, z=0.0), angular=types.Vector3(x=0.0, y=0.0, z=0.0))
        return types.Odometry(
            header=header,
            child_frame_id="base_link",
            pose=types.PoseWithCovariance(pose=pose, covariance=types.float_array([0.0] * 36)),
            twist=types.TwistWithCovariance(twist=still, covariance=types.float_array([0.0] * 36)),
        )

    def command_frame(self, robot: Robot) -> str:
        return robot.frame_id

    def state_frame(self, robot: Robot, msg: Any) -> str:
        return str(msg.header.frame_id)

    def tracks_cmd_vel(self, robot: Robot) -> bool:
        return bool(robot.cmd_vel_topic)

    def command_message(
        self, types: SimpleNamespace, robot: Robot, times: np.ndarray, rows: list[list[float]], start_seconds: float
    ) -> Any:
        """Each pose carries start time + its time as header stamp."""
        sec, nsec = split_seconds(start_seconds)
        poses = []
        for (psec, pnsec), (x, y, yaw) in zip(split_all_seconds(start_seconds + times), rows):
            qx, qy, qz, qw = quaternion_from_yaw(yaw)
            poses.append(
                types.PoseStamped(
                    header=types.Header(stamp=types.Time(sec=psec, nanosec=pnsec), frame_id=robot.frame_id),
                    pose=types.Pose(
                        position=types.Point(x=x, y=y, z=0.0), orientation=types.Quaternion(x=qx, y=qy, z=qz, w=qw)
                    ),
                )
            )
        header = types.Header(stamp=types.Time(sec=sec, nanosec=nsec), frame_id=robot.frame_id)
        return types.Path(header=header, poses=poses)

    def command_arrays(self, robot: Robot, msg: Any) -> tuple[np.ndarray, np.ndarray]:
        if not msg.poses:
            return np.zeros(0), np.zeros((0, 3))
        stamps = np.array([p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in msg.poses])
        poses = []
        for p in msg.poses:
            q = p.pose.orientation
            poses.append([p.pose.position.x, p.pose.position.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)])
        path = np.array(poses)
        path[:, YAW] = np.unwrap(path[:, YAW])
        return stamps - stamps[0], path
