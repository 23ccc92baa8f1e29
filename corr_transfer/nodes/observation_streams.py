"""transfer_node's observations: each source robot's buffer since the last reset, the checks a source
message's stamp passes before it is kept, and every target robot's latest state.

No rclpy here beyond the subscription a stream holds; transfer_node subscribes and logs.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from corr_transfer.robots import Robot


class ObservationBuffer:
    """Source observations since the last reset: seconds since the first, and states.

    Memory is bounded: when full, every second sample is dropped, which keeps the
    observations spread over the whole motion (what conditioning needs) at half density.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = max(16, int(capacity))
        self._elapsed = np.zeros(0)
        self._states = np.zeros((0, 0))
        self._n = 0
        self.decimations = 0

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._n = 0
        self.decimations = 0

    def append(self, elapsed: float, state: np.ndarray) -> None:
        if self._states.shape[1:] != state.shape or len(self._elapsed) == 0:
            self._elapsed = np.zeros(min(self.capacity, 1024))
            self._states = np.zeros((len(self._elapsed), len(state)))
            self._n = 0
        if self._n == len(self._elapsed):
            if self._n >= self.capacity:
                keep = np.arange(0, self._n, 2)
                self._elapsed[: len(keep)] = self._elapsed[keep]
                self._states[: len(keep)] = self._states[keep]
                self._n = len(keep)
                self.decimations += 1
            else:  # grow geometrically up to the capacity
                size = min(self.capacity, 2 * len(self._elapsed))
                self._elapsed = np.concatenate([self._elapsed, np.zeros(size - len(self._elapsed))])
                self._states = np.concatenate(
                    [self._states, np.zeros((size - len(self._states), self._states.shape[1]))]
                )
        self._elapsed[self._n] = elapsed
        self._states[self._n] = state
        self._n += 1

    def last_state(self) -> np.ndarray | None:
        return self._states[self._n - 1].copy() if self._n else None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self._elapsed[: self._n].copy(), self._states[: self._n].copy()


@dataclasses.dataclass
class SourceStream:
    """One source robot's observations since the last reset, on its own time line (its first
    observation is its phase 0), and its subscription."""

    robot: Robot
    buffer: ObservationBuffer
    subscription: object = None
    t0: float | None = None
    last_stamp: float = -math.inf
    past_end_warned: bool = False

    def clear(self) -> int:
        count = len(self.buffer)
        self.buffer.clear()
        self.t0, self.last_stamp, self.past_end_warned = None, -math.inf, False
        return count


@dataclasses.dataclass
class TargetState:
    """A target robot's latest state: stamp (s, node clock), state, when it was taken (steady s), and the
    frame it is in (an Odometry's header.frame_id; '' for a joint state)."""

    stamp: float
    state: np.ndarray
    received: float
    frame: str = ""


def stamp_problem(
    stream: SourceStream, stamp: float, now: float, max_stamp_age: float, max_stamp_lead: float
) -> tuple[str, str] | None:
    """Why a source message stamped `stamp` (s) is skipped when the node's clock reads `now`: (kind,
    text) for the log, or None to keep it. A `now` of 0 (simulated time not received yet) is not
    compared with; the stamp must come after the stream's last one."""
    topic = stream.robot.state_topic
    if now > 0.0:
        if 0 < max_stamp_age < now - stamp:
            return "old", (
                f"skipped a message on {topic} stamped {now - stamp:.3f} s before "
                f"the node's clock (max_stamp_age {max_stamp_age:g} s; replaying a bag? "
                f"use its /clock and use_sim_time)"
            )
        if 0 < max_stamp_lead < stamp - now:
            return "future", (
                f"skipped a message on {topic} stamped {stamp - now:.3f} s "
                f"after the node's clock (max_stamp_lead {max_stamp_lead:g} s)"
            )
    if stamp <= stream.last_stamp:
        return "order", (
            f"skipped a message on {topic} stamped {stamp:.6f} s, not after the last one ({stream.last_stamp:.6f} s)"
        )
    return None


def spread(count: int, most: int) -> np.ndarray | None:
    """Indices of at most `most` of `count` items, spread evenly (first and last kept); None: keep all
    (`most` 0, or no more than `most` items)."""
    if not count > most > 0:
        return None
    return np.unique(np.linspace(0, count - 1, most).round().astype(int))
