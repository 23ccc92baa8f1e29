"""bridge_node's simulated joint_trajectory_controllers: each arm's controllers (`ControllerGroup`: one
per controller of `controllers_from`'s arm, else one on the arm's command_topic), a trajectory taken or
rejected as ROS 2 Jazzy's joint_trajectory_controller does (corr_transfer.data.jtc), the control tick that
moves the arm along each controller's reference, and ~/<robot>/controller_state.

A part of BridgeNode (a mixin: its methods use the node's state, made in BridgeNode.__init__).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from corr_transfer.data.jtc import TrajectoryController, check_received, from_joint_trajectory, hold
from corr_transfer.data.states import split_seconds
from corr_transfer.nodes.common import resolve_config
from corr_transfer.robots import PATH_TYPE, Robot

# What ~/<robot>/controller_state carries: JTC's own message when control_msgs is importable, else ours.
CONTROL_MSGS_STATE = "control_msgs/msg/JointTrajectoryControllerState"
FALLBACK_STATE = "trajectory_msgs/msg/JointTrajectory"


@dataclass
class ControllerGroup:
    """One simulated joint_trajectory_controller of an arm: its joints (and their columns in the arm's state),
    the topic it takes trajectories on and the one it publishes its state on."""

    name: str
    joints: tuple[str, ...]
    indices: np.ndarray
    topic: str
    state_topic: str
    controller: TrajectoryController = field(init=False)
    publisher: Any = None

    def __post_init__(self) -> None:
        self.controller = TrajectoryController(self.joints)


def controller_state_class(type_name: str = "") -> tuple[type, str]:
    """(message class, type name) of ~/<robot>/controller_state: JTC's when control_msgs has it, else ours.
    `type_name` (one of the two): that one's class, e.g. for a subscriber to a bridge in another environment."""
    if type_name in ("", CONTROL_MSGS_STATE):
        try:
            from control_msgs.msg import JointTrajectoryControllerState

            return JointTrajectoryControllerState, CONTROL_MSGS_STATE
        except ImportError:  # no control_msgs, or one without this message (the tests' FollowJointTrajectory build)
            if type_name:
                raise
    from trajectory_msgs.msg import JointTrajectory

    return JointTrajectory, FALLBACK_STATE


class BridgeControllers:
    """BridgeNode's arm controllers: trajectories in, references out."""

    def _on_joint_trajectory(self, robot: Robot, group: ControllerGroup, msg) -> None:
        """A trajectory for one of an arm's simulated joint_trajectory_controllers: taken at once, or rejected."""
        now = self.now()
        try:
            received = from_joint_trajectory(msg, group.joints)
            reason = check_received(received, len(group.joints), now)
        except (ValueError, AttributeError, TypeError) as exc:
            reason = str(exc)
        if not reason:
            cell = self.world.cells[robot.name]
            if self.teleport_to_start and robot.name not in self._moved and hasattr(cell.robot, "reset_joints"):
                _, q = self.world.joint_state(robot.name)
                q[group.indices] = received.positions[0]
                cell.robot.reset_joints(q[: len(cell.robot.spec.joints)])  # where it begins
                self._release(robot.name)
            _, position = self.world.joint_state(robot.name)
            for sibling in self._groups[robot.name]:  # JTCs hold their joints from their activation on
                if sibling is not group and sibling.controller.active is None:
                    sibling.controller.receive(hold(position[sibling.indices]), now, position[sibling.indices])
            reason = group.controller.receive(received, now, position[group.indices])
        if reason:
            self._counts["ignored"] += 1
            self._last_error = f"rejected a trajectory for '{robot.name}' on {group.topic}: {reason}"
            kind = reason.split("(")[0].split(":")[0][:40]  # each kind of rejection has its own log line
            text = self._throttle(f"reject-{group.name}-{kind}", self._last_error)
            if text:
                self.get_logger().warning(text)
            return
        active = group.controller.active
        assert active is not None
        self._counts["commands"] += 1
        self._moved.add(robot.name)
        self._points[robot.name] = []
        end = self._sim_clock + max(0.0, active.end - now) + self.settle_time
        self._busy[robot.name] = max(self._busy.get(robot.name, -math.inf), end)
        late = max(0.0, now - active.start)
        self._event(
            "command",
            robot=robot.name,
            controller=group.name,
            points=len(received.times),
            start=active.start,
            end=active.end,
            late=late,
        )
        text = self._throttle(
            f"cmd-{group.name}",
            f"'{group.name}': {len(received.times)} points over {received.times[-1]:.2f} s from {active.start:.3f} s"
            + (f" ({late:.3f} s late: sampled from now on)" if late > 0 else ""),
        )
        if text:
            self.get_logger().info(text)

    def _release(self, robot: str) -> None:
        """Hand the arm back to the simulation's own control (its controllers forget their trajectories)."""
        for group in self._groups.get(robot, []):
            group.controller.release()

    def _control(self, running: list[str]) -> None:
        """One control tick of every running arm's controllers: each one's reference now, and its command for
        the next tick (JTC's command_next_), which the arm's position targets move towards over the tick."""
        now = self.now()
        for name, groups in self._groups.items():
            if name not in running or all(g.controller.active is None for g in groups):
                continue
            _, measured = self.world.joint_state(name)
            targets = np.vstack([measured, measured])
            samples = []
            for group in groups:
                reference = group.controller.reference(now)
                command = group.controller.reference(now + self.control_period)
                if reference is None or command is None:
                    continue
                targets[0, group.indices], targets[1, group.indices] = reference[0], command[0]
                samples.append((group, reference, command))
            try:
                self.world.set_command(name, np.array([0.0, self.control_period]), targets)
            except ValueError as exc:
                self._release(name)
                self._last_error = f"'{name}' cannot execute its trajectory: {exc}"
                self.get_logger().error(self._last_error)
                continue
            for group, reference, command in samples:
                self._publish_controller_state(group, now, reference, command, measured[group.indices])

    def _publish_controller_state(self, group: ControllerGroup, now: float, reference, command, measured) -> None:
        from trajectory_msgs.msg import JointTrajectoryPoint

        def point(target, state) -> None:
            target.positions, target.velocities, target.accelerations = (v.tolist() for v in state)

        msg = group.publisher.msg_type()
        msg.header.stamp.sec, msg.header.stamp.nanosec = split_seconds(now)
        msg.joint_names = list(group.joints)
        if self.controller_state_type == CONTROL_MSGS_STATE:
            point(msg.reference, reference)
            msg.feedback.positions = measured.tolist()
            msg.error.positions = (reference[0] - measured).tolist()
            point(msg.output, command)
        else:
            sample = JointTrajectoryPoint()
            point(sample, reference)
            msg.points = [sample]
        group.publisher.publish(msg)

    def _controller_groups(self, robots_file: str) -> dict[str, list[ControllerGroup]]:
        """Each simulated arm's controllers: the `controllers` of `robots_file`'s arm of that name (its joints
        must be the simulation's), else one on the arm's command_topic."""
        from corr_transfer.robots import load_robot_set

        deployed = load_robot_set(resolve_config(robots_file)) if robots_file else None
        groups: dict[str, list[ControllerGroup]] = {}
        for robot in self.robots:
            if robot.command_type == PATH_TYPE:  # a base: no controllers
                continue
            given = deployed[robot.name] if deployed is not None and robot.name in deployed.names else None
            if given is not None and given.joints != robot.joints:
                raise ValueError(
                    f"{robots_file}: '{robot.name}' has joints {list(given.joints)}, "
                    f"the simulation {list(robot.joints)}"
                )
            if given is not None and given.controllers:
                groups[robot.name] = [
                    ControllerGroup(
                        c.name,
                        c.joints,
                        np.array([robot.joints.index(j) for j in c.joints]),
                        c.trajectory_topic,
                        f"{c.name}/controller_state",
                    )
                    for c in given.controllers
                ]
            else:
                indices = np.arange(len(robot.joints))
                state_topic = f"~/{robot.name}/controller_state"
                groups[robot.name] = [
                    ControllerGroup(robot.name, robot.joints, indices, robot.command_topic, state_topic)
                ]
        return groups
