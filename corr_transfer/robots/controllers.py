"""A manipulator's ros2_control controllers, as the robot set's `controllers` field gives them."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from corr_transfer.robots.kinds import RobotSetError

JOINT_TRAJECTORY, GRIPPER_COMMAND = "joint_trajectory", "gripper_command"
CONTROLLER_KEYS = ("joints", "topic", "action", "type", "position", "max_effort")
ROS_NAME = re.compile(r"^/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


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


def parse_controllers(raw: Any, joints: tuple[str, ...], where: str) -> tuple[Controller, ...]:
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
        if not isinstance(name, str) or not ROS_NAME.match(name):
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
                if value and (not isinstance(value, str) or not value.startswith("/") or not ROS_NAME.match(value)):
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
    controller_type = spec.get("type", JOINT_TRAJECTORY)
    if controller_type not in (JOINT_TRAJECTORY, GRIPPER_COMMAND):
        raise RobotSetError(f"{where}.type must be {JOINT_TRAJECTORY} or {GRIPPER_COMMAND}, got {controller_type!r}")
    if controller_type == JOINT_TRAJECTORY:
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
    return {"type": controller_type, "position": (float(position[0]), float(position[1])), "max_effort": float(effort)}
