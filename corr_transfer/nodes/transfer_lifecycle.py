"""transfer_node's lifecycle transitions (rclpy.lifecycle, as nav2's nodes): `configure` loads and
checks the model, `activate` subscribes and starts the online and control timers; `deactivate`,
`shutdown` and `error` stop what the node drives (a hold for every arm it sent a trajectory to, a zero
command for every base, the controllers' goals still executing cancelled) and `cleanup` unloads.

A part of TransferNode (a mixin: its methods use the node's state, made in TransferNode.__init__).
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn

from corr_transfer.data.jtc import ActiveTrajectory, ReceivedTrajectory
from corr_transfer.nodes.output_messages import HOLD_TIME
from corr_transfer.robots import JOINT_TRAJECTORY_TYPE

CANCEL_WAIT = 1.0  # s a shutting-down node waits for its controllers to confirm a cancel


class TransferLifecycle:
    """TransferNode's lifecycle callbacks and what stopping and unloading take."""

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            model, path, source, robots_file, robots, sources, weights = self._prepare(
                self.model_path, self.source, self.robots, force=True
            )
        except ValueError as exc:
            self.model_error = f"configure failed: {exc}"
            self._set_error(self.model_error)
            self.get_logger().error(self.model_error)
            return TransitionCallbackReturn.FAILURE
        unusable = (
            "no model: set the 'model' parameter to a model file"
            + (f" (or wait for one on {self.model_topic})" if self.model_topic else "")
            if model is None
            else ""
        )
        if model is not None and not self._source_names(source, sources):
            unusable = f"no source: set the 'source' parameter to one of {', '.join(model.robots.names)}"
        if unusable:  # as nav2 does: a node that could not transfer anything does not configure
            self.model_error = f"configure failed: {unusable}"
            self._set_error(self.model_error)
            self.get_logger().error(self.model_error)
            return TransitionCallbackReturn.FAILURE
        self.lifecycle = "inactive"
        self._apply(model, path, source, robots_file, robots, sources, weights)
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.lifecycle = "active"
        self._sent = {}  # while inactive someone else may have moved the robots: start from their states
        self._setup_inputs(resubscribe=True)
        self._lifecycle_timers = [
            self.create_timer(1.0 / max(self.online_rate, 1e-3), self._online_tick),
            self.create_timer(1.0 / max(self.control_rate, 1e-3), self._control_tick),
        ]
        self.get_logger().info("active: subscribing and publishing")
        return super().on_activate(state)  # enables the lifecycle publishers

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_output("deactivated")  # the holds go out before the publishers are disabled
        self.lifecycle = "inactive"
        self.get_logger().info("inactive: no subscriptions, no output")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._unload("cleaned up")
        self.get_logger().info("unconfigured: model unloaded")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.lifecycle == "active":
            self._stop_output("shutting down")
        self._unload("shutting down")
        self.lifecycle = "finalized"
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error(f"lifecycle error in state {state.label}: unloading")
        try:
            self._stop_output("error")
            self._unload("error")
        except Exception as exc:
            self.get_logger().error(f"while recovering: {exc!r}")
        return TransitionCallbackReturn.SUCCESS

    def _stop_output(self, why: str) -> list:
        """No subscriptions, timers or trajectories any more; every base this node drives stopped, every
        controller goal still executing cancelled (returns the cancel futures)."""
        self._send_holds(why)
        self.lifecycle = "inactive"
        for timer in self._lifecycle_timers:
            self.destroy_timer(timer)
        self._lifecycle_timers = []
        self._bases.stop(why, self.robot_set, force=True)
        cancels = self._outputs.cancel_goals(why)
        self._teardown_inputs()
        self._sent = {}
        return cancels

    def _send_holds(self, why: str) -> list[str]:
        """Stop every arm this node sent a trajectory to: a one-point trajectory, at rest HOLD_TIME after
        receipt, where its reference would come to rest decelerating evenly from where it is now (as
        `data/jtc.py` samples the last trajectory). Returns what was sent, for the log and the response."""
        if self.robot_set is None:
            return []
        now, said = self._now(), []
        for name, sent in list(self._sent.items()):
            if name not in self.robot_set or self.robot_set[name].command_type != JOINT_TRAJECTORY_TYPE:
                continue
            robot = self.robot_set[name]
            pos, vel, acc = sent.sample(now)
            stop = pos + 0.5 * HOLD_TIME * vel
            where = self._outputs.hold(robot, stop)
            if not where:
                continue
            zero = np.zeros_like(stop)
            received = ReceivedTrajectory(0.0, np.array([HOLD_TIME]), stop[None, :], zero[None, :], zero[None, :])
            self._sent[name] = ActiveTrajectory(received, now, (pos, vel, acc))
            self._last_outputs[name] = f"held ({why}) on {', '.join(where)}"
            said.append(f"{name} held on {', '.join(where)}")
        if said:
            self.get_logger().info(f"{why}: {'; '.join(said)}")
        return said

    def _unload(self, why: str) -> None:
        self._teardown_inputs()
        self._outputs.cancel_goals(why)
        self._outputs.destroy()
        self._bases.trackers.clear()
        self.model, self.robot_set = None, None
        self.model_error = "not configured"
        self.lifecycle = "unconfigured"
        self._sent = {}
        self._reset()

    def close(self) -> None:
        """On shutdown (common.run): stop any base this node drives and cancel the goals still executing,
        waiting a moment for the controllers to confirm."""
        if self.lifecycle != "active":
            return
        self._send_holds("shutting down")
        self._bases.stop("shutting down", self.robot_set, force=True)
        cancels = self._outputs.cancel_goals("shutting down")
        if cancels:
            from rclpy.executors import SingleThreadedExecutor

            executor = SingleThreadedExecutor(context=self.context)
            executor.add_node(self)
            deadline = time.monotonic() + CANCEL_WAIT
            while not all(f.done() for f in cancels) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            executor.remove_node(self)
