"""The typed interfaces (package corr_transfer_interfaces), loaded lazily, and conversions between
them and the core's arrays.

corr_transfer_interfaces is a rosidl package that colcon builds (run.sh builds it into .colcon/);
a bare `pip install` of corr_transfer has no such package. The nodes must start either way, so
they never import it at module level: `typed(logger)` gives the generated modules, or None after
logging once (per process) why not, and the node keeps its std_srvs/std_msgs interfaces.

The conversions take the module namespace `typed()` returned (`iface`), so this file imports
nothing generated. Observations become (phases, states) arrays as corr_transfer.model takes them;
GeneratedTrajectory and the status record become messages. Used by trainer_node (Train action)
and meant for transfer_node (Condition service, TransferStatus).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from corr_transfer.data.states import (
    StateError,
    split_seconds,
    stamp_seconds,
    state_from_message,
    unwrap_angles,
)
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.nodes.common import ros_types
from corr_transfer.nodes.output_messages import command_message
from corr_transfer.robots import Robot

PACKAGE = "corr_transfer_interfaces"
NAN = float("nan")
# The RobotObservations field that carries each state message type, the TargetTrajectory field each command type.
OBSERVATION_FIELDS = {"sensor_msgs/msg/JointState": "joint_states", "nav_msgs/msg/Odometry": "odometry"}
TARGET_FIELDS = {"trajectory_msgs/msg/JointTrajectory": "joint_trajectory", "nav_msgs/msg/Path": "path"}

_loaded: dict[str, Any] = {}


def typed(logger=None) -> SimpleNamespace | None:
    """SimpleNamespace(msg, srv, action) of corr_transfer_interfaces, or None where it is unusable.

    Unusable: not importable (not built, or its install not on PYTHONPATH), or importable without
    its type support libraries (LD_LIBRARY_PATH not set before Python started). The first call
    that passes a logger after a failure logs the reason, once per process.
    """
    if "value" not in _loaded:
        try:
            from rclpy.type_support import check_for_type_support

            from corr_transfer_interfaces import action, msg, srv

            for kind in (msg.TransferStatus, msg.RobotObservations, srv.Condition, action.Train):
                check_for_type_support(kind)
            _loaded["value"], _loaded["why"] = SimpleNamespace(msg=msg, srv=srv, action=action), ""
        except Exception as exc:  # ImportError, UnsupportedTypeSupport, a broken build: all mean "not here"
            _loaded["value"], _loaded["why"] = None, f"{type(exc).__name__}: {exc}"
    if _loaded["value"] is None and logger is not None and not _loaded.get("logged"):
        _loaded["logged"] = True
        logger.warning(
            f"typed interfaces unavailable ({PACKAGE} cannot be used: {_loaded['why']}); the "
            f"std_srvs/std_msgs interfaces work as before. To have them, build {PACKAGE} with "
            f"colcon (bash run.sh builds it into .colcon/) and set LD_LIBRARY_PATH and PYTHONPATH "
            f"to its install (source install/setup.bash) before starting the node"
        )
    return _loaded["value"]


def unavailable_reason() -> str:
    """Why typed() returned None ('' when it did not, or was not called yet)."""
    return _loaded.get("why", "")


# --------------------------------------------------------------------------- small pieces


def time_msg(seconds: float):
    """builtin_interfaces/Time of float seconds."""
    from builtin_interfaces.msg import Time

    sec, nanosec = split_seconds(seconds)
    return Time(sec=sec, nanosec=nanosec)


def _duration(seconds: float):
    from builtin_interfaces.msg import Duration

    sec, nanosec = split_seconds(seconds)
    return Duration(sec=sec, nanosec=nanosec)


def percentiles(iface, values: Sequence[float] | np.ndarray | Mapping | None):
    """Percentiles msg of raw samples, or of the JSON status's {"p50", "p99", "max", "n"} (None: none)."""
    if isinstance(values, Mapping):
        return iface.msg.Percentiles(
            n=int(values.get("n", 0)),
            p50=float(values.get("p50", NAN)),
            p99=float(values.get("p99", NAN)),
            max=float(values.get("max", NAN)),
        )
    values = np.asarray(values if values is not None else [], dtype=np.float64)
    if not len(values):
        return iface.msg.Percentiles(n=0, p50=NAN, p99=NAN, max=NAN)
    return iface.msg.Percentiles(
        n=len(values),
        p50=float(np.percentile(values, 50)),
        p99=float(np.percentile(values, 99)),
        max=float(values.max()),
    )


# --------------------------------------------------------------------------- observations in


@dataclass
class ConditionInput:
    """A Condition request read into the model's terms."""

    observations: dict[str, tuple[np.ndarray, np.ndarray]]  # robot -> (phases (n,), states (n, D))
    weights: dict[str, float] | None  # blend weights, None: p = 1 (one robot) or shares by observation counts
    targets: list[str]  # robots to generate, in the model's order
    count: int  # observations over all robots


def observations_message(
    iface,
    robot: Robot,
    stamps: Sequence[float],
    states: np.ndarray,
    phases: Sequence[float] | None = None,
    weight: float = 0.0,
):
    """RobotObservations of one robot's (stamps (n,), states (n, D)) in the robot set's units, as a
    client fills it: its kind's state messages (JointState: names = the robot's joints; Odometry: yaw as a
    quaternion) in the field for their type."""
    out = iface.msg.RobotObservations(
        robot=robot.name, weight=float(weight), phases=[float(p) for p in (phases if phases is not None else [])]
    )
    samples = getattr(out, _field(OBSERVATION_FIELDS, robot, robot.state_type, "RobotObservations"))
    types = ros_types()
    for stamp, state in zip(stamps, np.asarray(states, dtype=np.float64)):
        samples.append(robot.kind_spec.state_message(types, robot, float(stamp), state, None))
    return out


def _field(fields: dict[str, str], robot: Robot, type_name: str, message: str) -> str:
    """The field of `message` that carries the robot's `type_name` messages; ValueError when none does."""
    if type_name not in fields:
        raise ValueError(
            f"robot '{robot.name}' (kind '{robot.kind}'): {message} has no field for {type_name} "
            f"(only {', '.join(fields)})"
        )
    return fields[type_name]


def condition_input(model, request, max_phase: float | None = None) -> ConditionInput:
    """A Condition.Request's observations as phases and states per robot; raises ValueError (StateError,
    or ConditioningError from corr_transfer.model) with a message a caller can act on.

    Stamps map to phase as on the state topic: (stamp - request.start) over the robot's demonstrated
    duration, `start` defaulting to the earliest stamp of the request; explicit `phases` replace that.
    """
    from corr_transfer.model.correspondence import ConditioningError

    if not request.observations:
        raise ConditioningError("no observations in the request")
    read: dict[str, tuple[np.ndarray, np.ndarray, bool]] = {}  # robot -> (times or phases, states, are phases)
    weights: dict[str, float] = {}
    for entry in request.observations:
        name = entry.robot
        if name not in model.robots:
            raise ConditioningError(f"unknown robot '{name}' (model has {', '.join(model.robots.names)})")
        if name in read:
            raise ConditioningError(f"robot '{name}' appears twice in the observations")
        robot = model.robots[name]
        try:
            wanted = _field(OBSERVATION_FIELDS, robot, robot.state_type, "RobotObservations")
        except ValueError as exc:
            raise ConditioningError(str(exc)) from None
        samples = getattr(entry, wanted)
        unwanted = " or ".join(f for f in OBSERVATION_FIELDS.values() if f != wanted and getattr(entry, f))
        if unwanted:
            raise ConditioningError(f"robot '{name}' is a {robot.kind} robot: fill {wanted}, not {unwanted}")
        if not samples:
            raise ConditioningError(f"robot '{name}': no observations ({wanted} is empty)")
        stamps, states = np.empty(len(samples)), np.empty((len(samples), robot.state_size))
        for i, msg in enumerate(samples):
            try:
                stamps[i], states[i] = state_from_message(robot, msg)
            except StateError as exc:
                raise StateError(f"{wanted}[{i}]: {exc}") from None
        states = unwrap_angles(robot, states)  # a yaw continuous across +-pi, as the node keeps it on the topic
        given = np.asarray(entry.phases, dtype=np.float64)
        if len(given):
            if len(given) != len(samples):
                raise ConditioningError(f"robot '{name}': {len(given)} phases for {len(samples)} observations")
            read[name] = (given, states, True)
        else:
            read[name] = (stamps, states, False)
        if not (math.isfinite(entry.weight) and entry.weight >= 0.0):
            raise ConditioningError(f"robot '{name}': weight {entry.weight} is not a non-negative number")
        weights[name] = float(entry.weight)
    stamped = [t for t, _, are_phases in read.values() if not are_phases]
    if stamp_seconds(request.start) > 0.0:
        start = stamp_seconds(request.start)
    else:
        start = min(float(t.min()) for t in stamped) if stamped else 0.0
    observations = {}
    for name, (values, states, are_phases) in read.items():
        phases = values if are_phases else model.phase_of(name, values - start)
        if not np.all(np.isfinite(phases)):
            raise ConditioningError(f"robot '{name}': non-finite phases")
        if phases.min() < 0.0:
            raise ConditioningError(
                f"robot '{name}': an observation before phase 0 (phase {phases.min():.3f}: "
                "stamped before the request's start)"
            )
        if max_phase is not None and phases.max() > max_phase:
            raise ConditioningError(
                f"robot '{name}': an observation past phase {max_phase:g} "
                f"(phase {phases.max():.3f}; the robot ran longer than demonstrated)"
            )
        observations[name] = (np.asarray(phases, dtype=np.float64), states)
    blend = None  # one robot: p = 1 whatever its weight; several, all 0: shares by observation counts
    if len(observations) > 1 and any(w > 0.0 for w in weights.values()):
        unset = [n for n, w in weights.items() if w == 0.0]
        if unset:
            raise ConditioningError(
                f"robot {', '.join(repr(n) for n in unset)}: weight 0 beside positive ones; give every observed "
                "robot a positive weight, or none (all 0: shares by observation counts)"
            )
        blend = weights
    unknown = [t for t in request.targets if t not in model.robots]
    if unknown:
        raise ConditioningError(
            f"unknown target robot(s) {', '.join(unknown)} (model has {', '.join(model.robots.names)})"
        )
    if request.targets:
        targets = [n for n in model.robots.names if n in set(request.targets)]
    else:
        targets = [n for n in model.robots.names if n not in observations]
    if not targets:
        raise ConditioningError("no target robot: every robot of the model is observed; name targets")
    return ConditionInput(observations, blend, targets, sum(len(p) for p, _ in observations.values()))


def generate(model, condition: ConditionInput, points: int, knots: int = 0) -> dict[str, GeneratedTrajectory]:
    """Every target's trajectory over phase 0..1 in `points` steps, timed by its demonstrated duration
    (correspondence.generate_from: as CorrespondenceModel.transfer does for one source; `knots` as there)."""
    from corr_transfer.model.correspondence import generate_from

    return generate_from(
        model, condition.observations, max(2, int(points)), condition.weights, condition.targets, knots=knots
    )


# --------------------------------------------------------------------------- trajectories out


def trajectory_std(iface, robot: Robot, trajectory: GeneratedTrajectory, start_seconds: float):
    """TrajectoryStd: the trajectory's standard deviation per point, row-major (points x dimensions)."""
    sec, nanosec = split_seconds(start_seconds)
    out = iface.msg.TrajectoryStd(
        robot=robot.name,
        names=list(robot.dimensions),
        time_from_start=[_duration(float(t)) for t in trajectory.times],
        std=np.asarray(trajectory.std, dtype=np.float64).ravel().tolist(),
    )
    out.header.stamp.sec, out.header.stamp.nanosec = sec, nanosec
    out.header.frame_id = robot.kind_spec.command_frame(robot)
    return out


def std_arrays(msg) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(times from start (T,), names, std (T, D)) of a TrajectoryStd."""
    names = list(msg.names)
    times = np.array([d.sec + d.nanosec * 1e-9 for d in msg.time_from_start])
    return times, names, np.asarray(msg.std, dtype=np.float64).reshape(len(times), len(names))


def target_trajectory(
    iface,
    types,
    robot: Robot,
    trajectory: GeneratedTrajectory | None,
    start_seconds: float,
    note: str = "",
    std: GeneratedTrajectory | None = None,
):
    """TargetTrajectory of one robot. `trajectory` None: refused (the note says why); `types` is
    corr_transfer.nodes.common.ros_types(); `std` the trajectory whose std to report (default: it)."""
    out = iface.msg.TargetTrajectory(robot=robot.name, kind=robot.kind, note=note, refused=trajectory is None)
    if trajectory is not None:
        command = command_message(types, robot, trajectory, start_seconds)  # what is sent: with velocities
        setattr(out, _field(TARGET_FIELDS, robot, robot.command_type, "TargetTrajectory"), command)
    source = std if std is not None else trajectory
    if source is not None:
        out.std = trajectory_std(iface, robot, source, start_seconds)
    return out


# --------------------------------------------------------------------------- status


def transfer_status(iface, record: Mapping[str, Any], stamp: float, state: str = ""):
    """TransferStatus of the transfer node's ~/status JSON record (its keys; absent ones take defaults).

    Beyond the JSON's keys it reads, when present: buffer_capacity, queue_depth, last_skip,
    last_condition_ms, last_condition_stamp (seconds), model_loaded.
    """
    out = iface.msg.TransferStatus(
        state=state,
        model=str(record.get("model") or ""),
        source=str(record.get("source") or ""),
        online=bool(record.get("online", False)),
        error=str(record.get("error") or ""),
        held=int(record.get("held", 0)),
        buffer_capacity=int(record.get("buffer_capacity", 0)),
        decimations=int(record.get("decimations", 0)),
        received=int(record.get("received", 0)),
        skipped=int(record.get("skipped", 0)),
        last_skip=str(record.get("last_skip") or ""),
        source_publishers=int(record.get("source_publishers", 0)),
        queue_depth=int(record.get("queue_depth", 0)),
        conditionings=int(record.get("conditionings", 0)),
        last_condition_ms=float(record["last_condition_ms"]) if record.get("last_condition_ms") is not None else NAN,
        lag_s=percentiles(iface, record.get("lag_s")),
        condition_ms=percentiles(iface, record.get("condition_ms")),
    )
    out.model_loaded = bool(record["model_loaded"]) if "model_loaded" in record else bool(out.model) and not out.error
    if record.get("last_condition_stamp"):
        out.last_condition_stamp = time_msg(float(record["last_condition_stamp"]))
    out.header.stamp = time_msg(stamp)
    return out


# --------------------------------------------------------------------------- training


def train_feedback(iface, record: Mapping[str, Any], carried: dict[str, Any]):
    """Train.Feedback of one trainer ~/progress record. `carried` keeps the search's trial, fold and
    scores (and the last loss) across records, so feedback while refitting still shows the best score."""
    for key in ("trial", "trials", "fold", "folds", "score", "best", "loss", "val_error", "stage", "steps"):
        if record.get(key) is not None:
            carried[key] = record[key]

    def number(key: str) -> float:
        value = carried.get(key)
        return float(value) if value is not None else NAN

    return iface.action.Train.Feedback(
        state=str(record.get("state", "")),
        stage=str(carried.get("stage", "")),
        step=max(0, int(record.get("step", carried.get("step", 0)) or 0)),
        steps=max(0, int(carried.get("steps", 0))),
        trial=int(carried.get("trial", 0)),
        trials=int(carried.get("trials", 0)),
        fold=int(carried.get("fold", 0)),
        folds=int(carried.get("folds", 0)),
        score=number("score"),
        best_score=number("best"),
        loss=number("loss"),
        val_error=number("val_error"),
        elapsed=float(record.get("elapsed", 0.0)),
        message=str(record.get("message", "")),
    )


def train_result(iface, record: Mapping[str, Any], summary: Mapping[str, Any] | None = None):
    """Train.Result of the trainer's final ~/progress record ("done", "cancelled" or "failed") and, for
    a written model, the training summary."""
    summary = summary or {}
    held_out = record.get("val_error", summary.get("held_out_error"))
    resumed = record.get("resumed")
    return iface.action.Train.Result(
        success=record.get("state") == "done" and bool(record.get("model")),
        message=str(record.get("message", "")),
        model_path=str(record.get("model") or ""),
        held_out_error=float(held_out) if held_out is not None else NAN,
        final_loss=float(record["loss"]) if record.get("loss") is not None else NAN,
        steps_run=max(0, int(record.get("step", 0) or 0)),
        seconds=float(summary.get("seconds", record.get("elapsed", 0.0))),
        resumed_from_step=int(resumed) if resumed is not None else -1,
    )
