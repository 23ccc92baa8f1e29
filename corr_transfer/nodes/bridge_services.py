"""bridge_node's services (~/reset_world, ~/play_demo) and its parameter changes (validated as a whole
first: a call that fails changes nothing).

A part of BridgeNode (a mixin: its methods use the node's state, made in BridgeNode.__init__).
"""

from __future__ import annotations

import math
import time

from rcl_interfaces.msg import SetParametersResult

from corr_transfer.nodes.common import log_response, refusal


class BridgeServices:
    """BridgeNode's service callbacks and set-parameters callback."""

    def _srv_reset(self, request, response):
        try:
            self._clock_base += self._sim_clock
            self._sim_clock = 0.0
            self.world.reset(self.task)
            self._pose_arms()
            self._pending.clear()
            for robot in self._groups:  # the simulation's own control holds the reset pose
                self._release(robot)
            self._moved.clear()
            self._points = {n: [] for n in self._points}
            self._demo_ends.clear()
            self._busy.clear()
            self._next_publish = 0.0
            self._anchor = (time.monotonic(), self._sim_clock)
            response.success, response.message = True, f"world reset for task {self.task.label}"
            self._event("reset")
            # Where the reset put every robot, even while paused (a real robot always says where it is).
            self._publish_states([r.name for r in self.robots])
            self._points = {n: [] for n in self._points}
        except Exception as exc:
            response.success, response.message = False, f"reset failed: {exc!r}"
            self._last_error = response.message
        log_response(self, "~/reset_world", response)
        return response

    def _srv_play_demo(self, request, response):
        names = [n.strip() for n in self.demo_robots.split(",") if n.strip()] or list(self.world.cells)
        unknown = [n for n in names if n not in self.world.cells]
        if unknown:
            response.success, response.message = False, f"not simulated here: {', '.join(unknown)}"
            log_response(self, "~/play_demo", response)
            return response
        try:
            durations = {}
            for name in names:
                cell = self.world.cells[name]
                times, states = self.experiment.plan(cell, self.task)  # the scripted demonstrator's reference
                if hasattr(cell.robot, "reset_joints"):  # planning moved the arm; start where the demo starts
                    cell.robot.reset_joints(states[0, : len(cell.robot.spec.joints)])
                self.world.set_command(name, times, states)
                self._release(name)  # the demonstrator drives it, not its controllers
                self._moved.add(name)
                self._points[name] = []
                durations[name] = float(times[-1] - times[0])
            self._demo_ends = {n: self._sim_clock + d for n, d in durations.items()}
            # Exactly the demonstration: a recorder stopped afterwards gets no idle tail.
            for n, end in self._demo_ends.items():
                self._busy[n] = max(self._busy.get(n, -math.inf), end)
            self._anchor = (time.monotonic(), self._sim_clock)  # planning took wall time: do not rush after
            self._event("demo_started", robots=names, durations=durations)
            response.success = True
            response.message = f"playing the demonstration of {self.task.label} on " + ", ".join(
                f"{n} ({d:.2f} s)" for n, d in durations.items()
            )
        except Exception as exc:
            response.success, response.message = False, f"cannot play the demonstration: {exc!r}"
            self._last_error = response.message
        log_response(self, "~/play_demo", response)
        return response

    def _on_set_parameters(self, params) -> SetParametersResult:
        # Validated as a whole first: a call that fails changes nothing.
        why, checked = refusal(self.parameters, params)
        if why is not None:
            return SetParametersResult(successful=False, reason=why)
        task = None
        for p in params:
            if p.name == "task":
                try:
                    task = self._task(str(p.value))
                except KeyError as exc:
                    return SetParametersResult(successful=False, reason=str(exc).strip('"'))
        self.parameters = checked
        for p in params:
            if p.name == "task":
                self.task = task
                self.get_logger().info(f"task = {self.task.label} (call ~/reset_world to start it)")
            elif p.name == "real_time_factor":
                factor = float(p.value)
                self.real_time_factor = factor
                self._anchor = (time.monotonic(), self._sim_clock)  # the new pace starts now, without a catch-up
                self.get_logger().info(f"real_time_factor = {factor:g}")
            elif p.name == "demo_robots":
                self.demo_robots = str(p.value)
            elif p.name == "settle_time":
                self.settle_time = float(p.value)
            elif p.name == "teleport_to_start":
                self.teleport_to_start = bool(p.value)
        return SetParametersResult(successful=True)
