"""Scripted demonstrators: task parameters -> the reference each robot executes.

Arms get a chain of rest-to-rest minimum-jerk Cartesian moves with fixed durations
(the same structure for every task instance; only the waypoints move with the
task), turned into joint angles by IK. The base gets a smooth Hermite approach to a
pose behind the cup and a straight push. Fixed segment durations keep the phases of
all demonstrations aligned, which is what a phase-conditioned model interpolates.
"""

from __future__ import annotations

import math

import numpy as np

from corr_transfer.sim.core import (
    CUP_RADIUS,
    HANDLE_BAR_Y,
    HANDLE_HOLE_Y,
    HANDLE_INNER_Y,
    HANDLE_Z,
    Segment,
    min_jerk,
    waypoint_path,
)
from corr_transfer.sim.mobile_base import CRADLE_FRONT

ARM_RATE = 30.0  # Hz at which arm references are planned and recorded
BASE_RATE = 20.0
HOME_TCP = np.array([0.3, 0.0, 0.3])
APPROACH_Z = 0.20
HOOK_SLACK = HANDLE_INNER_Y - 0.005 - HANDLE_HOLE_Y  # rod (r 5 mm) travels this far before it catches the bar
# Pushing: the cup sits against the cradle's back plate, this far ahead of the footprint.
CUP_AHEAD = CRADLE_FRONT + 0.02 + CUP_RADIUS  # the back plate is 2 cm thick


def _direction(cup: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, float]:
    d = np.asarray(goal, dtype=float) - np.asarray(cup, dtype=float)
    d = d / max(np.linalg.norm(d), 1e-9)
    return d, math.atan2(d[1], d[0])


def _near(angle: float, reference: float) -> float:
    """`angle` shifted by whole turns to lie within half a turn of `reference` (continuous yaw)."""
    return reference + (angle - reference + math.pi) % (2 * math.pi) - math.pi


def hook_waypoints(cup: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hook arm: thread the rod through the handle (hole axis along the mug's x), pull, withdraw.

    Returns (times, rows of tcp x, y, z, tool yaw, 0).
    """
    d, a = _direction(cup, goal)
    rod = np.array([math.sin(a), -math.cos(a)])  # the mug's x axis = the rod's direction
    yaw = _near(a + math.pi / 2, 1.5 * math.pi)
    hole = np.asarray(cup) + HANDLE_HOLE_Y * d
    outside = hole - HOOK_ROD_OUT * rod
    pulled = np.asarray(goal) + (HOOK_SLACK + HANDLE_HOLE_Y) * d
    backed = pulled - HOOK_SLACK * d

    def p(xy: np.ndarray, z: float) -> np.ndarray:
        return np.array([xy[0], xy[1], z, yaw, 0.0])

    start = np.array([*HOME_TCP, 1.5 * math.pi, 0.0])
    segments = [
        Segment(p(outside, APPROACH_Z), 2.0),
        Segment(p(outside, HANDLE_Z), 1.0),
        Segment(p(hole, HANDLE_Z), 1.0),
        Segment(p(pulled, HANDLE_Z), 3.0),
        Segment(p(backed, HANDLE_Z), 0.5),
        Segment(p(backed - HOOK_ROD_OUT * rod, HANDLE_Z), 1.0),
        Segment(p(backed - HOOK_ROD_OUT * rod, APPROACH_Z), 1.0),
    ]
    return waypoint_path(start, segments, ARM_RATE)


HOOK_ROD_OUT = 0.075  # how far beside the hole the rod's middle waits before threading


def grasp_waypoints(cup: np.ndarray, goal: np.ndarray, handle: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Grasping arm: fingers around the handle's outer bar, close, slide the cup to the goal, open.

    `handle` is the world direction the handle points to (default: towards the goal).
    The hand keeps its yaw while carrying, so the cup arrives with the handle offset unchanged.
    """
    d, a = _direction(cup, goal)
    if handle is not None:
        a = handle
        d = np.array([math.cos(a), math.sin(a)])
    yaw = _near(a, math.pi)  # flange y (the closing axis) across the bar
    bar = np.asarray(cup) + HANDLE_BAR_Y * d
    placed = np.asarray(goal) + HANDLE_BAR_Y * d
    lift = 0.015

    def p(xy: np.ndarray, z: float, grip: float) -> np.ndarray:
        return np.array([xy[0], xy[1], z, yaw, grip])

    start = np.array([*HOME_TCP, math.pi, 0.0])
    segments = [
        Segment(p(bar, APPROACH_Z, 0), 2.0),
        Segment(p(bar, HANDLE_Z, 0), 1.0),
        Segment(p(bar, HANDLE_Z, 1), 0.6),
        Segment(p(bar, HANDLE_Z + lift, 1), 0.5),
        Segment(p(placed, HANDLE_Z + lift, 1), 3.0),
        Segment(p(placed, HANDLE_Z, 1), 0.5),
        Segment(p(placed, HANDLE_Z, 0), 0.5),
        Segment(p(placed, APPROACH_Z, 0), 1.0),
    ]
    return waypoint_path(start, segments, ARM_RATE)


def hermite(p0: np.ndarray, yaw0: float, p1: np.ndarray, yaw1: float, n: int = 400, stretch: float = 1.0) -> np.ndarray:
    """Points (n, 2) of a cubic Hermite curve leaving p0 along yaw0 and arriving at p1 along yaw1."""
    k = stretch * float(np.linalg.norm(np.asarray(p1) - np.asarray(p0)))
    m0 = k * np.array([math.cos(yaw0), math.sin(yaw0)])
    m1 = k * np.array([math.cos(yaw1), math.sin(yaw1)])
    u = np.linspace(0.0, 1.0, n)[:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1


def _timed_curve(points: np.ndarray, duration: float, rate: float, yaw_end: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses (x, y, yaw) along a curve, rest to rest by arc length, heading along the tangent."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    times = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    s = min_jerk(times / duration) * arc[-1]
    x, y = np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])
    tangent = np.gradient(points, axis=0)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    yaw = np.interp(s, arc, heading)
    yaw += _near(yaw_end, yaw[-1]) - _near(heading[-1], yaw[-1])  # exact final heading, no jump
    return times, np.stack([x, y, yaw], axis=1)


BASE_APPROACH_S, BASE_PUSH_S = 12.0, 4.0  # the base's approach to the cup, then its push


def push_poses(
    start: tuple[float, float, float],
    cup: np.ndarray,
    goal: np.ndarray,
    approach_time: float = BASE_APPROACH_S,
    push_time: float = BASE_PUSH_S,
    gap: float = 0.1,
    stretch: float = 1.3,
    lead_in: float = 0.3,
) -> tuple[np.ndarray, np.ndarray]:
    """Base: a Hermite approach to a pose behind the cup facing the goal, a pause, a straight push.

    The push ends when the cup (held against the cradle) is on the goal. The approach is
    slow (12 s) and its curve stretched: the skid-steered base lags in tight slow turns,
    and a lagging recording replayed would lag again (measured: 9 s broke replays).
    """
    d, a = _direction(cup, goal)
    behind = np.asarray(cup) - (CUP_AHEAD + gap) * d
    final = np.asarray(goal) - CUP_AHEAD * d
    yaw_a = _near(a, start[2])
    # Curve to a point further back, then a straight lead-in: the skid-steered base settles
    # onto the push line before it stops behind the cup.
    lead = behind - lead_in * d
    curve = hermite(np.array(start[:2]), start[2], lead, yaw_a, stretch=stretch)
    line = lead + np.linspace(0.0, 1.0, 60)[1:, None] * (behind - lead)
    curve = np.concatenate([curve, line])
    t1, s1 = _timed_curve(curve, approach_time, BASE_RATE, yaw_a)
    s1[:, 2] = np.unwrap(s1[:, 2])
    t2 = np.arange(1.0 / BASE_RATE, push_time + 1e-9, 1.0 / BASE_RATE)
    u = min_jerk(t2 / push_time)[:, None]
    xy = behind + u * (final - behind)
    s2 = np.column_stack([xy, np.full(len(t2), s1[-1, 2])])
    return np.concatenate([t1, approach_time + t2]), np.concatenate([s1, s2])
