"""transfer_node's action outputs: FollowJointTrajectory goals to the joint_trajectory_controllers (with
controller_interface 'action' and control_msgs importable) and GripperCommand goals to the gripper
controllers (whatever controller_interface says: a gripper controller takes no trajectory).

What each goal came to is kept per action in the shared `results` (for /diagnostics and `failure`). A
controller preempts its running goal for a new one, so only the latest goal's answers are kept; the
others are logged. `cancel` cancels the goals still executing, as a node that stops driving an arm must
(a controller holds where a cancelled goal left it, so a hold is not sent on the actions).
"""

from __future__ import annotations

from corr_transfer.nodes.output_interface import Outgoing, Output, OutputOptions, OutputShared
from corr_transfer.nodes.output_messages import controller_part, gripper_position, tolerances
from corr_transfer.robots import Robot

GRIP_DEADBAND = 0.02  # of a gripper's position range: a smaller change of the learned value sends no new goal


def no_server(shared: OutputShared, action: str, client) -> list[str]:
    """[why] when the action's server is not ready (and so its result)."""
    if client.server_is_ready():
        return []
    shared.results[action] = "no action server"
    return [f"no action server on {action}"]


class FollowJointTrajectoryGoals(Output):
    """A FollowJointTrajectory client per joint_trajectory_controller; each trajectory a goal of its joints."""

    name = "follow_joint_trajectory"

    def __init__(self, shared: OutputShared) -> None:
        super().__init__(shared)
        self._clients: dict[str, object] = {}
        self._latest: dict[str, object] = {}  # action -> its latest goal's send future: what its result is about
        self._running: dict[str, object] = {}  # action -> the accepted handle of its latest goal, until it ends
        self._cancel_when_accepted: dict[int, str] = {}  # id(send future) -> why, for goals not yet accepted
        self._cancelled: dict[int, str] = {}  # id(send future) -> why this node cancelled its goal
        self._said_no_control_msgs = False
        self._follow_joint_trajectory = None

    def available(self, controller_interface: str) -> bool:
        """Whether the controllers get goals: controller_interface 'action' and control_msgs importable."""
        if controller_interface != "action":
            return False
        if self._follow_joint_trajectory is None:
            try:
                from control_msgs.action import FollowJointTrajectory
            except ImportError:
                if not self._said_no_control_msgs:
                    self._said_no_control_msgs = True
                    self.shared.node.get_logger().warning(
                        "controller_interface is 'action' but control_msgs is not installed: "
                        "sending trajectories on the controllers' joint_trajectory topics"
                    )
                return False
            self._follow_joint_trajectory = FollowJointTrajectory
        return True

    def setup(self, targets: list[Robot], options: OutputOptions) -> None:
        if not options.actions:
            return
        from rclpy.action import ActionClient

        wanted = {c.action_name for r in targets for c in r.controllers if not c.is_gripper}
        for name in list(self._clients):
            if name not in wanted:
                self._clients.pop(name).destroy()
        for name in wanted:
            if name not in self._clients:
                self._clients[name] = ActionClient(self.shared.node, self._follow_joint_trajectory, name)

    def drives(self, robot: Robot, part) -> bool:
        return part is not None and not part.is_gripper and part.action_name in self._clients

    def unready(self, robot: Robot, part) -> list[str]:
        return no_server(self.shared, part.action_name, self._clients[part.action_name])

    def publish(self, outgoing: Outgoing, part) -> list[str]:
        robot = outgoing.robot
        trajectory = controller_part(self.shared.types, robot, part, outgoing.built())
        return [self._send_goal(part.action_name, self._clients[part.action_name], trajectory, robot, part.joints)]

    def cancel(self, why: str) -> list:
        """Cancel every latest goal still executing or awaiting acceptance; returns the cancel futures."""
        futures = []
        for action, sent in self._latest.items():
            if id(sent) in self._cancelled:
                continue
            handle = self._running.get(action)
            if handle is not None:
                self._cancelled[id(sent)] = why
                futures.append(handle.cancel_goal_async())
                self.shared.node.get_logger().info(f"{action}: cancelling the goal still executing ({why})")
            elif not sent.done():
                self._cancel_when_accepted[id(sent)] = why
        return futures

    def destroy(self) -> None:
        for client in self._clients.values():
            client.destroy()
        self._clients.clear()
        self._running.clear()

    def _send_goal(self, action: str, client, trajectory, robot: Robot, joints) -> str:
        node, results = self.shared.node, self.shared.results
        if not client.server_is_ready():
            results[action] = "no action server"
            text = self.shared.throttle(f"action-{action}", f"no action server on {action}: goal not sent")
            if text:
                node.get_logger().warning(text)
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
        results[action] = "goal sent"

        def accepted(fut, action=action):
            handle = fut.result()
            latest = self._latest.get(action) is fut
            if handle is None or not handle.accepted:
                if latest:
                    results[action] = "goal rejected"
                node.get_logger().warning(f"{action}: goal rejected")
                return
            if latest:
                results[action] = "executing"
                self._running[action] = handle
            why = self._cancel_when_accepted.pop(id(fut), None)
            if why is not None:  # stopped while the goal was on its way: cancel it now
                self._cancelled[id(fut)] = why
                handle.cancel_goal_async()
                node.get_logger().info(f"{action}: cancelling the goal just accepted ({why})")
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
        logger = self.shared.node.get_logger()
        if self._latest.get(action) is not sent:
            logger.info(f"{action}: an earlier goal {text} (a newer goal was sent)")
            return
        self._running.pop(action, None)
        self.shared.results[action] = text
        if text == "succeeded" or ours is not None:
            logger.info(f"{action}: {text}")
        else:
            logger.warning(f"{action}: {text}")


class GripperGoals(Output):
    """A GripperCommand client per gripper controller (when control_msgs is importable; without it the
    gripper's target fails: unready). A published trajectory sends no goal at once: `grip` sends one as
    the trajectory runs, from its first point on, whenever the learned value has moved on."""

    name = "gripper"

    def __init__(self, shared: OutputShared) -> None:
        super().__init__(shared)
        self._gripper_command = None
        self._grippers: dict[str, object] = {}  # action -> GripperCommand client
        self._grip_sent: dict[str, float | None] = {}  # action -> the position last sent (None: send the next)

    def setup(self, targets: list[Robot], options: OutputOptions) -> None:
        from rclpy.action import ActionClient

        wanted = {c.action_name for r in targets for c in r.controllers if c.is_gripper}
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
                self.shared.node.get_logger().warning(
                    f"gripper_command controllers {', '.join(sorted(wanted))} need control_msgs, not installed"
                )
                return
            self._gripper_command = GripperCommand
        for name in wanted:
            if name not in self._grippers:
                self._grippers[name] = ActionClient(self.shared.node, self._gripper_command, name)

    def drives(self, robot: Robot, part) -> bool:
        return part is not None and part.is_gripper  # also without a client: unready says why

    def unready(self, robot: Robot, part) -> list[str]:
        gripper = self._grippers.get(part.action_name)
        if gripper is None:
            return [f"control_msgs is not installed: no GripperCommand for {part.action_name}"]
        return no_server(self.shared, part.action_name, gripper)

    def publish(self, outgoing: Outgoing, part) -> list[str]:
        self._grip_sent[part.action_name] = None
        return [f"{part.action_name} (gripper goals as it runs)"]

    def grippers(self, robot: Robot) -> list:
        """The robot's gripper_command controllers this node drives."""
        return [c for c in robot.controllers if c.is_gripper and c.action_name in self._grippers]

    def grip(self, robot: Robot, controller, value: float) -> None:
        """Send the gripper a GripperCommand goal for the learned value its trajectory has now, unless
        the last goal's position is within GRIP_DEADBAND of the range (the controller holds it)."""
        results = self.shared.results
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
            results[action] = "no action server"
            return
        goal = self._gripper_command.Goal()
        goal.command.position = float(position)
        goal.command.max_effort = float(controller.max_effort)
        self._grip_sent[action] = position
        results[action] = f"goal sent (position {position:.4g})"

        def accepted(fut, action=action, position=position):
            handle = fut.result()
            if handle is None or not handle.accepted:
                results[action] = "goal rejected"
                self.shared.node.get_logger().warning(f"{action}: gripper goal {position:.4g} rejected")
                return
            results[action] = f"executing (position {position:.4g})"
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
        self.shared.results[action] = f"{text} (position {position:.4g}, at {result.position:.4g})"

    def destroy(self) -> None:
        for client in self._grippers.values():
            client.destroy()
        self._grippers.clear()
        self._grip_sent.clear()
