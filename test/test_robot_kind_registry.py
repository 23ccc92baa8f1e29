"""A robot kind the package does not have, registered here alone, trains and transfers like the built-in ones.

The kind: a 1-D linear axis (a carriage on a rail), its state one joint of a sensor_msgs/JointState in
metres, its command a JointTrajectory of that joint (built on the package's JointSpaceKind). With a
mobile base it is written to real bags, a model is trained on them with `corr-transfer train` (in this
process, where the kind is registered) and `corr-transfer transfer` conditions on one robot's bag and
writes the other's command: base -> axis and axis -> base. Nothing of corr_transfer is changed for it.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import ClassVar

import numpy as np
import pytest
import yaml

from corr_transfer.cli.main import main
from corr_transfer.data import synthetic
from corr_transfer.data.bag_reader import read_messages
from corr_transfer.data.dataset import read_dataset, write_demonstration
from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.data.states import state_from_message
from corr_transfer.data.trajectory import command_to_arrays
from corr_transfer.robots import (
    JointSpaceKind,
    RobotSetError,
    load_robot_set,
    register_kind,
    robot_set_from_dict,
    unregister_kind,
)

AXIS = "linear_axis"
AXIS_TIMING = (40.0, 3.0)  # Hz, s: unlike the base's (20 Hz, 8 s)


class LinearAxisKind(JointSpaceKind):
    """One prismatic joint named in the robot set's `joints` (exactly one), in metres: its state read from a
    JointState by name, its command a JointTrajectory, as the package's joint-space kinds do."""

    name: ClassVar[str] = AXIS
    unit: ClassVar[str] = "m"
    joint_count: ClassVar[int | None] = 1


ROBOTS = {
    "robots": [
        {"name": "base", "kind": "mobile", "state_topic": "/base/odom", "command_topic": "/base/plan"},
        {
            "name": "rail",
            "kind": AXIS,
            "joints": ["carriage"],
            "state_topic": "/rail/joint_states",
            "command_topic": "/rail/joint_trajectory",
            "joint_limits": {"carriage": [0.0, 1.0]},
            "velocity_limits": {"carriage": 2.0},
        },
    ]
}


@pytest.fixture(scope="module")
def axis_kind() -> Iterator[None]:
    register_kind(LinearAxisKind)
    yield
    unregister_kind(AXIS)


def demonstrate(task: synthetic.Task, start_time: float) -> Demonstration:
    """The synthetic base driving the task's path; the carriage following the path's x (m)."""
    base = synthetic.demonstrate(task, start_time).trajectories["base"]
    rate, duration = AXIS_TIMING
    phases = np.linspace(0.0, 1.0, int(rate * duration) + 1)
    points, _ = synthetic.path(task, phases)
    rail = RobotTrajectory(start_time + phases * duration, points[:, :1])
    return Demonstration(task.label, {"base": base, "rail": rail})


@pytest.fixture(scope="module")
def world(axis_kind, tmp_path_factory) -> SimpleNamespace:
    """Paired bags of 8 tasks, their robot-set file, and a held-out task's bag."""
    root = tmp_path_factory.mktemp("axis")
    robots = robot_set_from_dict(ROBOTS, "axis test")
    robots_file = root / "robots.yaml"
    robots_file.write_text(yaml.safe_dump(robots.to_dict(), sort_keys=False))
    *train_tasks, new_task = synthetic.tasks(9, seed=5)
    for i, task in enumerate(train_tasks):
        write_demonstration(root / "data" / f"demo_{i}", demonstrate(task, 20.0 * i), robots)
    truth = demonstrate(new_task, 500.0)
    write_demonstration(root / "new", truth, robots)
    return SimpleNamespace(
        root=root, robots=robots, robots_file=robots_file, data=root / "data", new=root / "new", truth=truth
    )


def test_the_kind_reads_and_writes_its_robot_set_and_bags(world):
    robots = load_robot_set(world.robots_file)
    rail = robots["rail"]
    assert rail.kind_spec.name == AXIS and rail.dimensions == ("carriage",) and rail.state_size == 1
    assert robots.to_dict() == world.robots.to_dict()
    demos = read_dataset(world.data, robots)
    assert len(demos) == 8
    msg = next(iter(read_messages(world.new, ["/rail/joint_states"]))).msg
    stamp, state = state_from_message(rail, msg)
    assert stamp == pytest.approx(500.0)
    assert state.tolist() == pytest.approx([world.truth.trajectories["rail"].states[0, 0]])
    base, rail_entry = ROBOTS["robots"]
    with pytest.raises(RobotSetError, match=r"'linear_axis' robot has 1 joint\(s\)"):
        robot_set_from_dict({"robots": [base, {**rail_entry, "joints": ["a", "b"]}]})
    with pytest.raises(RobotSetError, match="'controllers' is only for kind 'manipulator', not 'linear_axis'"):
        robot_set_from_dict({"robots": [base, {**rail_entry, "controllers": {"c": ["carriage"]}}]})


@pytest.fixture(scope="module")
def model(world) -> Path:
    out = world.root / "model.safetensors"
    code = main(
        ["train", str(world.data), "--robots", str(world.robots_file), "--out", str(out), "--recipe", "defaults"]
        + ["--predictor", "head", "--quiet"]
    )
    assert code == 0 and out.is_file()
    return out


def transferred(world, model: Path, source: str, target: str, tmp: Path) -> tuple[np.ndarray, np.ndarray]:
    """`corr-transfer transfer` from the held-out task's `source` bag: the target's command as (times, states)."""
    out = tmp / f"{source}_to_{target}"
    code = main(["transfer", str(model), "--source", source, "--bag", str(world.new), "--out", str(out)])
    assert code == 0
    robot = world.robots[target]
    (command,) = [m.msg for m in read_messages(out, [robot.command_topic])]
    return command_to_arrays(robot, command)


def test_transfers_from_the_new_kind_to_a_base(world, model, tmp_path):
    times, states = transferred(world, model, "rail", "base", tmp_path)
    truth = world.truth.trajectories["base"]
    assert times[-1] == pytest.approx(truth.duration, rel=0.05)
    expected = truth.at_phases(np.linspace(0.0, 1.0, len(times)))
    error = np.hypot(*(states[:, :2] - expected[:, :2]).T)
    spread = np.ptp(expected[:, :2], axis=0).max()
    assert error.mean() < 0.1 * spread, (error.mean(), spread)


def test_transfers_from_a_base_to_the_new_kind(world, model, tmp_path):
    times, states = transferred(world, model, "base", "rail", tmp_path)
    truth = world.truth.trajectories["rail"]
    assert states.shape == (len(times), 1) and times[-1] == pytest.approx(AXIS_TIMING[1], rel=0.05)
    expected = truth.at_phases(np.linspace(0.0, 1.0, len(times)))
    assert np.abs(states - expected).mean() < 0.1 * np.ptp(expected), np.abs(states - expected).mean()


def test_an_unknown_kind_is_refused_at_load_naming_the_known_ones(world):
    unregister_kind(AXIS)
    try:
        with pytest.raises(RobotSetError) as caught:
            load_robot_set(world.robots_file)
        said = "unknown robot kind 'linear_axis' in robot 'rail': known kinds are manipulator, mobile"
        assert said in str(caught.value)
        assert str(world.robots_file) in str(caught.value)
    finally:
        register_kind(LinearAxisKind)


def test_a_network_trains_on_the_new_kind_and_transfers_to_it(world, tmp_path):
    """The blended CNMP (tiny, 60 steps): trained on the kind's bags, it writes a timed, finite carriage
    trajectory from the base's held-out bag."""
    out = tmp_path / "network.safetensors"
    sizes = ["--encoder-layers", "16,16", "--decoder-layers", "16,16", "--batch-size", "8", "--eval-every", "30"]
    code = main(
        ["train", str(world.data), "--robots", str(world.robots_file), "--out", str(out), "--recipe", "defaults"]
        + ["--steps", "60", "--seed", "1", *sizes, "--quiet"]
    )
    assert code == 0
    times, states = transferred(world, out, "base", "rail", tmp_path)
    assert states.shape == (100, 1) and np.all(np.isfinite(states))
    assert np.all(np.diff(times) > 0) and times[-1] == pytest.approx(AXIS_TIMING[1], rel=0.05)


def test_the_registry_refuses_a_second_class_under_a_name_and_fields_no_robot_holds(axis_kind):
    class Impostor(LinearAxisKind):
        pass

    with pytest.raises(ValueError, match="'linear_axis' is already registered"):
        register_kind(Impostor)

    class Wheeled(LinearAxisKind):
        name: ClassVar[str] = "wheeled"
        fields: ClassVar[tuple[str, ...]] = ("wheel_radius",)

    with pytest.raises(ValueError, match=r"unknown field\(s\) \['wheel_radius'\]"):
        register_kind(Wheeled)
    assert robot_set_from_dict(ROBOTS)["rail"].kind_spec.__class__ is LinearAxisKind
