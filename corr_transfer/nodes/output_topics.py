"""transfer_node's topic outputs: each target's command_topic (latched), its ~/<robot>/std (latched,
with `publish_std`), each ros2_control controller's <controller>/joint_trajectory (reliable, when the
controllers take no FollowJointTrajectory goals) and a base's cmd_vel_topic (reliable), whose
TwistStamped commands its path tracker (base_tracking) makes from the published Path.

The command and controller topics get serialised messages from the templates (message_templates: ~0.07
ms a message instead of ~1 ms built and converted). A hold goes out on the command and controller topics.
"""

from __future__ import annotations

from corr_transfer.nodes.base_tracking import BaseTrackers
from corr_transfer.nodes.common import LATCHED, RELIABLE, message_class
from corr_transfer.nodes.output_interface import Outgoing, OutputOptions, OutputShared, TopicOutput
from corr_transfer.nodes.output_messages import controller_part, std_message
from corr_transfer.robots import Robot


def no_subscriber(pub, topic: str) -> list[str]:
    """[why] when `pub` exists and nothing subscribes to it: a send on it would be lost."""
    if pub is not None and pub.get_subscription_count() == 0:
        return [f"nothing subscribes to {topic}"]
    return []


class CommandTopic(TopicOutput):
    """The robot's command_topic (JointTrajectory or Path, latched)."""

    name = "command"

    def setup(self, targets: list[Robot], options: OutputOptions) -> None:
        wanted = {}
        for robot in targets:
            wanted[(robot.command_topic, robot.command_type)] = (
                message_class(robot.command_type),
                robot.command_topic,
                LATCHED,
            )
        self.sync(wanted)

    def drives(self, robot: Robot, part) -> bool:
        return part is None and (robot.command_topic, robot.command_type) in self.publishers

    def publish(self, outgoing: Outgoing, part) -> list[str]:
        robot = outgoing.robot
        self.publishers[(robot.command_topic, robot.command_type)].publish(
            self.shared.templates.command(robot, outgoing.trajectory, outgoing.start_seconds)
        )
        return [robot.command_topic]

    def hold(self, robot: Robot, part, msg) -> list[str]:
        self.publishers[(robot.command_topic, robot.command_type)].publish(msg)
        return [robot.command_topic]

    def unready(self, robot: Robot, part) -> list[str]:
        if robot.controllers:  # the controllers receive it, not the command_topic
            return []
        return no_subscriber(self.publishers.get((robot.command_topic, robot.command_type)), robot.command_topic)

    def prepare(self, robot: Robot, part, points: int) -> None:
        self.shared.templates.template(robot, None, points)


class StdTopic(TopicOutput):
    """~/<robot>/std: the trajectory's standard deviation (std_msgs/Float64MultiArray, latched)."""

    name = "std"

    def setup(self, targets: list[Robot], options: OutputOptions) -> None:
        from std_msgs.msg import Float64MultiArray

        topics = [f"~/{robot.name}/std" for robot in targets] if options.publish_std else []
        self.sync({topic: (Float64MultiArray, topic, LATCHED) for topic in topics})

    def drives(self, robot: Robot, part) -> bool:
        return part is None and f"~/{robot.name}/std" in self.publishers

    def publish(self, outgoing: Outgoing, part) -> list[str]:
        robot = outgoing.robot
        self.publishers[f"~/{robot.name}/std"].publish(std_message(robot, outgoing.trajectory.std))
        return []  # beside the command: not a place the trajectory went


class ControllerTopics(TopicOutput):
    """Each joint_trajectory_controller's <controller>/joint_trajectory (reliable): its joints of the
    command, when the controllers take no FollowJointTrajectory goals."""

    name = "joint_trajectory"

    def setup(self, targets: list[Robot], options: OutputOptions) -> None:
        from trajectory_msgs.msg import JointTrajectory

        wanted = {}
        for robot in targets:
            for controller in robot.controllers:
                if not options.actions and not controller.is_gripper:
                    wanted[controller.trajectory_topic] = (JointTrajectory, controller.trajectory_topic, RELIABLE)
        self.sync(wanted)

    def drives(self, robot: Robot, part) -> bool:
        return part is not None and not part.is_gripper and part.trajectory_topic in self.publishers

    def publish(self, outgoing: Outgoing, part) -> list[str]:
        self.publishers[part.trajectory_topic].publish(
            self.shared.templates.controller(outgoing.robot, part, outgoing.trajectory, outgoing.start_seconds)
        )
        return [part.trajectory_topic]

    def hold(self, robot: Robot, part, msg) -> list[str]:
        self.publishers[part.trajectory_topic].publish(controller_part(self.shared.types, robot, part, msg))
        return [part.trajectory_topic]

    def unready(self, robot: Robot, part) -> list[str]:
        return no_subscriber(self.publishers.get(part.trajectory_topic), part.trajectory_topic)

    def prepare(self, robot: Robot, part, points: int) -> None:
        self.shared.templates.template(robot, tuple(part.joints), points)


class CmdVelTracking(TopicOutput):
    """A base's cmd_vel_topic (geometry_msgs/TwistStamped, reliable) and its path tracker: a published
    Path is tracked (`trackers`, ticked by the node) rather than sent."""

    name = "cmd_vel"
    after_controllers = True

    def __init__(self, shared: OutputShared) -> None:
        super().__init__(shared)
        self.trackers = BaseTrackers(shared.node, self.publisher, shared.on_error)

    def setup(self, targets: list[Robot], options: OutputOptions) -> None:
        from geometry_msgs.msg import TwistStamped

        topics = [robot.cmd_vel_topic for robot in targets if robot.kind_spec.tracks_cmd_vel(robot)]
        self.sync({topic: (TwistStamped, topic, RELIABLE) for topic in topics})

    def publisher(self, robot: Robot):
        """The publisher of a base's cmd_vel_topic, or None."""
        return self.publishers.get(robot.cmd_vel_topic) if robot.cmd_vel_topic else None

    def drives(self, robot: Robot, part) -> bool:
        return part is None and self.publisher(robot) is not None

    def publish(self, outgoing: Outgoing, part) -> list[str]:
        tracking = self.trackers.follow(outgoing.robot, outgoing.trajectory, outgoing.start_seconds)
        return [] if tracking is None else [tracking]
