"""Robot sets: which robots take part, what their state is, where it travels.

A robot set is a YAML file (see docs/design.md)::

    robots:
      - name: rover
        kind: mobile
        state_topic: /rover/odom
        command_topic: /rover/plan
      - name: arm
        kind: manipulator
        joints: [shoulder, elbow, wrist]
        state_topic: /arm/joint_states
        command_topic: /arm/joint_trajectory
        joint_limits: {shoulder: [-3.14, 3.14]}   # optional

The state of a mobile robot is (x, y, yaw) from nav_msgs/Odometry; the state of a
manipulator is its joint positions from sensor_msgs/JointState, taken by joint name.

Optional keys for real robots (files without them keep working, and a model's robot set
may differ from the deployed one in these alone; RobotSet.differences ignores them):

manipulators
    controllers        {controller: [joints]}: ros2_control joint_trajectory_controllers, each
                       taking its joint group on `<controller>/joint_trajectory` (its action
                       `<controller>/follow_joint_trajectory`); every joint in exactly one, so a
                       gripper gets a controller of its own. Or {controller: {joints: [...],
                       topic: ..., action: ...}} for other names; a gripper on a
                       gripper_action_controller: {joints: [gripper], type: gripper_command,
                       position: [at low, at high], max_effort: N} (GripperCommand goals on
                       <controller>/gripper_cmd, the learned value's joint_limits mapped onto
                       `position`).
    velocity_limits    {joint: rad/s}: a trajectory faster than this is refused.
    max_start_jump     rad: a trajectory starting further than this from the arm's current
                       joint state (any joint) is refused.
    joint_state_topic  where the arm's current state is read when it is not its state_topic: a
                       shared sensor_msgs/JointState topic such as ros2_control's /joint_states
                       (joint_state_broadcaster), taken by this arm's joint names.
    path_tolerance     {joint: rad}: FollowJointTrajectory goals' path tolerance per joint (the
                       controller aborts a goal whose tracking error exceeds it).
    goal_tolerance     {joint: rad}: the goals' goal tolerance per joint (how near the end counts).
    goal_time_tolerance s: how late the end may be reached (the goals' goal_time_tolerance).
mobile bases
    cmd_vel_topic      geometry_msgs/TwistStamped velocity commands from the path tracker.
    velocity_limits    {linear: m/s, angular: rad/s} for the tracker.
    acceleration_limits {linear: m/s^2, angular: rad/s^2} for the tracker.
    max_start_jump     m: a path starting further than this from the base's odometry is refused.
    base_frame         the frame of the velocity commands (TwistStamped header.frame_id; default
                       base_link). The Path is in `frame_id` (default odom), which the odometry's
                       header.frame_id must match.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

MOBILE = "mobile"
MANIPULATOR = "manipulator"
KINDS = (MOBILE, MANIPULATOR)
MOBILE_DIMENSIONS = ("x", "y", "yaw")

_REQUIRED = ("name", "kind", "state_topic", "command_topic")
_OPTIONAL = (
    "joints",
    "joint_limits",
    "frame_id",
    "controllers",
    "velocity_limits",
    "acceleration_limits",
    "max_start_jump",
    "cmd_vel_topic",
    "joint_state_topic",
    "path_tolerance",
    "goal_tolerance",
    "goal_time_tolerance",
    "base_frame",
)
_MANIPULATOR_ONLY = ("controllers", "joint_state_topic", "path_tolerance", "goal_tolerance", "goal_time_tolerance")
_MOBILE_ONLY = ("cmd_vel_topic", "acceleration_limits", "base_frame")
BASE_LIMIT_KEYS = ("linear", "angular")
JOINT_TRAJECTORY, GRIPPER_COMMAND = "joint_trajectory", "gripper_command"
CONTROLLER_KEYS = ("joints", "topic", "action", "type", "position", "max_effort")
_NAME = re.compile(r"^/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


class RobotSetError(ValueError):
    """A robot-set file or description is malformed; the message names what and where."""


@dataclass(frozen=True)
class Controller:
    """A ros2_control controller driving a group of a manipulator's joints: a joint_trajectory_controller,
    or (type gripper_command, one joint) a gripper_action_controller taking control_msgs/GripperCommand."""

    name: str  # absolute, e.g. /arm_controller
    joints: tuple[str, ...]
    topic: str = ""  # default <name>/joint_trajectory
    action: str = ""  # default <name>/follow_joint_trajectory, or <name>/gripper_cmd for a gripper
    type: str = JOINT_TRAJECTORY
    # gripper_command: the gripper position (m or rad) at the low and at the high end of the learned value's
    # range (the joint's joint_limits, else [0, 1]), and the command's max_effort.
    position: tuple[float, float] = (0.0, 1.0)
    max_effort: float = 0.0

    @property
    def trajectory_topic(self) -> str:
        return self.topic or f"{self.name}/joint_trajectory"

    @property
    def action_name(self) -> str:
        return self.action or f"{self.name}/{'gripper_cmd' if self.is_gripper else 'follow_joint_trajectory'}"

    @property
    def is_gripper(self) -> bool:
        return self.type == GRIPPER_COMMAND

    def to_dict(self) -> Any:
        if not self.topic and not self.action and not self.is_gripper:
            return list(self.joints)
        out: dict[str, Any] = {"joints": list(self.joints)}
        if self.topic:
            out["topic"] = self.topic
        if self.action:
            out["action"] = self.action
        if self.is_gripper:
            out.update(type=self.type, position=list(self.position), max_effort=self.max_effort)
        return out


@dataclass(frozen=True)
class Robot:
    name: str
    kind: str
    state_topic: str
    command_topic: str
    joints: tuple[str, ...] = ()
    # Per state dimension (lower, upper); absent entries are unbounded.
    joint_limits: dict[str, tuple[float, float]] = field(default_factory=dict)
    frame_id: str = "odom"
    controllers: tuple[Controller, ...] = ()
    # Manipulators: per joint (rad/s); mobile bases: 'linear' (m/s) and 'angular' (rad/s).
    velocity_limits: dict[str, float] = field(default_factory=dict)
    acceleration_limits: dict[str, float] = field(default_factory=dict)  # mobile: linear, angular
    max_start_jump: float | None = None
    cmd_vel_topic: str = ""
    joint_state_topic: str = ""  # manipulators: a shared JointState topic for the current state
    path_tolerance: dict[str, float] = field(default_factory=dict)  # manipulators: rad per joint
    goal_tolerance: dict[str, float] = field(default_factory=dict)  # manipulators: rad per joint
    goal_time_tolerance: float | None = None  # manipulators: s
    base_frame: str = "base_link"  # mobile: the velocity commands' frame

    @property
    def current_state_topic(self) -> str:
        """Where the robot's current state is read: joint_state_topic when given, else state_topic."""
        return self.joint_state_topic or self.state_topic

    @property
    def dimensions(self) -> tuple[str, ...]:
        """Names of the state dimensions, in the order the model uses them."""
        return MOBILE_DIMENSIONS if self.kind == MOBILE else self.joints

    @property
    def state_size(self) -> int:
        return len(self.dimensions)

    @property
    def state_type(self) -> str:
        return "nav_msgs/msg/Odometry" if self.kind == MOBILE else "sensor_msgs/msg/JointState"

    @property
    def command_type(self) -> str:
        return "nav_msgs/msg/Path" if self.kind == MOBILE else "trajectory_msgs/msg/JointTrajectory"

    def limits(self) -> tuple[list[float], list[float]]:
        """Lower and upper bound per dimension (infinite where unknown)."""
        low = [self.joint_limits.get(d, (-math.inf, math.inf))[0] for d in self.dimensions]
        high = [self.joint_limits.get(d, (-math.inf, math.inf))[1] for d in self.dimensions]
        return low, high

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "kind": self.kind,
            "state_topic": self.state_topic,
            "command_topic": self.command_topic,
        }
        if self.kind == MANIPULATOR:
            out["joints"] = list(self.joints)
        if self.joint_limits:
            out["joint_limits"] = {k: list(v) for k, v in self.joint_limits.items()}
        if self.frame_id != "odom":
            out["frame_id"] = self.frame_id
        if self.controllers:
            out["controllers"] = {c.name: c.to_dict() for c in self.controllers}
        if self.velocity_limits:
            out["velocity_limits"] = dict(self.velocity_limits)
        if self.acceleration_limits:
            out["acceleration_limits"] = dict(self.acceleration_limits)
        if self.max_start_jump is not None:
            out["max_start_jump"] = self.max_start_jump
        if self.cmd_vel_topic:
            out["cmd_vel_topic"] = self.cmd_vel_topic
        if self.joint_state_topic:
            out["joint_state_topic"] = self.joint_state_topic
        for key in ("path_tolerance", "goal_tolerance"):
            if getattr(self, key):
                out[key] = dict(getattr(self, key))
        if self.goal_time_tolerance is not None:
            out["goal_time_tolerance"] = self.goal_time_tolerance
        if self.base_frame != "base_link":
            out["base_frame"] = self.base_frame
        return out

    def joint_velocity_limits(self) -> list[float]:
        """A manipulator's velocity limit per joint, in joint order (infinite where none is given)."""
        return [self.velocity_limits.get(j, math.inf) for j in self.joints]


@dataclass(frozen=True)
class RobotSet:
    robots: tuple[Robot, ...]

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.robots]

    def __getitem__(self, name: str) -> Robot:
        for robot in self.robots:
            if robot.name == name:
                return robot
        raise KeyError(f"unknown robot '{name}' (robot set has: {', '.join(self.names)})")

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def __iter__(self):
        return iter(self.robots)

    def __len__(self) -> int:
        return len(self.robots)

    def index(self, name: str) -> int:
        return self.names.index(self[name].name)

    def to_dict(self) -> dict[str, Any]:
        return {"robots": [r.to_dict() for r in self.robots]}

    def differences(self, other: RobotSet) -> list[str]:
        """Human-readable differences between two robot sets (empty when they match)."""
        diffs: list[str] = []
        if self.names != other.names:
            diffs.append(f"robots {self.names} != {other.names}")
            return diffs
        for a, b in zip(self.robots, other.robots):
            for key in ("kind", "joints", "state_topic", "command_topic"):
                if getattr(a, key) != getattr(b, key):
                    diffs.append(f"{a.name}.{key}: {getattr(a, key)!r} != {getattr(b, key)!r}")
        return diffs


def robot_set_from_dict(data: Any, source: str = "<robot set>") -> RobotSet:
    """Validate and build a robot set; every error names the field and the source."""
    if not isinstance(data, dict) or "robots" not in data:
        raise RobotSetError(f"{source}: missing top-level field 'robots'")
    entries = data["robots"]
    if not isinstance(entries, list) or len(entries) < 2:
        raise RobotSetError(f"{source}: 'robots' must list at least two robots")
    robots: list[Robot] = []
    for i, entry in enumerate(entries):
        where = f"{source}: robots[{i}]"
        if not isinstance(entry, dict):
            raise RobotSetError(f"{where}: expected a mapping, got {type(entry).__name__}")
        unknown = set(entry) - set(_REQUIRED) - set(_OPTIONAL)
        if unknown:
            raise RobotSetError(f"{where}: unknown field(s) {sorted(unknown)} (allowed: {list(_REQUIRED + _OPTIONAL)})")
        for key in _REQUIRED:
            if key not in entry:
                raise RobotSetError(f"{where}: missing field '{key}'")
            if not isinstance(entry[key], str) or not entry[key]:
                raise RobotSetError(f"{where}: field '{key}' must be a non-empty string")
        where = f"{source}: robot '{entry['name']}'"
        kind = entry["kind"]
        if kind not in KINDS:
            raise RobotSetError(f"{where}: field 'kind' is '{kind}', expected one of {list(KINDS)}")
        joints: tuple[str, ...] = ()
        if kind == MANIPULATOR:
            raw = entry.get("joints")
            if not isinstance(raw, list) or not raw or not all(isinstance(j, str) for j in raw):
                raise RobotSetError(f"{where}: field 'joints' must be a non-empty list of names")
            if len(set(raw)) != len(raw):
                raise RobotSetError(f"{where}: field 'joints' repeats a name")
            joints = tuple(raw)
        elif "joints" in entry:
            raise RobotSetError(f"{where}: field 'joints' is only for kind 'manipulator'")
        for key in ("state_topic", "command_topic"):
            if not entry[key].startswith("/"):
                raise RobotSetError(f"{where}: field '{key}' must be an absolute topic name")
        for key in _MANIPULATOR_ONLY if kind == MOBILE else _MOBILE_ONLY:
            if key in entry:
                raise RobotSetError(
                    f"{where}: field '{key}' is only for kind '{MANIPULATOR if kind == MOBILE else MOBILE}'"
                )
        limits = _parse_limits(entry.get("joint_limits", {}), joints if joints else MOBILE_DIMENSIONS, where)
        cmd_vel = entry.get("cmd_vel_topic", "")
        if cmd_vel and (not isinstance(cmd_vel, str) or not _NAME.match(cmd_vel) or not cmd_vel.startswith("/")):
            raise RobotSetError(f"{where}: field 'cmd_vel_topic' must be an absolute topic name, got {cmd_vel!r}")
        shared = entry.get("joint_state_topic", "")
        if shared and (not isinstance(shared, str) or not _NAME.match(shared) or not shared.startswith("/")):
            raise RobotSetError(
                f"{where}: field 'joint_state_topic' must be an absolute topic name (e.g. /joint_states), "
                f"got {shared!r}"
            )
        jump = entry.get("max_start_jump")
        if jump is not None and (
            isinstance(jump, bool) or not isinstance(jump, (int, float)) or not math.isfinite(jump) or jump <= 0
        ):
            raise RobotSetError(
                f"{where}: field 'max_start_jump' must be a positive number ({'rad' if joints else 'm'}), got {jump!r}"
            )
        speed_keys = joints if joints else BASE_LIMIT_KEYS
        late = entry.get("goal_time_tolerance")
        if late is not None and (
            isinstance(late, bool) or not isinstance(late, (int, float)) or not math.isfinite(late) or late < 0
        ):
            raise RobotSetError(f"{where}: field 'goal_time_tolerance' must be a number of seconds >= 0, got {late!r}")
        base_frame = entry.get("base_frame", "base_link")
        if not isinstance(base_frame, str) or not base_frame:
            raise RobotSetError(f"{where}: field 'base_frame' must be a non-empty frame name, got {base_frame!r}")
        robots.append(
            Robot(
                name=entry["name"],
                kind=kind,
                state_topic=entry["state_topic"],
                command_topic=entry["command_topic"],
                joints=joints,
                joint_limits=limits,
                frame_id=str(entry.get("frame_id", "odom")),
                controllers=_parse_controllers(entry.get("controllers"), joints, where),
                velocity_limits=_parse_rates(entry.get("velocity_limits"), "velocity_limits", speed_keys, where),
                acceleration_limits=_parse_rates(
                    entry.get("acceleration_limits"), "acceleration_limits", BASE_LIMIT_KEYS, where
                ),
                max_start_jump=None if jump is None else float(jump),
                cmd_vel_topic=cmd_vel,
                joint_state_topic=shared,
                path_tolerance=_parse_rates(entry.get("path_tolerance"), "path_tolerance", joints, where),
                goal_tolerance=_parse_rates(entry.get("goal_tolerance"), "goal_tolerance", joints, where),
                goal_time_tolerance=None if late is None else float(late),
                base_frame=base_frame,
            )
        )
    names = [r.name for r in robots]
    if len(set(names)) != len(names):
        raise RobotSetError(f"{source}: robot names must be unique, got {names}")
    topics = [r.state_topic for r in robots] + [r.command_topic for r in robots]
    if len(set(topics)) != len(topics):
        raise RobotSetError(f"{source}: every state_topic and command_topic must be distinct")
    outputs = [
        (r.name, t)
        for r in robots
        for t in [c.trajectory_topic for c in r.controllers] + ([r.cmd_vel_topic] if r.cmd_vel_topic else [])
    ]
    for name, topic in outputs:
        if topic in topics or [t for _, t in outputs].count(topic) > 1:
            raise RobotSetError(
                f"{source}: robot '{name}': output topic {topic} (a controller's or cmd_vel_topic) "
                f"is used twice, or is also a state_topic or command_topic"
            )
    commands = {r.command_topic for r in robots} | {t for _, t in outputs}
    for robot in robots:
        if robot.joint_state_topic in commands:
            raise RobotSetError(
                f"{source}: robot '{robot.name}': joint_state_topic {robot.joint_state_topic} is also a command topic"
            )
    return RobotSet(tuple(robots))


def _parse_controllers(raw: Any, joints: tuple[str, ...], where: str) -> tuple[Controller, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, dict) or not raw:
        raise RobotSetError(
            f"{where}: field 'controllers' must map controller names to lists of joints, "
            f"e.g. {{arm_controller: [joint1, joint2], gripper_controller: [gripper]}}"
        )
    controllers: list[Controller] = []
    owner: dict[str, str] = {}
    for name, spec in raw.items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise RobotSetError(f"{where}: controllers: '{name}' is not a valid ROS name")
        topic = action = ""
        gripper: dict[str, Any] = {}
        if isinstance(spec, dict):
            unknown = set(spec) - set(CONTROLLER_KEYS)
            if unknown:
                raise RobotSetError(
                    f"{where}: controllers['{name}']: unknown field(s) {sorted(unknown)} "
                    f"(allowed: {', '.join(CONTROLLER_KEYS)})"
                )
            gripper = _parse_gripper(spec, f"{where}: controllers['{name}']")
            topic, action, spec = spec.get("topic", ""), spec.get("action", ""), spec.get("joints")
            for key, value in (("topic", topic), ("action", action)):
                if value and (not isinstance(value, str) or not value.startswith("/") or not _NAME.match(value)):
                    raise RobotSetError(
                        f"{where}: controllers['{name}'].{key} must be an absolute ROS name, got {value!r}"
                    )
        if not isinstance(spec, list) or not spec or not all(isinstance(j, str) for j in spec):
            raise RobotSetError(f"{where}: controllers['{name}'] must list the joints it drives")
        for joint in spec:
            if joint not in joints:
                raise RobotSetError(f"{where}: controllers['{name}'] names joint '{joint}', not one of {list(joints)}")
            if joint in owner:
                raise RobotSetError(f"{where}: joint '{joint}' is in two controllers ('{owner[joint]}', '{name}')")
            owner[joint] = name
        if gripper and len(spec) != 1:
            raise RobotSetError(f"{where}: controllers['{name}'] is a gripper_command: it drives one joint, got {spec}")
        full = name if name.startswith("/") else "/" + name
        controllers.append(Controller(name=full, joints=tuple(spec), topic=topic, action=action, **gripper))
    missing = [j for j in joints if j not in owner]
    if missing:
        raise RobotSetError(
            f"{where}: joint(s) {missing} are in no controller (give each joint group a controller, "
            f"e.g. the gripper its own)"
        )
    return tuple(controllers)


def _parse_gripper(spec: dict, where: str) -> dict[str, Any]:
    """The gripper_command fields of a controller's mapping ({} for a joint_trajectory controller)."""
    kind = spec.get("type", JOINT_TRAJECTORY)
    if kind not in (JOINT_TRAJECTORY, GRIPPER_COMMAND):
        raise RobotSetError(f"{where}.type must be {JOINT_TRAJECTORY} or {GRIPPER_COMMAND}, got {kind!r}")
    if kind == JOINT_TRAJECTORY:
        extra = [k for k in ("position", "max_effort") if k in spec]
        if extra:
            raise RobotSetError(f"{where}: {', '.join(extra)} only for type {GRIPPER_COMMAND}")
        return {}
    position = spec.get("position", [0.0, 1.0])
    if not (
        isinstance(position, list)
        and len(position) == 2
        and all(isinstance(p, (int, float)) and not isinstance(p, bool) and math.isfinite(p) for p in position)
        and position[0] != position[1]
    ):
        raise RobotSetError(
            f"{where}.position must be [at the low end, at the high end], two numbers, got {position!r}"
        )
    effort = spec.get("max_effort", 0.0)
    if isinstance(effort, bool) or not isinstance(effort, (int, float)) or not math.isfinite(effort) or effort < 0:
        raise RobotSetError(f"{where}.max_effort must be a number >= 0, got {effort!r}")
    return {"type": kind, "position": (float(position[0]), float(position[1])), "max_effort": float(effort)}


def _parse_rates(raw: Any, key: str, names: tuple[str, ...], where: str) -> dict[str, float]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise RobotSetError(f"{where}: field '{key}' must map {list(names)} to positive numbers")
    out: dict[str, float] = {}
    for name, value in raw.items():
        if name not in names:
            raise RobotSetError(f"{where}: {key} names '{name}', not one of {list(names)}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise RobotSetError(f"{where}: {key}['{name}'] must be a positive number, got {value!r}")
        out[name] = float(value)
    return out


def _parse_limits(raw: Any, dims: tuple[str, ...], where: str) -> dict[str, tuple[float, float]]:
    if not isinstance(raw, dict):
        raise RobotSetError(f"{where}: field 'joint_limits' must map names to [lower, upper]")
    limits: dict[str, tuple[float, float]] = {}
    for name, bounds in raw.items():
        if name not in dims:
            raise RobotSetError(f"{where}: joint_limits names '{name}', not one of {list(dims)}")
        ok = isinstance(bounds, (list, tuple)) and len(bounds) == 2 and all(isinstance(b, (int, float)) for b in bounds)
        if not ok or not bounds[0] < bounds[1]:
            raise RobotSetError(f"{where}: joint_limits['{name}'] must be [lower, upper], lower < upper")
        limits[name] = (float(bounds[0]), float(bounds[1]))
    return limits


def load_robot_set(path: str | Path) -> RobotSet:
    """Read a robot-set YAML file; errors name the file and the offending field."""
    path = Path(path)
    if not path.is_file():
        raise RobotSetError(f"robot-set file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise RobotSetError(f"{path}: not valid YAML: {exc}") from None
    return robot_set_from_dict(data, str(path))
