"""A path tracker for differential-drive bases: a timed path plus odometry -> (v, w) commands.

Real bases take velocity commands (geometry_msgs/TwistStamped on cmd_vel), not the timed
nav_msgs/Path the model generates. This turns one into the other, the way a local planner
does, within the base's speed, acceleration and yaw-rate limits:

- pure pursuit on a time-indexed path: the carrot is the path's pose `lookahead_time`
  seconds ahead of the present reference (at least `min_lookahead` metres from the base),
  and the base turns along the arc through it (curvature 2 y / L^2 in its own frame);
- its speed is the path's own speed at the present time plus a correction on the
  along-track error (`along_gain`), so it keeps to the schedule the arm's trajectory
  shares; it drives backwards where the path does (motion opposite to the path's yaw);
- where the path stands still but turns (or at its end) it turns on the spot to the path's yaw;
- after the end it closes on the last pose (`goal_tolerance`, `yaw_tolerance`) and stops,
  or gives up `settle_timeout` seconds after the end;
- a speed or yaw rate over its limit is scaled down with the other, keeping the curvature;
  then each changes by at most its acceleration limit times the time since the last command.

Pure numpy, no ROS: transfer_node runs it on a timer; tests run it against a simulated base.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from corr_transfer.robots import Robot

if TYPE_CHECKING:
    from collections.abc import Sequence

IDLE, WAITING, TRACKING, SETTLING, DONE, TIMED_OUT = "idle", "waiting", "tracking", "settling", "done", "timed out"


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class TrackerLimits:
    linear_speed: float = 0.5  # m/s
    angular_speed: float = 1.0  # rad/s
    linear_accel: float = 1.0  # m/s^2
    angular_accel: float = 2.0  # rad/s^2

    @classmethod
    def of(cls, robot: Robot) -> TrackerLimits:
        """The robot set's velocity_limits / acceleration_limits (linear, angular); defaults where absent."""
        d = cls()
        v, a = robot.velocity_limits, robot.acceleration_limits
        return cls(
            v.get("linear", d.linear_speed),
            v.get("angular", d.angular_speed),
            a.get("linear", d.linear_accel),
            a.get("angular", d.angular_accel),
        )


@dataclass(frozen=True)
class TrackerSettings:
    lookahead_time: float = 0.8  # s ahead of the present reference
    min_lookahead: float = 0.25  # m
    along_gain: float = 1.0  # 1/s: speed added per metre behind the reference
    yaw_gain: float = 2.0  # 1/s: turn rate per radian of heading error (turning on the spot)
    goal_tolerance: float = 0.03  # m
    yaw_tolerance: float = 0.05  # rad
    settle_timeout: float = 5.0  # s after the path's end


class PathTracker:
    """Follows one timed path at a time; `update(now, pose)` gives the next (v, w)."""

    def __init__(self, limits: TrackerLimits = TrackerLimits(), settings: TrackerSettings = TrackerSettings()):
        self.limits = limits
        self.settings = settings
        self.status = IDLE
        self.v = 0.0
        self.w = 0.0
        self._times = np.zeros(0)
        self._states = np.zeros((0, 3))
        self._start = 0.0
        self._last: float | None = None
        self._at_goal = False

    # ------------------------------------------------------------------ the path

    def set_path(self, times: np.ndarray, states: np.ndarray, start: float) -> None:
        """Follow (times from its start, (x, y, yaw) per time) starting at clock time `start`.

        The current speeds are kept, so a replanned path continues smoothly.
        """
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        states = np.array(states, dtype=np.float64).reshape(len(times), 3)
        if len(times) < 1 or not (np.all(np.isfinite(times)) and np.all(np.isfinite(states))):
            raise ValueError("a path needs at least one finite pose")
        if len(times) > 1 and np.any(np.diff(times) <= 0):
            raise ValueError("path times must strictly increase")
        states[:, 2] = np.unwrap(states[:, 2])
        self._times, self._states, self._start = times - times[0], states, float(start)
        self.status, self._at_goal = WAITING, False

    def stop(self) -> None:
        """Forget the path; the next commands are zero."""
        self.status = IDLE
        self.v = self.w = 0.0
        self._last = None

    @property
    def active(self) -> bool:
        return self.status in (WAITING, TRACKING, SETTLING)

    @property
    def end_pose(self) -> np.ndarray | None:
        return self._states[-1].copy() if len(self._states) else None

    def reference(self, t: float) -> np.ndarray:
        """The path's pose at t seconds from its start (held at both ends)."""
        times = self._times
        if len(times) == 1:
            return self._states[0].copy()
        return np.array([np.interp(t, times, self._states[:, k]) for k in range(3)])

    # ------------------------------------------------------------------ control

    def update(self, now: float, pose: Sequence[float] | np.ndarray) -> tuple[float, float]:
        """The command (v m/s, w rad/s) for the base at `pose` (x, y, yaw) at clock time `now`."""
        x, y, th = (float(p) for p in pose)
        dt = 0.05 if self._last is None else min(max(now - self._last, 0.0), 0.5)
        self._last = now
        if not self.active:
            return self._limit(0.0, 0.0, dt)
        s = self.settings
        t = now - self._start
        end = float(self._times[-1])
        if t < 0.0:
            self.status = WAITING
            v, w = 0.0, 0.0
        elif t <= end:
            self.status = TRACKING
            v, w = self._pursue(t, x, y, th)
        else:
            self.status = SETTLING
            v, w = self._settle(x, y, th)
            if self.status != DONE and t > end + s.settle_timeout:
                self.status, v, w = TIMED_OUT, 0.0, 0.0
        # Done or given up: the commands still ramp down to zero within the acceleration limits
        # (`moving` says when they have).
        return self._limit(v, w, dt)

    @property
    def moving(self) -> bool:
        """Whether the last command was not zero (keep sending commands until it is)."""
        return self.v != 0.0 or self.w != 0.0

    def _pursue(self, t: float, x: float, y: float, th: float) -> tuple[float, float]:
        s = self.settings
        end = float(self._times[-1])
        ref = self.reference(t)
        h = 0.05
        lo, hi = max(t - h, 0.0), min(t + h, end)
        rate = (self.reference(hi) - self.reference(lo)) / (hi - lo) if hi > lo else np.zeros(3)
        speed = math.hypot(rate[0], rate[1])
        # Forward where the path moves along its yaw, backward where it moves against it.
        direction = 1.0 if speed < 1e-6 or math.cos(math.atan2(rate[1], rate[0]) - ref[2]) >= 0 else -1.0
        c, sn = math.cos(th), math.sin(th)
        along = c * (ref[0] - x) + sn * (ref[1] - y)  # reference ahead of the base (+) or behind (-)
        if speed < 0.02 and math.hypot(ref[0] - x, ref[1] - y) < 3 * s.goal_tolerance:
            # The path stands (nearly) still here: hold position, turn to its yaw.
            return s.along_gain * along, rate[2] + s.yaw_gain * wrap(ref[2] - th)
        ahead = min(t + s.lookahead_time, end)
        carrot = self.reference(ahead)
        while math.hypot(carrot[0] - x, carrot[1] - y) < s.min_lookahead and ahead < end:
            ahead = min(ahead + 0.1, end)
            carrot = self.reference(ahead)
        v = direction * speed + s.along_gain * along
        dx, dy = carrot[0] - x, carrot[1] - y
        xl, yl = c * dx + sn * dy, -sn * dx + c * dy
        l2 = xl * xl + yl * yl
        if l2 < 1e-8:
            return v, rate[2]
        return v, v * 2.0 * yl / l2

    def _settle(self, x: float, y: float, th: float) -> tuple[float, float]:
        s = self.settings
        gx, gy, gth = self._states[-1]
        dx, dy = gx - x, gy - y
        distance = math.hypot(dx, dy)
        if distance < s.goal_tolerance:
            self._at_goal = True
        elif distance > 3 * s.goal_tolerance:
            self._at_goal = False
        if self._at_goal:  # there: turn to the path's last yaw, then stop
            error = wrap(gth - th)
            if abs(error) < s.yaw_tolerance:
                self.status = DONE
                return 0.0, 0.0
            return 0.0, s.yaw_gain * error
        c, sn = math.cos(th), math.sin(th)
        xl, yl = c * dx + sn * dy, -sn * dx + c * dy
        bearing = math.atan2(yl, abs(xl))  # off the nearer of forward and backward
        if abs(bearing) > math.radians(60):  # the goal is beside the base: face it (either end) first
            return 0.0, s.yaw_gain * bearing * (1.0 if xl >= 0 else -1.0)
        v = s.along_gain * xl
        return v, v * 2.0 * yl / (xl * xl + yl * yl)

    def _limit(self, v: float, w: float, dt: float) -> tuple[float, float]:
        lim = self.limits
        if abs(v) > lim.linear_speed:  # keep the curvature: scale both
            w *= lim.linear_speed / abs(v)
            v = math.copysign(lim.linear_speed, v)
        if abs(w) > lim.angular_speed:
            v *= lim.angular_speed / abs(w)
            w = math.copysign(lim.angular_speed, w)
        dv, dw = lim.linear_accel * dt, lim.angular_accel * dt
        self.v = min(max(v, self.v - dv), self.v + dv)
        self.w = min(max(w, self.w - dw), self.w + dw)
        return self.v, self.w
