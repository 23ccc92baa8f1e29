"""Demonstrations: one task instance done by every robot of a set, aligned by phase.

A robot's phase runs from its first (0) to its last (1) sample in a demonstration,
so robots recorded at different rates and for different durations line up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class DemonstrationError(ValueError):
    """A demonstration is malformed (too short, non-finite, unpaired, ...)."""


@dataclass
class RobotTrajectory:
    """One robot's recorded states: stamps in seconds (increasing) and states (T, D)."""

    stamps: np.ndarray
    states: np.ndarray

    def __post_init__(self) -> None:
        self.stamps = np.asarray(self.stamps, dtype=np.float64).reshape(-1)
        self.states = np.asarray(self.states, dtype=np.float64)
        if self.states.ndim != 2 or len(self.states) != len(self.stamps):
            raise DemonstrationError(
                f"states must be (T, D) with T = {len(self.stamps)} stamps, got {self.states.shape}"
            )
        if len(self.stamps) < 2:
            raise DemonstrationError("a trajectory needs at least two samples")
        if not (np.all(np.isfinite(self.stamps)) and np.all(np.isfinite(self.states))):
            raise DemonstrationError("trajectory holds non-finite stamps or states")
        if np.any(np.diff(self.stamps) <= 0):
            raise DemonstrationError("trajectory stamps must strictly increase")

    @property
    def duration(self) -> float:
        return float(self.stamps[-1] - self.stamps[0])

    @property
    def phases(self) -> np.ndarray:
        return (self.stamps - self.stamps[0]) / self.duration

    def at_phases(self, phases: np.ndarray) -> np.ndarray:
        """States linearly interpolated at the given phases in [0, 1]; shape (len(phases), D)."""
        phases = np.clip(np.asarray(phases, dtype=np.float64), 0.0, 1.0)
        own = self.phases
        return np.stack([np.interp(phases, own, self.states[:, d]) for d in range(self.states.shape[1])], axis=1)

    @classmethod
    def uniform(cls, states: np.ndarray, duration: float = 1.0, start: float = 0.0) -> RobotTrajectory:
        """States sampled uniformly in time over `duration` seconds."""
        states = np.asarray(states, dtype=np.float64)
        return cls(start + np.linspace(0.0, duration, len(states)), states)


@dataclass
class Demonstration:
    """One task instance: each robot's trajectory, keyed by robot name."""

    task: str
    trajectories: dict[str, RobotTrajectory]
    # Where it came from (bag paths), for messages and for the data digest.
    sources: list[str] = field(default_factory=list)

    def resampled(self, robots: list[str], phases: np.ndarray) -> list[np.ndarray]:
        """Each named robot's states at the same phases: a list of (len(phases), D_r)."""
        missing = [r for r in robots if r not in self.trajectories]
        if missing:
            raise DemonstrationError(f"demonstration '{self.task}' lacks robot(s) {missing}")
        return [self.trajectories[r].at_phases(phases) for r in robots]
