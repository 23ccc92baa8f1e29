"""What every one of transfer_node's outputs is (`Output`), what they share (`OutputShared`: the node,
its message templates, the controllers' latest results) and the trajectory they send (`Outgoing`).

An output drives parts of a target: the robot itself (part None: its command_topic, its std, its base's
cmd_vel) or one of its ros2_control controllers. controller_outputs.OUTPUTS registers the outputs by name;
ControllerOutputs routes each part of a target to the first output that drives it and calls, in the
robot's order (the robot, then its controllers), each output's `publish`, `hold`, `unready` and `prepare`,
and every output's `setup`, `cancel` and `destroy`. Modelled on rosbags' StorageWriter plugins and
nav2_core's controller interface: the node knows the protocol, not the outputs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from corr_transfer.nodes.message_templates import MessageTemplates
from corr_transfer.nodes.output_messages import command_message
from corr_transfer.robots import Robot


@dataclass(frozen=True)
class OutputOptions:
    """The node's parameters that choose the outputs: `publish_std`, and whether the controllers get
    FollowJointTrajectory goals (controller_interface 'action' with control_msgs importable)."""

    publish_std: bool
    actions: bool


@dataclass
class Outgoing:
    """One target's trajectory on its way out, with the full command message built once, on first use
    (an action goal keeps its message; the topics get theirs serialised from the templates)."""

    types: Any
    robot: Robot
    trajectory: Any
    start_seconds: float
    _built: Any = field(default=None, repr=False)

    def built(self):
        if self._built is None:
            self._built = command_message(self.types, self.robot, self.trajectory, self.start_seconds)
        return self._built


class OutputShared:
    """What the outputs share: the node (publishers, action clients, logger), the ros types
    (common.ros_types()), a log throttle, the message templates and `results` (action -> what its latest
    goal came to, for /diagnostics and `failure`); `on_error(text)` is told when a base is stopped for lack
    of odometry."""

    def __init__(self, node, types, throttle, on_error: Callable[[str], None]) -> None:
        self.node = node
        self.types = types
        self.throttle = throttle
        self.on_error = on_error
        self.results: dict[str, str] = {}
        self.templates = MessageTemplates(types, node.get_logger())

    def create_publisher(self, msg_type, topic: str, qos):
        """A lifecycle publisher (it publishes only while the node is active: rclpy.lifecycle enables
        it on activate and disables it on deactivate), enabled at once when made while active."""
        make = getattr(self.node, "create_lifecycle_publisher", None)
        if make is None:
            return self.node.create_publisher(msg_type, topic, qos)
        pub = make(msg_type, topic, qos)
        if getattr(self.node, "lifecycle", "") == "active":
            pub.on_activate(None)
        return pub

    def destroy_publisher(self, pub) -> None:
        destroy = getattr(self.node, "destroy_lifecycle_publisher", self.node.destroy_publisher)
        destroy(pub)


class Output:
    """One kind of output. `setup` makes (and destroys) what the targets need; `drives` says which parts
    of a robot it takes (part None: the robot, else one of its controllers); the per-part calls return
    where they sent, or what is missing. `hold`, `unready`, `prepare` and `cancel` do nothing unless an
    output has that step."""

    name: ClassVar[str] = ""
    after_controllers: ClassVar[bool] = False  # a robot-level output routed after the robot's controllers

    def __init__(self, shared: OutputShared) -> None:
        self.shared = shared

    def setup(self, targets: list[Robot], options: OutputOptions) -> None:
        raise NotImplementedError

    def drives(self, robot: Robot, part) -> bool:
        raise NotImplementedError

    def publish(self, outgoing: Outgoing, part) -> list[str]:
        """Send the part its share of the trajectory; where it went."""
        raise NotImplementedError

    def hold(self, robot: Robot, part, msg) -> list[str]:
        """Stop the part at the one-point JointTrajectory `msg` (output_messages.hold_message); where."""
        return []

    def unready(self, robot: Robot, part) -> list[str]:
        """Why what the part is sent would reach nothing (an empty list: it has a receiver)."""
        return []

    def prepare(self, robot: Robot, part, points: int) -> None:
        """Make ahead what sending `points` points will take."""

    def cancel(self, why: str) -> list:
        """Cancel what is still executing; the cancel futures."""
        return []

    def destroy(self) -> None:
        raise NotImplementedError


class TopicOutput(Output):
    """An output of publishers, one per key (a topic, with what tells two apart on it)."""

    def __init__(self, shared: OutputShared) -> None:
        super().__init__(shared)
        self.publishers: dict[Any, Any] = {}

    def sync(self, wanted: dict[Any, tuple[type, str, Any]]) -> None:
        """Keep the publishers of `wanted` (key -> (message type, topic, QoS)), destroy the others."""
        for key in list(self.publishers):
            if key not in wanted:
                self.shared.destroy_publisher(self.publishers.pop(key))
        for key, (msg_type, topic, qos) in wanted.items():
            if key not in self.publishers:
                self.publishers[key] = self.shared.create_publisher(msg_type, topic, qos)

    def destroy(self) -> None:
        for key in list(self.publishers):
            self.shared.destroy_publisher(self.publishers.pop(key))
