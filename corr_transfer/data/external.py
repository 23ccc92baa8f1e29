"""The ACNMP experiment-4 data set (Akbulut et al., CoRL 2020; Apache-2.0).

Two planar arms (3 and 4 joints) press a button in CoppeliaSim: 12 paired training
demonstrations of 300 uniform steps and one test pair. A copy ships in
corr_transfer/datasets/acnmp_experiment4 with its README; this module turns it
into corr_transfer demonstrations and bags.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from corr_transfer.data.dataset import write_demonstration
from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.robots import RobotSet, robot_set_from_dict

EMBEDDED = Path(__file__).resolve().parent.parent / "datasets" / "acnmp_experiment4"
STEP_SECONDS = 0.05  # CoppeliaSim's default simulation step; the data carry no clock
# Steps the original work observed on the 3-DOF test trajectory.
TEST_OBSERVATION_STEPS = np.array([0, 29, 59, 89, 119, 149, 179, 209, 239, 269, 299])


def robot_set() -> RobotSet:
    return robot_set_from_dict(
        {
            "robots": [
                {
                    "name": "arm3",
                    "kind": "manipulator",
                    "joints": ["joint1", "joint2", "joint3"],
                    "state_topic": "/arm3/joint_states",
                    "command_topic": "/arm3/joint_trajectory",
                },
                {
                    "name": "arm4",
                    "kind": "manipulator",
                    "joints": ["joint1", "joint2", "joint3", "joint4"],
                    "state_topic": "/arm4/joint_states",
                    "command_topic": "/arm4/joint_trajectory",
                },
            ]
        },
        "acnmp_experiment4",
    )


@dataclass
class AcnmpExperiment4:
    robots: RobotSet
    train: list[Demonstration]
    test: Demonstration  # the new task: arm3 is the source, arm4 the ground truth


def _demo(label: str, arm3: np.ndarray, arm4: np.ndarray) -> Demonstration:
    duration = STEP_SECONDS * (len(arm3) - 1)
    return Demonstration(
        label, {"arm3": RobotTrajectory.uniform(arm3, duration), "arm4": RobotTrajectory.uniform(arm4, duration)}
    )


def load(folder: str | Path = EMBEDDED) -> AcnmpExperiment4:
    folder = Path(folder)
    try:
        arm3 = np.load(folder / "3doftraining_joint_trajectories.npy")
        arm4 = np.load(folder / "4doftraining_joint_trajectories.npy")
        test3 = np.load(folder / "3dofbuttontotransfer.npy")
        test4 = np.load(folder / "4dofbuttongroundtruth.npy")
    except OSError as exc:
        raise FileNotFoundError(f"ACNMP experiment-4 data not found in {folder}: {exc}") from None
    train = [_demo(f"acnmp4-{i:02d}", arm3[i], arm4[i]) for i in range(len(arm3))]
    return AcnmpExperiment4(robot_set(), train, _demo("acnmp4-test", test3[0], test4[0]))


def write_bags(data: AcnmpExperiment4, folder: str | Path, split_robots: bool = False) -> list[Path]:
    """Training demonstrations as MCAP bags; `split_robots` records each arm in its own labelled bag."""
    folder = Path(folder)
    paths = []
    for demo in data.train:
        if split_robots:
            for name in data.robots.names:
                paths.append(write_demonstration(folder / f"{demo.task}-{name}", demo, data.robots, names=[name]))
        else:
            paths.append(write_demonstration(folder / demo.task, demo, data.robots))
    return paths
