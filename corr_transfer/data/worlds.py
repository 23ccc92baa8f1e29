"""Fresh paired-demonstration worlds drawn from a seed: robot sets and tasks no setting was tuned on.

The demo's tasks have been looked at while its settings were chosen; a benchmark that must say how
a method does on a task nobody looked at needs worlds it can draw anew from a seed of its own. Two
worlds, plain numpy (no ROS, no simulator), each with robots recorded at different rates and for
slightly different durations per demonstration, as real recordings are:

- ``planar``: a rover (x, y, yaw) and two planar arms trace one short path. The path is
  synthetic.path (a quadratic Bezier from synthetic.START through a via point to a goal), which is
  LINEAR in the task parameters (via, goal). The arms follow it by exact inverse kinematics, but the
  tasks vary by a few centimetres around a pose far from any singularity, so at a given phase
  each arm's joints are a near-linear function of the task, and so of the rover's states. The
  rover drives the path scaled to floor size, facing along it (its heading stays within about
  30 deg of one direction, so it is near-linear too).
- ``reaching``: a 2-link arm, a 3-link arm (tool pointing away from its shoulder) and a mobile
  base reach a target spread over 145 deg and a factor two in distance. The arms move in joint
  space to the inverse-kinematics solution; the base curves out to the target scaled to floor
  size. The correspondence between any two of them is NONLINEAR (IK / forward kinematics).

``world(name, seed)`` returns a World that unpacks as ``robots, train, test``; its ``task_error``
scores a generated trajectory in task space, in cm (see there for what it measures).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from corr_transfer.data import synthetic
from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.robots import RobotSet, robot_set_from_dict

WORLDS = ("planar", "reaching")
BASE_SCALE = synthetic.BASE_SCALE  # floor metres per task-plane metre
DURATION_JITTER = 0.15  # each recording lasts its robot's nominal duration times U(1 - j, 1 + j)

# planar: the arms' link lengths; arm b's tool keeps one absolute orientation (rad).
PLANAR_ARM_A = (0.40, 0.30)
PLANAR_ARM_B = (0.30, 0.25, 0.10)
PLANAR_TOOL = 0.0
# reaching: link lengths, the arms' common home tip position, the base's start.
REACH_ARM2 = synthetic.ARM2_LINKS
REACH_ARM3 = synthetic.ARM3_LINKS
REACH_HOME = np.array([0.25, -0.25])


@dataclass(frozen=True)
class TaskError:
    """Where a trajectory puts a robot's tip (arm) or base in task space versus the task, in cm."""

    path_cm: float  # mean distance over the given phases from the task's reference point at each phase
    end_cm: float  # distance at the last given phase (phase 1 for a whole trajectory): where it lands


@dataclass(frozen=True)
class Timing:
    rate: float  # Hz
    duration: float  # nominal seconds


@dataclass
class _Spec:
    """One world's robots and kinematics: how a task becomes states, and states a tip position."""

    robots: RobotSet
    timing: dict[str, Timing]
    draw: Callable[[np.random.Generator], tuple[np.ndarray, ...]]  # one task's parameters
    label: Callable[[tuple[np.ndarray, ...]], str]
    states: Callable[[str, tuple[np.ndarray, ...], np.ndarray], np.ndarray]  # robot, task, phases -> (n, D)
    tip: Callable[[str, np.ndarray], np.ndarray]  # robot, states (n, D) -> (n, 2) metres


@dataclass
class World:
    """A robot set, training and test demonstrations, and the tasks behind them (by demonstration label).

    Unpacks as ``robots, train, test``.
    """

    name: str
    seed: int
    robots: RobotSet
    train: list[Demonstration]
    test: list[Demonstration]
    tasks: dict[str, tuple[np.ndarray, ...]] = field(repr=False)
    spec: _Spec = field(repr=False)

    def __iter__(self) -> Iterator:
        return iter((self.robots, self.train, self.test))

    def tip(self, robot: str, states: np.ndarray) -> np.ndarray:
        """(n, 2) task-space position, in metres, of an arm's tip or a base's position for states (n, D)."""
        return self.spec.tip(robot, np.asarray(states, dtype=np.float64))

    def reference(self, label: str, robot: str, phases: np.ndarray) -> np.ndarray:
        """(n, 2) where the task asks the robot's tip (base) to be at each phase: its noise-free
        demonstration's, which for `planar` is exactly the task's path (base: scaled to the floor)."""
        phases = np.asarray(phases, dtype=np.float64)
        return self.tip(robot, self.spec.states(robot, self.tasks[label], phases))

    def task_error(self, label: str, robot: str, phases: np.ndarray, states: np.ndarray) -> TaskError:
        """Task-space error of `states` (n, D) at `phases` (n,) for the task of demonstration `label`.

        path_cm: mean over the phases of the distance between the tip (arm) or base position the
        states give (forward kinematics) and the task's reference point at the same phase; end_cm:
        that distance at the last phase, i.e. where the robot lands against the task's goal when
        the phases end at 1. Arms in the task plane; bases on the floor (BASE_SCALE times larger).
        """
        gap = np.linalg.norm(self.tip(robot, states) - self.reference(label, robot, phases), axis=1) * 100.0
        return TaskError(float(gap.mean()), float(gap[-1]))


def _ease(phases: np.ndarray) -> np.ndarray:
    return 0.5 - 0.5 * np.cos(np.pi * np.asarray(phases))  # as synthetic.path eases its path


def _bezier(start: np.ndarray, via: np.ndarray, goal: np.ndarray, phases: np.ndarray):
    """synthetic.path's eased quadratic Bezier moved to start at `start` (a Bezier moves with its points)."""
    shift = synthetic.START - start
    pts, heading = synthetic.path(synthetic.Task(tuple(via + shift), tuple(goal + shift)), phases)
    return pts - shift, heading


def _arm_tip(links: tuple[float, ...], states: np.ndarray) -> np.ndarray:
    angles = np.cumsum(states, axis=1)
    return np.stack([(np.cos(angles) * links).sum(axis=1), (np.sin(angles) * links).sum(axis=1)], axis=1)


def _tool_ik(points: np.ndarray, links: tuple[float, float, float], tool: np.ndarray) -> np.ndarray:
    """3-link IK: the tip on `points` with the last link at absolute angle `tool` (n,), elbow down."""
    wrist = points - links[2] * np.column_stack([np.cos(tool), np.sin(tool)])
    q12 = synthetic.two_link_ik(wrist, links[0], links[1])
    return np.column_stack([q12, tool - q12.sum(axis=1)])


def _arm(name: str, joints: list[str]) -> dict:
    return {
        "name": name,
        "kind": "manipulator",
        "joints": joints,
        "state_topic": f"/{name}/joint_states",
        "command_topic": f"/{name}/joint_trajectory",
        "joint_limits": {j: [-3.1, 3.1] for j in joints},
    }


def _base(name: str) -> dict:
    return {"name": name, "kind": "mobile", "state_topic": f"/{name}/odom", "command_topic": f"/{name}/plan"}


def _planar() -> _Spec:
    robots = robot_set_from_dict(
        {"robots": [_base("rover"), _arm("arm_a", ["shoulder", "elbow"]), _arm("arm_b", ["j1", "j2", "j3"])]},
        "world planar",
    )
    start = synthetic.START

    def draw(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        # A few centimetres around a path heading +y: the IK is near-linear there, the heading within ~30 deg.
        via = start + np.array([rng.uniform(-0.02, 0.02), rng.uniform(0.035, 0.065)])
        goal = start + np.array([rng.uniform(-0.04, 0.04), rng.uniform(0.13, 0.19)])
        return via, goal

    def states(robot: str, task: tuple[np.ndarray, ...], phases: np.ndarray) -> np.ndarray:
        pts, heading = _bezier(start, task[0], task[1], phases)
        if robot == "rover":
            return np.column_stack([BASE_SCALE * pts, heading])
        if robot == "arm_a":
            return synthetic.two_link_ik(pts, *PLANAR_ARM_A)
        return _tool_ik(pts, PLANAR_ARM_B, np.full(len(pts), PLANAR_TOOL))

    def tip(robot: str, states: np.ndarray) -> np.ndarray:
        if robot == "rover":
            return states[:, :2]
        return _arm_tip(PLANAR_ARM_A if robot == "arm_a" else PLANAR_ARM_B, states)

    def label(task: tuple[np.ndarray, ...]) -> str:
        (vx, vy), (gx, gy) = task
        return f"via{vx:+.3f}{vy:+.3f}-goal{gx:+.3f}{gy:+.3f}"

    timing = {"rover": Timing(20.0, 8.0), "arm_a": Timing(50.0, 4.0), "arm_b": Timing(30.0, 5.0)}
    return _Spec(robots, timing, draw, label, states, tip)


def _reaching() -> _Spec:
    robots = robot_set_from_dict(
        {"robots": [_arm("arm2", ["shoulder", "elbow"]), _arm("arm3", ["j1", "j2", "j3"]), _base("base")]},
        "world reaching",
    )
    home_bearing = float(np.arctan2(REACH_HOME[1], REACH_HOME[0]))
    home2 = synthetic.two_link_ik(REACH_HOME[None], *REACH_ARM2)[0]
    home3 = _tool_ik(REACH_HOME[None], REACH_ARM3, np.array([home_bearing]))[0]

    def draw(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        bearing, reach = rng.uniform(np.radians(-45.0), np.radians(100.0)), rng.uniform(0.30, 0.60)
        return (reach * np.array([np.cos(bearing), np.sin(bearing)]),)

    def states(robot: str, task: tuple[np.ndarray, ...], phases: np.ndarray) -> np.ndarray:
        target = task[0]
        s = _ease(phases)[:, None]
        if robot == "base":
            goal = BASE_SCALE * target
            # From the origin facing +x, curving out to the target: the heading follows the bearing.
            pts, heading = _bezier(np.zeros(2), np.array([0.5 * np.linalg.norm(goal), 0.0]), goal, phases)
            return np.column_stack([pts, heading])
        if robot == "arm2":
            goal_q = synthetic.two_link_ik(target[None], *REACH_ARM2)[0]
            return home2 + s * (goal_q - home2)
        bearing = np.arctan2(target[1], target[0])
        goal_q = _tool_ik(target[None], REACH_ARM3, np.array([bearing]))[0]  # tool pointing outward
        return home3 + s * (goal_q - home3)

    def tip(robot: str, states: np.ndarray) -> np.ndarray:
        if robot == "base":
            return states[:, :2]
        return _arm_tip(REACH_ARM2 if robot == "arm2" else REACH_ARM3, states)

    def label(task: tuple[np.ndarray, ...]) -> str:
        x, y = task[0]
        return f"target{x:+.3f}{y:+.3f}"

    timing = {"arm2": Timing(50.0, 4.0), "arm3": Timing(30.0, 5.0), "base": Timing(20.0, 8.0)}
    return _Spec(robots, timing, draw, label, states, tip)


_SPECS = {"planar": _planar, "reaching": _reaching}


def _record(
    spec: _Spec, label: str, task: tuple[np.ndarray, ...], rng: np.random.Generator, start_time: float, noise: float
) -> Demonstration:
    trajectories = {}
    for name in spec.robots.names:
        timing = spec.timing[name]
        duration = timing.duration * rng.uniform(1.0 - DURATION_JITTER, 1.0 + DURATION_JITTER)
        n = int(timing.rate * duration) + 1
        phases = np.linspace(0.0, 1.0, n)
        states = spec.states(name, task, phases)
        if noise > 0:
            states = states + rng.normal(0.0, noise, states.shape)
        # Each robot's clock starts a little apart, as separately started recorders do.
        trajectories[name] = RobotTrajectory(start_time + rng.uniform(0.0, 0.5) + phases * duration, states)
    return Demonstration(label, trajectories)


def world(name: str, seed: int, train: int = 10, test: int = 10, noise: float = 0.0) -> World:
    """A fresh world: `train` training and `test` test demonstrations, every random draw (tasks,
    durations, clock offsets, noise) from `seed`'s own stream, training tasks first.

    noise: standard deviation of Gaussian noise added to every recorded state (rad, m; 0: exact).
    """
    if name not in _SPECS:
        raise ValueError(f"unknown world '{name}' (worlds: {', '.join(WORLDS)})")
    if train < 1 or test < 0:
        raise ValueError(f"need at least one training demonstration and no negative test count, got {train}, {test}")
    spec = _SPECS[name]()
    rng = np.random.default_rng([seed, WORLDS.index(name)])
    tasks: dict[str, tuple[np.ndarray, ...]] = {}
    demos: list[Demonstration] = []
    for i in range(train + test):
        task = spec.draw(rng)
        label = f"{name}-{'train' if i < train else 'test'}{i if i < train else i - train:02d}-{spec.label(task)}"
        tasks[label] = task
        demos.append(_record(spec, label, task, rng, start_time=100.0 + 30.0 * i, noise=noise))
    return World(name, seed, spec.robots, demos[:train], demos[train:], tasks, spec)
