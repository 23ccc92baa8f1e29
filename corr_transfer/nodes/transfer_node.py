"""transfer_node: watch the source robot, drive every other robot to do the same task.

The ROS side of CorrespondenceModel.transfer (DESIGN.md, "ROS interface"). A lifecycle
node (rclpy.lifecycle): `configure` loads the model and checks it against the robot set,
`activate` subscribes and lets output out, `deactivate` stops output (and any base it
drives), `cleanup` unloads. With `autostart` (the default) it configures and activates
itself, so `ros2 run corr_transfer transfer_node` works in one step; otherwise drive it
with `ros2 lifecycle set /transfer_node configure|activate|deactivate|cleanup`.

Robot set: the model's own (model.robots), or the `robots` file, which must match it in
robots, kinds, joints and state/command topics and may add what a real robot needs
(robots.py: controllers, cmd_vel_topic, velocity and acceleration limits, max_start_jump).

Subscribes (while active)
    <source state_topic>    sensor_msgs/JointState or nav_msgs/Odometry (sensor-data QoS); with
                            `sources`, one subscription per source robot, each on its own time line.
                            The first observation after a reset is phase 0; a stamp maps to
                            phase by the source's demonstrated duration in the model
                            (model.phase_of). Bad messages (NaN, missing joints, empty,
                            out-of-order or repeated stamps, stamps further than
                            `max_stamp_age` behind or `max_stamp_lead` ahead of the node's
                            clock) are logged and skipped. When the clock jumps back (a
                            simulator restarted, with use_sim_time), the observations are
                            forgotten as on ~/reset.
    <target state_topic>    every other robot's current state (sensor-data QoS): where its
                            trajectory starts (below) and, for a base, the path tracker's odometry.
    <model_topic>           std_msgs/String, optional: a model path announced by trainer_node;
                            the node switches to it as if the `model` parameter had changed.

Publishes (while active), for every robot of the model but the source
    <command_topic>         trajectory_msgs/JointTrajectory (arms) or nav_msgs/Path (bases),
                            reliable, transient local (a late subscriber gets the last one):
                            the predicted mean over the target's demonstrated duration, started
                            from the target's current state (`approach_time`), checked first:
                            never non-finite, within the robot set's joint_limits (clipped or
                            refused by `limit_policy`), refused past max_start_jump or a joint's
                            velocity limit; the ~/condition response says which.
    <controller>/joint_trajectory   with `controllers` in the robot set: each joint group's
                            part of the same trajectory (trajectory_msgs/JointTrajectory,
                            reliable, volatile, so a controller started later does not run an
                            old one), e.g. the arm's joints to /arm_controller/joint_trajectory
                            and the gripper's to its own controller. With
                            `controller_interface: action` and control_msgs installed, a
                            FollowJointTrajectory goal to <controller>/follow_joint_trajectory
                            instead (its result is logged and in /diagnostics); without
                            control_msgs the node says so once and uses the topics.
    <cmd_vel_topic>         geometry_msgs/TwistStamped at `control_rate` Hz for a base with a
                            cmd_vel_topic: a path tracker (corr_transfer.data.tracking: pure
                            pursuit within the base's velocity, acceleration and yaw-rate
                            limits) drives it along the published Path from its odometry, then
                            stops it; zero when odometry is older than `odom_timeout`, on
                            deactivate and when the clock jumps back.
    ~/<robot>/std           std_msgs/Float64MultiArray (a type no controller executes; reliable,
                            transient local): the prediction's standard deviation at the
                            command's points, row i for point i; layout dim[0] "points" (T),
                            dim[1] the dimension names, comma-separated (joints; x,y,yaw).

    A trajectory's start (JointTrajectory header stamp, first Path pose stamp) is "now +
    start_delay" for ~/condition. In online mode every republication after a reset keeps one
    start, so the targets follow one time line while predictions improve: the time of the
    first publication (`online_start: first_publication`, after the source has reached
    `online_min_phase`) or the source's first observation (`first_observation`: the
    targets move in step with the source); they start from the targets' states at the first
    publication.

    ~/status                std_msgs/String JSON at `status_rate` Hz: lifecycle state, observations
                            held, received and skipped, conditionings, receive lag and
                            conditioning time percentiles since the last status, matched
                            publishers of the source topic.
    ~/status_typed          corr_transfer_interfaces/msg/TransferStatus (reliable), beside ~/status
                            at the same rate and from the same record, plus what the JSON leaves
                            out (buffer capacity, queue depth, last skip, last conditioning's
                            duration and time). Only where corr_transfer_interfaces is built.
    /diagnostics            diagnostic_msgs/DiagnosticArray every `diagnostics_period` s: the model
                            (loaded, lifecycle state), conditioning (last latency, observations
                            held of buffer_size, skipped), each target (current state, last
                            output, tracker), the last error.

Services (std_srvs/Trigger unless said; in every lifecycle state, answering why not when not active)
    ~/condition   condition on the observations since the last reset and publish; the
                  response says what was published, or why nothing was (no model, no
                  observations, inactive, ...): success=false, never a crash. With several
                  `sources`, their latents blend by `source_weights` (default: each source's
                  share of the observations conditioned on); a source with no observations
                  yet is left out, and the response says so.
    ~/reset       forget the observations; the next one is phase 0 again.
    ~/reload      read the `model` file again (e.g. after retraining); keeps the observations.
    ~/condition_observations   corr_transfer_interfaces/srv/Condition, only where that package is
                  built (otherwise the node says so once and has no such service): the
                  observations come in the request (one robot, or several blended by their
                  `weight`s, by observation counts when all are 0), and the response holds every target's
                  JointTrajectory or Path with its TrajectoryStd, in the model's robot order. The
                  observations the node holds are neither used nor cleared; stamps are not
                  checked against the node's clock (a recording may be passed), only for phase.
                  Each trajectory goes through ~/condition's checks (start from the target's
                  current state, limits, velocities; a refused one has `refused` and a `note`),
                  so the response is what would be sent; `publish: true` also sends it exactly
                  as ~/condition does (every target must be one the node drives, not its
                  source). Bad requests (unknown robot, missing joints, non-finite values, bad
                  quaternions, no observations, bad points) give success=false with the reason
                  and change nothing. Counted in the status's conditionings and timings.
    ~/change_state, ~/get_state, ...   the lifecycle services (lifecycle_msgs).

Parameters (config/transfer_node.yaml): `model`, `source` (or `sources` and `source_weights`), `online`
and the tuning below,
with ranges and choices in their descriptors; those unsafe to change at run time are
read-only. A set-parameters call is validated as a whole before anything is applied (with
SetParametersAtomically, all or nothing; the plain SetParameters service sets each
parameter alone, as ROS defines it). Setting `model`, `source`, `sources`, `source_weights` or
`robots` at run time swaps them without restarting; one that cannot be loaded is refused and the
old one kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile
from std_msgs.msg import String
from std_srvs.srv import Trigger

from corr_transfer.data.approach import check_velocities, start_from
from corr_transfer.data.conditioning import nearest_indices, parse_names, parse_phases, parse_weights
from corr_transfer.data.limits import POLICIES, check_trajectory
from corr_transfer.data.states import StateError, stamp_seconds, state_from_message, unwrap_yaw
from corr_transfer.data.tracking import DONE, PathTracker, TrackerLimits, TrackerSettings
from corr_transfer.data.trajectory import build_command
from corr_transfer.model.checkpoint import ModelFileError
from corr_transfer.model.correspondence import (
    ConditioningError,
    CorrespondenceModel,
    blend_text,
    check_weights,
    generate_from,
)
from corr_transfer.model.ensemble import ModelEnsemble, load_models
from corr_transfer.nodes import interfaces
from corr_transfer.nodes.common import (
    DIAG_ERROR,
    DIAG_OK,
    DIAG_WARN,
    LATCHED,
    RELIABLE,
    SENSOR,
    SERVICE_QOS,
    Diagnostics,
    Throttle,
    declare,
    log_response,
    message_class,
    resolve_config,
    ros_types,
    run,
    wall_timer,
)
from corr_transfer.robots import MOBILE, Robot, RobotSet, RobotSetError, load_robot_set

NAME = "transfer_node"
MAX_POINTS = 100000  # the `points` parameter's maximum, also for Condition requests
# Parameters held under another attribute name (self.model is the loaded model).
ATTRIBUTES = {"model": "model_path"}
ONLINE_STARTS = ("first_publication", "first_observation")
# Parameters a change of which loads and checks the model and its sources again (_prepare, _apply).
SOURCE_PARAMETERS = ("model", "source", "robots", "sources", "source_weights")
CONTROLLER_INTERFACES = ("topic", "action")


class ObservationBuffer:
    """Source observations since the last reset: seconds since the first, and states.

    Memory is bounded: when full, every second sample is dropped, which keeps the
    observations spread over the whole motion (what conditioning needs) at half density.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = max(16, int(capacity))
        self._elapsed = np.zeros(0)
        self._states = np.zeros((0, 0))
        self._n = 0
        self.decimations = 0

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._n = 0
        self.decimations = 0

    def append(self, elapsed: float, state: np.ndarray) -> None:
        if self._states.shape[1:] != state.shape or len(self._elapsed) == 0:
            self._elapsed = np.zeros(min(self.capacity, 1024))
            self._states = np.zeros((len(self._elapsed), len(state)))
            self._n = 0
        if self._n == len(self._elapsed):
            if self._n >= self.capacity:
                keep = np.arange(0, self._n, 2)
                self._elapsed[: len(keep)] = self._elapsed[keep]
                self._states[: len(keep)] = self._states[keep]
                self._n = len(keep)
                self.decimations += 1
            else:  # grow geometrically up to the capacity
                size = min(self.capacity, 2 * len(self._elapsed))
                self._elapsed = np.concatenate([self._elapsed, np.zeros(size - len(self._elapsed))])
                self._states = np.concatenate(
                    [self._states, np.zeros((size - len(self._states), self._states.shape[1]))]
                )
        self._elapsed[self._n] = elapsed
        self._states[self._n] = state
        self._n += 1

    def last_state(self) -> np.ndarray | None:
        return self._states[self._n - 1].copy() if self._n else None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self._elapsed[: self._n].copy(), self._states[: self._n].copy()


@dataclasses.dataclass
class SourceStream:
    """One source robot's observations since the last reset, on its own time line (its first
    observation is its phase 0), and its subscription."""

    robot: Robot
    buffer: ObservationBuffer
    subscription: object = None
    t0: float | None = None
    last_stamp: float = -math.inf
    past_end_warned: bool = False

    def clear(self) -> int:
        count = len(self.buffer)
        self.buffer.clear()
        self.t0, self.last_stamp, self.past_end_warned = None, -math.inf, False
        return count


@dataclasses.dataclass
class TargetState:
    """A target robot's latest state: stamp (s, node clock), state, when it was taken (steady s)."""

    stamp: float
    state: np.ndarray
    received: float


class TransferNode(LifecycleNode):
    def __init__(self, **kwargs) -> None:
        super().__init__(NAME, **kwargs)
        self._types = ros_types()
        self._throttle = Throttle()
        d = self._declare_parameters()
        import torch

        torch.set_num_threads(max(1, d["threads"]))  # more threads only contend on a shared machine
        self.model: CorrespondenceModel | ModelEnsemble | None = None
        self.robot_set: RobotSet | None = None  # the deployed robot set (model's, or the `robots` file)
        self.model_error = "not configured"
        self.lifecycle = "unconfigured"
        self._streams: dict[str, SourceStream] = {}  # source robot -> its observations, in the sources' order
        self._capacity = ObservationBuffer(self.buffer_size).capacity  # each source's
        self._online_origin: float | None = None
        self._start_states: dict[str, np.ndarray | None] = {}
        self._reset()  # the rest of the per-task state, as a reset leaves it
        self._target_subs: dict[str, object] = {}
        self._current: dict[str, TargetState] = {}
        self._pubs: dict[tuple[str, str], object] = {}  # (topic, type) -> publisher
        self._trackers: dict[str, PathTracker] = {}
        self._action_clients: dict[str, object] = {}
        self._action_results: dict[str, str] = {}
        self._latest_goals: dict[str, object] = {}  # action -> its latest goal's send future: what its result is about
        self._outputs: dict[str, str] = {}  # robot -> what happened to its last trajectory
        self._tracker_notes: dict[str, str] = {}
        self._lifecycle_timers: list = []
        self._model_sub = None
        self.conditionings = 0
        self._received = 0
        self._lags: deque[float] = deque(maxlen=5000)
        self._condition_ms: deque[float] = deque(maxlen=1000)
        self._last_condition_ms: float | None = None
        self._last_condition_stamp = 0.0  # node clock (s) of the last conditioning; 0: none yet
        self._last_result = ""
        self._error = ("", -1e9)
        self._said_no_control_msgs = False
        self._follow_joint_trajectory = None

        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_service(Trigger, "~/condition", self._srv_condition, qos_profile=SERVICE_QOS)
        self.create_service(Trigger, "~/reset", self._srv_reset, qos_profile=SERVICE_QOS)
        self.create_service(Trigger, "~/reload", self._srv_reload, qos_profile=SERVICE_QOS)
        # The typed interfaces, beside the Trigger services and the JSON status: only where
        # corr_transfer_interfaces is built (typed() says once why not, and the node goes on without).
        self._iface = interfaces.typed(self.get_logger())
        services = "~/condition ~/reset ~/reload"
        self._status_typed_pub = None
        if self._iface is not None:
            self.create_service(
                self._iface.srv.Condition,
                "~/condition_observations",
                self._srv_condition_observations,
                qos_profile=SERVICE_QOS,
            )
            self._status_typed_pub = self.create_publisher(self._iface.msg.TransferStatus, "~/status_typed", RELIABLE)
            services += " ~/condition_observations"
        # A clock that goes back (simulation restarted) makes every later stamp look old: start over.
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(seconds=-0.5), on_clock_change=False),
            post_callback=self._on_clock_jump,
        )
        self._status_pub = self.create_publisher(String, "~/status", RELIABLE)
        if d["status_rate"] > 0:
            wall_timer(self, 1.0 / d["status_rate"], self._publish_status)  # also while a simulator is paused
        self.diagnostics = (
            Diagnostics(self, self._diagnostics, d["diagnostics_period"]) if d["diagnostics_period"] > 0 else None
        )
        state = "unconfigured (autostart false: configure and activate it through ~/change_state)"
        if self.autostart:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()
            state = self.lifecycle + ("" if self.lifecycle == "active" else f": {self.model_error}")
        self.get_logger().info(
            f"ready: {state}; online={self.online}, services {services}"
            + (f", following models announced on {self.model_topic}" if self.model_topic else "")
        )

    # ------------------------------------------------------------------ parameters

    def _declare_parameters(self) -> dict:
        """Every parameter, with its range or choices; the read-only ones are returned, the rest set on self."""

        def p(name, default, text, read_only=False, **limits):
            value = declare(self, name, default, text, read_only, **limits)
            if not read_only:
                setattr(self, ATTRIBUTES.get(name, name), value)
            return value

        p(
            "model",
            "",
            "path of the model file (.safetensors) to transfer with; several, comma-separated: their average",
        )
        p("source", "", "name of the source robot, as in the model's robot set")
        p(
            "sources",
            "",
            "several source robots, comma-separated (e.g. arm2,base): one subscription each, their latents "
            "blended; empty: `source` alone",
        )
        p(
            "source_weights",
            "",
            "blend weights of `sources`, NAME=W,... (one positive number each, normalised to sum 1); "
            "empty: each source's share of the observations conditioned on",
        )
        p(
            "robots",
            "",
            "robot-set file matching the model's robots, adding what real robots need (controllers, "
            "cmd_vel_topic, limits); empty: the model's own robot set",
        )
        p("online", False, "re-condition and republish as observations arrive")
        p("points", 100, "points per published trajectory", minimum=2, maximum=MAX_POINTS)
        p("min_observations", 1, "online mode: observations needed before the first publication", minimum=1)
        p(
            "online_min_phase",
            0.0,
            "online mode: publish once the source has reached this phase",
            minimum=0.0,
            maximum=10.0,
        )
        p("online_start", "first_publication", "online mode: start of the trajectories", choices=ONLINE_STARTS)
        p(
            "max_conditioning",
            100,
            "most observations given to the model (spread evenly over those held; 0: all)",
            minimum=0,
        )
        p(
            "condition_phases",
            "",
            "comma-separated phases to condition at (nearest observations); empty: all observations",
        )
        p(
            "max_phase",
            1.5,
            "observations past this phase are skipped (the source ran longer than demonstrated)",
            minimum=0.0,
        )
        p("start_delay", 0.0, "~/condition: seconds from now to the trajectories' start", minimum=0.0, maximum=3600.0)
        p("publish_std", True, "also publish the standard deviations on ~/<robot>/std (Float64MultiArray)")
        p(
            "limit_policy",
            "clip",
            "generated values outside the robot set's joint_limits: 'clip' them, or 'refuse' that robot's trajectory",
            choices=POLICIES,
        )
        p(
            "max_stamp_age",
            60.0,
            "skip observations stamped more than this many seconds before the node's clock "
            "(0: no check; replay old bags with use_sim_time)",
            minimum=0.0,
        )
        p(
            "max_stamp_lead",
            1.0,
            "skip observations stamped more than this many seconds after the node's clock (0: no check)",
            minimum=0.0,
        )
        p(
            "approach_time",
            1.0,
            "seconds in which a trajectory goes from the target's current state to the "
            "generated one (0: start at the generated start)",
            minimum=0.0,
            maximum=600.0,
        )
        p(
            "require_current_state",
            False,
            "refuse a target's trajectory while its current state is unknown "
            "(false: publish it as generated, and say so)",
        )
        p(
            "max_state_age",
            0.0,
            "a target state stamped more than this many seconds before the node's clock "
            "counts as unknown (0: the latest one counts, however old)",
            minimum=0.0,
        )
        p(
            "odom_timeout",
            1.0,
            "path tracker: seconds without odometry (steady clock) before it stops the base",
            minimum=0.0,
        )
        p(
            "lookahead_time",
            TrackerSettings.lookahead_time,
            "path tracker: seconds ahead on the path it steers to",
            minimum=0.0,
            maximum=10.0,
        )
        p(
            "goal_tolerance",
            TrackerSettings.goal_tolerance,
            "path tracker: metres from the path's end at which it stops",
            minimum=0.001,
            maximum=10.0,
        )
        d = {
            "online_rate": p(
                "online_rate",
                20.0,
                "online mode: most re-conditionings per second (Hz)",
                True,
                minimum=0.01,
                maximum=1000.0,
            ),
            "queue_depth": p(
                "queue_depth",
                50,
                "source subscription queue (sensor-data QoS, best effort): "
                "messages that may wait while the node conditions",
                True,
                minimum=1,
                maximum=100000,
            ),
            "buffer_size": p(
                "buffer_size",
                20000,
                "most observations held per source; beyond, every second one is dropped",
                True,
                minimum=16,
                maximum=10_000_000,
            ),
            "model_topic": p(
                "model_topic",
                "",
                "std_msgs/String topic announcing new model paths to switch to (e.g. /trainer_node/model); empty: none",
                True,
            ),
            "threads": p(
                "threads",
                1,
                "torch CPU threads for inference (small networks: 1 is fastest)",
                True,
                minimum=1,
                maximum=256,
            ),
            "status_rate": p(
                "status_rate", 1.0, "~/status messages per second (0: none)", True, minimum=0.0, maximum=100.0
            ),
            "diagnostics_period": p(
                "diagnostics_period",
                1.0,
                "seconds between /diagnostics messages (0: none)",
                True,
                minimum=0.0,
                maximum=3600.0,
            ),
            "control_rate": p(
                "control_rate",
                20.0,
                "path tracker: velocity commands per second (Hz)",
                True,
                minimum=1.0,
                maximum=1000.0,
            ),
            "controller_interface": p(
                "controller_interface",
                "topic",
                "with controllers in the robot set: "
                "'topic' (<controller>/joint_trajectory) or 'action' (FollowJointTrajectory "
                "goals; needs control_msgs, else the topic)",
                True,
                choices=CONTROLLER_INTERFACES,
            ),
            "autostart": p(
                "autostart",
                True,
                "configure and activate at start-up (false: wait for the lifecycle transitions)",
                True,
            ),
        }
        for name in (
            "online_rate",
            "queue_depth",
            "buffer_size",
            "model_topic",
            "control_rate",
            "controller_interface",
            "autostart",
        ):
            setattr(self, name, d[name])
        return d

    def _check_values(self, values: dict) -> str | None:
        """Why these new values are not acceptable, or None (nothing is applied here)."""
        for name, value in values.items():
            if name == "condition_phases":
                try:
                    parse_phases(str(value))
                except ValueError as exc:
                    return str(exc)
            elif name == "sources" and str(value).strip():
                try:
                    parse_names(str(value), name)
                except ValueError as exc:
                    return str(exc)
            elif name == "source_weights":
                try:
                    parse_weights(str(value), name)
                except ValueError as exc:
                    return str(exc)
            elif name == "online_start" and value not in ONLINE_STARTS:
                return f"online_start must be one of {', '.join(ONLINE_STARTS)}, got '{value}'"
            elif name == "limit_policy" and value not in POLICIES:
                return f"limit_policy must be one of {', '.join(POLICIES)}, got '{value}'"
            elif name == "points" and int(value) < 2:
                return "points must be at least 2"
            elif isinstance(value, float) and not math.isfinite(value):
                return f"{name} must be finite, got {value}"
        return None

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """All of a call's values checked first, the model loaded if it changes, and only then applied."""
        values = {p.name: p.value for p in params}
        why = self._check_values(values)
        prepared = None
        if why is None and self.lifecycle in ("inactive", "active") and set(SOURCE_PARAMETERS) & set(values):
            path = str(values.get("model", self.model_path))
            source = str(values.get("source", self.source))
            robots = str(values.get("robots", self.robots))
            sources = str(values.get("sources", self.sources))
            weights = str(values.get("source_weights", self.source_weights))
            try:
                prepared = self._prepare(
                    path, source, robots, force="model" in values, sources=sources, weights=weights
                )
            except ValueError as exc:
                why = str(exc)
        if why is not None:
            self._set_error(f"refused {', '.join(sorted(values))} change: {why}")
            self.get_logger().error(self._error[0])
            return SetParametersResult(successful=False, reason=why)
        for name, value in values.items():
            attr = ATTRIBUTES.get(name, name)
            if prepared is not None and name in SOURCE_PARAMETERS:
                continue  # _apply below sets them, seeing what changed
            if hasattr(self, attr):
                setattr(self, attr, type(getattr(self, attr))(value))
            self.get_logger().info(f"{name} = {value}")
        if prepared is not None:
            self._apply(*prepared)
        elif "publish_std" in values and self.lifecycle in ("inactive", "active"):
            self._setup_outputs()
        if {"lookahead_time", "goal_tolerance"} & set(values):
            for tracker in self._trackers.values():
                tracker.settings = self._tracker_settings()
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ lifecycle

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            model, path, source, robots_file, robots, sources, weights = self._prepare(
                self.model_path, self.source, self.robots, force=True
            )
        except ValueError as exc:
            self.model_error = f"configure failed: {exc}"
            self._set_error(self.model_error)
            self.get_logger().error(self.model_error)
            return TransitionCallbackReturn.FAILURE
        self.lifecycle = "inactive"
        self._apply(model, path, source, robots_file, robots, sources, weights)
        if self.model_topic and self._model_sub is None:
            self._model_sub = self.create_subscription(String, self.model_topic, self._on_model_announced, LATCHED)
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.lifecycle = "active"
        self._setup_inputs(resubscribe=True)
        self._lifecycle_timers = [
            self.create_timer(1.0 / max(self.online_rate, 1e-3), self._online_tick),
            self.create_timer(1.0 / max(self.control_rate, 1e-3), self._control_tick),
        ]
        self.get_logger().info("active: subscribing and publishing")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_output("deactivated")
        self.lifecycle = "inactive"
        self.get_logger().info("inactive: no subscriptions, no output")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._unload()
        self.get_logger().info("unconfigured: model unloaded")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.lifecycle == "active":
            self._stop_output("shutting down")
        self._unload()
        self.lifecycle = "finalized"
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error(f"lifecycle error in state {state.label}: unloading")
        try:
            self._stop_output("error")
            self._unload()
        except Exception as exc:
            self.get_logger().error(f"while recovering: {exc!r}")
        return TransitionCallbackReturn.SUCCESS

    def _stop_output(self, why: str) -> None:
        """No subscriptions, timers or trajectories any more; every base this node drives stopped."""
        self.lifecycle = "inactive"
        for timer in self._lifecycle_timers:
            self.destroy_timer(timer)
        self._lifecycle_timers = []
        self._stop_bases(why, force=True)
        self._teardown_inputs()

    def _unload(self) -> None:
        self._teardown_inputs()
        for key in list(self._pubs):
            self.destroy_publisher(self._pubs.pop(key))
        self._trackers.clear()
        for client in self._action_clients.values():
            client.destroy()
        self._action_clients.clear()
        if self._model_sub is not None:
            self.destroy_subscription(self._model_sub)
            self._model_sub = None
        self.model, self.robot_set = None, None
        self.model_error = "not configured"
        self.lifecycle = "unconfigured"
        self._reset()

    def close(self) -> None:
        """On shutdown (common.run): stop any base this node drives."""
        if self.lifecycle == "active":
            self._stop_bases("shutting down", force=True)

    # ----------------------------------------------------------------- model and source

    def _prepare(
        self,
        path: str,
        source: str,
        robots_file: str,
        force: bool = False,
        sources: str | None = None,
        weights: str | None = None,
    ):
        """(model, path, source, robots file, deployed robot set, sources, source_weights) for these values
        (`sources`, `weights` None: the node's), loaded and checked; ValueError saying why not. Nothing is
        changed here."""
        sources = self.sources if sources is None else sources
        weights = self.source_weights if weights is None else weights
        model = self.model
        if force or path != self.model_path or model is None:
            model = None
            if path:
                try:
                    # Several files, comma-separated: their average (model/ensemble.py).
                    model = load_models([Path(p.strip()).expanduser() for p in path.split(",") if p.strip()])
                except Exception as exc:  # ModelFileError, or anything a foreign file provokes: refuse it
                    if not isinstance(exc, ModelFileError):
                        exc = ModelFileError(f"{path}: cannot load: {exc!r}")
                    raise ValueError(str(exc)) from None
        robots = None if model is None else model.robots
        if robots_file:
            try:
                deployed = load_robot_set(resolve_config(robots_file))
            except RobotSetError as exc:
                raise ValueError(str(exc)) from None
            if model is not None:
                diffs = model.robots.differences(deployed)
                if diffs:
                    raise ValueError(f"robot set {robots_file} does not match the model's: {'; '.join(diffs)}")
            robots = deployed
        names = self._source_names(source, sources)
        if source and sources.strip() and source not in names:
            raise ValueError(f"source '{source}' is not among sources ({sources}): empty `source` or list it there")
        for name in names if model is not None else []:
            if name not in model.robots:
                raise ValueError(f"unknown source robot '{name}' (model has {', '.join(model.robots.names)})")
        if model is not None and len(names) > 1 and len(names) == len(model.robots.names):
            raise ValueError(f"sources name every robot of the model ({sources}): none is left to drive")
        given = parse_weights(weights, "source_weights")
        if given is not None:
            check_weights(given, names, "source_weights")
        return model, path, source, robots_file, robots, sources, weights

    @staticmethod
    def _source_names(source: str, sources: str) -> list[str]:
        """The source robots: `sources` (comma-separated) when set, else `source` alone (ValueError: bad list)."""
        if sources.strip():
            return parse_names(sources, "sources")
        return [source] if source else []

    def _apply(
        self,
        model,
        path: str,
        source: str,
        robots_file: str,
        robots: RobotSet | None,
        sources: str = "",
        weights: str = "",
    ) -> None:
        before = self._source_keys()
        self.model, self.model_path, self.source, self.robots, self.robot_set = model, path, source, robots_file, robots
        self.sources, self.source_weights = sources, weights
        if model is None:
            self.model_error = "no model: set the 'model' parameter to a model file"
        elif not self._source_names(source, sources):
            self.model_error = f"no source: set the 'source' parameter to one of {', '.join(model.robots.names)}"
        else:
            self.model_error = ""
        self._setup_outputs()
        if self.lifecycle == "active":
            self._setup_inputs(resubscribe=before != self._source_keys())
        elif before != self._source_keys():
            self._streams = {}  # none subscribed while not active: made again on activate
            self._reset()
        if model is None:
            self.get_logger().warning(self.model_error)
            return
        if self.model_error:
            self.get_logger().error(self.model_error)
        s = model.info
        self.get_logger().info(
            f"model {path}: method {model.method}, robots {', '.join(model.robots.names)} "
            f"(demonstrated durations {', '.join(f'{n} {d:.2f} s' for n, d in model.durations.items())})"
            + (f", trained on {len(s.get('train_demos', []))} demonstrations" if s else "")
            + (f"; robot set {robots_file}" if robots_file else "")
        )

    def _source_keys(self) -> tuple[tuple[str, str, str], ...] | None:
        """(name, state topic, state type) of every source robot, or None while there is none or one is
        not the model's."""
        try:
            names = self._source_names(self.source, self.sources)
        except ValueError:
            return None
        if self.model is None or not names or any(n not in self.model.robots for n in names):
            return None
        return tuple((n, self.model.robots[n].state_topic, self.model.robots[n].state_type) for n in names)

    def _source_label(self) -> str:
        """The sources as the parameters name them: `sources`, or `source`."""
        return self.sources if self.sources.strip() else self.source

    def _targets(self) -> list[Robot]:
        keys = self._source_keys()
        if self.robot_set is None or keys is None:
            return []
        return [r for r in self.robot_set if r.name not in {k[0] for k in keys}]

    def _setup_outputs(self) -> None:
        """Publishers for every target's outputs (created at configure; output is let out only while active)."""
        from geometry_msgs.msg import TwistStamped
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        wanted: dict[tuple[str, str], tuple[type, QoSProfile]] = {}
        trackers: dict[str, PathTracker] = {}
        use_actions = self._actions_available()
        for robot in self._targets():
            wanted[(robot.command_topic, robot.command_type)] = (message_class(robot.command_type), LATCHED)
            if self.publish_std:
                wanted[(f"~/{robot.name}/std", "std")] = (Float64MultiArray, LATCHED)
            for controller in robot.controllers:
                if not use_actions:
                    wanted[(controller.trajectory_topic, "controller")] = (JointTrajectory, RELIABLE)
            if robot.kind == MOBILE and robot.cmd_vel_topic:
                wanted[(robot.cmd_vel_topic, "cmd_vel")] = (TwistStamped, RELIABLE)
                old = self._trackers.get(robot.name)
                trackers[robot.name] = (
                    old
                    if old is not None and old.limits == TrackerLimits.of(robot)
                    else PathTracker(TrackerLimits.of(robot), self._tracker_settings())
                )
        for key in list(self._pubs):
            if key not in wanted:
                self.destroy_publisher(self._pubs.pop(key))
        for key, (msg_type, qos) in wanted.items():
            if key not in self._pubs:
                self._pubs[key] = self.create_publisher(msg_type, key[0], qos)
        self._trackers = trackers
        if use_actions:
            self._setup_action_clients()

    def _tracker_settings(self) -> TrackerSettings:
        return dataclasses.replace(
            TrackerSettings(), lookahead_time=float(self.lookahead_time), goal_tolerance=float(self.goal_tolerance)
        )

    def _actions_available(self) -> bool:
        if self.controller_interface != "action":
            return False
        if self._follow_joint_trajectory is None:
            try:
                from control_msgs.action import FollowJointTrajectory
            except ImportError:
                if not self._said_no_control_msgs:
                    self._said_no_control_msgs = True
                    self.get_logger().warning(
                        "controller_interface is 'action' but control_msgs is not installed: "
                        "sending trajectories on the controllers' joint_trajectory topics"
                    )
                return False
            self._follow_joint_trajectory = FollowJointTrajectory
        return True

    def _setup_action_clients(self) -> None:
        from rclpy.action import ActionClient

        wanted = {c.action_name for r in self._targets() for c in r.controllers}
        for name in list(self._action_clients):
            if name not in wanted:
                self._action_clients.pop(name).destroy()
        for name in wanted:
            if name not in self._action_clients:
                self._action_clients[name] = ActionClient(self, self._follow_joint_trajectory, name)

    def _setup_inputs(self, resubscribe: bool) -> None:
        """Each source's subscription (resubscribed when they changed) and every target's state subscription."""
        if resubscribe:
            for stream in self._streams.values():
                if stream.subscription is not None:
                    self.destroy_subscription(stream.subscription)
            self._streams = {}
            self._reset()
            # Sensor-data QoS (best effort, volatile), with room to absorb a conditioning's pause.
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=max(1, self.queue_depth),
                reliability=SENSOR.reliability,
                durability=SENSOR.durability,
            )
            targets = [f"{r.name} on {r.command_topic}" for r in self._targets()]
            for name, topic, state_type in self._source_keys() or ():
                stream = SourceStream(self.model.robots[name], ObservationBuffer(self.buffer_size))
                stream.subscription = self.create_subscription(
                    message_class(state_type),
                    topic,
                    lambda msg, stream=stream: self._on_state(stream, msg),
                    qos,
                    event_callbacks=SubscriptionEventCallbacks(
                        matched=lambda status, topic=topic: self.get_logger().info(
                            f"{topic}: {status.current_count} publisher(s) matched"
                        )
                    ),
                )
                self._streams[name] = stream
                self.get_logger().info(
                    f"source '{name}': listening on {topic} ({state_type}); targets: {'; '.join(targets)}"
                )
        wanted = {r.name: r for r in self._targets()}
        for name in list(self._target_subs):
            if name not in wanted or self._target_subs[name][0] != wanted[name].state_topic:
                self.destroy_subscription(self._target_subs.pop(name)[1])
                self._current.pop(name, None)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=5, reliability=SENSOR.reliability, durability=SENSOR.durability
        )
        for name, robot in wanted.items():
            if name not in self._target_subs:
                sub = self.create_subscription(
                    message_class(robot.state_type),
                    robot.state_topic,
                    lambda msg, r=robot: self._on_target_state(r, msg),
                    qos,
                )
                self._target_subs[name] = (robot.state_topic, sub)

    def _teardown_inputs(self) -> None:
        for stream in self._streams.values():
            if stream.subscription is not None:
                self.destroy_subscription(stream.subscription)
                stream.subscription = None
        for _, sub in self._target_subs.values():
            self.destroy_subscription(sub)
        self._target_subs.clear()
        self._current.clear()

    def _on_model_announced(self, msg: String) -> None:
        path = msg.data.strip()
        if not path:
            return
        if self.lifecycle == "unconfigured":
            self.get_logger().info(
                f"model announced on {self.model_topic} while unconfigured: {path} (kept for configure)"
            )
        if path == self.model_path and self.model is not None:
            # The trainer retrained into the same file: every announcement is a new model.
            self.get_logger().info(f"model announced again on {self.model_topic}: reloading {path}")
            try:
                self._apply(*self._prepare(path, self.source, self.robots, force=True))
            except ValueError as exc:
                self.get_logger().error(f"kept the current model: {exc}")
            return
        self.get_logger().info(f"new model announced on {self.model_topic}: {path}")
        result = self.set_parameters([Parameter("model", value=path)])[0]
        if not result.successful:
            self.get_logger().error(f"kept the current model: {result.reason}")

    # ------------------------------------------------------------------- observations

    def _reset(self) -> int:
        count = sum(stream.clear() for stream in self._streams.values())
        self._online_origin = None
        self._start_states = {}
        self._skipped = 0
        self._last_skip = ""
        self._dirty = False
        return count

    def _on_clock_jump(self, jump: TimeJump) -> None:
        count = self._reset()
        self._current.clear()  # the old world's states and times mean nothing now
        self._stop_bases("the clock jumped back")
        self.get_logger().warning(
            f"the clock jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s (simulation "
            f"restarted?): forgot {count} observation(s); the next one is phase 0"
        )

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_state(self, stream: SourceStream, msg) -> None:
        model, robot = self.model, stream.robot
        if model is None or self.lifecycle != "active" or self._streams.get(robot.name) is not stream:
            return
        try:
            stamp, state = state_from_message(robot, msg)
        except StateError as exc:
            self._skip(f"bad: {exc.kind}", f"skipped a message on {robot.state_topic}: {exc}")
            return
        except Exception as exc:  # anything else a malformed message can cause
            self._skip("bad", f"skipped an unreadable message on {robot.state_topic}: {exc!r}")
            return
        now = self._now()
        if stamp <= 0.0:  # unset header: the receive time is the best we have
            stamp = now
        if now > 0.0:  # zero: simulated time not received yet, nothing to compare with
            if 0 < self.max_stamp_age < now - stamp:
                self._skip(
                    "old",
                    f"skipped a message on {robot.state_topic} stamped {now - stamp:.3f} s before "
                    f"the node's clock (max_stamp_age {self.max_stamp_age:g} s; replaying a bag? "
                    f"use its /clock and use_sim_time)",
                )
                return
            if 0 < self.max_stamp_lead < stamp - now:
                self._skip(
                    "future",
                    f"skipped a message on {robot.state_topic} stamped {stamp - now:.3f} s "
                    f"after the node's clock (max_stamp_lead {self.max_stamp_lead:g} s)",
                )
                return
        if stamp <= stream.last_stamp:
            self._skip(
                "order",
                f"skipped a message on {robot.state_topic} stamped {stamp:.6f} s, "
                f"not after the last one ({stream.last_stamp:.6f} s)",
            )
            return
        if stream.t0 is None:
            stream.t0 = stamp
            self.get_logger().info(f"first observation of '{robot.name}' at {stamp:.3f} s: phase 0")
        elapsed = stamp - stream.t0
        if float(model.phase_of(robot.name, elapsed)) > self.max_phase:
            if not stream.past_end_warned:
                self.get_logger().warning(
                    f"'{robot.name}' has run {elapsed:.2f} s, past phase {self.max_phase} of its demonstrated "
                    f"{model.durations[robot.name]:.2f} s: skipping later observations until ~/reset"
                )
                stream.past_end_warned = True
            self._skipped += 1
            return
        if robot.kind == MOBILE and len(stream.buffer):  # keep yaw continuous across +-pi
            state = unwrap_yaw(robot, np.stack([stream.buffer.last_state(), state]))[1]
        stream.last_stamp = stamp
        stream.buffer.append(elapsed, state)
        self._dirty = True
        self._received += 1
        # Receive lag (the clock when the message was taken minus its stamp): meaningful when both use one clock.
        self._lags.append(now - stamp)

    def _on_target_state(self, robot: Robot, msg) -> None:
        try:
            stamp, state = state_from_message(robot, msg)
        except Exception as exc:  # StateError, or anything a malformed message causes: skip it
            text = self._throttle(
                f"target-{robot.name}",
                f"skipped a message on {robot.state_topic} (current state of '{robot.name}'): {exc}",
            )
            if text:
                self.get_logger().warning(text)
            return
        self._current[robot.name] = TargetState(stamp if stamp > 0 else self._now(), state, time.monotonic())

    def _skip(self, key: str, text: str) -> None:
        self._skipped += 1
        self._last_skip = text
        text = self._throttle(key, text)
        if text:
            self.get_logger().warning(text)

    def _set_error(self, text: str) -> None:
        self._error = (text, time.monotonic())

    # ---------------------------------------------------------------------- transfer

    def _current_state(self, robot: Robot) -> tuple[np.ndarray | None, str]:
        """The target's current state, or None and why it is not known."""
        entry = self._current.get(robot.name)
        if entry is None:
            return None, f"no current state of '{robot.name}' on {robot.state_topic} yet"
        age = self._now() - entry.stamp
        if 0 < self.max_state_age < age:
            return None, (
                f"the current state of '{robot.name}' on {robot.state_topic} is {age:.2f} s old "
                f"(max_state_age {self.max_state_age:g} s)"
            )
        return entry.state, ""

    def _start_state(self, robot: Robot, online: bool) -> tuple[np.ndarray | None, str]:
        """Where this target's trajectory starts: its current state, or (online republications) its state at
        the first publication since the reset, as the trajectory's start time stays the same."""
        if online and robot.name in self._start_states:
            return self._start_states[robot.name], ""
        state, why = self._current_state(robot)
        if online:
            self._start_states[robot.name] = state
        return state, why

    def _not_active(self) -> str:
        why = f"{NAME} is {self.lifecycle}" + (f" ({self.model_error})" if self.model_error else "")
        return why + ": activate it (lifecycle transitions configure, activate) to condition"

    def condition(self, online: bool = False) -> tuple[bool, str]:
        """Condition on the held observations and publish; (success, what was done or why not)."""
        if self.lifecycle != "active":
            return False, self._not_active()
        model = self.model
        if model is None or self.model_error:
            return False, self.model_error or "no model loaded"
        held = [s for s in self._streams.values() if len(s.buffer)]
        if not held:
            extra = (
                f" ({self._skipped} message(s) skipped as unusable; last: {self._last_skip})" if self._skipped else ""
            )
            watched = " or ".join(f"'{s.robot.name}' on {s.robot.state_topic}" for s in self._streams.values())
            return False, (f"no observations of {watched or 'any source'} since the last reset" + extra)
        start = time.perf_counter()
        try:
            wanted = parse_phases(self.condition_phases)
            weights = parse_weights(self.source_weights, "source_weights")
        except ValueError as exc:
            return False, str(exc)
        observations, used = {}, []
        for stream in held:  # each source on its own time line, bounded alone
            name, (elapsed, states) = stream.robot.name, stream.buffer.arrays()
            phases = model.phase_of(name, elapsed)
            idx = nearest_indices(phases, wanted)
            if len(idx) > self.max_conditioning > 0:
                idx = idx[np.unique(np.linspace(0, len(idx) - 1, self.max_conditioning).round().astype(int))]
            observations[name] = (phases[idx], states[idx])
            span = f"phase {phases[0]:.2f}..{phases[-1]:.2f}"
            used.append(f"{len(idx)} of {len(stream.buffer)} observation(s) of '{name}' ({span})")
        blend = {n: w for n, w in weights.items() if n in observations} if weights and len(held) > 1 else None
        try:
            trajectories = generate_from(
                model, observations, max(2, self.points), blend, targets=[r.name for r in self._targets()]
            )
        except ConditioningError as exc:
            return False, f"cannot condition: {exc}"
        if len(held) > 1:
            used[-1] += f" ({blend_text(observations, blend, 'source_weights')})"
        silent = [f"'{n}'" for n, s in self._streams.items() if not len(s.buffer)]
        if silent:
            used[-1] += f" (none of {', '.join(silent)} since the last reset: left out)"
        if online and self.online_start == "first_observation":
            start_seconds = min(float(s.t0) for s in held)
        elif online and self._online_origin is not None:
            start_seconds = self._online_origin
        else:
            start_seconds = self._now() + self.start_delay
            if online:
                self._online_origin = start_seconds
        _, published, notes = self._check_and_send(self._targets(), trajectories, start_seconds, online)
        took = self._count_conditioning(start)
        self._dirty = False
        text = (
            f"conditioned on {', '.join(used)} in {took:.1f} ms; "
            + (f"published {'; '.join(published)}" if published else "published nothing")
            + (f"; {'; '.join(notes)}" if notes else "")
        )
        self._last_result = text
        return bool(published), text

    def _check_and_send(
        self, targets: list[Robot], trajectories: dict, start_seconds: float, online: bool = False, publish: bool = True
    ) -> tuple[dict, list[str], list[str]]:
        """Each target's generated trajectory checked (`_checked`: from its current state, limits,
        velocities) and, with `publish`, sent everywhere it goes: the one path of ~/condition, online
        mode and ~/condition_observations. Returns ({robot: (trajectory to send or None, notes)},
        [what was published / would be sent], [notes prefixed by the robot])."""
        outcomes, published, notes = {}, [], []
        for target in targets:
            trajectory = trajectories.get(target.name)
            if trajectory is None:
                continue
            trajectory, said = self._checked(target, trajectory, online)
            outcomes[target.name] = (trajectory, said)
            notes += [f"{target.name} {note}" for note in said]
            if trajectory is None:
                if publish:
                    self._outputs[target.name] = said[-1]
                continue
            shape = (
                f"{len(trajectory.times)} points over {trajectory.duration:.2f} s, mean std "
                f"{float(np.mean(trajectory.std)):.3g}"
            )
            if publish:
                where = self._publish_trajectory(target, trajectory, start_seconds)
                self._outputs[target.name] = f"published on {where}"
                published.append(f"{target.name} on {where} ({shape})")
            else:
                published.append(f"{target.name} ({shape})")
        return outcomes, published, notes

    def _count_conditioning(self, start: float) -> float:
        """Count a conditioning that began at perf_counter() `start`; returns its duration (ms)."""
        self.conditionings += 1
        took = 1e3 * (time.perf_counter() - start)
        self._condition_ms.append(took)
        self._last_condition_ms = took
        self._last_condition_stamp = self._now()
        return took

    def _checked(self, robot: Robot, trajectory, online: bool):
        """(the trajectory to send or None, [what was changed, or last, why it was refused])."""
        notes = []
        current, why = self._start_state(robot, online)
        if current is None:
            if self.require_current_state:
                return None, [f"refused: {why} (require_current_state)"]
            notes.append(f"starts at the generated start, unchecked: {why}")
        else:
            start = start_from(robot, trajectory, current, self.approach_time)
            if start.refused:
                return None, [start.note]
            trajectory = start.trajectory
            if start.note:
                notes.append(start.note)
        check = check_trajectory(robot, trajectory, self.limit_policy)
        if check.refused:
            return None, notes + [check.note]
        if check.note:
            notes.append(check.note)
        too_fast = check_velocities(robot, check.trajectory)
        if too_fast:
            return None, notes + [
                too_fast + (f" (approach_time {self.approach_time:g} s)" if current is not None else "")
            ]
        return check.trajectory, notes

    def _publish_trajectory(self, robot: Robot, trajectory, start_seconds: float) -> str:
        """Send one target's trajectory everywhere it goes; returns where, for the response."""
        msg = build_command(self._types, robot, trajectory, start_seconds)
        self._pubs[(robot.command_topic, robot.command_type)].publish(msg)
        where = [robot.command_topic]
        std_pub = self._pubs.get((f"~/{robot.name}/std", "std"))
        if std_pub is not None:
            std_pub.publish(self._std_message(robot, trajectory.std))
        for controller in robot.controllers:
            part = self._controller_part(robot, controller, msg)
            client = self._action_clients.get(controller.action_name)
            if client is not None:
                where.append(self._send_goal(controller.action_name, client, part))
            else:
                self._pubs[(controller.trajectory_topic, "controller")].publish(part)
                where.append(controller.trajectory_topic)
        tracker = self._trackers.get(robot.name)
        if tracker is not None:
            tracker.set_path(trajectory.times, trajectory.mean, start_seconds)
            self._tracker_notes.pop(robot.name, None)
            where.append(f"{robot.cmd_vel_topic} (tracking)")
        return ", ".join(where)

    def _std_message(self, robot: Robot, std: np.ndarray):
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension

        msg = Float64MultiArray()
        rows, cols = std.shape
        msg.layout.dim = [
            MultiArrayDimension(label="points", size=rows, stride=rows * cols),
            MultiArrayDimension(label=",".join(robot.dimensions), size=cols, stride=cols),
        ]
        msg.data = np.ascontiguousarray(std, dtype=np.float64).ravel().tolist()
        return msg

    def _controller_part(self, robot: Robot, controller, msg):
        """The controller's joints of a full JointTrajectory (same header and timing)."""
        columns = [robot.joints.index(j) for j in controller.joints]
        empty = self._types.float_array([])
        points = [
            self._types.JointTrajectoryPoint(
                positions=[p.positions[i] for i in columns],
                velocities=empty,
                accelerations=empty,
                effort=empty,
                time_from_start=p.time_from_start,
            )
            for p in msg.points
        ]
        return self._types.JointTrajectory(header=msg.header, joint_names=list(controller.joints), points=points)

    def _send_goal(self, action: str, client, trajectory) -> str:
        if not client.server_is_ready():
            self._action_results[action] = "no action server"
            text = self._throttle(f"action-{action}", f"no action server on {action}: goal not sent")
            if text:
                self.get_logger().warning(text)
            return f"{action} (no server: not sent)"
        goal = self._follow_joint_trajectory.Goal()
        goal.trajectory = trajectory
        future = client.send_goal_async(goal)
        # A controller preempts its running goal for a new one: the answers about older goals are only logged.
        self._latest_goals[action] = future
        self._action_results[action] = "goal sent"

        def accepted(fut, action=action):
            handle = fut.result()
            latest = self._latest_goals.get(action) is fut
            if handle is None or not handle.accepted:
                if latest:
                    self._action_results[action] = "goal rejected"
                self.get_logger().warning(f"{action}: goal rejected")
                return
            if latest:
                self._action_results[action] = "executing"
            handle.get_result_async().add_done_callback(lambda res, action=action: self._goal_done(action, res, fut))

        future.add_done_callback(accepted)
        return f"{action} (goal)"

    def _goal_done(self, action: str, future, sent) -> None:
        """A goal's end: its status (a cancelled goal's result may say SUCCESSFUL) and the error code."""
        from action_msgs.msg import GoalStatus

        response = future.result()
        code = int(getattr(response.result, "error_code", 0))
        words = {
            GoalStatus.STATUS_SUCCEEDED: "succeeded",
            GoalStatus.STATUS_ABORTED: "aborted",
            GoalStatus.STATUS_CANCELED: "canceled",
        }
        text = words.get(response.status, f"status {response.status}")
        if code:
            text += f", error {code}: {getattr(response.result, 'error_string', '')}"
        if self._latest_goals.get(action) is not sent:
            self.get_logger().info(f"{action}: an earlier goal {text} (a newer goal was sent)")
        elif text == "succeeded":
            self._action_results[action] = text
            self.get_logger().info(f"{action}: {text}")
        else:
            self._action_results[action] = text
            self.get_logger().warning(f"{action}: {text}")

    # -------------------------------------------------------------------- base tracker

    def _control_tick(self) -> None:
        """One velocity command per tracked base, from its latest odometry."""
        if self.lifecycle != "active":
            return
        from geometry_msgs.msg import TwistStamped

        now = self._now()
        for name, tracker in self._trackers.items():
            if not (tracker.active or tracker.moving):
                continue
            robot = self.robot_set[name]
            entry = self._current.get(name)
            if entry is None or (self.odom_timeout > 0 and time.monotonic() - entry.received > self.odom_timeout):
                tracker.stop()
                note = f"stopped: no odometry on {robot.state_topic} for {self.odom_timeout:g} s"
                self._tracker_notes[name] = note
                self._set_error(f"'{name}' {note}")
                self.get_logger().error(f"'{name}' {note}")
                v = w = 0.0
            else:
                was = tracker.status
                v, w = tracker.update(now, entry.state)
                if tracker.status != was and not tracker.active:
                    end = tracker.end_pose
                    miss = math.hypot(entry.state[0] - end[0], entry.state[1] - end[1])
                    note = f"{tracker.status}: {miss:.3f} m from the path's end"
                    self._tracker_notes[name] = note
                    # One call line per severity: rclpy refuses a call site that changes severity.
                    if tracker.status == DONE:
                        self.get_logger().info(f"'{name}' {note}")
                    else:
                        self.get_logger().warning(f"'{name}' {note}")
            msg = TwistStamped()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id = "base_link"
            msg.twist.linear.x, msg.twist.angular.z = float(v), float(w)
            self._pubs[(robot.cmd_vel_topic, "cmd_vel")].publish(msg)

    def _stop_bases(self, why: str, force: bool = False) -> None:
        from geometry_msgs.msg import TwistStamped

        for name, tracker in self._trackers.items():
            if not (tracker.active or tracker.moving or force):
                continue
            tracker.stop()
            pub = self._pubs.get((self.robot_set[name].cmd_vel_topic, "cmd_vel")) if self.robot_set else None
            if pub is not None:
                msg = TwistStamped()
                msg.header.stamp = self.get_clock().now().to_msg()
                msg.header.frame_id = "base_link"
                pub.publish(msg)  # zero: stop
            self._tracker_notes[name] = f"stopped ({why})"

    # ---------------------------------------------------------------------- services

    def _srv_condition(self, request, response):
        try:
            response.success, response.message = self.condition()
        except Exception as exc:  # the contract: a reason, never a crash
            response.success, response.message = False, f"internal error while conditioning: {exc!r}"
            self._set_error(response.message)
        if not response.success:
            self._last_result = response.message
        return log_response(self, "~/condition", response)

    def _srv_reset(self, request, response):
        count = self._reset()
        response.success, response.message = True, f"forgot {count} observation(s); the next one is phase 0"
        self.get_logger().info(f"~/reset: {response.message}")
        return response

    def _srv_reload(self, request, response):
        if not self.model_path:
            response.success, response.message = False, "no 'model' parameter set: nothing to reload"
        elif self.lifecycle == "unconfigured":
            response.success, response.message = False, f"{NAME} is unconfigured: configure it to load the model"
        else:
            try:
                self._apply(*self._prepare(self.model_path, self.source, self.robots, force=True))
                response.success, response.message = True, f"reloaded {self.model_path}"
            except ValueError as exc:
                response.success, response.message = False, f"kept the old model: {exc}"
        return log_response(self, "~/reload", response, failure="error")

    def _srv_condition_observations(self, request, response):
        try:
            response.success, response.message, response.trajectories = self.condition_observations(request)
        except Exception as exc:  # the contract: a reason, never a crash
            response.success, response.message, response.trajectories = (
                False,
                f"internal error while conditioning: {exc!r}",
                [],
            )
            self._set_error(response.message)
        if not response.success:
            self._last_result = response.message
        return log_response(self, "~/condition_observations", response)

    def condition_observations(self, request) -> tuple[bool, str, list]:
        """Condition.srv: generate every target's trajectory from the request's observations (the
        observations the node holds are neither read nor cleared); (success, message, [TargetTrajectory]).

        Each trajectory goes through the same checks as on ~/condition (start from the target's current
        state, joint limits, velocities: `_check_and_send`), so the response holds what would be sent;
        `publish` also sends it, exactly as ~/condition does. A bad request changes nothing.
        """
        if self.lifecycle != "active":
            return False, self._not_active(), []
        model = self.model
        if model is None or self.robot_set is None:
            return False, self.model_error or "no model loaded", []
        points = int(request.points) or int(self.points)
        if not 2 <= points <= MAX_POINTS:
            return (
                False,
                f"bad request: points must be 0 (the node's `points`, {self.points}) or 2..{MAX_POINTS}, got {points}",
                [],
            )
        try:
            condition = interfaces.condition_input(model, request, max_phase=self.max_phase)
        except ValueError as exc:  # StateError, ConditioningError: what is wrong with the request
            return False, f"bad request: {exc}", []
        if request.publish:
            drivable = {r.name for r in self._targets()}
            missing = [n for n in condition.targets if n not in drivable]
            if missing:
                sources, label = {k[0] for k in self._source_keys() or ()}, self._source_label()
                why = (
                    f"it is the node's source '{missing[0]}'"
                    if len(missing) == 1 and missing[0] in sources
                    else f"the node drives {', '.join(sorted(drivable)) or 'no robot'} (source '{label}')"
                )
                return (
                    False,
                    (
                        f"bad request: publish is true but the node has no outputs for "
                        f"{', '.join(missing)} ({why}); leave publish false or name other targets"
                    ),
                    [],
                )
        used = {}
        for name, (phases, states) in condition.observations.items():
            if len(phases) > self.max_conditioning > 0:  # as ~/condition: spread evenly, bounded
                keep = np.unique(np.linspace(0, len(phases) - 1, self.max_conditioning).round().astype(int))
                condition.observations[name] = (phases[keep], states[keep])
            used[name] = (len(condition.observations[name][0]), len(phases), float(phases.min()), float(phases.max()))
        start = time.perf_counter()
        try:
            generated = interfaces.generate(model, condition, points)
        except ConditioningError as exc:
            return False, f"cannot condition: {exc}", []
        start_seconds = (
            stamp_seconds(request.trajectory_start)
            if stamp_seconds(request.trajectory_start) > 0.0
            else self._now() + self.start_delay
        )
        targets = [self.robot_set[n] for n in condition.targets]
        outcomes, done, notes = self._check_and_send(
            targets, generated, start_seconds, online=False, publish=bool(request.publish)
        )
        trajectories = []
        for robot in targets:
            trajectory, said = outcomes[robot.name]
            raw = generated[robot.name]
            std = raw if trajectory is None and np.all(np.isfinite(raw.std)) else None
            trajectories.append(
                interfaces.target_trajectory(
                    self._iface, self._types, robot, trajectory, start_seconds, note="; ".join(said), std=std
                )
            )
        took = self._count_conditioning(start)
        observed = ", ".join(
            f"{k} of {n} observation(s) of '{name}' (phase {lo:.2f}..{hi:.2f})" for name, (k, n, lo, hi) in used.items()
        )
        blend = f" ({blend_text(condition.observations, condition.weights)})" if len(used) > 1 else ""
        verb = "published" if request.publish else "generated (not published)"
        text = (
            f"conditioned on {observed}{blend} in {took:.1f} ms; "
            + (f"{verb} {'; '.join(done)}" if done else f"{verb.split()[0]} nothing")
            + (f"; {'; '.join(notes)}" if notes else "")
        )
        self._last_result = text
        return bool(done), text, trajectories

    # ----------------------------------------------------------------------- reports

    def _publish_status(self) -> None:
        """What the node holds and how far behind it runs, since the last status (for operators, benchmarks)."""
        lags, times = np.array(self._lags), np.array(self._condition_ms)
        self._lags.clear()
        self._condition_ms.clear()

        def stats(values):
            if not len(values):
                return None
            return {
                "p50": float(np.percentile(values, 50)),
                "p99": float(np.percentile(values, 99)),
                "max": float(values.max()),
                "n": int(len(values)),
            }

        record = {
            "model": self.model_path,
            "source": self._source_label(),
            "online": self.online,
            "lifecycle": self.lifecycle,
            "held": self._held(),
            "received": self._received,
            "skipped": self._skipped,
            # Publishers of the source topic matched now: 0 means nothing this node would hear.
            "source_publishers": self._source_publishers(),
            "decimations": sum(s.buffer.decimations for s in self._streams.values()),
            "conditionings": self.conditionings,
            "lag_s": stats(lags),
            "condition_ms": stats(times),
            "error": self.model_error,
        }
        self._status_pub.publish(String(data=json.dumps(record)))
        if self._status_typed_pub is not None:  # the same record, typed, with what the JSON leaves out
            typed = {
                **record,
                "buffer_capacity": self._capacity,
                "queue_depth": self.queue_depth,
                "last_skip": self._last_skip,
                "last_condition_ms": self._last_condition_ms,
                "last_condition_stamp": self._last_condition_stamp,
                "model_loaded": self.model is not None,
            }
            self._status_typed_pub.publish(
                interfaces.transfer_status(self._iface, typed, self._now(), state=self.lifecycle)
            )

    def _held(self) -> int:
        """Observations held, over every source."""
        return sum(len(s.buffer) for s in self._streams.values())

    def _source_publishers(self) -> int:
        """Publishers matched now on the least-heard source's state topic (0: one this node would not hear)."""
        counts = [s.subscription.get_publisher_count() if s.subscription else 0 for s in self._streams.values()]
        return min(counts, default=0)

    def _diagnostics(self) -> list:
        entries = []
        loaded = self.model is not None
        if self.lifecycle == "unconfigured":
            level = DIAG_ERROR if self.model_error.startswith("configure failed") else DIAG_WARN
        else:
            level = DIAG_OK if loaded and not self.model_error else DIAG_WARN
        message = f"{self.lifecycle}: " + (self.model_error or f"model loaded, source '{self._source_label()}'")
        entries.append(
            (
                "model",
                level,
                message,
                {
                    "lifecycle state": self.lifecycle,
                    "model loaded": loaded,
                    "model": self.model_path or "none",
                    "method": getattr(self.model, "method", "") if loaded else "",
                    "source": self._source_label(),
                    "robot set": self.robots or ("the model's" if loaded else "none"),
                    "robots": ", ".join(self.robot_set.names) if self.robot_set else "",
                },
            )
        )
        recent_error = self._error[0] if time.monotonic() - self._error[1] < 30.0 else ""
        last = self._last_condition_ms
        entries.append(
            (
                "conditioning",
                DIAG_WARN if recent_error else DIAG_OK,
                recent_error or (f"last condition {last:.1f} ms" if last is not None else "no condition yet"),
                {
                    "last condition latency (ms)": last if last is not None else "none",
                    "conditionings": self.conditionings,
                    "online": self.online,
                    "observations held": self._held(),
                    "buffer size": self.buffer_size,
                    "source queue depth": self.queue_depth,
                    "observations received": self._received,
                    "messages skipped": self._skipped,
                    "last skip": self._last_skip or "none",
                    "buffer decimations": sum(s.buffer.decimations for s in self._streams.values()),
                    "source publishers": self._source_publishers(),
                    "last result": self._last_result[:500] or "none",
                    "last error": self._error[0] or "none",
                },
            )
        )
        for robot in self._targets():
            state, why = self._current_state(robot)
            output = self._outputs.get(robot.name, "nothing yet")
            values = {
                "current state": "unknown" if state is None else " ".join(f"{v:.4g}" for v in state),
                "state topic": robot.state_topic,
                "last output": output[:500],
            }
            tracker = self._trackers.get(robot.name)
            if tracker is not None:
                values["tracker"] = tracker.status
                values["tracker note"] = self._tracker_notes.get(robot.name, "")
                values["cmd_vel (v, w)"] = f"{tracker.v:.3f} {tracker.w:.3f}"
            for c in robot.controllers:
                if c.action_name in self._action_results:
                    values[c.action_name] = self._action_results[c.action_name]
            level = (
                DIAG_WARN
                if output.startswith("refused") or "stopped: no odometry" in self._tracker_notes.get(robot.name, "")
                else DIAG_OK
            )
            entries.append((f"target {robot.name}", level, why or output[:200], values))
        return entries

    def _online_tick(self) -> None:
        if not (self.online and self._dirty) or self._held() < max(1, self.min_observations):
            return
        if self.online_min_phase > 0 and self.model is not None:  # the furthest source's phase
            reached = [
                float(self.model.phase_of(n, s.last_stamp - s.t0)) for n, s in self._streams.items() if s.t0 is not None
            ]
            if max(reached, default=0.0) < self.online_min_phase:
                return
        try:
            ok, text = self.condition(online=True)
        except Exception as exc:
            ok, text = False, f"internal error while conditioning: {exc!r}"
            self._set_error(text)
        if ok:
            text = self._throttle("online", f"online: {text}")
            if text:
                self.get_logger().info(text)
        else:
            self._dirty = False
            text = self._throttle("online-fail", f"online: {text}")
            if text:
                self.get_logger().warning(text)


def main(args: list[str] | None = None) -> int:
    return run(TransferNode, args)


if __name__ == "__main__":
    sys.exit(main())
