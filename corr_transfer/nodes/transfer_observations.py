"""transfer_node's observations: each source's state messages checked and held (observation_streams),
each target's current state, a reset or a clock jump that forgets them, and online mode's tick, which
conditions on them as they come.

A part of TransferNode (a mixin: its methods use the node's state, made in TransferNode.__init__).
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.clock import TimeJump

from corr_transfer.data.states import StateError, state_from_message, unwrap_angles
from corr_transfer.nodes.observation_streams import SourceStream, TargetState, stamp_problem
from corr_transfer.robots import Robot


class TransferObservations:
    """TransferNode's source and target state callbacks, its resets and its online tick."""

    def _reset(self) -> int:
        count = sum(stream.clear() for stream in self._streams.values())
        self._online_origin = None
        self._counts.reset_skips()
        self._dirty = False
        return count

    def _on_clock_jump(self, jump: TimeJump) -> None:
        count = self._reset()
        self._current.clear()  # the old world's states and times mean nothing now
        self._sent = {}
        self._bases.stop("the clock jumped back", self.robot_set)
        self.get_logger().warning(
            f"the clock jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s (simulation "
            f"restarted?): forgot {count} observation(s); the next one is phase 0"
        )

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_state(self, stream: SourceStream, msg) -> None:
        model, robot = self.model, stream.robot
        if model is None or self.lifecycle != "active" or self._streams.get(robot.name) is not stream:
            return
        try:
            stamp, state = state_from_message(robot, msg)
        except StateError as exc:
            self._skip(f"bad: {exc.kind}", f"skipped a message on {robot.state_topic}: {exc}")
            return
        except Exception as exc:  # anything else a malformed message can cause
            self._skip("bad", f"skipped an unreadable message on {robot.state_topic}: {exc!r}")
            return
        now = self._now()
        if stamp <= 0.0:  # unset header: the receive time is the best we have
            stamp = now
        problem = stamp_problem(stream, stamp, now, self.max_stamp_age, self.max_stamp_lead)
        if problem is not None:
            self._skip(*problem)
            return
        if stream.t0 is None:
            stream.t0 = stamp
            self.get_logger().info(f"first observation of '{robot.name}' at {stamp:.3f} s: phase 0")
        elapsed = stamp - stream.t0
        if float(model.phase_of(robot.name, elapsed)) > self.max_phase:
            if not stream.past_end_warned:
                self.get_logger().warning(
                    f"'{robot.name}' has run {elapsed:.2f} s, past phase {self.max_phase} of its demonstrated "
                    f"{model.durations[robot.name]:.2f} s: skipping later observations until ~/reset"
                )
                stream.past_end_warned = True
            self._counts.skipped += 1
            return
        if robot.kind_spec.angle_dimensions(robot) and len(stream.buffer):  # keep a yaw continuous across +-pi
            state = unwrap_angles(robot, np.stack([stream.buffer.last_state(), state]))[1]
        stream.last_stamp = stamp
        stream.buffer.append(elapsed, state)
        self._dirty = True
        self._counts.received += 1
        # Receive lag (the clock when the message was taken minus its stamp): meaningful when both use one clock.
        self._counts.lags.append(now - stamp)

    def _on_target_state(self, robot: Robot, msg) -> None:
        try:
            stamp, state = state_from_message(robot, msg)
        except Exception as exc:  # StateError, or anything a malformed message causes: skip it
            if robot.joint_state_topic and isinstance(exc, StateError) and exc.kind == "missing joints":
                return  # a shared topic carries other robots' joints too
            text = self._throttle(
                f"target-{robot.name}",
                f"skipped a message on {robot.current_state_topic} (current state of '{robot.name}'): {exc}",
            )
            if text:
                self.get_logger().warning(text)
            return
        frame = robot.kind_spec.state_frame(robot, msg)
        self._current[robot.name] = TargetState(stamp if stamp > 0 else self._now(), state, time.monotonic(), frame)

    def _skip(self, key: str, text: str) -> None:
        self._counts.skip(text)
        text = self._throttle(key, text)
        if text:
            self.get_logger().warning(text)

    def _set_error(self, text: str) -> None:
        self._counts.set_error(text)

    def _online_tick(self) -> None:
        if not (self.online and self._dirty) or self._held() < max(1, self.min_observations):
            return
        if self.online_min_phase > 0 and self.model is not None:  # the furthest source's phase
            reached = [
                float(self.model.phase_of(n, s.last_stamp - s.t0)) for n, s in self._streams.items() if s.t0 is not None
            ]
            if max(reached, default=0.0) < self.online_min_phase:
                return
        try:
            ok, text = self.condition(online=True)
        except Exception as exc:
            ok, text = False, f"internal error while conditioning: {exc!r}"
            self._set_error(text)
        if ok:
            text = self._throttle("online", f"online: {text}")
            if text:
                self.get_logger().info(text)
        else:
            self._dirty = False
            text = self._throttle("online-fail", f"online: {text}")
            if text:
                self.get_logger().warning(text)
