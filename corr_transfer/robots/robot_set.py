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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from corr_transfer.robots.controllers import ROS_NAME, Controller, parse_controllers
from corr_transfer.robots.kinds import KIND_FIELDS, RobotKind, RobotSetError, kinds_taking, robot_kind

_REQUIRED = ("name", "kind", "state_topic", "command_topic")
_OPTIONAL = ("joints", "joint_limits", "frame_id", "velocity_limits", "max_start_jump", *KIND_FIELDS)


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
    def kind_spec(self) -> RobotKind:
        """The robot kind registered under `kind` (corr_transfer/robots/kinds.py)."""
        return robot_kind(self.kind, self.name)

    @property
    def dimensions(self) -> tuple[str, ...]:
        """Names of the state dimensions, in the order the model uses them."""
        return self.kind_spec.dimensions(self)

    @property
    def state_size(self) -> int:
        return len(self.dimensions)

    @property
    def state_type(self) -> str:
        return self.kind_spec.state_type

    @property
    def command_type(self) -> str:
        return self.kind_spec.command_type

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
        self.kind_spec.write_joints(self, out)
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
        try:
            kind = robot_kind(entry["kind"], entry["name"])
        except RobotSetError as exc:
            raise RobotSetError(f"{source}: field 'kind': {exc}") from None
        joints = kind.read_joints(entry, where)
        for key in ("state_topic", "command_topic"):
            if not entry[key].startswith("/"):
                raise RobotSetError(f"{where}: field '{key}' must be an absolute topic name")
        for key in KIND_FIELDS:
            if key in entry and key not in kind.fields:
                owners = " or ".join(f"'{k}'" for k in kinds_taking(key))
                raise RobotSetError(f"{where}: field '{key}' is only for kind {owners}, not '{kind.name}'")
        dimensions = kind.dimensions(Robot(entry["name"], kind.name, "", "", joints=joints))
        limits = _parse_limits(entry.get("joint_limits", {}), dimensions, where)
        cmd_vel = entry.get("cmd_vel_topic", "")
        if cmd_vel and (not isinstance(cmd_vel, str) or not ROS_NAME.match(cmd_vel) or not cmd_vel.startswith("/")):
            raise RobotSetError(f"{where}: field 'cmd_vel_topic' must be an absolute topic name, got {cmd_vel!r}")
        shared = entry.get("joint_state_topic", "")
        if shared and (not isinstance(shared, str) or not ROS_NAME.match(shared) or not shared.startswith("/")):
            raise RobotSetError(
                f"{where}: field 'joint_state_topic' must be an absolute topic name (e.g. /joint_states), "
                f"got {shared!r}"
            )
        jump = entry.get("max_start_jump")
        if jump is not None and (
            isinstance(jump, bool) or not isinstance(jump, (int, float)) or not math.isfinite(jump) or jump <= 0
        ):
            raise RobotSetError(
                f"{where}: field 'max_start_jump' must be a positive number ({kind.unit}), got {jump!r}"
            )
        speed_keys = kind.velocity_keys or joints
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
                kind=kind.name,
                state_topic=entry["state_topic"],
                command_topic=entry["command_topic"],
                joints=joints,
                joint_limits=limits,
                frame_id=str(entry.get("frame_id", "odom")),
                controllers=parse_controllers(entry.get("controllers"), joints, where),
                velocity_limits=_parse_rates(entry.get("velocity_limits"), "velocity_limits", speed_keys, where),
                acceleration_limits=_parse_rates(
                    entry.get("acceleration_limits"), "acceleration_limits", speed_keys, where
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
