"""transfer_node's trajectory messages, serialised from a template per robot instead of built afresh.

A 100-point JointTrajectory or Path is hundreds of rclpy objects: building the two of a conditioning took
~1.1 ms and rclpy's conversion on publish ~0.6 ms more, as long as the inference (issue 41). Here each
robot's message is serialised once (CDR, by rclpy), the byte offsets of every value that changes are found,
and a publication writes the new values there with numpy and publishes the bytes (`Publisher.publish`
takes serialised messages; a lifecycle publisher too).

- One template per robot (and controller), for the most points seen: n points are its first n elements.
  This works because JointTrajectory.points and Path.poses are serialised last and an element's bytes do
  not depend on later ones; the sequence's count is patched. The point count of spliced trajectories varies
  from one publication to the next, so a template per count would be remade all the time.
- Offsets are found, not computed: a message whose values are unique markers is serialised and each
  marker's bytes looked up (the layout, padding and byte order are Fast CDR's, whatever they are).
  A template is checked when made: filled at several point counts, deserialised, it must equal what
  output_messages' builders make of the same trajectory; otherwise (or for points beyond
  TEMPLATE_MAX_POINTS, stamps outside a Time, trajectories without velocities) the message is built as
  before, so nothing depends on the check passing.
- What is returned is immutable bytes: nothing kept from one publication (the last trajectory, kept as
  arrays for splicing) can be changed by the next. Action goals keep their message, so they are still
  built (output_messages).

Padding bytes are whatever rclpy's serialisation left there, as in any message rclpy publishes.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message

from corr_transfer.data.states import split_seconds
from corr_transfer.nodes.output_messages import command_message, controller_part
from corr_transfer.robots import JOINT_TRAJECTORY_TYPE, PATH_TYPE, Robot

if TYPE_CHECKING:
    from corr_transfer.data.trajectory import GeneratedTrajectory

TEMPLATE_MAX_POINTS = 5000  # beyond, messages are built (a template's index arrays grow with its points)
CACHE_SIZE = 64  # templates kept; beyond, all are dropped (robot sets changed many times)
_INT32 = 2**31


class SerializedTemplate:
    """One message type's CDR bytes with up to `points` elements, and where each changing value lies.

    `make(values, n)` builds the message (rclpy objects) from `values`: name -> array, (per,) for the
    header's fields, (n, per) for each element's; `fields` names them: name -> (per, "f8" or "time",
    whether it belongs to each element). "time" values are (sec, nanosec) pairs. Raises ValueError when a
    marker is not found exactly once or the sequence count cannot be located.
    """

    def __init__(self, make: Callable[[dict, int], Any], fields: dict[str, tuple[int, str, bool]], points: int):
        self.points = points
        # Markers new to this process for every template: the serialised buffer's padding is uninitialised
        # memory, which may still hold an earlier template's markers (a fixed seed found them twice).
        rng = np.random.default_rng(next(_MARKER_SEEDS))
        marked = {}
        for name, (per, kind, each) in fields.items():
            shape = (points, per) if each else (per,)
            if kind == "f8":
                marked[name] = rng.uniform(1.0, 2.0, shape)  # random mantissas: unique 8-byte patterns
            else:
                marked[name] = (rng.integers(10**8, 2 * 10**9, shape), rng.integers(10**8, 10**9, shape))
        msg = make(marked, points)
        data = bytes(serialize_message(msg))
        self._order = "<" if data[1] & 1 else ">"  # the encapsulation: CDR_LE ids are odd
        self._index: dict[str, tuple[np.ndarray, str, bool]] = {}
        first, ends = len(data), np.zeros(points, dtype=np.int64)
        for name, (per, kind, each) in fields.items():
            patterns = self._bytes(kind, marked[name]).reshape(-1, 8)
            starts = np.array([_find_once(data, p.tobytes(), name) for p in patterns], dtype=np.intp)
            starts = starts.reshape((points, per) if each else (1, per))
            index = (starts[:, :, None] + np.arange(8)).reshape(len(starts), per * 8)
            self._index[name] = (index, kind, each)
            if each:
                first = min(first, int(starts[0].min()))
                ends = np.maximum(ends, starts.max(axis=1) + 8)
        self._ends = ends  # byte length of the message with 1, 2, ... elements (the last field ends each one)
        self._buffer = bytearray(data[: int(ends[-1])])
        self._u8 = np.frombuffer(self._buffer, dtype=np.uint8)
        self._count = self._locate_count(make, marked, data, first)

    def _bytes(self, kind: str, values: Any) -> np.ndarray:
        """The values' bytes in the template's byte order, one row of 8 per value (a time: sec, nanosec)."""
        if kind == "f8":
            return np.ascontiguousarray(values, dtype=self._order + "f8").view(np.uint8).reshape(-1, 8)
        sec, nsec = values
        pair = np.empty((np.size(sec), 2), dtype=self._order + "u4")
        pair[:, 0] = np.asarray(sec, dtype=np.int64).reshape(-1) % 2**32  # int32 as its two's complement bits
        pair[:, 1] = np.asarray(nsec, dtype=np.int64).reshape(-1)
        return pair.view(np.uint8).reshape(-1, 8)

    def _locate_count(self, make: Callable[[dict, int], Any], marked: dict, data: bytes, first: int) -> int:
        """The offset of the sequence's count: the one place before the first element holding the count
        with all elements and the count minus one with one element fewer (padding bytes, uninitialised
        memory, differ between serialisations, so a plain comparison would not do)."""
        fewer = {}
        for name, value in marked.items():
            _, kind, each = self._index[name]
            if not each:
                fewer[name] = value
            elif kind == "f8":
                fewer[name] = value[:-1]
            else:
                fewer[name] = (value[0][:-1], value[1][:-1])
        other = bytes(serialize_message(make(fewer, self.points - 1)))
        count = np.dtype(self._order + "u4")
        want, less = np.array(self.points, count).tobytes(), np.array(self.points - 1, count).tobytes()
        found = [o for o in range(first - 3) if data[o : o + 4] == want and other[o : o + 4] == less]
        if len(found) != 1:
            raise ValueError(f"the sequence count is not found once before offset {first} ({found})")
        return found[0]

    def fill(self, values: dict[str, Any], n: int) -> bytes:
        """The serialised message with n <= points elements and these values (as for `make`)."""
        for name, (index, kind, each) in self._index.items():
            rows = index[:n] if each else index
            self._u8[rows] = self._bytes(kind, values[name]).reshape(rows.shape)
        self._u8[self._count : self._count + 4] = np.frombuffer(
            np.array(n, dtype=self._order + "u4").tobytes(), dtype=np.uint8
        )
        return bytes(memoryview(self._buffer)[: int(self._ends[n - 1])])


_MARKER_SEEDS = itertools.count(41)


def _find_once(data: bytes, pattern: bytes, name: str) -> int:
    at = data.find(pattern)
    if at < 0 or data.find(pattern, at + 1) >= 0:
        raise ValueError(f"a marker of '{name}' is found {'no' if at < 0 else 'more than one'} time(s)")
    return at


def _split(seconds: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(sec, nanosec) arrays of each element, as data/trajectory.py `_split_all` splits them (round half to
    even of seconds * 1e9); None when one is not finite or outside a builtin_interfaces Time."""
    if not (np.all(np.isfinite(seconds)) and np.all(np.abs(seconds) < 9e9)):
        return None
    total = np.rint(seconds * 1e9).astype(np.int64)
    sec, nsec = total // 1_000_000_000, total % 1_000_000_000
    if np.any(sec < -_INT32) or np.any(sec >= _INT32):
        return None
    return sec, nsec


def _header_stamp(start_seconds: float) -> tuple[np.ndarray, np.ndarray] | None:
    if not math.isfinite(start_seconds):
        return None
    sec, nsec = split_seconds(start_seconds)  # the builders' own split of a header stamp
    if not -_INT32 <= sec < _INT32:
        return None
    return np.array([sec]), np.array([nsec])


def _rates(trajectory: GeneratedTrajectory) -> tuple[np.ndarray, np.ndarray] | None:
    """The trajectory's velocities and accelerations when command_message puts them in the points."""
    velocities = getattr(trajectory, "velocities", None)
    accelerations = getattr(trajectory, "accelerations", None)
    shape = np.shape(trajectory.mean)
    if velocities is None or accelerations is None or np.shape(velocities) != shape or np.shape(accelerations) != shape:
        return None
    return np.asarray(velocities, dtype=np.float64), np.asarray(accelerations, dtype=np.float64)


class MessageTemplates:
    """The command messages ControllerOutputs publishes: serialised bytes from a checked template where one
    can be made (see the module docstring), else the message built by output_messages' builders."""

    def __init__(self, types: SimpleNamespace, logger: Any = None) -> None:
        self._types = types  # common.ros_types()
        self._logger = logger
        self._cache: dict[tuple, SerializedTemplate | None] = {}

    def command(self, robot: Robot, trajectory: GeneratedTrajectory, start_seconds: float) -> bytes | Any:
        """The robot's command_topic message (JointTrajectory or Path) for `trajectory`, as
        output_messages.command_message builds it."""
        data = self._fill(robot, None, _columns(robot, None), trajectory, start_seconds)
        return data if data is not None else command_message(self._types, robot, trajectory, start_seconds)

    def controller(
        self, robot: Robot, controller: Any, trajectory: GeneratedTrajectory, start_seconds: float
    ) -> bytes | Any:
        """The controller's part of the robot's JointTrajectory, as output_messages.controller_part
        makes it."""
        joints = tuple(controller.joints)
        data = self._fill(robot, joints, _columns(robot, joints), trajectory, start_seconds)
        if data is not None:
            return data
        return controller_part(
            self._types, robot, controller, command_message(self._types, robot, trajectory, start_seconds)
        )

    def template(self, robot: Robot, joints: tuple[str, ...] | None, n: int) -> SerializedTemplate | None:
        """The checked template for the robot's command (joints None) or a controller's part (its joints)
        with at least n points; None when there is none (messages are then built)."""
        key = (robot.command_type, robot.name, tuple(robot.joints), robot.frame_id, joints)
        held = self._cache.get(key, False)
        if held is None or (held and held.points >= n):
            return held
        if n > TEMPLATE_MAX_POINTS:
            return None
        if len(self._cache) >= CACHE_SIZE:
            self._cache.clear()
        points = max(n, held.points if held else 0)
        try:
            made = self._make(robot, joints, points)
        except Exception as exc:  # ValueError from the checks, or anything rclpy says: build them instead
            made = None
            if self._logger is not None:
                self._logger.warning(
                    f"no serialised template for '{robot.name}'"
                    + (f" {list(joints)}" if joints else "")
                    + f" ({exc}): its messages are built for each publication"
                )
        self._cache[key] = made
        return made

    def _fill(
        self,
        robot: Robot,
        joints: tuple[str, ...] | None,
        columns: list[int],
        trajectory: GeneratedTrajectory,
        start_seconds: float,
    ) -> bytes | None:
        values = _values(robot, columns, trajectory, start_seconds)
        if values is None:
            return None
        template = self.template(robot, joints, len(trajectory.times))
        return None if template is None else template.fill(values, len(trajectory.times))

    def _make(self, robot: Robot, joints: tuple[str, ...] | None, points: int) -> SerializedTemplate:
        """A template with `points` elements, checked against the builders at several point counts."""
        if robot.command_type not in (PATH_TYPE, JOINT_TRAJECTORY_TYPE):
            raise ValueError(f"templates are for Path and JointTrajectory commands, not {robot.command_type}")
        t = self._types
        frame = robot.kind_spec.command_frame(robot)

        def header(v: dict) -> Any:
            (sec,), (nsec,) = (np.asarray(a).tolist() for a in v["stamp"])
            return t.Header(stamp=t.Time(sec=sec, nanosec=nsec), frame_id=frame)

        def rows(v: dict, name: str) -> list:
            return np.asarray(v[name], dtype=np.float64).tolist()

        if robot.command_type == PATH_TYPE:
            fields = {"stamp": (1, "time", False), "stamps": (1, "time", True)}
            fields.update({name: (1, "f8", True) for name in ("x", "y", "qz", "qw")})

            def make(v: dict, n: int) -> Any:
                sec, nsec = (np.asarray(a).reshape(-1).tolist() for a in v["stamps"])
                x, y, qz, qw = ([row[0] for row in rows(v, name)] for name in ("x", "y", "qz", "qw"))
                poses = [
                    t.PoseStamped(
                        header=t.Header(stamp=t.Time(sec=sec[i], nanosec=nsec[i]), frame_id=frame),
                        pose=t.Pose(
                            position=t.Point(x=x[i], y=y[i], z=0.0),
                            orientation=t.Quaternion(x=0.0, y=0.0, z=qz[i], w=qw[i]),
                        ),
                    )
                    for i in range(n)
                ]
                return t.Path(header=header(v), poses=poses)

        else:
            names = list(robot.joints if joints is None else joints)
            fields = {"stamp": (1, "time", False), "times": (1, "time", True)}
            fields.update({name: (len(names), "f8", True) for name in ("positions", "velocities", "accelerations")})

            def make(v: dict, n: int) -> Any:
                sec, nsec = (np.asarray(a).reshape(-1).tolist() for a in v["times"])
                pos, vel, acc = (rows(v, name) for name in ("positions", "velocities", "accelerations"))
                points_ = [
                    t.JointTrajectoryPoint(
                        positions=pos[i],
                        velocities=vel[i],
                        accelerations=acc[i],
                        effort=[],
                        time_from_start=t.Duration(sec=sec[i], nanosec=nsec[i]),
                    )
                    for i in range(n)
                ]
                return t.JointTrajectory(header=header(v), joint_names=names, points=points_)

        for attempt in range(3):  # stale bytes may match a marker by chance: new markers, then give up
            try:
                template = SerializedTemplate(make, fields, points)
                break
            except ValueError:
                if attempt == 2:
                    raise
        self._check(robot, joints, template)
        return template

    def _check(self, robot: Robot, joints: tuple[str, ...] | None, template: SerializedTemplate) -> None:
        """Raise ValueError unless the template, filled at several point counts, deserialises to what the
        builders make of the same trajectory."""
        rng = np.random.default_rng(7)
        columns = _columns(robot, joints)
        for n in sorted({template.points, max(1, template.points - 1), 1}):
            trajectory = _probe(robot, n, rng)
            start = 1.7e9 + float(rng.uniform(0.0, 1e6))
            built = command_message(self._types, robot, trajectory, start)
            if joints is not None:
                built = controller_part(self._types, robot, SimpleNamespace(joints=list(joints)), built)
            values = _values(robot, columns, trajectory, start)
            cls = type(built)
            if values is None or deserialize_message(template.fill(values, n), cls) != deserialize_message(
                serialize_message(built), cls
            ):
                raise ValueError(f"filled with {n} point(s), it differs from the built message")


def _columns(robot: Robot, joints: tuple[str, ...] | None) -> list[int]:
    """The robot's state columns of its command (joints None) or of a controller's joints."""
    return list(range(robot.state_size)) if joints is None else [robot.joints.index(j) for j in joints]


def _values(robot: Robot, columns: list[int], trajectory: GeneratedTrajectory, start_seconds: float) -> dict | None:
    """A template's values for the trajectory's message, as output_messages builds it (see
    SerializedTemplate); None when it must be built: no points, stamps outside a Time, or an arm's
    trajectory without velocities and accelerations (command_message leaves them out then)."""
    n = len(trajectory.times)
    mobile = robot.command_type == PATH_TYPE
    rates = None if mobile else _rates(trajectory)
    stamp = _header_stamp(float(start_seconds))
    times = np.asarray(trajectory.times, dtype=np.float64)
    split = _split(start_seconds + times if mobile else times) if n else None
    if split is None or stamp is None or (not mobile and rates is None):
        return None
    mean = np.asarray(trajectory.mean, dtype=np.float64)
    if mobile:
        half = (mean[:, 2] / 2.0).tolist()  # as quaternion_from_yaw: math.sin and cos of yaw / 2.0
        return {
            "stamp": stamp,
            "stamps": split,
            "x": mean[:, 0],
            "y": mean[:, 1],
            "qz": np.fromiter(map(math.sin, half), np.float64, n),
            "qw": np.fromiter(map(math.cos, half), np.float64, n),
        }
    return {
        "stamp": stamp,
        "times": split,
        "positions": mean[:, columns],
        "velocities": rates[0][:, columns],
        "accelerations": rates[1][:, columns],
    }


def _probe(robot: Robot, n: int, rng: np.random.Generator) -> GeneratedTrajectory:
    """A spliced trajectory of n points with random values, for checking a template."""
    from corr_transfer.data.approach import SplicedTrajectory

    dims = robot.state_size
    mean = rng.normal(size=(n, dims))
    return SplicedTrajectory(
        robot.name,
        np.linspace(0.0, 1.0, n),
        np.cumsum(rng.uniform(0.01, 0.2, n)),
        mean,
        np.abs(mean),
        velocities=rng.normal(size=(n, dims)),
        accelerations=rng.normal(size=(n, dims)),
    )
