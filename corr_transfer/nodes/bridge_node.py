"""bridge_node: a PyBullet world (corr_transfer.sim) holding robots that ROS drives.

One SimWorld of experiment `experiment` (A, B or C) for task instance `task`, with the
robots named in `robots` (default: all of the experiment), each in its own cell.

Subscribes, per robot (reliable, volatile)
    <command_topic>     trajectory_msgs/JointTrajectory (arms, joints by name) or nav_msgs/Path
                        (bases).
                        An arm's JointTrajectory goes to its simulated joint_trajectory_controller;
                        with `controllers_from` (a robot set with `controllers`, e.g.
                        robots_c_ros2_control.yaml), each controller takes its own joints on
                        <controller>/joint_trajectory and the arm's command_topic is not subscribed,
                        as on a ros2_control robot. A JointTrajectory is executed as ROS 2 Jazzy's
                        joint_trajectory_controller
                        (JTC) executes it, by corr_transfer.data.jtc (see "How the bridge models a
                        joint_trajectory_controller" below): it replaces the active one at once; a
                        header stamp of 0 means on receipt; before its first point the reference is
                        interpolated from the one the arm's controller had when it arrived (so a
                        first point at time_from_start > 0 is approached smoothly, and a start in the
                        future is approached at once); a start in the past is sampled at now; past
                        its end the last point is held. A trajectory JTC would reject (no points,
                        times not strictly increasing, wrong joints or sizes, non-zero velocity at
                        the end, a stamped one that has already ended) is rejected with a log line,
                        and the arm goes on as before.
                        A Path runs on the bridge's clock from its start stamp (first pose stamp,
                        else header stamp; zero = now): a start in the future waits, one in the past
                        starts part-way through, one that has already ended is ignored. Malformed
                        commands are logged and ignored.

    <cmd_vel_topic>     geometry_msgs/TwistStamped, bases, with `base_input: cmd_vel`: the base is
                        driven by velocity commands (forward speed, yaw rate) as a real
                        differential-drive base's driver is, stopping 0.5 s after the last
                        one; a Path on its command_topic is then not executed (it only keeps the
                        simulation running, with pause_when_idle). The topic is the robot
                        set's cmd_vel_topic, else /<robot>/cmd_vel. Non-finite commands are
                        ignored with a warning.

Publishes
    <state_topic>       sensor_msgs/JointState or nav_msgs/Odometry at `publish_rate` Hz of
                        simulated time (reliable, so a recorder loses nothing). After
                        ~/reset_world every robot's state is published once, even while paused,
                        so that subscribers (transfer_node) know where the reset put it.
    /clock              rosgraph_msgs/Clock, when `publish_clock` is true: run the other nodes with
                        use_sim_time:=true, and the world may run faster than real time
                        (`real_time_factor`, which may be changed while running; 0: as fast as
                        the machine goes) with every stamp still consistent.
    ~/outcome           std_msgs/String JSON at `outcome_rate` Hz: per robot, the task score of
                        corr_transfer.sim (cup pose, goal error, direction error, or path error
                        for experiment A) and whether it is within the simulation's tolerance.
    ~/<robot>/cup_pose  geometry_msgs/PoseStamped of that robot's cup (cup experiments).
    ~/<robot>/controller_state
                        (<controller>/controller_state with `controllers_from`)
                        each arm's controller reference, as JTC's ~/controller_state: at every
                        control tick (`controller_rate` Hz of the bridge's clock) from the arm's first
                        trajectory on, stamped with the tick's time. control_msgs/msg/
                        JointTrajectoryControllerState when control_msgs is importable (reference,
                        feedback: the measured positions, error, output: the command for the next
                        tick); else trajectory_msgs/msg/JointTrajectory whose one point is the
                        reference (positions, velocities, accelerations; the measured positions are on
                        the state topic). A controller that has received nothing holds its
                        joints from when a sibling started. ~/reset_world and ~/play_demo hand the
                        arm back to the simulation's own control until its next trajectory.
    ~/events            std_msgs/String JSON: reset, demo_started, demo_finished (one per robot, when
                        its demonstration ends: stop its recorder then), command (a trajectory taken:
                        an arm's on receipt, with its start and end times; a base's when it starts).
    /diagnostics        diagnostic_msgs/DiagnosticArray every `diagnostics_period` s: simulated time,
                        real-time factor reached, ticks behind, robots running, commands taken and
                        ignored, the last error.

Services (std_srvs/Trigger)
    ~/reset_world       fresh cells for the current `task` parameter (set it first to change task).
    ~/play_demo         run the scripted demonstrator of `task` on the robots in `demo_robots`
                        (default: all, a paired demonstration), so the whole loop (record,
                        train, transfer) can be driven through ROS alone.

With `pause_when_idle`, a robot is simulated, and its state published, only while it has
something to do (its demonstration, or a trajectory and `settle_time` after it), like a
paused Gazebo in between; simulated time stands still while nobody runs. A robot's state
messages then start exactly with its demonstration and end with it, so recorders get no
idle lead-in or tail. Use it with /clock.

With `teleport_to_start` (default false), an arm that has not moved since the last reset is put at
the first state of the trajectory it receives (as corr_transfer.sim's execute and demonstrators do);
that hides a jump from the arm's position to the trajectory's start, which a real arm would make.

How the bridge models a joint_trajectory_controller (JTC). corr_transfer.data.jtc follows ros2_controllers'
Jazzy joint_trajectory_controller: Trajectory::sample and interpolate_between_points (src/trajectory.cpp:
linear between points with positions only, cubic with velocities, quintic with velocities and
accelerations; the approach to the first point from the state at arrival; the last point held) and
validate_trajectory_msg (src/joint_trajectory_controller.cpp: what it rejects, with Jazzy's default
allow_nonzero_velocity_at_trajectory_end: false). Every `controller_rate` tick the bridge samples the
reference at now and at now + one tick (JTC's command for its next update) and moves the simulated arm's
position targets linearly between the two over the tick.

Where it simplifies: a new trajectory starts from the controller's reference, as JTC does with
open_loop_control: true (Jazzy's default takes the measured state, which differs by the tracking error);
velocities and accelerations on every point or on none; no tolerances, goal handling,
FollowJointTrajectory action, angle wraparound or partial joint goals; the arm's tracking is PyBullet's
position control, not a ros2_control hardware interface. Tests: test/data/test_jtc.py (the sampling),
test/nodes/test_bridge_jtc.py (the reference over DDS).

The node class holds its world, state and clock; its parts are mixins in modules beside this one: its
simulated controllers (bridge_controllers), its base input (bridge_base_input), its services and
parameter changes (bridge_services) and its reports (bridge_reports).
"""

from __future__ import annotations

import math
import sys
import time
from typing import get_args

import numpy as np
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from std_srvs.srv import Trigger

from corr_transfer.data.states import quaternion_from_yaw, split_seconds
from corr_transfer.nodes.bridge_base_input import BridgeBaseInput
from corr_transfer.nodes.bridge_controllers import (
    CONTROL_MSGS_STATE,
    FALLBACK_STATE,
    BridgeControllers,
    ControllerGroup,
    controller_state_class,
)
from corr_transfer.nodes.bridge_reports import BridgeReports
from corr_transfer.nodes.bridge_services import BridgeServices
from corr_transfer.nodes.common import (
    RELIABLE,
    SERVICE_QOS,
    Diagnostics,
    Throttle,
    declare_parameters,
    message_class,
    run,
    wall_timer,
)
from corr_transfer.nodes.node_parameters import BaseInput, BridgeParameters
from corr_transfer.robots import PATH_TYPE, Robot

__all__ = [
    "BASE_INPUTS",
    "CONTROL_MSGS_STATE",
    "FALLBACK_STATE",
    "NAME",
    "BridgeNode",
    "ControllerGroup",
    "controller_state_class",
    "main",
]

BASE_INPUTS: tuple[str, ...] = get_args(BaseInput)

NAME = "bridge_node"


class BridgeNode(BridgeControllers, BridgeBaseInput, BridgeServices, BridgeReports, Node):
    """The node: its world, its state, made here, and the clock that steps the world and publishes the
    robots' states; the rest in its parts (the mixins, each in its own module)."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NAME, **kwargs)
        from corr_transfer.sim import experiments as sim

        self._sim = sim
        self.parameters = p = declare_parameters(self, BridgeParameters)
        name, robots, task = p.experiment.upper(), p.robots, p.task
        self.publish_rate = float(p.publish_rate)
        self.real_time_factor = float(p.real_time_factor)
        self.publish_clock = bool(p.publish_clock)
        if self.real_time_factor != 1.0 and not self.publish_clock:
            self.get_logger().warning(
                "real_time_factor is not 1 but /clock is not published: stamps (wall time) "
                "and simulated motion will disagree; set publish_clock:=true"
            )
        self.outcome_rate = float(p.outcome_rate)
        self.demo_robots = p.demo_robots
        self.teleport_to_start = p.teleport_to_start
        self.controller_rate = float(p.controller_rate)
        self.start_at_demo_pose = p.start_at_demo_pose
        self.pause_when_idle = p.pause_when_idle
        self.settle_time = float(p.settle_time)
        self.base_input = p.base_input
        if self.base_input not in BASE_INPUTS:
            raise ValueError(f"base_input must be one of {', '.join(BASE_INPUTS)}, got '{self.base_input}'")
        controllers_file = p.controllers_from
        diagnostics_period = float(p.diagnostics_period)
        if name not in sim.EXPERIMENTS:
            raise ValueError(f"unknown experiment '{name}' (choose from {', '.join(sim.EXPERIMENTS)})")
        self.experiment = sim.EXPERIMENTS[name]
        self.robot_set = self.experiment.robot_set()
        names = [n.strip() for n in robots.split(",") if n.strip()] or self.experiment.robot_names
        self.task = self._task(task)
        self.world = sim.SimWorld(self.experiment, self.task, names)
        self.robots: list[Robot] = [self.robot_set[n] for n in names]
        self._pose_arms()
        self._throttle = Throttle()
        self._clock_base = 0.0  # simulated seconds before the last reset: /clock never goes back
        self._pending: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}  # bases' paths not yet started
        # Each arm's simulated joint_trajectory_controller, ticking every _control_steps physics steps.
        self._groups = self._controller_groups(controllers_file)  # robot -> its controllers
        self._control_steps = max(1, round(1.0 / (self.controller_rate * sim.TIMESTEP)))
        self.control_period = self._control_steps * sim.TIMESTEP
        self._steps_to_control = self._control_steps
        state_type, self.controller_state_type = controller_state_class()
        # 120 messages a second per controller: a deeper history, so a subscriber busy for a moment loses none.
        state_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
        for group in (g for groups in self._groups.values() for g in groups):
            group.publisher = self.create_publisher(state_type, group.state_topic, state_qos)
        self._moved: set[str] = set()
        self._points: dict[str, list[np.ndarray]] = {n: [] for n in names}
        self._demo_ends: dict[str, float] = {}  # robot -> simulated time its demonstration ends
        self._sim_clock = 0.0  # simulated seconds since the last reset
        self._busy: dict[str, float] = {}  # pause_when_idle: robot -> simulated time until which it runs
        self._next_publish = 0.0
        self._state_pubs = {}
        self._counts = {"commands": 0, "ignored": 0, "cmd_vel": 0}
        self._error = ("", -1e9)
        self.cmd_vel_topics: dict[str, str] = {}
        for robot in self.robots:
            self._state_pubs[robot.name] = self.create_publisher(
                message_class(robot.state_type), robot.state_topic, RELIABLE
            )
            if robot.command_type == PATH_TYPE:  # a base drives its Path; an arm's controllers take theirs
                self.create_subscription(
                    message_class(robot.command_type),
                    robot.command_topic,
                    lambda msg, r=robot: self._on_command(r, msg),
                    RELIABLE,
                )
            for group in self._groups.get(robot.name, []):
                self.create_subscription(
                    message_class(robot.command_type),
                    group.topic,
                    lambda msg, r=robot, g=group: self._on_joint_trajectory(r, g, msg),
                    RELIABLE,
                )
            if robot.command_type == PATH_TYPE and self.base_input == "cmd_vel":
                from geometry_msgs.msg import TwistStamped

                topic = robot.cmd_vel_topic or f"/{robot.name}/cmd_vel"
                self.cmd_vel_topics[robot.name] = topic
                self.create_subscription(TwistStamped, topic, lambda msg, r=robot: self._on_cmd_vel(r, msg), RELIABLE)
        self._clock_pub = None
        if self.publish_clock:
            from rosgraph_msgs.msg import Clock

            from corr_transfer.nodes.common import LATCHED

            self._clock_msg = Clock
            self._clock_pub = self.create_publisher(Clock, "/clock", LATCHED)
        self._outcome_pub = self.create_publisher(String, "~/outcome", RELIABLE)
        self._events = self.create_publisher(String, "~/events", RELIABLE)
        from geometry_msgs.msg import PoseStamped

        self._pose_msg = PoseStamped
        self._cup_pubs = {
            r.name: self.create_publisher(PoseStamped, f"~/{r.name}/cup_pose", RELIABLE) for r in self.robots
        }
        self.create_service(Trigger, "~/reset_world", self._srv_reset, qos_profile=SERVICE_QOS)
        self.create_service(Trigger, "~/play_demo", self._srv_play_demo, qos_profile=SERVICE_QOS)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._anchor = (time.monotonic(), self._sim_clock)
        self._stats = {"ticks": 0, "behind": 0}
        # Wall timers: with use_sim_time the node's clock is the /clock this node itself publishes.
        wall_timer(self, 0.005, self._tick)
        if self.outcome_rate > 0:
            wall_timer(self, 1.0 / self.outcome_rate, self._publish_outcome)
        self._diag_anchor = (time.monotonic(), self._clock_base + self._sim_clock, 0, 0)
        self.diagnostics = Diagnostics(self, self._diagnostics, diagnostics_period) if diagnostics_period > 0 else None
        self.get_logger().info(
            f"ready: experiment {name}, task {self.task.label}, robots {', '.join(names)}; "
            f"states at {self.publish_rate:g} Hz, real-time factor {self.real_time_factor:g}; "
            f"arm controllers ({', '.join(g.name for gs in self._groups.values() for g in gs) or 'none'}) "
            f"at {1.0 / self.control_period:g} Hz publishing {self.controller_state_type}"
            + (", publishing /clock" if self.publish_clock else "")
            + (
                f"; bases driven by velocity commands on {', '.join(self.cmd_vel_topics.values())}"
                if self.cmd_vel_topics
                else ""
            )
        )

    def _task(self, label: str):
        if not label:
            return self.experiment.test_tasks()[0]
        return self.experiment.task(label)

    def _pose_arms(self) -> None:
        if not self.start_at_demo_pose:
            return
        for cell in self.world.cells.values():
            if hasattr(cell.robot, "reset_joints"):
                _, states = self.experiment.plan(cell, self.task)  # planning moves the arm; we set it after
                cell.robot.reset_joints(states[0, : len(cell.robot.spec.joints)])

    def now(self) -> float:
        """The bridge's clock in seconds: simulated time with /clock, else the node's (wall) clock."""
        if self.publish_clock:
            return self._clock_base + self._sim_clock
        return self.get_clock().now().nanoseconds * 1e-9

    def _stamp(self, msg_header) -> None:
        msg_header.stamp.sec, msg_header.stamp.nanosec = split_seconds(self.now())

    def _tick(self) -> None:
        """Step the world up to where the wall clock says it should be, publishing on the way."""
        if self._paused():
            self._anchor = (time.monotonic(), self._sim_clock)
            return
        wall0, sim0 = self._anchor
        dt = self._sim.TIMESTEP
        limit = int(0.1 / dt)  # at most 0.1 s of simulation per tick: stay responsive when behind
        if self.real_time_factor <= 0:  # as fast as the machine goes (needs /clock to make sense)
            steps = int(0.02 / dt)
        else:
            steps = int((sim0 + (time.monotonic() - wall0) * self.real_time_factor - self._sim_clock) / dt)
        if steps > limit:
            self._stats["behind"] += 1
            steps = limit
            self._anchor = (time.monotonic(), self._sim_clock + steps * dt)
            text = self._throttle(
                "behind",
                f"the simulation runs behind real-time factor {self.real_time_factor:g} (the machine is too slow)",
            )
            if text:
                self.get_logger().warning(text)
        self._stats["ticks"] += 1
        for _ in range(max(0, steps)):
            self._start_pending()
            if self._paused():
                break
            running = self._running()  # none while only a future start is pending: time still goes on
            for name in running:
                self.world.cells[name].step(1)  # each cell keeps its own time (SimWorld.set_command uses it)
            self._sim_clock += dt
            self._steps_to_control -= 1
            if self._steps_to_control <= 0:
                self._steps_to_control = self._control_steps
                self._control(running)
            if self._sim_clock + 1e-9 >= self._next_publish:
                self._publish_states(running)
                self._next_publish += 1.0 / self.publish_rate
            self._check_demo_ends()

    def _check_demo_ends(self) -> None:
        for name, end in list(self._demo_ends.items()):
            if self._sim_clock >= end - 1e-6:  # this robot's demonstration is over (a recorder may stop)
                del self._demo_ends[name]
                self._event("demo_finished", robot=name, all_finished=not self._demo_ends)

    def _paused(self) -> bool:
        return self.pause_when_idle and not self._pending and not self._running()

    def _running(self) -> list[str]:
        """The robots being simulated now: all of them, or with pause_when_idle those with work to do."""
        if not self.pause_when_idle:
            return list(self.world.cells)
        return [n for n in self.world.cells if self._sim_clock < self._busy.get(n, -math.inf) - 1e-6]

    def _publish_states(self, running: list[str]) -> None:
        if self._clock_pub is not None:
            msg = self._clock_msg()
            msg.clock.sec, msg.clock.nanosec = split_seconds(self.now())
            self._clock_pub.publish(msg)
        for robot in self.robots:
            if robot.name not in running:  # paused: a frozen robot says nothing
                continue
            if robot.command_type == PATH_TYPE:  # a simulated base
                x, y, yaw = self.world.odometry(robot.name)
                msg = message_class(robot.state_type)()
                self._stamp(msg.header)
                msg.header.frame_id = robot.frame_id
                msg.child_frame_id = "base_link"
                msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
                o = msg.pose.pose.orientation
                o.x, o.y, o.z, o.w = quaternion_from_yaw(float(yaw))
            else:
                names, positions = self.world.joint_state(robot.name)
                msg = message_class(robot.state_type)()
                self._stamp(msg.header)
                msg.name = list(names)
                msg.position = [float(v) for v in positions]
            self._state_pubs[robot.name].publish(msg)
            points = self._points[robot.name]
            if len(points) < 20000:  # the executed path, for experiment A's path score
                points.append(self.experiment.task_point(self.world.cells[robot.name]))

    def close(self) -> None:
        ticks = max(1, self._stats["ticks"])
        self.get_logger().info(
            f"simulated {self._clock_base + self._sim_clock:.1f} s; behind real time in "
            f"{100.0 * self._stats['behind'] / ticks:.1f} % of ticks"
        )
        self.world.close()


def main(args: list[str] | None = None) -> int:
    return run(BridgeNode, args)


if __name__ == "__main__":
    sys.exit(main())
