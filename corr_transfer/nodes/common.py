"""What every corr_transfer node shares: parameters, QoS, message classes, the main loop.

Nothing here knows about models or robots beyond message plumbing; the science
stays in corr_transfer.model / corr_transfer.data.
"""

from __future__ import annotations

import importlib
import signal
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any, TypeVar

import rclpy
from pydantic import BaseModel, Field
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions

from corr_transfer import settings
from corr_transfer.settings import SettingSpec

Parameters = TypeVar("Parameters", bound=BaseModel)

# Trajectories are latched: a target robot (or a user's plot) that starts late still gets the last one.
LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
SENSOR = qos_profile_sensor_data
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
# Service requests wait here while a node is busy: with rclpy's default (depth 10), 50 calls
# in flight at once got 11 answers (test_reliability_transfer); with 200, all of them.
SERVICE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200, reliability=ReliabilityPolicy.RELIABLE)


def _fast(cls):
    """A constructor for an rclpy message class that sets every field given, skipping defaults.

    The generated __init__ builds a default for each nested field even when one is passed
    (kwargs.get(name, Default())), which doubles the cost of a 100-pose Path; this sets the
    fields through their ordinary setters only. Missing fields fall back to the normal path.
    """
    fields = tuple(cls.get_fields_and_field_types())

    def make(**kwargs):
        if len(kwargs) != len(fields):
            return cls(**kwargs)
        msg = cls.__new__(cls)
        msg._check_fields = False
        for name in fields:
            setattr(msg, name, kwargs[name])
        return msg

    return make


def ros_types() -> SimpleNamespace:
    """rclpy message classes for the robot kinds' message builders (corr_transfer/robots/kinds.py: commands and
    states; the rclpy twin of BAG_TYPES)."""
    from builtin_interfaces.msg import Duration, Time
    from geometry_msgs.msg import (
        Point,
        Pose,
        PoseStamped,
        PoseWithCovariance,
        Quaternion,
        Twist,
        TwistWithCovariance,
        Vector3,
    )
    from nav_msgs.msg import Odometry, Path
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Header
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    return SimpleNamespace(
        Header=_fast(Header),
        Time=_fast(Time),
        Duration=_fast(Duration),
        JointTrajectory=_fast(JointTrajectory),
        JointTrajectoryPoint=_fast(JointTrajectoryPoint),
        Path=_fast(Path),
        PoseStamped=_fast(PoseStamped),
        Pose=_fast(Pose),
        Point=_fast(Point),
        Quaternion=_fast(Quaternion),
        JointState=_fast(JointState),
        Odometry=_fast(Odometry),
        PoseWithCovariance=_fast(PoseWithCovariance),
        TwistWithCovariance=_fast(TwistWithCovariance),
        Twist=_fast(Twist),
        Vector3=_fast(Vector3),
        float_array=lambda values: [float(v) for v in values],
    )


def message_class(type_name: str):
    """'sensor_msgs/msg/JointState' -> the rclpy class."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def resolve_config(value: str) -> Path:
    """A file path as given, else looked up in the package's config folder (installed share/, then source).

    So a parameter file can say `robots: robots_c.yaml` and work both after colcon build
    and from a source checkout.
    """
    path = Path(value).expanduser()
    if path.is_absolute() or path.exists():
        return path
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory("corr_transfer")) / "config" / path)
    except Exception:  # not installed through colcon, or no AMENT_PREFIX_PATH: the source tree's config/
        pass
    candidates.append(Path(__file__).resolve().parents[2] / "config" / path)
    for candidate in candidates:
        if candidate.exists():
            return candidate
    return path


def wall_timer(node: Node, period: float, callback):
    """A timer on the machine's steady clock, not the node's: with use_sim_time the node's clock is
    /clock, which stands still while a simulator is paused, and housekeeping (discovering topics,
    flushing a bag, reporting status) must go on then."""
    from rclpy.clock import Clock, ClockType

    return node.create_timer(period, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


def descriptor(spec: SettingSpec, range_in_description: bool = False) -> ParameterDescriptor:
    """The ROS descriptor of one setting: its help (with its range when `range_in_description`), its
    integer or floating-point range (rclpy then refuses values outside it, at start-up and when set),
    its choices in the constraints text, and whether it is read-only."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange

    text = spec.help + (f" ({spec.range_text})" if range_in_description and spec.range_text else "")
    out = ParameterDescriptor(description=text, read_only=spec.read_only)
    low, high = spec.minimum, spec.maximum
    if spec.kind is int and (low is not None or high is not None):
        out.integer_range = [
            IntegerRange(
                from_value=int(low if low is not None else -(2**63)),
                to_value=int(high if high is not None else 2**63 - 1),
                step=0,
            )
        ]
    elif spec.kind is float and (low is not None or high is not None):
        out.floating_point_range = [
            FloatingPointRange(
                from_value=float(low if low is not None else -1e308),
                to_value=float(high if high is not None else 1e308),
                step=0.0,
            )
        ]
    if spec.choices:
        out.additional_constraints = "one of " + ", ".join(spec.choices)
    return out


def declare_settings(node: Node, specs: list[SettingSpec], range_in_description: bool = True) -> dict[str, Any]:
    """One parameter per setting, its descriptor carrying the setting's help, choices and range, so
    `ros2 param describe` shows what the CLI's --help does; the values (tuples for lists), by name."""
    values = {}
    for spec in specs:
        default = list(spec.default) if spec.kind is tuple else spec.default
        value = node.declare_parameter(spec.name, default, descriptor(spec, range_in_description)).value
        values[spec.name] = tuple(value) if spec.kind is tuple else value
    return values


def declare_parameters(node: Node, cls: type[Parameters]) -> Parameters:
    """Declare a node's parameters from their one definition (`cls`, a pydantic class: settings.py) and
    return their values at start-up, as given (a node reports a value it cannot run with in its own words).
    A set-parameters call is checked with settings.checked_update."""
    return cls.model_construct(**declare_settings(node, settings.specs(cls), range_in_description=False))


def refusal(parameters: BaseModel, params: list) -> tuple[str | None, Any]:
    """(why a set-parameters call is refused, or None; the parameters with its values if not): checked as a
    whole, before any of it applies. Parameters that `parameters` does not define are left to the caller."""
    values = {p.name: p.value for p in params if p.name in type(parameters).model_fields}
    try:
        return None, settings.checked_update(parameters, values)
    except settings.SettingsError as exc:
        return str(exc), parameters


def setting_values(node: Node, specs: list) -> dict[str, Any]:
    """The settings whose parameters differ from their defaults (what the user set), as settings values."""
    values = {}
    for spec in specs:
        value = node.get_parameter(spec.name).value
        value = tuple(int(v) for v in value) if spec.kind is tuple else value
        if value != spec.default:
            values[spec.name] = value
    return values


def diagnostics_period_field() -> Any:
    """The read-only `diagnostics_period` parameter of a node that publishes /diagnostics (seconds; 0: none)."""
    return Field(
        1.0, ge=0.0, json_schema_extra=settings.READ_ONLY, description="seconds between /diagnostics messages (0: none)"
    )


# diagnostic_msgs/DiagnosticStatus levels
DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3


class Diagnostics:
    """/diagnostics (diagnostic_msgs/DiagnosticArray) for a node, as ROS tools (rqt_robot_monitor,
    diagnostic_aggregator) read it: every `period` seconds of the machine's steady clock (so also
    while a simulator is paused), `collect()` gives [(what, level, message, {key: value})] and
    each becomes a DiagnosticStatus named "<node>: <what>". A collector that fails is reported
    as an ERROR status instead of stopping the node.
    """

    def __init__(
        self,
        node: Node,
        collect: Callable[[], list[tuple[str, int, str, dict]]],
        period: float = 1.0,
        hardware_id: str = "",
    ) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        self._types = DiagnosticArray, DiagnosticStatus, KeyValue
        self.node = node
        self.collect = collect
        self.hardware_id = hardware_id or node.get_name()
        self.publisher = node.create_publisher(DiagnosticArray, "/diagnostics", RELIABLE)
        self.timer = wall_timer(node, period, self.publish) if period > 0 else None

    def publish(self) -> None:
        DiagnosticArray, DiagnosticStatus, KeyValue = self._types
        try:
            entries = list(self.collect())
        except Exception as exc:  # a bug in the collector must not take the node down
            entries = [("diagnostics", DIAG_ERROR, f"cannot collect diagnostics: {exc!r}", {})]
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        for what, level, message, values in entries:
            status = DiagnosticStatus(
                level=bytes([int(level)]),
                name=f"{self.node.get_name()}: {what}",
                message=str(message),
                hardware_id=self.hardware_id,
            )
            status.values = [KeyValue(key=str(k), value=_diag_value(v)) for k, v in values.items()]
            msg.status.append(status)
        self.publisher.publish(msg)


def _diag_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


class Throttle:
    """At most one report per key every `period` seconds, with a count of what it swallowed.

    It returns the text to log (or None) instead of logging: rclpy refuses one call
    site logging at different severities, so each caller logs at its own line.
    """

    def __init__(self, period: float = 2.0) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._swallowed: dict[str, int] = {}

    def __call__(self, key: str, text: str) -> str | None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) < self.period:
            self._swallowed[key] = self._swallowed.get(key, 0) + 1
            return None
        self._last[key] = now
        extra = self._swallowed.pop(key, 0)
        return text + (f" ({extra} more like this since the last report)" if extra else "")


def run(node_class: Callable[[], Node], args: list[str] | None = None) -> int:
    """Init, spin until Ctrl-C / SIGTERM, then tear down cleanly; the exit status is 0 on a clean stop.

    rclpy's own handlers would shut the context down inside the signal, before the node
    can close its files or log; so we take SIGINT and SIGTERM ourselves, leave the spin
    loop, let the node close (bags, training threads) and only then shut rclpy down.
    """
    stop: list[int] = []

    def on_signal(signum, frame) -> None:
        stop.append(signum)

    rclpy.init(args=sys.argv if args is None else args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    code = 0
    try:
        node = node_class()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop and rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.1)
            except (KeyboardInterrupt, ExternalShutdownException):
                raise
            except Exception as exc:  # a callback's bug must not take the node down: log it and go on
                node.get_logger().error(f"callback failed: {exc!r}\n{traceback.format_exc()}")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # a bug, not a bad message: report it and exit non-zero
        if node is not None:
            node.get_logger().fatal(f"stopped by an unexpected error: {exc!r}")
        else:
            print(f"failed to start: {exc!r}", file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            why = signal.Signals(stop[0]).name if stop else "shutdown"
            node.get_logger().info(f"shutting down ({why})")
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:
                    node.get_logger().error(f"error while closing: {exc!r}")
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return code


def log_response(node, service: str, response, failure: str = "warning"):
    """Log a service's outcome (info on success, `failure` level otherwise) and return the response."""
    # One call line per severity: rclpy refuses a call site that changes severity between calls.
    text = f"{service}: {response.message}"
    if response.success:
        node.get_logger().info(text)
    elif failure == "error":
        node.get_logger().error(text)
    else:
        node.get_logger().warning(text)
    return response
