"""transfer_node: watch the source robot, publish what every other robot should do.

The ROS side of CorrespondenceModel.transfer (DESIGN.md, "ROS interface"):

Subscribes
    <source state_topic>    sensor_msgs/JointState or nav_msgs/Odometry (sensor-data QoS).
                            The first observation after a reset is phase 0; a stamp maps to
                            phase by the source's demonstrated duration in the model
                            (model.phase_of). Bad messages (NaN, missing joints, empty,
                            out-of-order or repeated stamps, stamps further than
                            `max_stamp_age` behind or `max_stamp_lead` ahead of the node's
                            clock) are logged and skipped. When the clock jumps back (a
                            simulator restarted, with use_sim_time), the observations are
                            forgotten as on ~/reset.
    <model_topic>           std_msgs/String, optional: a model path announced by trainer_node;
                            the node switches to it as if the `model` parameter had changed.

Publishes (reliable, transient local, depth 1), for every robot of the model but the source
    <command_topic>         trajectory_msgs/JointTrajectory (arms) or nav_msgs/Path (bases):
                            the predicted mean over the target's demonstrated duration, checked
                            first (corr_transfer.data.limits): never non-finite, and within the
                            robot set's joint_limits, clipped or refused by `limit_policy`;
                            the ~/condition response says which.
    <command_topic>/std     the same message type, holding the prediction's standard
                            deviation instead of the mean (per joint; x, y and yaw for a base)
                            for a user who wants to see the uncertainty.

    A trajectory's start (JointTrajectory header stamp, first Path pose stamp) is "now +
    start_delay" for ~/condition. In online mode every republication after a reset keeps one
    start, so the targets follow one time line while predictions improve: the time of the
    first publication (`online_start: first_publication`, after the source has reached
    `online_min_phase`) or the source's first observation (`first_observation`: the
    targets move in step with the source).

    ~/status                std_msgs/String JSON at `status_rate` Hz: observations held, received and
                            skipped, conditionings, receive lag (clock minus stamp) and conditioning
                            time percentiles since the last status, and how many publishers of the
                            source topic are matched (`source_publishers`).

Services (std_srvs/Trigger)
    ~/condition   condition on the observations since the last reset and publish; the
                  response says what was published, or why nothing was (no model, no
                  observations, ...): success=false, never a crash.
    ~/reset       forget the observations; the next one is phase 0 again.
    ~/reload      read the `model` file again (e.g. after retraining); keeps the observations.

Parameters (config/transfer_node.yaml): `model`, `source`, `online` and the tuning below.
Setting `model` or `source` at run time swaps them without restarting the node; a model
that cannot be loaded is refused and the old one kept. The robot set is the one the model
was trained on (model.robots).
"""

from __future__ import annotations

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
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile
from std_msgs.msg import String
from std_srvs.srv import Trigger

from corr_transfer.data.conditioning import nearest_indices, parse_phases
from corr_transfer.data.limits import POLICIES, check_trajectories
from corr_transfer.data.states import StateError, state_from_message, unwrap_yaw
from corr_transfer.data.trajectory import build_command
from corr_transfer.model.checkpoint import ModelFileError
from corr_transfer.model.correspondence import ConditioningError, CorrespondenceModel
from corr_transfer.model.ensemble import ModelEnsemble, load_models
from corr_transfer.nodes.common import (
    LATCHED,
    RELIABLE,
    SENSOR,
    SERVICE_QOS,
    Throttle,
    declare,
    log_response,
    message_class,
    ros_types,
    run,
    wall_timer,
)
from corr_transfer.robots import MOBILE, Robot

NAME = "transfer_node"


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
                self._states = np.concatenate([self._states, np.zeros((size - len(self._states),
                                                                       self._states.shape[1]))])
        self._elapsed[self._n] = elapsed
        self._states[self._n] = state
        self._n += 1

    def last_state(self) -> np.ndarray | None:
        return self._states[self._n - 1].copy() if self._n else None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self._elapsed[: self._n].copy(), self._states[: self._n].copy()


class TransferNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NAME, **kwargs)
        self._types = ros_types()
        self._throttle = Throttle()
        self.model_path = str(declare(self, "model", "", "path of the model file (.safetensors) to transfer with; "
                                      "several, comma-separated: their average"))
        self.source = str(declare(self, "source", "", "name of the source robot, as in the model's robot set"))
        self.online = bool(declare(self, "online", False, "re-condition and republish as observations arrive"))
        self.points = int(declare(self, "points", 100, "points per published trajectory"))
        self.online_rate = float(declare(self, "online_rate", 20.0,
                                         "online mode: most re-conditionings per second (Hz)", read_only=True))
        self.min_observations = int(declare(self, "min_observations", 1,
                                            "online mode: observations needed before the first publication"))
        self.online_min_phase = float(declare(self, "online_min_phase", 0.0,
                                              "online mode: publish once the source has reached this phase"))
        self.online_start = str(declare(self, "online_start", "first_publication",
                                        "online mode: start of the trajectories, 'first_publication' "
                                        "or 'first_observation'"))
        self.max_conditioning = int(declare(self, "max_conditioning", 100,
                                            "most observations given to the model (spread evenly over those held)"))
        self.condition_phases = str(declare(self, "condition_phases", "",
                                            "comma-separated phases to condition at (nearest observations); "
                                            "empty: all observations"))
        self.queue_depth = int(declare(self, "queue_depth", 50,
                                       "source subscription queue (sensor-data QoS, best effort): messages "
                                       "that may wait while the node conditions", read_only=True))
        self.buffer_size = int(declare(self, "buffer_size", 20000,
                                       "most observations held; beyond, every second one is dropped",
                                       read_only=True))
        self.max_phase = float(declare(self, "max_phase", 1.5, "observations past this phase are skipped "
                                                               "(the source ran longer than demonstrated)"))
        self.start_delay = float(declare(self, "start_delay", 0.0,
                                         "~/condition: seconds from now to the trajectories' start"))
        self.publish_std = bool(declare(self, "publish_std", True, "also publish <command_topic>/std"))
        self.limit_policy = str(declare(self, "limit_policy", "clip",
                                        "generated values outside the robot set's joint_limits: 'clip' "
                                        "them, or 'refuse' that robot's trajectory"))
        if self.limit_policy not in POLICIES:
            self.get_logger().error(f"limit_policy '{self.limit_policy}' is not one of {', '.join(POLICIES)}: "
                                    "using 'refuse'")
            self.limit_policy = "refuse"
        self.max_stamp_age = float(declare(self, "max_stamp_age", 60.0,
                                           "skip observations stamped more than this many seconds before the "
                                           "node's clock (0: no check; replay old bags with use_sim_time)"))
        self.max_stamp_lead = float(declare(self, "max_stamp_lead", 1.0,
                                            "skip observations stamped more than this many seconds after the "
                                            "node's clock (0: no check)"))
        self.model_topic = str(declare(self, "model_topic", "",
                                       "std_msgs/String topic announcing new model paths to switch to "
                                       "(e.g. /trainer_node/model); empty: none", read_only=True))

        threads = int(declare(self, "threads", 1, "torch CPU threads for inference (small networks: 1 is fastest)",
                              read_only=True))
        import torch

        torch.set_num_threads(max(1, threads))  # more threads only contend on a shared machine
        self.model: CorrespondenceModel | ModelEnsemble | None = None
        self.model_error = "no model: set the 'model' parameter to a model file"
        self._buffer = ObservationBuffer(self.buffer_size)
        self._t0: float | None = None
        self._online_origin: float | None = None
        self._reset()  # the rest of the per-task state, as a reset leaves it
        self._subscription = None
        self._command_pubs: dict[tuple[str, str], object] = {}
        self.conditionings = 0
        self._received = 0
        self._lags: deque[float] = deque(maxlen=5000)
        self._condition_ms: deque[float] = deque(maxlen=1000)

        self._load(self.model_path, self.source, initial=True)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_service(Trigger, "~/condition", self._srv_condition, qos_profile=SERVICE_QOS)
        self.create_service(Trigger, "~/reset", self._srv_reset, qos_profile=SERVICE_QOS)
        self.create_service(Trigger, "~/reload", self._srv_reload, qos_profile=SERVICE_QOS)
        # A clock that goes back (simulation restarted) makes every later stamp look old: start over.
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(seconds=-0.5), on_clock_change=False),
            post_callback=self._on_clock_jump)
        self._timer = self.create_timer(1.0 / max(self.online_rate, 1e-3), self._online_tick)
        self._status_pub = self.create_publisher(String, "~/status", RELIABLE)
        status_rate = float(declare(self, "status_rate", 1.0, "~/status messages per second (0: none)",
                                    read_only=True))
        if status_rate > 0:
            wall_timer(self, 1.0 / status_rate, self._publish_status)  # also while a simulator is paused
        if self.model_topic:
            self.create_subscription(String, self.model_topic, self._on_model_announced, LATCHED)
        self.get_logger().info(f"ready: online={self.online}, services ~/condition ~/reset ~/reload"
                               + (f", following models announced on {self.model_topic}" if self.model_topic else ""))

    # ----------------------------------------------------------------- model and source

    def _load(self, path: str, source: str, initial: bool = False, force: bool = False) -> str | None:
        """Switch to (path, source); returns why not (the old state is kept), or None on success."""
        model = self.model
        if path != self.model_path or force or model is None:
            if not path:
                model, self.model_error = None, "no model: set the 'model' parameter to a model file"
            else:
                try:
                    # Several files, comma-separated: their average (model/ensemble.py).
                    model = load_models([Path(p.strip()).expanduser() for p in path.split(",") if p.strip()])
                except Exception as exc:  # ModelFileError, or anything a foreign file provokes: refuse it
                    if not isinstance(exc, ModelFileError):
                        exc = ModelFileError(f"{path}: cannot load: {exc!r}")
                    if initial:
                        self.model_error = f"no model: {exc}"
                        self.get_logger().error(f"cannot load model: {exc}")
                    return str(exc)
        if model is not None and source and source not in model.robots:
            reason = f"unknown source robot '{source}' (model has {', '.join(model.robots.names)})"
            if initial:
                self.model, self.model_path, self.source = model, path, source
                self.model_error = reason
                self.get_logger().error(reason)
            return reason
        before = (self.source, self._source_key())
        self.model, self.model_path, self.source = model, path, source
        resubscribe = initial or before != (self.source, self._source_key())
        if model is None:
            self._setup_topics(resubscribe)
            self.get_logger().warning(self.model_error)
            return None
        if not source:
            self.model_error = f"no source: set the 'source' parameter to one of {', '.join(model.robots.names)}"
            self.get_logger().error(self.model_error)
        else:
            self.model_error = ""
        self._setup_topics(resubscribe)
        s = model.info
        self.get_logger().info(
            f"model {path}: method {model.method}, robots {', '.join(model.robots.names)} "
            f"(demonstrated durations {', '.join(f'{n} {d:.2f} s' for n, d in model.durations.items())})"
            + (f", trained on {len(s.get('train_demos', []))} demonstrations" if s else ""))
        return None

    def _source_key(self) -> tuple[str, str] | None:
        if self.model is None or self.source not in self.model.robots:
            return None
        robot = self.model.robots[self.source]
        return robot.state_topic, robot.state_type

    def _setup_topics(self, resubscribe: bool) -> None:
        model = self.model
        wanted: dict[tuple[str, str], Robot] = {}
        if self._source_key() is not None:
            for robot in model.robots:
                if robot.name == self.source:
                    continue
                wanted[(robot.command_topic, robot.command_type)] = robot
                if self.publish_std:
                    wanted[(robot.command_topic + "/std", robot.command_type)] = robot
        for key in list(self._command_pubs):
            if key not in wanted:
                self.destroy_publisher(self._command_pubs.pop(key))
        for key in wanted:
            if key not in self._command_pubs:
                self._command_pubs[key] = self.create_publisher(message_class(key[1]), key[0], LATCHED)
        if resubscribe:
            if self._subscription is not None:
                self.destroy_subscription(self._subscription)
                self._subscription = None
            self._reset()
            if self._source_key() is not None:
                robot = model.robots[self.source]
                # Sensor-data QoS (best effort, volatile), with room to absorb a conditioning's pause.
                qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, self.queue_depth),
                                 reliability=SENSOR.reliability, durability=SENSOR.durability)
                topic = robot.state_topic
                self._subscription = self.create_subscription(
                    message_class(robot.state_type), topic, self._on_state, qos,
                    event_callbacks=SubscriptionEventCallbacks(matched=lambda status: self.get_logger().info(
                        f"{topic}: {status.current_count} publisher(s) matched")))
                targets = [f"{r.name} on {r.command_topic}" for r in model.robots if r.name != self.source]
                self.get_logger().info(f"source '{robot.name}': listening on {robot.state_topic} "
                                       f"({robot.state_type}); targets: {'; '.join(targets)}")

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        values = {p.name: p.value for p in params}
        if "model" in values or "source" in values:
            path = str(values.get("model", self.model_path))
            source = str(values.get("source", self.source))
            why = self._load(path, source, force="model" in values)
            if why is not None:
                self.get_logger().error(f"refused {', '.join(sorted(values))} change: {why}")
                return SetParametersResult(successful=False, reason=why)
        for name in ("online", "online_min_phase", "online_start", "points", "min_observations", "max_conditioning",
                     "max_phase", "start_delay", "condition_phases", "publish_std", "limit_policy",
                     "max_stamp_age", "max_stamp_lead"):
            if name not in values:
                continue
            if name == "condition_phases":
                try:
                    parse_phases(str(values[name]))
                except ValueError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
            if name == "online_start" and values[name] not in ("first_publication", "first_observation"):
                return SetParametersResult(successful=False,
                                           reason="online_start must be first_publication or first_observation")
            if name == "limit_policy" and values[name] not in POLICIES:
                return SetParametersResult(successful=False, reason=f"limit_policy must be one of {POLICIES}")
            if name == "points" and int(values[name]) < 2:
                return SetParametersResult(successful=False, reason="points must be at least 2")
            setattr(self, name, type(getattr(self, name))(values[name]))
            if name == "publish_std":
                self._setup_topics(resubscribe=False)
            self.get_logger().info(f"{name} = {values[name]}")
        return SetParametersResult(successful=True)

    def _on_model_announced(self, msg: String) -> None:
        path = msg.data.strip()
        if not path:
            return
        if path == self.model_path and self.model is not None:
            # The trainer retrained into the same file: every announcement is a new model.
            self.get_logger().info(f"model announced again on {self.model_topic}: reloading {path}")
            why = self._load(path, self.source, force=True)
            if why is not None:
                self.get_logger().error(f"kept the current model: {why}")
            return
        self.get_logger().info(f"new model announced on {self.model_topic}: {path}")
        result = self.set_parameters([Parameter("model", value=path)])[0]
        if not result.successful:
            self.get_logger().error(f"kept the current model: {result.reason}")

    # ------------------------------------------------------------------- observations

    def _reset(self) -> int:
        count = len(self._buffer)
        self._buffer.clear()
        self._t0 = None
        self._online_origin = None
        self._last_stamp = -math.inf
        self._skipped = 0
        self._last_skip = ""
        self._past_end_warned = False
        self._dirty = False
        return count

    def _on_clock_jump(self, jump: TimeJump) -> None:
        count = self._reset()
        self.get_logger().warning(f"the clock jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s (simulation "
                                  f"restarted?): forgot {count} observation(s); the next one is phase 0")

    def _on_state(self, msg) -> None:
        model, robot = self.model, self.model.robots[self.source] if self.model and self.source else None
        if robot is None:
            return
        try:
            stamp, state = state_from_message(robot, msg)
        except StateError as exc:
            self._skip("bad", f"skipped a message on {robot.state_topic}: {exc}")
            return
        except Exception as exc:  # anything else a malformed message can cause
            self._skip("bad", f"skipped an unreadable message on {robot.state_topic}: {exc!r}")
            return
        now = self.get_clock().now().nanoseconds * 1e-9
        if stamp <= 0.0:  # unset header: the receive time is the best we have
            stamp = now
        if now > 0.0:  # zero: simulated time not received yet, nothing to compare with
            if 0 < self.max_stamp_age < now - stamp:
                self._skip("old", f"skipped a message on {robot.state_topic} stamped {now - stamp:.3f} s before "
                                  f"the node's clock (max_stamp_age {self.max_stamp_age:g} s; replaying a bag? "
                                  f"use its /clock and use_sim_time)")
                return
            if 0 < self.max_stamp_lead < stamp - now:
                self._skip("future", f"skipped a message on {robot.state_topic} stamped {stamp - now:.3f} s "
                                     f"after the node's clock (max_stamp_lead {self.max_stamp_lead:g} s)")
                return
        if stamp <= self._last_stamp:
            self._skip("order", f"skipped a message on {robot.state_topic} stamped {stamp:.6f} s, "
                                f"not after the last one ({self._last_stamp:.6f} s)")
            return
        if self._t0 is None:
            self._t0 = stamp
            self.get_logger().info(f"first observation of '{robot.name}' at {stamp:.3f} s: phase 0")
        elapsed = stamp - self._t0
        if float(model.phase_of(robot.name, elapsed)) > self.max_phase:
            if not self._past_end_warned:
                self.get_logger().warning(
                    f"'{robot.name}' has run {elapsed:.2f} s, past phase {self.max_phase} of its demonstrated "
                    f"{model.durations[robot.name]:.2f} s: skipping later observations until ~/reset")
                self._past_end_warned = True
            self._skipped += 1
            return
        if robot.kind == MOBILE and len(self._buffer):  # keep yaw continuous across +-pi
            state = unwrap_yaw(robot, np.stack([self._buffer.last_state(), state]))[1]
        self._last_stamp = stamp
        self._buffer.append(elapsed, state)
        self._dirty = True
        self._received += 1
        # Receive lag (the clock when the message was taken minus its stamp): meaningful when both use one clock.
        self._lags.append(now - stamp)

    def _skip(self, key: str, text: str) -> None:
        self._skipped += 1
        self._last_skip = text
        text = self._throttle(key, text)
        if text:
            self.get_logger().warning(text)

    # ---------------------------------------------------------------------- transfer

    def condition(self, online: bool = False) -> tuple[bool, str]:
        """Condition on the held observations and publish; (success, what was done or why not)."""
        model = self.model
        if model is None or self.model_error:
            return False, self.model_error or "no model loaded"
        robot = model.robots[self.source]
        if len(self._buffer) == 0:
            extra = (f" ({self._skipped} message(s) skipped as unusable; last: {self._last_skip})"
                     if self._skipped else "")
            return False, (f"no observations of '{robot.name}' on {robot.state_topic} since the last reset"
                           + extra)
        start = time.perf_counter()
        elapsed, states = self._buffer.arrays()
        phases = model.phase_of(robot.name, elapsed)
        try:
            idx = nearest_indices(phases, parse_phases(self.condition_phases))
        except ValueError as exc:
            return False, str(exc)
        if len(idx) > self.max_conditioning > 0:
            idx = idx[np.unique(np.linspace(0, len(idx) - 1, self.max_conditioning).round().astype(int))]
        try:
            trajectories = model.transfer(robot.name, phases[idx], states[idx], points=max(2, self.points))
        except ConditioningError as exc:
            return False, f"cannot condition: {exc}"
        if online and self.online_start == "first_observation":
            start_seconds = float(self._t0)
        elif online and self._online_origin is not None:
            start_seconds = self._online_origin
        else:
            start_seconds = self.get_clock().now().nanoseconds * 1e-9 + self.start_delay
            if online:
                self._online_origin = start_seconds
        published, notes = [], []
        for name, check in check_trajectories(model.robots, trajectories, self.limit_policy).items():
            target, trajectory = model.robots[name], check.trajectory
            if check.note:
                notes.append(f"{name} {check.note}")
            pub = self._command_pubs.get((target.command_topic, target.command_type))
            if pub is None or trajectory is None:
                continue
            pub.publish(build_command(self._types, target, trajectory, start_seconds))
            std_pub = self._command_pubs.get((target.command_topic + "/std", target.command_type))
            if std_pub is not None:
                std_pub.publish(build_command(self._types, target, trajectory, start_seconds, trajectory.std))
            published.append(f"{name} on {target.command_topic} ({len(trajectory.times)} points over "
                             f"{trajectory.duration:.2f} s, mean std {float(np.mean(trajectory.std)):.3g})")
        self.conditionings += 1
        self._condition_ms.append(1e3 * (time.perf_counter() - start))
        self._dirty = False
        text = (f"conditioned on {len(idx)} of {len(self._buffer)} observation(s) of '{robot.name}' "
                f"(phase {phases[0]:.2f}..{phases[-1]:.2f}) in {1e3 * (time.perf_counter() - start):.1f} ms; "
                + (f"published {'; '.join(published)}" if published else "published nothing")
                + (f"; {'; '.join(notes)}" if notes else ""))
        return bool(published), text

    def _srv_condition(self, request, response):
        try:
            response.success, response.message = self.condition()
        except Exception as exc:  # the contract: a reason, never a crash
            response.success, response.message = False, f"internal error while conditioning: {exc!r}"
        return log_response(self, "~/condition", response)

    def _srv_reset(self, request, response):
        count = self._reset()
        response.success, response.message = True, f"forgot {count} observation(s); the next one is phase 0"
        self.get_logger().info(f"~/reset: {response.message}")
        return response

    def _srv_reload(self, request, response):
        if not self.model_path:
            response.success, response.message = False, "no 'model' parameter set: nothing to reload"
        else:
            why = self._load(self.model_path, self.source, force=True)
            response.success = why is None
            response.message = f"reloaded {self.model_path}" if why is None else f"kept the old model: {why}"
        return log_response(self, "~/reload", response, failure="error")

    def _publish_status(self) -> None:
        """What the node holds and how far behind it runs, since the last status (for operators, benchmarks)."""
        lags, times = np.array(self._lags), np.array(self._condition_ms)
        self._lags.clear()
        self._condition_ms.clear()

        def stats(values):
            if not len(values):
                return None
            return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
                    "max": float(values.max()), "n": int(len(values))}

        record = {"model": self.model_path, "source": self.source, "online": self.online,
                  "held": len(self._buffer), "received": self._received, "skipped": self._skipped,
                  # Publishers of the source topic matched now: 0 means nothing this node would hear.
                  "source_publishers": self._subscription.get_publisher_count() if self._subscription else 0,
                  "decimations": self._buffer.decimations, "conditionings": self.conditionings,
                  "lag_s": stats(lags), "condition_ms": stats(times), "error": self.model_error}
        self._status_pub.publish(String(data=json.dumps(record)))

    def _online_tick(self) -> None:
        if not (self.online and self._dirty) or len(self._buffer) < max(1, self.min_observations):
            return
        if self.online_min_phase > 0 and self.model is not None and self.source in self.model.robots:
            if float(self.model.phase_of(self.source, self._last_stamp - self._t0)) < self.online_min_phase:
                return
        try:
            ok, text = self.condition(online=True)
        except Exception as exc:
            ok, text = False, f"internal error while conditioning: {exc!r}"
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
