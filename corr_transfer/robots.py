"""Robot sets: which robots take part, what their state is, where it travels.

A robot set is a YAML file (see DESIGN.md)::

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

MOBILE = "mobile"
MANIPULATOR = "manipulator"
KINDS = (MOBILE, MANIPULATOR)
MOBILE_DIMENSIONS = ("x", "y", "yaw")

_REQUIRED = ("name", "kind", "state_topic", "command_topic")
_OPTIONAL = ("joints", "joint_limits", "frame_id")


class RobotSetError(ValueError):
    """A robot-set file or description is malformed; the message names what and where."""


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
        return out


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
            raise RobotSetError(f"{where}: unknown field(s) {sorted(unknown)} "
                                f"(allowed: {list(_REQUIRED + _OPTIONAL)})")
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
        limits = _parse_limits(entry.get("joint_limits", {}), joints if joints else MOBILE_DIMENSIONS, where)
        robots.append(Robot(name=entry["name"], kind=kind, state_topic=entry["state_topic"],
                            command_topic=entry["command_topic"], joints=joints,
                            joint_limits=limits, frame_id=str(entry.get("frame_id", "odom"))))
    names = [r.name for r in robots]
    if len(set(names)) != len(names):
        raise RobotSetError(f"{source}: robot names must be unique, got {names}")
    topics = [r.state_topic for r in robots] + [r.command_topic for r in robots]
    if len(set(topics)) != len(topics):
        raise RobotSetError(f"{source}: every state_topic and command_topic must be distinct")
    return RobotSet(tuple(robots))


def _parse_limits(raw: Any, dims: tuple[str, ...], where: str) -> dict[str, tuple[float, float]]:
    if not isinstance(raw, dict):
        raise RobotSetError(f"{where}: field 'joint_limits' must map names to [lower, upper]")
    limits: dict[str, tuple[float, float]] = {}
    for name, bounds in raw.items():
        if name not in dims:
            raise RobotSetError(f"{where}: joint_limits names '{name}', not one of {list(dims)}")
        ok = isinstance(bounds, (list, tuple)) and len(bounds) == 2 and all(
            isinstance(b, (int, float)) for b in bounds)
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
