"""Robot kinds: what a robot set's `kind: <name>` means, one class per kind, in a registry.

A kind owns everything that differs between kinds of robot: its state dimensions, its state and
command message types (as type strings: the core never imports rclpy), reading a state from a
message and writing one, building a command message from a trajectory and reading one back, which
state dimensions are angles, what its start jump measures, and which robot-set fields it takes.
Nothing outside these classes asks which kind a robot is; it asks the robot's kind
(`robot.kind_spec`). A new kind is a subclass registered under its name (`register_kind`), in
the package or out of it (a test, a plugin).

Messages are read from any object with the ROS field names (rclpy messages and rosbags ones
alike) and built from a `types` namespace (data/bags.BAG_TYPES for bags, nodes/common.ros_types
for rclpy), so the same code serves both.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

if TYPE_CHECKING:
    from types import SimpleNamespace

    from corr_transfer.robots.robot_set import Robot

# The robot-set fields some kinds take and others refuse ("field 'x' is only for kind 'y'").
KIND_FIELDS = (
    "controllers",
    "joint_state_topic",
    "path_tolerance",
    "goal_tolerance",
    "goal_time_tolerance",
    "cmd_vel_topic",
    "acceleration_limits",
    "base_frame",
)


class RobotSetError(ValueError):
    """A robot-set file or description is malformed; the message names what and where."""


class RobotKind(ABC):
    """One kind of robot. Subclasses set the class attributes and implement the abstract methods."""

    name: ClassVar[str]  # as the robot set writes it: `kind: <name>`
    state_type: ClassVar[str]  # e.g. "sensor_msgs/msg/JointState"
    command_type: ClassVar[str]  # e.g. "trajectory_msgs/msg/JointTrajectory"
    unit: ClassVar[str]  # of a start jump and of max_start_jump: "m" or "rad"
    fields: ClassVar[tuple[str, ...]] = ()  # which of KIND_FIELDS this kind takes
    # Keys of `velocity_limits` other than the joints (a base's "linear", "angular"); () : the joints.
    velocity_keys: ClassVar[tuple[str, ...]] = ()
    limits_joint_velocities: ClassVar[bool] = False  # velocity_limits bound each state dimension (rad/s)

    # ------------------------------------------------------------------ the robot-set file

    @abstractmethod
    def read_joints(self, entry: Mapping[str, Any], where: str) -> tuple[str, ...]:
        """The robot's joints from its robot-set entry (() for a kind without), or RobotSetError."""

    def write_joints(self, robot: Robot, out: dict[str, Any]) -> None:
        """Put the robot's joints in its robot-set entry `out` (as read_joints reads them)."""
        if robot.joints:
            out["joints"] = list(robot.joints)

    # ------------------------------------------------------------------ the state

    @abstractmethod
    def dimensions(self, robot: Robot) -> tuple[str, ...]:
        """Names of the state dimensions, in the order the model uses them."""

    def angle_dimensions(self, robot: Robot) -> tuple[int, ...]:
        """Indices of the state dimensions that are angles read from messages as wrapped to (-pi, pi]:
        unwrapped over a trajectory, and taken the short way round in an offset."""
        return ()

    def start_jump(self, robot: Robot, offset: np.ndarray) -> tuple[float, str]:
        """(how far a trajectory starts from the robot, in `unit`; which dimensions that is measured in) of
        the offset (current - start) per dimension. Default: the largest dimension's."""
        k = int(np.argmax(np.abs(offset)))
        return float(abs(offset[k])), self.dimensions(robot)[k]

    @abstractmethod
    def read_state(self, robot: Robot, msg: Any) -> np.ndarray:
        """The state vector of one state message; StateError (data/states) when it gives none."""

    @abstractmethod
    def state_message(
        self, types: SimpleNamespace, robot: Robot, stamp: float, state: np.ndarray, joint_order: list[str] | None
    ) -> Any:
        """A state message holding `state` at `stamp` seconds (`joint_order`: the joints in another order)."""

    # ------------------------------------------------------------------ the command

    def command_frame(self, robot: Robot) -> str:
        """The frame_id of the robot's command (and of its state) messages; '' for none."""
        return ""

    def state_frame(self, robot: Robot, msg: Any) -> str:
        """The frame a state message is in, which must be the command's (a base's odometry and its Path);
        '' for a kind whose states are in no frame."""
        return ""

    def tracks_cmd_vel(self, robot: Robot) -> bool:
        """Whether a path tracker turns the robot's trajectories into velocity commands."""
        return False

    @abstractmethod
    def command_message(
        self, types: SimpleNamespace, robot: Robot, times: np.ndarray, rows: list[list[float]], start_seconds: float
    ) -> Any:
        """The command message of a trajectory: `rows` (T, D) at `times` (T,) seconds after `start_seconds`."""

    @abstractmethod
    def command_arrays(self, robot: Robot, msg: Any) -> tuple[np.ndarray, np.ndarray]:
        """(times from start in seconds (T,), states (T, D)) of a command message."""


_KINDS: dict[str, RobotKind] = {}
K = TypeVar("K", bound=type[RobotKind])


def register_kind(cls: K) -> K:
    """Class decorator: register the kind under its `name` (one class per name)."""
    name = getattr(cls, "name", "")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{cls.__name__}: a robot kind needs a non-empty `name`")
    held = _KINDS.get(name)
    if held is not None and type(held) is not cls:
        raise ValueError(f"robot kind '{name}' is already registered ({type(held).__name__})")
    unknown = set(cls.fields) - set(KIND_FIELDS)
    if unknown:
        raise ValueError(f"robot kind '{name}': unknown field(s) {sorted(unknown)} (kinds choose from {KIND_FIELDS})")
    _KINDS[name] = cls()
    return cls


def unregister_kind(name: str) -> None:
    """Remove a registered kind (a test's own, when it is done)."""
    _KINDS.pop(name, None)


def known_kinds() -> tuple[str, ...]:
    return tuple(_KINDS)


def robot_kind(name: str, robot: str = "") -> RobotKind:
    """The kind registered as `name`; RobotSetError naming the known ones when there is none."""
    kind = _KINDS.get(name)
    if kind is None:
        who = f" in robot '{robot}'" if robot else ""
        raise RobotSetError(f"unknown robot kind '{name}'{who}: known kinds are {', '.join(sorted(_KINDS))}")
    return kind


def kinds_taking(field: str) -> list[str]:
    """The kinds that take the robot-set field `field`."""
    return [name for name, kind in _KINDS.items() if field in kind.fields]
