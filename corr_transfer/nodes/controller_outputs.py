"""transfer_node's outputs to the robots' controllers: the publishers of every target's command, its
standard deviation and each ros2_control controller's part of it (joint_trajectory topics, or
FollowJointTrajectory goals through action clients), the cmd_vel publishers of the bases, and what
each controller last answered.

A controller's result is kept per action for /diagnostics; `failure` says when the latest goal of a
target's controllers failed (aborted, rejected, canceled by someone else). `cancel_goals` cancels the
goals still executing, as a node that stops driving an arm must; `hold` sends a trajectory that stops
an arm where it is on the topics (Jazzy's joint_trajectory_controller rejects an empty trajectory, so a
one-point trajectory is how a topic client stops it). `unready` says why a target's outputs would go
nowhere (no subscriber on a topic, no action server), so that a send is a failure, not a silent loss.
"""

from __future__ import annotations

import numpy as np
from rclpy.qos import QoSProfile

from corr_transfer.data.bag_writer import std_layout
from corr_transfer.data.trajectory import build_command
from corr_transfer.nodes.common import LATCHED, RELIABLE, message_class
from corr_transfer.robots import JOINT_TRAJECTORY_TYPE, Robot

# Latest results of a controller's goal that mean the arm did not do what was sent.
FAILED = ("aborted", "canceled", "goal rejected")
HOLD_TIME = 0.2  # s: a hold trajectory's one point is this far after its receipt (JTC needs > 0 to interpolate)
GRIP_DEADBAND = 0.02  # of a gripper's position range: a smaller change of the learned value sends no new goal


def gripper_position(robot: Robot, controller, value: float) -> float:
    """The GripperCommand position for the learned value of the controller's joint: the joint's
    joint_limits (else [0, 1]) mapped linearly onto the controller's `position` [at low, at high], clipped."""
    low, high = robot.joint_limits.get(controller.joints[0], (0.0, 1.0))
    share = min(1.0, max(0.0, (float(value) - low) / (high - low)))
    start, end = controller.position
    return start + share * (end - start)


def std_message(robot: Robot, std: np.ndarray):
    """std_msgs/Float64MultiArray of a (points x dimensions) std: dim[0] "points", dim[1] the names."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    dims, data = std_layout(robot, std)  # the arrays are the core's, shared with the bags' std messages
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims]
    msg.data = data.tolist()
    return msg


def controller_part(types, robot: Robot, controller, msg):
    """The controller's joints of a full JointTrajectory (same header, timing, and velocities and
    accelerations where the full one has them)."""
    columns = [robot.joints.index(j) for j in controller.joints]
    empty = types.float_array([])

    def part(values):
        return types.float_array([values[i] for i in columns]) if len(values) else empty

    points = [
        types.JointTrajectoryPoint(
            positions=part(p.positions),
            velocities=part(p.velocities),
            accelerations=part(p.accelerations),
            effort=empty,
            time_from_start=p.time_from_start,
        )
        for p in msg.points
    ]
    return types.JointTrajectory(header=msg.header, joint_names=list(controller.joints), points=points)


def command_message(types, robot: Robot, trajectory, start_seconds: float):
    """build_command's message, its JointTrajectory points carrying the trajectory's velocities and
    accelerations when it has them (a SplicedTrajectory): JTC then interpolates quintically between
    points instead of giving piecewise-constant feed-forward velocities."""
    msg = build_command(types, robot, trajectory, start_seconds)
    velocities = getattr(trajectory, "velocities", None)
    accelerations = getattr(trajectory, "accelerations", None)
    if (
        robot.command_type != JOINT_TRAJECTORY_TYPE
        or velocities is None
        or np.shape(velocities) != np.shape(trajectory.mean)
    ):
        return msg
    for point, v, a in zip(msg.points, np.asarray(velocities).tolist(), np.asarray(accelerations).tolist()):
        point.velocities = types.float_array(v)
        point.accelerations = types.float_array(a)
    return msg


def tolerances(per_joint: dict[str, float], joints) -> list:
    """control_msgs/JointTolerance of each of `joints` the robot set gives a position tolerance (rad); the
    others are left out (the controller's own tolerance applies to them)."""
    from control_msgs.msg import JointTolerance

    return [JointTolerance(name=j, position=float(per_joint[j])) for j in joints if j in per_joint]


def hold_message(types, robot: Robot, position: np.ndarray):
    """One point at `position`, at rest, HOLD_TIME after receipt (stamp 0: JTC starts it on receipt)."""
    from corr_transfer.data.states import split_seconds

    sec, nsec = split_seconds(HOLD_TIME)
    zero = types.float_array([0.0] * len(robot.joints))
    point = types.JointTrajectoryPoint(
        positions=types.float_array([float(x) for x in position]),
        velocities=zero,
        accelerations=zero,
        effort=types.float_array([]),
        time_from_start=types.Duration(sec=sec, nanosec=nsec),
    )
    header = types.Header(stamp=types.Time(sec=0, nanosec=0), frame_id="")
    return types.JointTrajectory(header=header, joint_names=list(robot.joints), points=[point])


class ControllerOutputs:
    """The node's publishers and FollowJointTrajectory clients for its targets, made by `setup` (again
    whenever the targets or the options change) and destroyed by `destroy`."""

    def __init__(self, node, types, throttle) -> None:
        self._node = node
        self._types = types  # common.ros_types()
        self._throttle = throttle
        self._pubs: dict[tuple[str, str], object] = {}  # (topic, type) -> publisher
        self._clients: dict[str, object] = {}
        self.results: dict[str, str] = {}  # action -> what its latest goal came to
        self._latest: dict[str, object] = {}  # action -> its latest goal's send future: what its result is about
        self._running: dict[str, object] = {}  # action -> the accepted handle of its latest goal, until it ends
        self._cancel_when_accepted: dict[int, str] = {}  # id(send future) -> why, for goals not yet accepted
        self._cancelled: dict[int, str] = {}  # id(send future) -> why this node cancelled its goal
        self._said_no_control_msgs = False
        self._follow_joint_trajectory = None
        self._gripper_command = None
        self._grippers: dict[str, object] = {}  # action -> GripperCommand client
        self._grip_sent: dict[str, float | None] = {}  # action -> the position last sent (None: send the next)
        from corr_transfer.nodes.message_templates import MessageTemplates  # it imports this module's builders

        self._templates = MessageTemplates(types, node.get_logger())

    def setup(self, targets: list[Robot], publish_std: bool, controller_interface: str) -> None:
        """Publishers (and action clients) for every target's outputs; those no longer wanted destroyed."""
        from geometry_msgs.msg import TwistStamped
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        wanted: dict[tuple[str, str], tuple[type, QoSProfile]] = {}
        use_actions = self._actions_available(controller_interface)
        for robot in targets:
            wanted[(robot.command_topic, robot.command_type)] = (message_class(robot.command_type), LATCHED)
            if publish_std:
                wanted[(f"~/{robot.name}/std", "std")] = (Float64MultiArray, LATCHED)
            for controller in robot.controllers:
                if not use_actions and not controller.is_gripper:
                    wanted[(controller.trajectory_topic, "controller")] = (JointTrajectory, RELIABLE)
            if robot.kind_spec.tracks_cmd_vel(robot):
                wanted[(robot.cmd_vel_topic, "cmd_vel")] = (TwistStamped, RELIABLE)
        for key in list(self._pubs):
            if key not in wanted:
                self._destroy(self._pubs.pop(key))
        for key, (msg_type, qos) in wanted.items():
            if key not in self._pubs:
                self._pubs[key] = self._create(msg_type, key[0], qos)
        if use_actions:
            self._setup_action_clients({c.action_name for r in targets for c in r.controllers if not c.is_gripper})
        self._setup_grippers({c.action_name for r in targets for c in r.controllers if c.is_gripper})

    def cmd_vel(self, robot: Robot):
        """The publisher of a base's cmd_vel_topic, or None."""
        return self._pubs.get((robot.cmd_vel_topic, "cmd_vel")) if robot.cmd_vel_topic else None

    def unready(self, robot: Robot) -> str:
        """Why the robot's trajectory would reach no controller ('' when each output has a receiver): a
        controller topic (or, without controllers, the command_topic) nothing subscribes to, or an action
        server that is not ready. A joint_trajectory_controller that is not active drops what it gets."""
        missing = []
        if not robot.controllers:
            pub = self._pubs.get((robot.command_topic, robot.command_type))
            if pub is not None and pub.get_subscription_count() == 0:
                missing.append(f"nothing subscribes to {robot.command_topic}")
        for controller in robot.controllers:
            if controller.is_gripper:
                gripper = self._grippers.get(controller.action_name)
                if gripper is None:
                    missing.append(f"control_msgs is not installed: no GripperCommand for {controller.action_name}")
                elif not gripper.server_is_ready():
                    self.results[controller.action_name] = "no action server"
                    missing.append(f"no action server on {controller.action_name}")
                continue
            client = self._clients.get(controller.action_name)
            if client is not None:
                if not client.server_is_ready():
                    self.results[controller.action_name] = "no action server"
                    missing.append(f"no action server on {controller.action_name}")
                continue
            pub = self._pubs.get((controller.trajectory_topic, "controller"))
            if pub is not None and pub.get_subscription_count() == 0:
                missing.append(f"nothing subscribes to {controller.trajectory_topic}")
        if not missing:
            return ""
        return "; ".join(missing) + " (is its controller loaded and active?)"

    def hold(self, robot: Robot, position: np.ndarray) -> list[str]:
        """Stop an arm at `position` on its command_topic and every controller topic (not the actions:
        cancel_goals stops those, and a controller holds where a cancelled goal left it); returns where."""
        if robot.command_type != JOINT_TRAJECTORY_TYPE:  # a hold is a one-point JointTrajectory
            return []
        msg = hold_message(self._types, robot, position)
        where = []
        pub = self._pubs.get((robot.command_topic, robot.command_type))
        if pub is not None:
            pub.publish(msg)
            where.append(robot.command_topic)
        for controller in robot.controllers:
            pub = self._pubs.get((controller.trajectory_topic, "controller"))
            if pub is not None:
                pub.publish(controller_part(self._types, robot, controller, msg))
                where.append(controller.trajectory_topic)
        return where

    def publish(self, robot: Robot, trajectory, start_seconds: float) -> list[str]:
        """Send one target's trajectory to its command_topic, its std and its controllers; returns where.

        The topics get serialised messages from the templates (message_templates: ~0.07 ms a message
        instead of ~1 ms built and converted); an action goal keeps its message, so it gets one built."""
        self._pubs[(robot.command_topic, robot.command_type)].publish(
            self._templates.command(robot, trajectory, start_seconds)
        )
        where = [robot.command_topic]
        std_pub = self._pubs.get((f"~/{robot.name}/std", "std"))
        if std_pub is not None:
            std_pub.publish(std_message(robot, trajectory.std))
        built = None
        for controller in robot.controllers:
            if controller.is_gripper:  # goals as the trajectory runs (`grip`), from its first point on
                self._grip_sent[controller.action_name] = None
                where.append(f"{controller.action_name} (gripper goals as it runs)")
                continue
            client = self._clients.get(controller.action_name)
            if client is not None:
                if built is None:
                    built = command_message(self._types, robot, trajectory, start_seconds)
                part = controller_part(self._types, robot, controller, built)
                where.append(self._send_goal(controller.action_name, client, part, robot, controller.joints))
            else:
                self._pubs[(controller.trajectory_topic, "controller")].publish(
                    self._templates.controller(robot, controller, trajectory, start_seconds)
                )
                where.append(controller.trajectory_topic)
        return where

    def prepare(self, targets: list[Robot], points: int) -> None:
        """Make the message templates for trajectories of up to `points` points now (tens of ms each
        once), rather than on the first publication."""
        for robot in targets:
            self._templates.template(robot, None, points)
            for controller in robot.controllers:
                if not controller.is_gripper and controller.action_name not in self._clients:
                    self._templates.template(robot, tuple(controller.joints), points)

    def grip(self, robot: Robot, controller, value: float) -> None:
        """Send the gripper a GripperCommand goal for the learned value its trajectory has now, unless
        the last goal's position is within GRIP_DEADBAND of the range (the controller holds it)."""
        action = controller.action_name
        client = self._grippers.get(action)
        if client is None or action not in self._grip_sent:
            return
        position = gripper_position(robot, controller, value)
        last = self._grip_sent[action]
        if last is not None and abs(position - last) <= GRIP_DEADBAND * abs(
            controller.position[1] - controller.position[0]
        ):
            return
        if not client.server_is_ready():
            self.results[action] = "no action server"
            return
        goal = self._gripper_command.Goal()
        goal.command.position = float(position)
        goal.command.max_effort = float(controller.max_effort)
        self._grip_sent[action] = position
        self.results[action] = f"goal sent (position {position:.4g})"

        def accepted(fut, action=action, position=position):
            handle = fut.result()
            if handle is None or not handle.accepted:
                self.results[action] = "goal rejected"
                self._node.get_logger().warning(f"{action}: gripper goal {position:.4g} rejected")
                return
            self.results[action] = f"executing (position {position:.4g})"
            handle.get_result_async().add_done_callback(lambda res: self._gripper_done(action, position, res))

        client.send_goal_async(goal).add_done_callback(accepted)

    def _gripper_done(self, action: str, position: float, future) -> None:
        """A gripper goal's end, kept while it is the last one sent (a newer goal replaces it)."""
        from action_msgs.msg import GoalStatus

        if self._grip_sent.get(action) != position:
            return
        response = future.result()
        result = response.result
        if response.status == GoalStatus.STATUS_SUCCEEDED:
            text = "reached" if result.reached_goal else ("stalled" if result.stalled else "succeeded")
        else:
            text = {GoalStatus.STATUS_ABORTED: "aborted", GoalStatus.STATUS_CANCELED: "canceled"}.get(
                response.status, f"status {response.status}"
            )
        self.results[action] = f"{text} (position {position:.4g}, at {result.position:.4g})"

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
        for action, sent in self._latest.items():
            if id(sent) in self._cancelled:
                continue
            handle = self._running.get(action)
            if handle is not None:
                self._cancelled[id(sent)] = why
                futures.append(handle.cancel_goal_async())
                self._node.get_logger().info(f"{action}: cancelling the goal still executing ({why})")
            elif not sent.done():
                self._cancel_when_accepted[id(sent)] = why
        return futures

    def _create(self, msg_type, topic: str, qos):
        """A lifecycle publisher (it publishes only while the node is active: rclpy.lifecycle enables
        it on activate and disables it on deactivate), enabled at once when made while active."""
        make = getattr(self._node, "create_lifecycle_publisher", None)
        if make is None:
            return self._node.create_publisher(msg_type, topic, qos)
        pub = make(msg_type, topic, qos)
        if getattr(self._node, "lifecycle", "") == "active":
            pub.on_activate(None)
        return pub

    def _destroy(self, pub) -> None:
        destroy = getattr(self._node, "destroy_lifecycle_publisher", self._node.destroy_publisher)
        destroy(pub)

    def destroy(self) -> None:
        for key in list(self._pubs):
            self._destroy(self._pubs.pop(key))
        for client in [*self._clients.values(), *self._grippers.values()]:
            client.destroy()
        self._clients.clear()
        self._grippers.clear()
        self._grip_sent.clear()
        self._running.clear()

    def _actions_available(self, controller_interface: str) -> bool:
        if controller_interface != "action":
            return False
        if self._follow_joint_trajectory is None:
            try:
                from control_msgs.action import FollowJointTrajectory
            except ImportError:
                if not self._said_no_control_msgs:
                    self._said_no_control_msgs = True
                    self._node.get_logger().warning(
                        "controller_interface is 'action' but control_msgs is not installed: "
                        "sending trajectories on the controllers' joint_trajectory topics"
                    )
                return False
            self._follow_joint_trajectory = FollowJointTrajectory
        return True

    def _setup_grippers(self, wanted: set[str]) -> None:
        """GripperCommand clients (whatever controller_interface says: a gripper controller takes no
        trajectory), when control_msgs is importable; without it the gripper's target fails (unready)."""
        from rclpy.action import ActionClient

        for name in list(self._grippers):
            if name not in wanted:
                self._grippers.pop(name).destroy()
                self._grip_sent.pop(name, None)
        if not wanted:
            return
        if self._gripper_command is None:
            try:
                from control_msgs.action import GripperCommand
            except ImportError:
                self._node.get_logger().warning(
                    f"gripper_command controllers {', '.join(sorted(wanted))} need control_msgs, not installed"
                )
                return
            self._gripper_command = GripperCommand
        for name in wanted:
            if name not in self._grippers:
                self._grippers[name] = ActionClient(self._node, self._gripper_command, name)

    def grippers(self, robot: Robot) -> list:
        """The robot's gripper_command controllers this node drives."""
        return [c for c in robot.controllers if c.is_gripper and c.action_name in self._grippers]

    def _setup_action_clients(self, wanted: set[str]) -> None:
        from rclpy.action import ActionClient

        for name in list(self._clients):
            if name not in wanted:
                self._clients.pop(name).destroy()
        for name in wanted:
            if name not in self._clients:
                self._clients[name] = ActionClient(self._node, self._follow_joint_trajectory, name)

    def _send_goal(self, action: str, client, trajectory, robot: Robot, joints) -> str:
        if not client.server_is_ready():
            self.results[action] = "no action server"
            text = self._throttle(f"action-{action}", f"no action server on {action}: goal not sent")
            if text:
                self._node.get_logger().warning(text)
            return f"{action} (no server: not sent)"
        goal = self._follow_joint_trajectory.Goal()
        goal.trajectory = trajectory
        goal.path_tolerance = tolerances(robot.path_tolerance, joints)
        goal.goal_tolerance = tolerances(robot.goal_tolerance, joints)
        if robot.goal_time_tolerance is not None:
            from builtin_interfaces.msg import Duration

            from corr_transfer.data.states import split_seconds

            sec, nsec = split_seconds(robot.goal_time_tolerance)
            goal.goal_time_tolerance = Duration(sec=sec, nanosec=nsec)
        future = client.send_goal_async(goal)
        # A controller preempts its running goal for a new one: the answers about older goals are only logged.
        self._latest[action] = future
        self._running.pop(action, None)
        self.results[action] = "goal sent"

        def accepted(fut, action=action):
            handle = fut.result()
            latest = self._latest.get(action) is fut
            if handle is None or not handle.accepted:
                if latest:
                    self.results[action] = "goal rejected"
                self._node.get_logger().warning(f"{action}: goal rejected")
                return
            if latest:
                self.results[action] = "executing"
                self._running[action] = handle
            why = self._cancel_when_accepted.pop(id(fut), None)
            if why is not None:  # stopped while the goal was on its way: cancel it now
                self._cancelled[id(fut)] = why
                handle.cancel_goal_async()
                self._node.get_logger().info(f"{action}: cancelling the goal just accepted ({why})")
            handle.get_result_async().add_done_callback(lambda res, action=action: self._goal_done(action, res, fut))

        future.add_done_callback(accepted)
        return f"{action} (goal)"

    def _goal_done(self, action: str, future, sent) -> None:
        """A goal's end: its status (a cancelled goal's result may say SUCCESSFUL) and the error code."""
        from action_msgs.msg import GoalStatus

        response = future.result()
        code = int(getattr(response.result, "error_code", 0))
        words = {
            GoalStatus.STATUS_SUCCEEDED: "succeeded",
            GoalStatus.STATUS_ABORTED: "aborted",
            GoalStatus.STATUS_CANCELED: "canceled",
        }
        text = words.get(response.status, f"status {response.status}")
        ours = self._cancelled.pop(id(sent), None)
        if text == "canceled" and ours is not None:
            text = f"canceled ({ours})"
        if code:
            text += f", error {code}: {getattr(response.result, 'error_string', '')}"
        if self._latest.get(action) is not sent:
            self._node.get_logger().info(f"{action}: an earlier goal {text} (a newer goal was sent)")
            return
        self._running.pop(action, None)
        self.results[action] = text
        if text == "succeeded" or ours is not None:
            self._node.get_logger().info(f"{action}: {text}")
        else:
            self._node.get_logger().warning(f"{action}: {text}")
