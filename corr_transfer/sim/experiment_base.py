"""What every experiment shares: a robot's Cell (its own physics client and copy of the scene), the
execution of a trajectory in it, and the Experiment base class (robot set, demonstration, execution,
scoring), which ExperimentA (sim/path_experiment.py) and ExperimentB and C (sim/cup_experiments.py) fill in.
"""

from __future__ import annotations

import math
import time
from typing import Any, Generic

import numpy as np
import pybullet as pb

from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.robots import MANIPULATOR, MOBILE, RobotSet, robot_set_from_dict
from corr_transfer.sim import demonstrators as demo
from corr_transfer.sim.arms import GRIPPER, SPECS, Arm
from corr_transfer.sim.core import TIMESTEP, body_xy_yaw, connect, load_floor
from corr_transfer.sim.mobile_base import MobileBase
from corr_transfer.sim.scoring import Outcome
from corr_transfer.sim.tasks import CupTask, PathTask, TaskT

SETTLE = 0.75  # seconds simulated after a trajectory ends, so a pushed cup comes to rest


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
