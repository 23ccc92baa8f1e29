"""The paper's three experiments as PyBullet worlds: tasks, demonstrators, execution, scores.

- A: the base and an arm follow the same (scaled) Cartesian path around an obstacle;
- B: four robots retrieve a cup to a goal, each its own way (hook, grasp, push);
- C: a cup at a fixed place is pulled (arm) or pushed (base) in different directions.

Each robot works in its own physics client (a Cell) holding its own copy of the
scene, in one shared task frame: the floor is the table top, arms are mounted on it
near the origin, facing +x. Nothing here imports ROS.

Over 400 lines because the three experiments share one Cell/SimWorld and differ only in tasks,
demonstrators and scores, each a short class here.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import numpy as np
import pybullet as pb

from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.robots import MANIPULATOR, MOBILE, RobotSet, robot_set_from_dict
from corr_transfer.sim import demonstrators as demo
from corr_transfer.sim.arms import GRIPPER, SPECS, Arm
from corr_transfer.sim.core import TIMESTEP, body_xy_yaw, connect, load_cup, load_floor
from corr_transfer.sim.mobile_base import MobileBase
from corr_transfer.sim.scoring import Outcome, direction_deg, path_errors

if TYPE_CHECKING:
    from collections.abc import Callable

SETTLE = 0.75  # seconds simulated after a trajectory ends, so a pushed cup comes to rest
TOWARD_ROBOT = math.pi  # C's angles are measured from the direction pointing at the arm (-x)

# The test tasks of A, B and C come from this seed, drawn once on 2026-12-20. No setting, preset or
# code path was chosen by looking at errors on these tasks (the presets under config/train/ were tuned
# on earlier, hand-written test tasks, which are no longer reported: CHANGELOG.md).
TEST_TASK_SEED = 20261220
TEST_STREAMS = ("A", "B", "C")  # one sub-stream of the seed per experiment, in this order


def draw_test_tasks(
    experiment: str,
    count: int,
    low: list[float],
    high: list[float],
    decimals: list[int],
    distance: Callable[[tuple[float, ...], list[tuple[float, ...]]], float],
    margin: float,
) -> list[tuple[float, ...]]:
    """`count` task parameter vectors drawn uniformly in [low, high] (rounded to `decimals`) from the
    experiment's sub-stream of TEST_TASK_SEED, each at least `margin` (by `distance`) from every training
    task and every earlier draw: a test task is never a copy of a training one."""
    stream = np.random.SeedSequence(TEST_TASK_SEED).spawn(len(TEST_STREAMS))[TEST_STREAMS.index(experiment)]
    rng = np.random.default_rng(stream)
    drawn: list[tuple[float, ...]] = []
    while len(drawn) < count:
        params = tuple(round(float(v), d) for v, d in zip(rng.uniform(low, high), decimals))
        if distance(params, drawn) >= margin:
            drawn.append(params)
    return drawn


@dataclass(frozen=True)
class CupTask:
    """Retrieve the cup from `cup` to `goal` (x, y in metres, on the floor/table)."""

    label: str
    cup: tuple[float, float]
    goal: tuple[float, float]
    handle: float | None = None  # world direction the handle points to; None: towards the goal
    desired_angle_deg: float | None = None  # C: push/pull direction, from "towards the arm", CCW

    @property
    def handle_direction(self) -> float:
        if self.handle is not None:
            return self.handle
        return math.atan2(self.goal[1] - self.cup[1], self.goal[0] - self.cup[0])


@dataclass(frozen=True)
class PathTask:
    """Go from start to end around a cylindrical obstacle (A), in the base's task frame.

    The obstacle stands at `fraction` of the way along the route, `offset` to its left;
    the path bulges to the left far enough to clear it.
    """

    label: str
    fraction: float
    offset: float


# An experiment's kind of task: CupTask for B and C, PathTask for A.
TaskT = TypeVar("TaskT", bound=CupTask | PathTask)


class Cell:
    """One robot and its copy of the task scene in a private DIRECT physics client."""

    def __init__(
        self, experiment: Experiment, task: CupTask | PathTask, robot_name: str, start: np.ndarray | None = None
    ) -> None:
        self.experiment = experiment
        self.name = robot_name
        self.kind = experiment.kinds[robot_name]
        self.cid = connect()
        self.closed = False
        self.floor = load_floor(self.cid)
        self.time = 0.0
        self.cup: int | None = None
        self.obstacle: int | None = None
        self.collided = False
        if self.kind == "base":
            pose = tuple(start[:3]) if start is not None else experiment.base_start(task)
            self.robot: MobileBase | Arm = MobileBase(self.cid, pose)
        else:
            self.robot = Arm(self.cid, SPECS[self.kind])
            if start is not None:
                self.robot.reset_joints(np.asarray(start)[: len(self.robot.spec.joints)])
        experiment.populate(self, task)
        if isinstance(self.robot, Arm):
            self.robot.cup = self.cup
        for _ in range(5):  # let contacts settle before anything moves
            pb.stepSimulation(physicsClientId=self.cid)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.robot.control(self.time)
            pb.stepSimulation(physicsClientId=self.cid)
            self.time += TIMESTEP
            if self.obstacle is not None and not self.collided:
                self.collided = any(
                    pb.getContactPoints(b, self.obstacle, physicsClientId=self.cid) for b in self.robot.bodies
                )

    @property
    def arm(self) -> Arm:
        """The cell's robot, which must be an arm."""
        if not isinstance(self.robot, Arm):
            raise TypeError(f"'{self.name}' is a mobile base, not an arm")
        return self.robot

    def cup_pose(self) -> tuple[float, float, float] | None:
        return None if self.cup is None else body_xy_yaw(self.cid, self.cup)

    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        target, dist, yaw, pitch = self.experiment.camera(self.kind)
        view = pb.computeViewMatrixFromYawPitchRoll(target, dist, yaw, pitch, 0, 2, physicsClientId=self.cid)
        proj = pb.computeProjectionMatrixFOV(60, width / height, 0.05, 20, physicsClientId=self.cid)
        img = pb.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=self.cid)
        return np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))[:, :, :3]

    def close(self) -> None:
        if not self.closed:
            pb.disconnect(self.cid)
            self.closed = True

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: the client may already be gone
            pass


def _run(
    cell: Cell, times: np.ndarray, states: np.ndarray, rate: float, settle: float = SETTLE
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Execute a trajectory from the cell's current time, recording the state at `rate` Hz.

    Returns (stamps from 0, states, task-space points at every recorded sample).
    """
    cell.robot.set_command(times, states, cell.time)
    start = cell.time
    duration = float(times[-1] - times[0])
    every = max(1, int(round(1.0 / (rate * TIMESTEP))))
    stamps, recorded, points = [], [], []
    steps = int(math.ceil((duration + settle) / TIMESTEP))
    for i in range(steps + 1):
        if i % every == 0 and cell.time - start <= duration + 1e-9:
            stamps.append(cell.time - start)
            recorded.append(cell.robot.state())
            points.append(cell.experiment.task_point(cell))
        if i < steps:
            cell.step()
    out = np.array(recorded)
    if cell.kind == "base":
        out[:, 2] = np.unwrap(out[:, 2])
    return np.array(stamps), out, points


class Experiment(Generic[TaskT]):
    """Common machinery; subclasses define robots, tasks, scenes, demonstrators and scores."""

    name = ""
    kinds: dict[str, str] = {}  # robot name -> 'base' or an arms.SPECS key
    rates = {"base": demo.BASE_RATE}

    def __init__(self) -> None:
        self._robot_set: RobotSet | None = None

    # -- what subclasses provide ----------------------------------------------------------

    def train_tasks(self) -> list:
        raise NotImplementedError

    def test_tasks(self) -> list:
        raise NotImplementedError

    def populate(self, cell: Cell, task: TaskT) -> None:
        """Load the task's objects (cup, obstacle) into a fresh cell."""
        raise NotImplementedError

    def base_start(self, task: TaskT) -> tuple[float, float, float]:
        raise NotImplementedError

    def plan(self, cell: Cell, task: TaskT) -> tuple[np.ndarray, np.ndarray]:
        """The scripted demonstrator's reference (times, states) for the cell's robot."""
        raise NotImplementedError

    def score(self, cell: Cell, task: TaskT, outcome: Outcome, points: list[np.ndarray]) -> None:
        raise NotImplementedError

    def task_point(self, cell: Cell) -> np.ndarray:
        """Where the robot is in the task plane (base footprint or tool centre), for path scores."""
        if isinstance(cell.robot, MobileBase):
            return np.array(cell.robot.pose()[:2])
        return cell.robot.tcp_pose()[0][:2].copy()

    def camera(self, kind: str) -> tuple[list[float], float, float, float]:
        return [0.45, 0.0, 0.0], 1.4, 90.0, -50.0

    # -- the public API -------------------------------------------------------------------

    @property
    def robot_names(self) -> list[str]:
        return list(self.kinds)

    def robot_set(self) -> RobotSet:
        """Names, kinds, topics, URDF joint names and limits (read from the URDFs)."""
        if self._robot_set is None:
            entries: list[dict[str, Any]] = []
            cid = connect()
            try:
                for name, kind in self.kinds.items():
                    if kind == "base":
                        entries.append(
                            {
                                "name": name,
                                "kind": MOBILE,
                                "state_topic": f"/{name}/odom",
                                "command_topic": f"/{name}/plan",
                            }
                        )
                        continue
                    arm = Arm(cid, SPECS[kind])
                    limits = {j: [float(lo), float(hi)] for j, lo, hi in zip(arm.joint_names, arm.lower, arm.upper)}
                    if arm.spec.has_gripper:
                        limits[GRIPPER] = [0.0, 1.0]
                    entries.append(
                        {
                            "name": name,
                            "kind": MANIPULATOR,
                            "joints": list(arm.dimensions),
                            "state_topic": f"/{name}/joint_states",
                            "command_topic": f"/{name}/joint_trajectory",
                            "joint_limits": limits,
                        }
                    )
            finally:
                pb.disconnect(cid)
            self._robot_set = robot_set_from_dict({"robots": entries}, f"experiment {self.name}")
        return self._robot_set

    def tasks(self) -> list:
        return self.train_tasks() + self.test_tasks()

    def task(self, label: str) -> TaskT:
        for t in self.tasks():
            if t.label == label:
                return t
        raise KeyError(f"experiment {self.name} has no task '{label}'")

    def rate(self, robot_name: str) -> float:
        return self.rates.get(self.kinds[robot_name], demo.ARM_RATE)

    def reference(self, task: TaskT, robot_name: str) -> tuple[np.ndarray, np.ndarray]:
        """The demonstrator's planned reference for one robot (before physics)."""
        cell = Cell(self, task, robot_name)
        try:
            return self.plan(cell, task)
        finally:
            cell.close()

    def demonstrate_robot(self, task: TaskT, robot_name: str) -> tuple[RobotTrajectory, Outcome]:
        """Run the scripted demonstrator in simulation; the recorded trajectory and its score."""
        cpu = time.process_time()
        cell = Cell(self, task, robot_name)
        try:
            times, states = self.plan(cell, task)
            if isinstance(cell.robot, Arm):
                cell.robot.reset_joints(states[0, : len(cell.robot.spec.joints)])
                cell.step(5)
            stamps, recorded, points = _run(cell, times, states, self.rate(robot_name))
            outcome = self._outcome(cell, task, stamps, points, cpu)
        finally:
            cell.close()
        return RobotTrajectory(stamps, recorded), outcome

    def demonstrate(self, task: TaskT, robot_name: str | None = None) -> Demonstration:
        """A Demonstration of `task` by every robot (or by one), recorded in simulation."""
        names = [robot_name] if robot_name else self.robot_names
        return Demonstration(task.label, {n: self.demonstrate_robot(task, n)[0] for n in names})

    def execute(
        self, task: TaskT, robot_name: str, times: np.ndarray, states: np.ndarray, snapshot: bool = False
    ) -> Outcome:
        """Run a trajectory (times in s from its start, states (T, D) in the robot's dimension
        order) on one robot in a fresh world for `task`, starting at its first state; score it."""
        cpu = time.process_time()
        times = np.asarray(times, dtype=float).reshape(-1)
        states = np.asarray(states, dtype=float)
        expected = self.robot_set()[robot_name].state_size
        if states.ndim != 2 or states.shape != (len(times), expected):
            raise ValueError(
                f"robot '{robot_name}' needs states of shape ({len(times)}, {expected}), got {states.shape}"
            )
        cell = Cell(self, task, robot_name, start=states[0])
        try:
            stamps, _, points = _run(cell, times, states, self.rate(robot_name))
            outcome = self._outcome(cell, task, stamps, points, cpu)
            if snapshot:
                outcome.image = cell.render()
        finally:
            cell.close()
        return outcome

    def closing_point(self, task: TaskT, robot_name: str, states: np.ndarray) -> np.ndarray | None:
        """Where (x, y, z of the tool) a grasping arm's trajectory first closes its gripper, by the
        arm's forward kinematics; None for robots without a gripper or a trajectory that never closes."""
        robot = self.robot_set()[robot_name]
        states = np.asarray(states, dtype=float)
        if GRIPPER not in robot.dimensions or not (states[:, -1] > 0.5).any():
            return None
        cell = Cell(self, task, robot_name, start=states[0])
        try:
            cell.arm.reset_joints(states[int(np.argmax(states[:, -1] > 0.5)), :-1])
            return np.asarray(cell.arm.tcp_pose()[0], dtype=float)
        finally:
            cell.close()

    def _outcome(self, cell: Cell, task: TaskT, stamps: np.ndarray, points: list[np.ndarray], cpu: float) -> Outcome:
        outcome = Outcome(task=task.label, robot=cell.name, duration=float(stamps[-1]), cpu_seconds=0.0)
        self.score(cell, task, outcome, points)
        outcome.cpu_seconds = time.process_time() - cpu
        return outcome


class CupExperiment(Experiment[CupTask]):
    """B and C: bring the cup to the goal. Score: the cup's final distance from the goal."""

    def populate(self, cell: Cell, task: CupTask) -> None:
        cell.cup = load_cup(cell.cid, np.array(task.cup), task.handle_direction)

    def base_start(self, task: CupTask) -> tuple[float, float, float]:
        return (3.0, 0.0, math.pi)

    def plan(self, cell: Cell, task: CupTask) -> tuple[np.ndarray, np.ndarray]:
        cup, goal = np.array(task.cup), np.array(task.goal)
        if cell.kind == "base":
            return demo.push_poses(self.base_start(task), cup, goal, **self.push_options(task))
        if cell.kind == "xarm_hook":
            times, points = demo.hook_waypoints(cup, goal)
        else:
            times, points = demo.grasp_waypoints(cup, goal, task.handle)
        return times, cell.arm.plan(points)

    def push_options(self, task: CupTask) -> dict:
        return {}

    def score(self, cell: Cell, task: CupTask, outcome: Outcome, points: list[np.ndarray]) -> None:
        pose = cell.cup_pose()
        assert pose is not None  # populate() loaded the cup
        x, y, _ = pose
        outcome.cup_start_xy = (task.cup[0], task.cup[1])
        outcome.cup_final_xy = (x, y)
        outcome.goal_xy = (task.goal[0], task.goal[1])
        outcome.goal_error_m = float(math.hypot(x - task.goal[0], y - task.goal[1]))
        outcome.executed_path = np.array(points)
        if task.desired_angle_deg is not None:
            outcome.desired_angle_deg = task.desired_angle_deg
            outcome.outcome_angle_deg = direction_deg(np.array(task.cup), np.array([x, y]), TOWARD_ROBOT)
            err = outcome.outcome_angle_deg - task.desired_angle_deg
            outcome.direction_error_deg = abs((err + 180.0) % 360.0 - 180.0)


B_GOAL = (0.3, 0.0)
# Cup positions around the goal: (bearing from the goal in degrees, distance in metres).
B_TRAIN = [(-45, 0.22), (-30, 0.28), (-15, 0.22), (0, 0.28), (15, 0.22), (30, 0.28), (45, 0.22)]
B_TEST_MARGIN_M = 0.02  # a test cup at least this far from every training cup (and other test cup)


def _b_cup(bearing: float, dist: float) -> tuple[float, float]:
    b = math.radians(bearing)
    return (round(B_GOAL[0] + dist * math.cos(b), 4), round(B_GOAL[1] + dist * math.sin(b), 4))


def _b_nearest(params: tuple[float, ...], drawn: list[tuple[float, ...]]) -> float:
    cup = np.array(_b_cup(*params))
    return min(float(np.linalg.norm(cup - np.array(_b_cup(*other)))) for other in B_TRAIN + drawn)


@functools.cache
def b_test_places() -> list[tuple[float, ...]]:
    """Ten test places (ten places x 3 sources give 30 runs per target robot), drawn in the span of the
    training places: bearing in degrees, distance in metres. Drawn when first asked for, not at import."""
    return draw_test_tasks("B", 10, [-45.0, 0.22], [45.0, 0.28], [1, 3], _b_nearest, B_TEST_MARGIN_M)


class ExperimentB(CupExperiment):
    """Different paths, four robots: hook pulls by the handle, two hands grasp and pull, base pushes."""

    name = "B"
    kinds = {"base": "base", "hook_arm": "xarm_hook", "grasp_arm": "xarm_gripper", "kuka": "kuka"}

    @staticmethod
    def _task(label: str, bearing: float, dist: float) -> CupTask:
        return CupTask(label, _b_cup(bearing, dist), B_GOAL)

    def train_tasks(self) -> list[CupTask]:
        return [self._task(f"B-{i:02d}", b, r) for i, (b, r) in enumerate(B_TRAIN)]

    def test_tasks(self) -> list[CupTask]:
        return [self._task(f"B-test-{i:02d}", b, r) for i, (b, r) in enumerate(b_test_places())]


C_CUP = (0.5, 0.0)
C_DISTANCE = 0.2
C_TRAIN = [-90.0, -75.0, -45.0, 0.0, 45.0, 75.0, 90.0]
C_TEST_MARGIN_DEG = 5.0  # a test direction at least this far from every training (and other test) one


@functools.cache
def c_test_directions() -> list[float]:
    """Four test directions (as the paper's Table I has), drawn in the span of the training directions."""
    return [
        angle
        for (angle,) in draw_test_tasks(
            "C",
            4,
            [-90.0],
            [90.0],
            [1],
            lambda p, drawn: min(abs(p[0] - other) for other in C_TRAIN + [d[0] for d in drawn]),
            C_TEST_MARGIN_DEG,
        )
    ]


class ExperimentC(CupExperiment):
    """Different complexity: one cup place, different goal directions (handle towards the arm)."""

    name = "C"
    kinds = {"base": "base", "grasp_arm": "xarm_gripper"}

    @staticmethod
    def _task(label: str, angle: float) -> CupTask:
        a = TOWARD_ROBOT + math.radians(angle)
        goal = (C_CUP[0] + C_DISTANCE * math.cos(a), C_CUP[1] + C_DISTANCE * math.sin(a))
        return CupTask(
            label, C_CUP, (round(goal[0], 4), round(goal[1], 4)), handle=TOWARD_ROBOT, desired_angle_deg=angle
        )

    def train_tasks(self) -> list[CupTask]:
        return [self._task(f"C-{i:02d}", a) for i, a in enumerate(C_TRAIN)]

    def test_tasks(self) -> list[CupTask]:
        return [self._task(f"C-test-{i:02d}", a) for i, a in enumerate(c_test_directions())]


A_LENGTH = 4.0  # the base's route: (0, 0) -> (4, 0), heading +x
A_OBSTACLE_RADIUS = 0.15
A_CLEARANCE = 0.15 + 0.34 + 0.35  # obstacle radius + Husky half width + margin (body swing, lag)
A_WIDTH = 0.6  # width of the path's bulge (Gaussian sigma, metres)
A_SCALE = 0.12  # arm path = this scale of the base path, turned -90 degrees, offset
A_ORIGIN = np.array([0.33, 0.24])
A_PEN_Z = 0.06
A_TRAIN = [(0.35, -0.1), (0.35, 0.1), (0.45, -0.1), (0.55, 0.1), (0.65, -0.1), (0.65, 0.1)]
A_TEST_MARGIN_M = 0.1  # a test obstacle's centre at least this far from every training (and other test) one


def _a_obstacle(fraction: float, offset: float) -> np.ndarray:
    return np.array([fraction * A_LENGTH, offset])


def _a_nearest(params: tuple[float, ...], drawn: list[tuple[float, ...]]) -> float:
    return min(float(np.linalg.norm(_a_obstacle(*params) - _a_obstacle(*other))) for other in A_TRAIN + drawn)


@functools.cache
def a_test_obstacles() -> list[tuple[float, ...]]:
    """Two test obstacles (fraction of the route, offset to its left in metres), drawn in the training span."""
    return draw_test_tasks("A", 2, [0.35, -0.1], [0.65, 0.1], [3, 3], _a_nearest, A_TEST_MARGIN_M)


def a_path(task: PathTask, n: int = 400) -> np.ndarray:
    """The task's path (n, 2) in the base's frame: straight, bulging left around the obstacle."""
    x = np.linspace(0.0, A_LENGTH, n)
    peak = task.offset + A_CLEARANCE
    y = peak * np.exp(-(((x - task.fraction * A_LENGTH) / A_WIDTH) ** 2))
    return np.stack([x, y], axis=1)


def to_arm_frame(points: np.ndarray) -> np.ndarray:
    """Base-frame path points -> the arm's table plane (scaled, turned by -90 deg, offset).

    The base's left maps away from the arm, so the arm reaches around the obstacle's far
    side and its links never sweep over it.
    """
    points = np.asarray(points)
    return A_ORIGIN + A_SCALE * np.stack([points[:, 1], -points[:, 0]], axis=1)


class ExperimentA(Experiment[PathTask]):
    """Same Cartesian path: the base and the arm's tool go around an obstacle on the same
    (scaled) path. Score: task-space path error and obstacle collisions."""

    name = "A"
    kinds = {"base": "base", "arm": "xarm_pen"}
    durations = {"base": 16.0, "arm": 8.0}

    def train_tasks(self) -> list[PathTask]:
        return [PathTask(f"A-{i:02d}", f, o) for i, (f, o) in enumerate(A_TRAIN)]

    def test_tasks(self) -> list[PathTask]:
        return [PathTask(f"A-test-{i:02d}", f, o) for i, (f, o) in enumerate(a_test_obstacles())]

    def base_start(self, task: PathTask) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    def task_path(self, task: PathTask, robot_name: str) -> np.ndarray:
        path = a_path(task)
        return path if self.kinds[robot_name] == "base" else to_arm_frame(path)

    def populate(self, cell: Cell, task: PathTask) -> None:
        centre = np.array([[task.fraction * A_LENGTH, task.offset]])
        radius, height = A_OBSTACLE_RADIUS, 0.5
        if cell.kind != "base":
            # Lower than the flange: only the tool can touch it, as only the base's body can.
            centre, radius, height = to_arm_frame(centre), A_OBSTACLE_RADIUS * A_SCALE, 0.12
        col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=cell.cid)
        vis = pb.createVisualShape(
            pb.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=[0.2, 0.4, 1, 1], physicsClientId=cell.cid
        )
        cell.obstacle = pb.createMultiBody(
            0.0, col, vis, [centre[0, 0], centre[0, 1], height / 2], physicsClientId=cell.cid
        )

    def plan(self, cell: Cell, task: PathTask) -> tuple[np.ndarray, np.ndarray]:
        path = self.task_path(task, cell.name)
        duration = self.durations[cell.kind if cell.kind == "base" else "arm"]
        rate = self.rate(cell.name)
        times, poses = demo._timed_curve(path, duration, rate, 0.0 if cell.kind == "base" else -math.pi / 2)
        if cell.kind == "base":
            poses[:, 2] = np.unwrap(poses[:, 2])
            return times, poses
        rows = np.column_stack(
            [poses[:, :2], np.full(len(times), A_PEN_Z), np.full(len(times), math.pi), np.zeros(len(times))]
        )
        return times, cell.arm.plan(rows)

    def score(self, cell: Cell, task: PathTask, outcome: Outcome, points: list[np.ndarray]) -> None:
        executed = np.array(points)
        reference = self.task_path(task, cell.name)
        mean, worst = path_errors(executed, reference)
        scale = 1.0 if cell.kind == "base" else A_SCALE
        outcome.executed_path = executed
        outcome.path_error_m, outcome.path_error_max_m = mean, worst
        outcome.path_error_task = mean / scale
        outcome.end_error_m = float(np.linalg.norm(executed[-1] - reference[-1]))
        outcome.collided = bool(cell.collided)

    def camera(self, kind: str) -> tuple[list[float], float, float, float]:
        if kind == "base":
            return [2.0, 0.4, 0.0], 4.0, 0.0, -60.0
        return super().camera(kind)


EXPERIMENTS: dict[str, Experiment] = {"A": ExperimentA(), "B": ExperimentB(), "C": ExperimentC()}


class SimWorld:
    """A persistent world for a ROS bridge: one cell per robot, stepped in lock step.

    Each robot has its own copy of the task scene (its own cup), as in the paper's
    separate simulations; `cup_pose(robot)` asks for that robot's cup.
    """

    def __init__(
        self, experiment: Experiment | str, task: CupTask | PathTask, robot_names: list[str] | None = None
    ) -> None:
        self.experiment = EXPERIMENTS[experiment] if isinstance(experiment, str) else experiment
        self.robot_names = list(robot_names or self.experiment.robot_names)
        unknown = [n for n in self.robot_names if n not in self.experiment.kinds]
        if unknown:
            raise KeyError(f"experiment {self.experiment.name} has no robot(s) {unknown}")
        self.cells: dict[str, Cell] = {}
        self.task = task
        self.reset(task)

    def reset(self, task: CupTask | PathTask | None = None) -> None:
        """Fresh cells for `task` (default: the current one), robots at their demonstrators' start."""
        self.task = task if task is not None else self.task
        self.close()
        for name in self.robot_names:
            cell = Cell(self.experiment, self.task, name)
            cell.time = 0.0
            self.cells[name] = cell

    @property
    def sim_time(self) -> float:
        return next(iter(self.cells.values())).time if self.cells else 0.0

    def step(self, n: int = 1) -> None:
        for cell in self.cells.values():
            cell.step(n)

    def set_command(self, robot: str, times: np.ndarray, states: np.ndarray) -> None:
        """Start executing a trajectory now (times from its start, states in dimension order)."""
        cell = self.cells[robot]
        cell.robot.set_command(np.asarray(times, dtype=float), np.asarray(states, dtype=float), cell.time)

    def joint_state(self, robot: str) -> tuple[list[str], np.ndarray]:
        cell = self.cells[robot]
        if not isinstance(cell.robot, Arm):
            raise ValueError(f"robot '{robot}' is a mobile base: use odometry()")
        return list(cell.robot.dimensions), cell.robot.state()

    def odometry(self, robot: str) -> tuple[float, float, float]:
        cell = self.cells[robot]
        if not isinstance(cell.robot, MobileBase):
            raise ValueError(f"robot '{robot}' is an arm: use joint_state()")
        return cell.robot.pose()

    def cup_pose(self, robot: str | None = None) -> tuple[float, float, float] | None:
        """(x, y, yaw) of that robot's cup (default: the first robot's), None without a cup."""
        return self.cells[robot or self.robot_names[0]].cup_pose()

    def render(self, robot: str, width: int = 320, height: int = 240) -> np.ndarray:
        return self.cells[robot].render(width, height)

    def close(self) -> None:
        for cell in self.cells.values():
            cell.close()
        self.cells = {}
