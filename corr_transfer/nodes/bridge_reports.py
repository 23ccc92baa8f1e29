"""What bridge_node reports: ~/events, ~/outcome (each robot's task score, by the simulation's own
scoring) with the cups' poses, /diagnostics and the last error.

A part of BridgeNode (a mixin: its methods use the node's state, made in BridgeNode.__init__).
"""

from __future__ import annotations

import json
import time

import numpy as np
from std_msgs.msg import String

from corr_transfer.data.states import quaternion_from_yaw
from corr_transfer.nodes.common import DIAG_OK, DIAG_WARN


class BridgeReports:
    """BridgeNode's events, outcome and diagnostics."""

    def _event(self, event: str, **fields) -> None:
        record = {"event": event, "task": self.task.label, "time": round(self.now(), 6), **fields}
        self._events.publish(String(data=json.dumps(record)))

    def outcome(self) -> dict:
        """Each robot's task score now, by the simulation's own scoring."""
        from corr_transfer.sim.scoring import Outcome

        robots = {}
        for name, cell in self.world.cells.items():
            outcome = Outcome(task=self.task.label, robot=name, duration=self._sim_clock, cpu_seconds=0.0)
            points = self._points[name] or [self.experiment.task_point(cell)]
            self.experiment.score(cell, self.task, outcome, points)
            entry = {
                k: (float(v) if isinstance(v, (float, np.floating)) else v)
                for k, v in outcome.summary().items()
                if k not in ("task", "robot")
            }
            entry["success"] = bool(outcome.success())
            if outcome.cup_final_xy is not None:
                entry["cup_xy"] = [float(v) for v in outcome.cup_final_xy]
                entry["goal_xy"] = [float(v) for v in outcome.goal_xy]
            robots[name] = entry
        return {"task": self.task.label, "time": round(self.now(), 6), "robots": robots}

    def _publish_outcome(self) -> None:
        try:
            record = self.outcome()
        except Exception as exc:
            text = self._throttle("outcome", f"cannot score the task: {exc!r}")
            if text:
                self.get_logger().warning(text)
            return
        self._outcome_pub.publish(String(data=json.dumps(record)))
        for name, cell in self.world.cells.items():
            pose = cell.cup_pose()
            if pose is None:
                continue
            msg = self._pose_msg()
            self._stamp(msg.header)
            msg.header.frame_id = "world"
            msg.pose.position.x, msg.pose.position.y = float(pose[0]), float(pose[1])
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = quaternion_from_yaw(float(pose[2]))
            self._cup_pubs[name].publish(msg)

    @property
    def _last_error(self) -> str:
        return self._error[0]

    @_last_error.setter
    def _last_error(self, text: str) -> None:
        self._error = (text, time.monotonic())

    @property
    def _last_error_time(self) -> float:
        return self._error[1]

    def _diagnostics(self) -> list:
        wall0, sim0, ticks0, behind0 = self._diag_anchor
        wall, sim = time.monotonic(), self._clock_base + self._sim_clock
        ticks, behind = self._stats["ticks"] - ticks0, self._stats["behind"] - behind0
        self._diag_anchor = (wall, sim, self._stats["ticks"], self._stats["behind"])
        rate = (sim - sim0) / (wall - wall0) if wall > wall0 else 0.0
        running = self._running()
        level, message = DIAG_OK, f"simulating {', '.join(running) or 'nothing (paused)'}"
        if ticks and behind / ticks > 0.5 and self.real_time_factor > 0:
            level, message = (
                DIAG_WARN,
                f"behind real-time factor {self.real_time_factor:g} in {behind} of {ticks} ticks",
            )
        if self._last_error and time.monotonic() - self._last_error_time < 30.0:  # a recent error: say so
            level, message = DIAG_WARN, f"{message}; {self._last_error}"
        values = {
            "experiment": self.experiment.name,
            "task": self.task.label,
            "simulated time (s)": sim,
            "real-time factor set": self.real_time_factor,
            "real-time factor reached": rate,
            "ticks behind": f"{behind} of {ticks}",
            "robots running": ", ".join(running),
            "trajectories pending": len(self._pending),
            "commands taken": self._counts["commands"],
            "velocity commands taken": self._counts["cmd_vel"],
            "commands ignored": self._counts["ignored"],
            "base input": self.base_input,
            "last error": self._last_error or "none",
        }
        return [("simulation", level, message, values)]
