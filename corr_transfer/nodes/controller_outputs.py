"""transfer_node's outputs to the robots' controllers, one class per output registered by name in
`OUTPUTS` (the protocol: output_interface.Output): the command topic, the std, the controllers'
joint_trajectory topics (output_topics), FollowJointTrajectory and GripperCommand goals (output_actions)
and the bases' cmd_vel trackers. `ControllerOutputs` routes each part of a target (the robot, each of its
controllers) to the first output that drives it, and sends, holds, checks and cancels through them.

`failure` says when the latest goal of a target's controllers failed (aborted, rejected, canceled by
someone else). `cancel_goals` cancels the goals still executing, as a node that stops driving an arm
must; `hold` sends a trajectory that stops an arm where it is on the topics. `unready` says why a
target's outputs would go nowhere (no subscriber on a topic, no action server), so that a send is a
failure, not a silent loss.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from corr_transfer.nodes.base_tracking import BaseTrackers
from corr_transfer.nodes.output_actions import GRIP_DEADBAND, FollowJointTrajectoryGoals, GripperGoals
from corr_transfer.nodes.output_interface import Outgoing, Output, OutputOptions, OutputShared
from corr_transfer.nodes.output_messages import (
    HOLD_TIME,
    command_message,
    controller_part,
    gripper_position,
    hold_message,
    std_message,
    tolerances,
)
from corr_transfer.nodes.output_topics import CmdVelTracking, CommandTopic, ControllerTopics, StdTopic
from corr_transfer.robots import JOINT_TRAJECTORY_TYPE, Robot

__all__ = [
    "FAILED",
    "GRIP_DEADBAND",
    "HOLD_TIME",
    "OUTPUTS",
    "ControllerOutputs",
    "command_message",
    "controller_part",
    "gripper_position",
    "hold_message",
    "std_message",
    "tolerances",
]

# Latest results of a controller's goal that mean the arm did not do what was sent.
FAILED = ("aborted", "canceled", "goal rejected")
# Every output by name, in the order a part is offered to them (the first that drives it takes it): a
# controller gets FollowJointTrajectory goals when there is a client for it, else its topic.
OUTPUTS: dict[str, type[Output]] = {
    output.name: output
    for output in (CommandTopic, StdTopic, FollowJointTrajectoryGoals, ControllerTopics, GripperGoals, CmdVelTracking)
}


class ControllerOutputs:
    """The node's outputs for its targets, made by `setup` (again whenever the targets or the options
    change) and destroyed by `destroy`. `on_error(text)` is told when a base is stopped for lack of
    odometry."""

    def __init__(self, node, types, throttle, on_error: Callable[[str], None]) -> None:
        self._shared = OutputShared(node, types, throttle, on_error)
        self.results = self._shared.results  # action -> what its latest goal came to
        self.outputs: dict[str, Output] = {name: output(self._shared) for name, output in OUTPUTS.items()}
        self._routes: dict[str, list[tuple[Output, object]]] = {}  # robot -> (output, part) in the robot's order

    @property
    def bases(self) -> BaseTrackers:
        """The bases' path trackers (the cmd_vel output's), which the node ticks and stops."""
        return self._cmd_vel.trackers

    @property
    def _cmd_vel(self) -> CmdVelTracking:
        output = self.outputs[CmdVelTracking.name]
        assert isinstance(output, CmdVelTracking)
        return output

    @property
    def _grippers(self) -> GripperGoals:
        output = self.outputs[GripperGoals.name]
        assert isinstance(output, GripperGoals)
        return output

    def setup(self, targets: list[Robot], publish_std: bool, controller_interface: str) -> None:
        """Every output for every target; what is no longer wanted destroyed."""
        actions = self.outputs[FollowJointTrajectoryGoals.name]
        assert isinstance(actions, FollowJointTrajectoryGoals)
        options = OutputOptions(publish_std, actions.available(controller_interface))
        for output in self.outputs.values():
            output.setup(targets, options)
        self._routes = {robot.name: self._route(robot) for robot in targets}

    def _route(self, robot: Robot) -> list[tuple[Output, object]]:
        """(output, part) for each part of the robot, in order: the robot, its controllers, then the
        robot-level outputs that come after the controllers."""
        outputs = list(self.outputs.values())
        route = [(o, None) for o in outputs if not o.after_controllers and o.drives(robot, None)]
        for controller in robot.controllers:
            route += [(o, controller) for o in outputs if o.drives(robot, controller)][:1]
        return route + [(o, None) for o in outputs if o.after_controllers and o.drives(robot, None)]

    def cmd_vel(self, robot: Robot):
        """The publisher of a base's cmd_vel_topic, or None."""
        return self._cmd_vel.publisher(robot)

    def unready(self, robot: Robot) -> str:
        """Why the robot's trajectory would reach no controller ('' when each output has a receiver): a
        controller topic (or, without controllers, the command_topic) nothing subscribes to, or an action
        server that is not ready. A joint_trajectory_controller that is not active drops what it gets."""
        missing = []
        for output, part in self._routes.get(robot.name, ()):
            missing += output.unready(robot, part)
        if not missing:
            return ""
        return "; ".join(missing) + " (is its controller loaded and active?)"

    def hold(self, robot: Robot, position: np.ndarray) -> list[str]:
        """Stop an arm at `position` on its command_topic and every controller topic (not the actions:
        cancel_goals stops those, and a controller holds where a cancelled goal left it); returns where."""
        if robot.command_type != JOINT_TRAJECTORY_TYPE:  # a hold is a one-point JointTrajectory
            return []
        msg = hold_message(self._shared.types, robot, position)
        where = []
        for output, part in self._routes.get(robot.name, ()):
            where += output.hold(robot, part, msg)
        return where

    def publish(self, robot: Robot, trajectory, start_seconds: float) -> list[str]:
        """Send one target's trajectory everywhere it goes (its command_topic, its std, its controllers,
        its base's tracker); returns where."""
        outgoing = Outgoing(self._shared.types, robot, trajectory, start_seconds)
        where = []
        for output, part in self._routes[robot.name]:
            where += output.publish(outgoing, part)
        return where

    def prepare(self, targets: list[Robot], points: int) -> None:
        """Make the message templates for trajectories of up to `points` points now (tens of ms each
        once), rather than on the first publication."""
        for robot in targets:
            for output, part in self._routes.get(robot.name, ()):
                output.prepare(robot, part, points)

    def grip(self, robot: Robot, controller, value: float) -> None:
        """Send the gripper a goal for the learned value its trajectory has now (output_actions.GripperGoals)."""
        self._grippers.grip(robot, controller, value)

    def grippers(self, robot: Robot) -> list:
        """The robot's gripper_command controllers this node drives."""
        return self._grippers.grippers(robot)

    def failure(self, robot: Robot) -> str:
        """'<action>: <result>' of each of the robot's controllers whose latest goal failed ('' if none)."""
        failed = []
        for c in robot.controllers:
            result = self.results.get(c.action_name, "")
            if result.startswith(FAILED) and not result.startswith("canceled ("):  # "canceled (why)": ours
                failed.append(f"{c.action_name}: {result}")
        return "; ".join(failed)

    def cancel_goals(self, why: str) -> list:
        """Cancel every latest goal still executing or awaiting acceptance; returns the cancel futures."""
        futures = []
        for output in self.outputs.values():
            futures += output.cancel(why)
        return futures

    def destroy(self) -> None:
        for output in self.outputs.values():
            output.destroy()
        self._routes = {}
