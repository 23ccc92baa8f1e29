"""transfer_node's base drivers: one path tracker (corr_transfer.data.tracking) per target base with a
cmd_vel_topic, the control tick that turns its published Path and odometry into TwistStamped commands,
and stopping the bases (zero commands) when the node stops driving them.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping

from corr_transfer.data.tracking import DONE, PathTracker, TrackerLimits, TrackerSettings
from corr_transfer.nodes.observation_streams import TargetState
from corr_transfer.robots import Robot, RobotSet


def tracker_settings(lookahead_time: float, goal_tolerance: float) -> TrackerSettings:
    return dataclasses.replace(
        TrackerSettings(), lookahead_time=float(lookahead_time), goal_tolerance=float(goal_tolerance)
    )


class BaseTrackers:
    """The trackers of the bases a node drives. `publisher(robot)` gives a base's cmd_vel publisher (or
    None); `node` is used for its logger and clock only; `on_error(text)` is told when a base is stopped
    for lack of odometry."""

    def __init__(self, node, publisher: Callable[[Robot], object], on_error: Callable[[str], None]) -> None:
        self._node = node
        self._publisher = publisher
        self._on_error = on_error
        self.trackers: dict[str, PathTracker] = {}
        self.notes: dict[str, str] = {}

    def setup(self, targets: list[Robot], settings: TrackerSettings) -> None:
        """A tracker per base target with a cmd_vel_topic (one whose limits did not change is kept)."""
        trackers = {}
        for robot in targets:
            if robot.kind_spec.tracks_cmd_vel(robot):
                old = self.trackers.get(robot.name)
                trackers[robot.name] = (
                    old
                    if old is not None and old.limits == TrackerLimits.of(robot)
                    else PathTracker(TrackerLimits.of(robot), settings)
                )
        self.trackers = trackers

    def set_settings(self, settings: TrackerSettings) -> None:
        for tracker in self.trackers.values():
            tracker.settings = settings

    def follow(self, robot: Robot, trajectory, start_seconds: float) -> str | None:
        """Track a base's new trajectory; where its commands go, or None when it has no tracker."""
        tracker = self.trackers.get(robot.name)
        if tracker is None:
            return None
        tracker.set_path(trajectory.times, trajectory.mean, start_seconds)
        self.notes.pop(robot.name, None)
        return f"{robot.cmd_vel_topic} (tracking)"

    def tick(self, now: float, robot_set: RobotSet, current: Mapping[str, TargetState], odom_timeout: float) -> None:
        """One velocity command per tracked base, from its latest odometry."""
        for name, tracker in self.trackers.items():
            if not (tracker.active or tracker.moving):
                continue
            robot = robot_set[name]
            entry = current.get(name)
            ended = None
            if entry is None or (odom_timeout > 0 and time.monotonic() - entry.received > odom_timeout):
                tracker.stop()
                note = f"stopped: no odometry on {robot.state_topic} for {odom_timeout:g} s"
                self.notes[name] = note
                self._on_error(f"'{name}' {note}")
                self._node.get_logger().error(f"'{name}' {note}")
                v = w = 0.0
            else:
                was = tracker.status
                v, w = tracker.update(now, entry.state)
                if tracker.status != was and not tracker.active:
                    end = tracker.end_pose
                    miss = math.hypot(entry.state[0] - end[0], entry.state[1] - end[1])
                    ended = f"{tracker.status}: {miss:.3f} m from the path's end"
                    self.notes[name] = ended
            self._publisher(robot).publish(self._twist(v, w, robot.base_frame))
            if ended is not None:  # logged once its command is out: a reader of the log sees that command
                # One call line per severity: rclpy refuses a call site that changes severity.
                if tracker.status == DONE:
                    self._node.get_logger().info(f"'{name}' {ended}")
                else:
                    self._node.get_logger().warning(f"'{name}' {ended}")

    def stop(self, why: str, robot_set: RobotSet | None, force: bool = False) -> None:
        """Stop every base that moves or follows a path (`force`: every base) with a zero command."""
        for name, tracker in self.trackers.items():
            if not (tracker.active or tracker.moving or force):
                continue
            tracker.stop()
            pub = self._publisher(robot_set[name]) if robot_set else None
            if pub is not None:
                pub.publish(self._twist(0.0, 0.0, robot_set[name].base_frame))
            self.notes[name] = f"stopped ({why})"

    def _twist(self, v: float, w: float, frame: str):
        from geometry_msgs.msg import TwistStamped

        msg = TwistStamped()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.header.frame_id = frame  # the robot set's base_frame
        msg.twist.linear.x, msg.twist.angular.z = float(v), float(w)
        return msg
