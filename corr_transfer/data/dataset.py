"""Datasets: folders of bags -> paired demonstrations, and demonstrations -> bags.

A bag holding the state topics of every robot is one paired demonstration. Bags
holding only some robots pair up across bags by their `corr_transfer.task` label.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from corr_transfer.data.bag_reader import bag_task, bag_topics, find_bags, read_messages
from corr_transfer.data.bag_writer import BagWriter
from corr_transfer.data.bags import BAG_TYPES, SENSOR_QOS, BagError
from corr_transfer.data.demonstration import Demonstration, DemonstrationError, RobotTrajectory
from corr_transfer.data.states import (
    StateError,
    align_turns,
    state_from_message,
    unwrap_angles,
)
from corr_transfer.robots import Robot, RobotSet


class DatasetError(ValueError):
    """A dataset cannot be turned into demonstrations; the message names the bag."""


@dataclass
class RobotRecording:
    """One robot's states read from one bag, with what was skipped and why."""

    trajectory: RobotTrajectory
    skipped: dict[str, int] = field(default_factory=dict)


def read_robot(path: Path, robot: Robot) -> RobotRecording:
    """One robot's trajectory from a bag's state topic.

    Stamps come from message headers (the bag's receive time where a header is
    zero). Messages that cannot give a state (a missing joint, non-finite values)
    and repeated stamps are skipped and counted; yaw is unwrapped.
    """
    stamps: list[float] = []
    states: list[np.ndarray] = []
    skipped: dict[str, int] = defaultdict(int)
    last_error = ""
    for item in read_messages(path, [robot.state_topic]):
        if item.msgtype != robot.state_type:
            raise DatasetError(
                f"{path}: topic {robot.state_topic} carries {item.msgtype}, "
                f"robot '{robot.name}' needs {robot.state_type}"
            )
        try:
            stamp, state = state_from_message(robot, item.msg)
        except StateError as exc:
            skipped[exc.kind] += 1
            last_error = str(exc)
            continue
        stamps.append(stamp if stamp > 0 else item.stamp_ns * 1e-9)
        states.append(state)
    if len(states) < 2:
        why = f"; last problem: {last_error}" if last_error else ""
        raise DatasetError(
            f"{path}: robot '{robot.name}' has {len(states)} usable message(s) "
            f"on {robot.state_topic} (need at least 2){why}"
        )
    order = np.argsort(np.asarray(stamps), kind="stable")
    stamp_arr = np.asarray(stamps)[order]
    state_arr = np.asarray(states)[order]
    keep = np.concatenate([[True], np.diff(stamp_arr) > 0])
    if not keep.all():
        skipped["repeated stamp"] += int((~keep).sum())
    state_arr = unwrap_angles(robot, state_arr[keep])
    try:
        trajectory = RobotTrajectory(stamp_arr[keep], state_arr)
    except DemonstrationError as exc:
        raise DatasetError(f"{path}: robot '{robot.name}': {exc}") from None
    return RobotRecording(trajectory, dict(skipped))


def read_dataset(folder: str | Path, robots: RobotSet) -> list[Demonstration]:
    """Every paired demonstration in a dataset folder, in a stable order.

    Raises DatasetError naming the bag for: no bags, a bag with no state topic of
    the set, a robot recorded twice for one task, and tasks that miss a robot.
    """
    try:
        bags = find_bags(folder)
    except BagError as exc:
        raise DatasetError(str(exc)) from None
    complete: list[Demonstration] = []
    by_task: dict[str, dict[str, tuple[Path, RobotTrajectory]]] = defaultdict(dict)
    for path in bags:
        try:
            topics = bag_topics(path)
            task = bag_task(path)
        except BagError as exc:
            raise DatasetError(str(exc)) from None
        present = [r for r in robots if r.state_topic in topics]
        if not present:
            wanted = ", ".join(r.state_topic for r in robots)
            raise DatasetError(
                f"{path}: no state topic of the robot set ({wanted}); bag has {sorted(topics) or 'no topics'}"
            )
        try:
            recordings = {r.name: read_robot(path, r).trajectory for r in present}
        except BagError as exc:
            raise DatasetError(str(exc)) from None
        if len(present) == len(robots):
            complete.append(Demonstration(task or path.name, recordings, [str(path)]))
            continue
        if task is None:
            missing = [r.name for r in robots if r.name not in recordings]
            raise DatasetError(
                f"{path}: holds only {sorted(recordings)} and no "
                f"'corr_transfer.task' label to pair it with bags of {missing}"
            )
        for name, trajectory in recordings.items():
            if name in by_task[task]:
                raise DatasetError(
                    f"task '{task}': robot '{name}' is recorded in both {by_task[task][name][0]} and {path}"
                )
            by_task[task][name] = (path, trajectory)
    for task, parts in sorted(by_task.items()):
        missing = [r.name for r in robots if r.name not in parts]
        if missing:
            found = ", ".join(f"{n} in {p.name}" for n, (p, _) in sorted(parts.items()))
            raise DatasetError(f"task '{task}' is unpaired: no bag has robot(s) {missing} (found {found})")
        complete.append(
            Demonstration(task, {n: t for n, (_, t) in parts.items()}, sorted({str(p) for p, _ in parts.values()}))
        )
    if not complete:
        raise DatasetError(f"{folder}: no paired demonstrations")
    return align_yaw_turns(complete, robots)


def align_yaw_turns(demos: list[Demonstration], robots: RobotSet) -> list[Demonstration]:
    """Every robot's angles (a base's yaw) on the turn of its first demonstration's (data/states.align_turns),
    so that a base that starts facing +-pi is not trained on two headings a full turn apart."""
    for robot in robots:
        if not robot.kind_spec.angle_dimensions(robot) or not demos:
            continue
        first = demos[0].trajectories[robot.name]
        for demo in demos[1:]:
            trajectory = demo.trajectories[robot.name]
            aligned = align_turns(robot, trajectory.states, first.at_phases(trajectory.phases))
            if not np.array_equal(aligned, trajectory.states):
                demo.trajectories[robot.name] = RobotTrajectory(trajectory.stamps, aligned)
    return demos


def dataset_digest(demos: list[Demonstration], robots: RobotSet) -> str:
    """SHA-256 over the demonstrations' stamps and states, robot by robot."""
    h = hashlib.sha256()
    for demo in demos:
        h.update(demo.task.encode())
        for name in robots.names:
            traj = demo.trajectories[name]
            h.update(np.ascontiguousarray(traj.stamps).tobytes())
            h.update(np.ascontiguousarray(traj.states).tobytes())
    return h.hexdigest()


def state_message(robot: Robot, stamp: float, state: np.ndarray, joint_order: list[str] | None = None) -> Any:
    """A rosbags state message of the robot's kind (JointState, Odometry) holding `state` at `stamp` seconds.

    `joint_order` writes the joints in another order than the robot set's (the
    reader matches by name, so a bag may list them in any order).
    """
    return robot.kind_spec.state_message(BAG_TYPES, robot, stamp, state, joint_order)


def write_demonstration(
    path: str | Path,
    demo: Demonstration,
    robots: RobotSet,
    names: list[str] | None = None,
    label: bool = True,
    joint_orders: dict[str, list[str]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write (some robots of) a demonstration as one MCAP bag, as the recorder does.

    `names` picks the robots (default: all, a paired bag); `label` stores the task
    under `corr_transfer.task` so partial bags pair up.
    """
    names = names or robots.names
    joint_orders = joint_orders or {}
    with BagWriter(path, task=demo.task if label else None, overwrite=overwrite) as writer:
        events = []
        for name in names:
            robot = robots[name]
            writer.add_topic(robot.state_topic, robot.state_type, SENSOR_QOS)
            traj = demo.trajectories[name]
            for stamp, state in zip(traj.stamps, traj.states):
                events.append((stamp, robot.state_topic, state_message(robot, stamp, state, joint_orders.get(name))))
        for stamp, topic, msg in sorted(events, key=lambda e: e[0]):
            writer.write(topic, msg, int(round(stamp * 1e9)))
    return Path(path)
