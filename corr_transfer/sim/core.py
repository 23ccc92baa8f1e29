"""PyBullet plumbing shared by every world: clients, the floor, the cup, timing helpers.

Every robot runs in its own DIRECT-mode physics client (a "cell"), so robots doing
the same task never touch each other's cup and a cell can be reset alone.
The floor doubles as the table top: arms are mounted on it, cups stand on it.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import pybullet as pb
import pybullet_data

TIMESTEP = 1.0 / 240.0  # PyBullet's default; contact-rich pushing is stable at this step
CUP_RADIUS = 0.041
CUP_URDF = "objects/mug.urdf"
# Mug frame: handle toward +y (outer bar at y 0.073..0.081), its hole open along x,
# hole centre at y 0.057, z 0.05 (measured from mug_col.obj).
HANDLE_HOLE_Y = 0.057
HANDLE_BAR_Y = 0.077
HANDLE_INNER_Y = 0.073
HANDLE_Z = 0.05


def connect() -> int:
    """A fresh DIRECT client with gravity, the default step and the data path set."""
    cid = pb.connect(pb.DIRECT)
    pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
    pb.setGravity(0, 0, -9.81, physicsClientId=cid)
    pb.setTimeStep(TIMESTEP, physicsClientId=cid)
    return cid


@contextmanager
def c_output_silenced() -> Iterator[None]:
    """Hide what C code prints to the terminal (PyBullet's URDF importer warns about every
    link without inertia); Python's own output is flushed first and restored after."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def load_urdf(*args, **kwargs) -> int:
    with c_output_silenced():
        return pb.loadURDF(*args, **kwargs)


def load_floor(cid: int) -> int:
    return load_urdf("plane.urdf", physicsClientId=cid)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return tuple(pb.getQuaternionFromEuler([0.0, 0.0, yaw]))


def load_cup(cid: int, xy: np.ndarray, handle_direction: float) -> int:
    """The mug on the floor at `xy`, its handle pointing along the world angle given."""
    # Mug +y is the handle, so rotate by -90 deg to point it along `handle_direction`.
    body = load_urdf(
        CUP_URDF, [float(xy[0]), float(xy[1]), 0.0], yaw_quaternion(handle_direction - math.pi / 2), physicsClientId=cid
    )
    return body


def body_xy_yaw(cid: int, body: int) -> tuple[float, float, float]:
    pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
    yaw = pb.getEulerFromQuaternion(orn)[2]
    return float(pos[0]), float(pos[1]), float(yaw)


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk progress 0->1 with zero velocity and acceleration at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


@dataclass
class Segment:
    """A straight move to `target` (any dimension) lasting `duration` seconds."""

    target: np.ndarray
    duration: float


def waypoint_path(start: np.ndarray, segments: list[Segment], rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample a chain of minimum-jerk straight moves at `rate` Hz: (times, points (T, D)).

    Rest-to-rest segments keep every demonstration of a task family the same shape,
    with only the waypoints moving as the task changes: easy to interpolate.
    """
    total = sum(s.duration for s in segments)
    times = np.arange(0.0, total + 1e-9, 1.0 / rate)
    if times[-1] < total - 1e-9:
        times = np.append(times, total)
    points = np.zeros((len(times), len(start)))
    begin, origin = 0.0, np.asarray(start, dtype=float)
    bounds = []
    for seg in segments:
        bounds.append((begin, begin + seg.duration, origin, np.asarray(seg.target, dtype=float)))
        begin += seg.duration
        origin = np.asarray(seg.target, dtype=float)
    for i, t in enumerate(times):
        for t0, t1, a, b in bounds:
            if t <= t1 + 1e-12:
                s = min_jerk(np.array((t - t0) / max(t1 - t0, 1e-9)))
                points[i] = a + (b - a) * s
                break
        else:
            points[i] = bounds[-1][3]
    return times, points


class TimedReference:
    """A commanded trajectory: states linearly interpolated in time, held at both ends."""

    def __init__(self, times: np.ndarray, states: np.ndarray) -> None:
        times = np.asarray(times, dtype=float).reshape(-1)
        states = np.asarray(states, dtype=float)
        if states.ndim != 2 or len(states) != len(times) or len(times) < 1:
            raise ValueError(f"times ({len(times)}) and states {states.shape} do not match")
        if len(times) > 1 and np.any(np.diff(times) <= 0):
            raise ValueError("command times must strictly increase")
        self.times = times - times[0]
        self.states = states

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def at(self, t: float) -> np.ndarray:
        """The state at time t: what np.interp gives per dimension, to the bit, in one step for all
        (the controllers call this three times per physics step, for the state and its rate; per
        dimension it was a third of an arm's run)."""
        times = self.times
        if len(times) == 1:
            return self.states[0].copy()
        if t != t:  # NaN: np.interp's answer, not an index past the end
            return np.full(self.states.shape[1], np.nan)
        if t <= times[0]:
            return self.states[0].copy()
        if t >= times[-1]:
            return self.states[-1].copy()
        j = int(np.searchsorted(times, t, side="right")) - 1
        lo, hi = self.states[j], self.states[j + 1]
        if t == times[j]:
            return lo.copy()
        return (hi - lo) / (times[j + 1] - times[j]) * (t - times[j]) + lo

    def velocity(self, t: float, dt: float = 0.02) -> np.ndarray:
        """Central-difference rate of the reference (zero outside its time span)."""
        if len(self.times) == 1 or t < 0 or t > self.duration:
            return np.zeros(self.states.shape[1])
        lo, hi = max(t - dt, 0.0), min(t + dt, self.duration)
        if hi <= lo:
            return np.zeros(self.states.shape[1])
        return (self.at(hi) - self.at(lo)) / (hi - lo)
