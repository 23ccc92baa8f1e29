"""bridge_node's base input: a base's Path on its command_topic (run on the bridge's clock from its start
stamp: a start in the future waits, one in the past starts part-way through, one that has already ended
is ignored) or, with `base_input: cmd_vel`, its TwistStamped velocity commands.

A part of BridgeNode (a mixin: its methods use the node's state, made in BridgeNode.__init__).
"""

from __future__ import annotations

import math

import numpy as np

from corr_transfer.data.states import stamp_seconds
from corr_transfer.data.trajectory import command_to_arrays
from corr_transfer.robots import Robot


class BridgeBaseInput:
    """BridgeNode's base commands: Paths and velocity commands."""

    def _on_command(self, robot: Robot, msg) -> None:
        """A base's Path."""
        try:
            times, states = command_to_arrays(robot, msg)
            if len(times) == 0:
                raise ValueError("no points")
            if not (np.all(np.isfinite(times)) and np.all(np.isfinite(states))):
                raise ValueError("non-finite times or values")
            if len(times) > 1 and np.any(np.diff(times) <= 0):
                raise ValueError("times must strictly increase")
            start = stamp_seconds(msg.poses[0].header.stamp) or stamp_seconds(msg.header.stamp)
        except (ValueError, IndexError, AttributeError) as exc:
            self._counts["ignored"] += 1
            self._last_error = f"ignored a malformed command for '{robot.name}' on {robot.command_topic}: {exc}"
            text = self._throttle(f"bad-{robot.name}", self._last_error)
            if text:
                self.get_logger().warning(text)
            return
        start = start if start > 0 else self.now()
        ended = self.now() - (start + float(times[-1] - times[0]))
        if ended > 0:  # like a trajectory controller: a goal that is over is not executed (no jump to its end)
            self._counts["ignored"] += 1
            text = self._throttle(
                f"stale-{robot.name}",
                f"ignored a trajectory for '{robot.name}' on "
                f"{robot.command_topic} that ended {ended:.3f} s ago "
                f"(start {start:.3f} s, clock {self.now():.3f} s)",
            )
            if text:
                self.get_logger().warning(text)
            return
        self._counts["commands"] += 1
        if robot.name in self.cmd_vel_topics:
            # Driven by cmd_vel: the plan is not executed, but while it runs the base has work to do.
            end = self._sim_clock + max(0.0, start - self.now()) + float(times[-1] - times[0]) + self.settle_time
            self._busy[robot.name] = max(self._busy.get(robot.name, -math.inf), end)
            text = self._throttle(
                f"cmd-{robot.name}",
                f"'{robot.name}': a plan of {len(times)} poses over "
                f"{times[-1] - times[0]:.2f} s (driven by "
                f"{self.cmd_vel_topics[robot.name]}, not by the plan)",
            )
            if text:
                self.get_logger().info(text)
            return
        self._pending[robot.name] = (start, times - times[0], states)
        self._start_pending()
        text = self._throttle(
            f"cmd-{robot.name}",
            f"'{robot.name}': {len(times)} points over {times[-1] - times[0]:.2f} s from {start:.3f} s",
        )
        if text:
            self.get_logger().info(text)

    def _on_cmd_vel(self, robot: Robot, msg) -> None:
        try:
            v, w = float(msg.twist.linear.x), float(msg.twist.angular.z)
            if not (math.isfinite(v) and math.isfinite(w)):
                raise ValueError(f"non-finite velocity ({v}, {w})")
        except (ValueError, AttributeError, TypeError) as exc:
            self._counts["ignored"] += 1
            self._last_error = f"ignored a bad velocity command for '{robot.name}': {exc}"
            text = self._throttle(f"bad-vel-{robot.name}", self._last_error)
            if text:
                self.get_logger().warning(text)
            return
        cell = self.world.cells.get(robot.name)
        if cell is None or not hasattr(cell.robot, "set_velocity"):
            return
        cell.robot.set_velocity(v, w, cell.time)
        self._counts["cmd_vel"] += 1
        self._moved.add(robot.name)
        # Simulated while commands come (and a moment after: the driver's timeout, then at rest).
        self._busy[robot.name] = max(self._busy.get(robot.name, -math.inf), self._sim_clock + 0.5 + self.settle_time)

    def _start_pending(self) -> None:
        """Start every received path whose start time has come, part-way if it is late."""
        if not self._pending:
            return
        now = self.now()
        for name, (start, times, states) in list(self._pending.items()):
            late = now - start
            if late < 0:
                continue
            del self._pending[name]
            if late > 0 and len(times) > 1:
                reference = self._sim_reference(times, states)
                keep = times > late
                if keep.any():
                    times = np.concatenate([[0.0], times[keep] - late])
                    states = np.vstack([reference.at(late), states[keep]])
                else:
                    times, states = np.zeros(1), states[-1:]
            try:
                self.world.set_command(name, times, states)
            except ValueError as exc:
                self.get_logger().error(f"'{name}' cannot execute the trajectory: {exc}")
                continue
            self._moved.add(name)
            self._points[name] = []
            end = self._sim_clock + float(times[-1]) + self.settle_time
            self._busy[name] = max(self._busy.get(name, -math.inf), end)
            self._event(
                "command", robot=name, points=len(times), start=now - late, end=now + float(times[-1]), late=late
            )

    @staticmethod
    def _sim_reference(times, states):
        from corr_transfer.sim.core import TimedReference

        return TimedReference(times, states)
