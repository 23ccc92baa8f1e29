"""transfer_node: watch the source robot, drive every other robot to do the same task.

The ROS side of CorrespondenceModel.transfer (docs/design.md, "ROS interface"): a lifecycle node, as
nav2's are (`configure` loads the model and checks it against the robot set, `activate` subscribes and
enables the outputs, `deactivate` holds what it drove, `cleanup` unloads; `autostart` does the first two).
Its topics, services and lifecycle are described in docs/interfaces/transfer_node.txt, its parameters
by their one definition (corr_transfer/model/transfer_settings.py). A set-parameters call is validated
as a whole before anything is applied (SetParametersAtomically: all or nothing) and applied once rclpy
has committed it; should applying fail, the old model, outputs and values are put back.

The node is in its own modules beside this one: its parameters (transfer_parameters), observations
(observation_streams), outputs to the controllers (controller_outputs, their messages serialised from
a template per robot: message_templates), base drivers (base_tracking) and reports (transfer_reports).
Over 400 lines: the node class is its lifecycle, wiring and conditioning flow, one idea that the
services and the online tick share.
"""

from __future__ import annotations

import json
import sys
import time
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

from corr_transfer.data.approach import check_velocities, hold, splice
from corr_transfer.data.conditioning import nearest_indices, parse_names, parse_phases, parse_weights
from corr_transfer.data.jtc import ActiveTrajectory, ReceivedTrajectory, check_received
from corr_transfer.data.limits import check_trajectory
from corr_transfer.data.states import StateError, stamp_seconds, state_from_message, unwrap_angles
from corr_transfer.model.checkpoint import ModelFileError
from corr_transfer.model.correspondence import (
    ConditioningError,
    CorrespondenceModel,
    blend_text,
    check_weights,
    generate_from,
)
from corr_transfer.model.device import DeviceError, resolve_device
from corr_transfer.model.ensemble import ModelEnsemble, load_models
from corr_transfer.nodes import interfaces, transfer_parameters, transfer_reports
from corr_transfer.nodes.base_tracking import tracker_settings
from corr_transfer.nodes.common import (
    LATCHED,
    RELIABLE,
    SENSOR,
    SERVICE_QOS,
    Diagnostics,
    Throttle,
    log_response,
    message_class,
    resolve_config,
    ros_types,
    run,
    wall_timer,
)
from corr_transfer.nodes.controller_outputs import HOLD_TIME, ControllerOutputs
from corr_transfer.nodes.observation_streams import ObservationBuffer, SourceStream, TargetState, spread, stamp_problem
from corr_transfer.nodes.transfer_parameters import MAX_POINTS, SOURCE_PARAMETERS
from corr_transfer.robots import JOINT_TRAJECTORY_TYPE, Robot, RobotSet, RobotSetError, load_robot_set

NAME = "transfer_node"
CANCEL_WAIT = 1.0  # s a shutting-down node waits for its controllers to confirm a cancel


def prediction(trajectory, origin: float):
    """A reference sampler that is the prediction itself (times after `origin`): for a target whose state is
    unknown and not required, the trajectory then starts at the prediction."""

    def sample(t: float):
        rel = np.clip(t - origin, trajectory.times[0], trajectory.times[-1])
        pos = np.array(
            [np.interp(rel, trajectory.times, trajectory.mean[:, d]) for d in range(trajectory.mean.shape[1])]
        )
        return pos, np.zeros_like(pos), np.zeros_like(pos)

    return sample


def on_device(model, device: str):
    """The model (or each model of an ensemble) moved to `device` for inference; returns it."""
    where = resolve_device(device)
    for member in getattr(model, "members", [model]):
        member.to(where)
    return model


class TransferNode(LifecycleNode):
    def __init__(self, **kwargs) -> None:
        super().__init__(NAME, **kwargs)
        self._types = ros_types()
        self._throttle = Throttle()
        d = transfer_parameters.declare_parameters(self)
        import torch

        torch.set_num_threads(max(1, d["threads"]))  # more threads only contend on a shared machine
        self.model: CorrespondenceModel | ModelEnsemble | None = None
        self.robot_set: RobotSet | None = None  # the deployed robot set (model's, or the `robots` file)
        self.model_error = "not configured"
        self.lifecycle = "unconfigured"
        self._counts = transfer_reports.Counters()
        self._streams: dict[str, SourceStream] = {}  # source robot -> its observations, in the sources' order
        self._capacity = ObservationBuffer(self.buffer_size).capacity  # each source's
        self._online_origin: float | None = None
        # robot -> the last trajectory sent to it, as its controller samples it: where the next one starts
        self._sent: dict[str, ActiveTrajectory] = {}
        self._reset()  # the rest of the per-task state, as a reset leaves it
        self._target_subs: dict[str, object] = {}
        self._current: dict[str, TargetState] = {}
        self._outputs = ControllerOutputs(self, self._types, self._throttle, self._counts.set_error)
        self._bases = self._outputs.bases  # the cmd_vel output's trackers: ticked and stopped by the node
        self._last_outputs: dict[str, str] = {}  # robot -> what happened to its last trajectory
        self._lifecycle_timers: list = []
        # Announced models are followed in every state: one announced to an unconfigured node configures it.
        self._model_sub = (
            self.create_subscription(String, self.model_topic, self._on_model_announced, LATCHED)
            if self.model_topic
            else None
        )

        # A call is validated as a whole (and a new model loaded) in the on-set callback, then applied in the
        # post-set one, once rclpy has committed the values; an application that fails puts the old back.
        self._pending: tuple[dict, tuple | None, dict] | None = None
        self._reverting = False
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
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

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """All of a call's values checked (and the model loaded if it changes) before any is committed;
        nothing is applied here (`_after_set_parameters` does, once rclpy has committed them)."""
        if self._reverting:  # the old values, put back after a failed application
            return SetParametersResult(successful=True)
        values = transfer_parameters.own(params)  # rclpy's own (use_sim_time, ...) are rclpy's
        if not values:
            return SetParametersResult(successful=True)
        current = {name: getattr(self, transfer_parameters.ATTRIBUTES.get(name, name)) for name in SOURCE_PARAMETERS}
        why, prepared = transfer_parameters.validate(
            values, {**current, "device": self.device}, self.lifecycle, self._prepare
        )
        if why is not None:
            self._set_error(f"refused {', '.join(sorted(values))} change: {why}")
            self.get_logger().error(self._counts.error[0])
            return SetParametersResult(successful=False, reason=why)
        self._pending = (values, prepared, {name: self.get_parameter(name).value for name in values})
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params: list[Parameter]) -> None:
        """Apply what `_on_set_parameters` validated. Should applying fail (a publisher or subscription that
        cannot be made, a device that fails), the node goes back to its old model, sources and outputs and
        the old values are set again, so what `get_parameters` says is what runs; the error is logged and in
        /diagnostics."""
        if self._reverting or self._pending is None:
            return
        values, prepared, old = self._pending
        self._pending = None
        before = (
            self.model,
            self.model_path,
            self.source,
            self.robots,
            self.robot_set,
            self.sources,
            self.source_weights,
        )
        attributes = {n: getattr(self, transfer_parameters.ATTRIBUTES.get(n, n)) for n in values}
        try:
            self._apply_parameters(values, prepared)
        except Exception as exc:
            why = f"could not apply {', '.join(sorted(values))} ({exc!r}): kept the old values and model"
            self._set_error(why)
            self.get_logger().error(why)
            for name, value in attributes.items():
                setattr(self, transfer_parameters.ATTRIBUTES.get(name, name), value)
            try:
                self._apply(*before)
                if "device" in values and self.model is not None:
                    on_device(self.model, self.device)
            except Exception as again:  # nothing more to fall back to: say so
                self.get_logger().error(f"while going back to the old model: {again!r}")
            self._reverting = True
            try:
                self.set_parameters([Parameter(name, value=value) for name, value in old.items()])
            finally:
                self._reverting = False

    def _apply_parameters(self, values: dict, prepared: tuple | None) -> None:
        """Make the node run with the validated `values` (`prepared`: the model and sources they load)."""
        transfer_parameters.assign(self, values, skip=SOURCE_PARAMETERS if prepared is not None else ())
        for name, value in values.items():
            if prepared is None or name not in SOURCE_PARAMETERS:  # _apply below logs the model and sources
                self.get_logger().info(f"{name} = {value}")
        if prepared is not None:
            self._apply(*prepared)
        elif "publish_std" in values and self.lifecycle in transfer_parameters.LOADED:
            self._setup_outputs()
        if "device" in values and self.model is not None:
            on_device(self.model, self.device)
            self.get_logger().info(f"inference on {resolve_device(self.device)}")
        if {"lookahead_time", "goal_tolerance"} & set(values):
            self._bases.set_settings(tracker_settings(self.lookahead_time, self.goal_tolerance))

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
        unusable = (
            "no model: set the 'model' parameter to a model file"
            + (f" (or wait for one on {self.model_topic})" if self.model_topic else "")
            if model is None
            else ""
        )
        if model is not None and not self._source_names(source, sources):
            unusable = f"no source: set the 'source' parameter to one of {', '.join(model.robots.names)}"
        if unusable:  # as nav2 does: a node that could not transfer anything does not configure
            self.model_error = f"configure failed: {unusable}"
            self._set_error(self.model_error)
            self.get_logger().error(self.model_error)
            return TransitionCallbackReturn.FAILURE
        self.lifecycle = "inactive"
        self._apply(model, path, source, robots_file, robots, sources, weights)
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.lifecycle = "active"
        self._sent = {}  # while inactive someone else may have moved the robots: start from their states
        self._setup_inputs(resubscribe=True)
        self._lifecycle_timers = [
            self.create_timer(1.0 / max(self.online_rate, 1e-3), self._online_tick),
            self.create_timer(1.0 / max(self.control_rate, 1e-3), self._control_tick),
        ]
        self.get_logger().info("active: subscribing and publishing")
        return super().on_activate(state)  # enables the lifecycle publishers

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_output("deactivated")  # the holds go out before the publishers are disabled
        self.lifecycle = "inactive"
        self.get_logger().info("inactive: no subscriptions, no output")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._unload("cleaned up")
        self.get_logger().info("unconfigured: model unloaded")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.lifecycle == "active":
            self._stop_output("shutting down")
        self._unload("shutting down")
        self.lifecycle = "finalized"
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error(f"lifecycle error in state {state.label}: unloading")
        try:
            self._stop_output("error")
            self._unload("error")
        except Exception as exc:
            self.get_logger().error(f"while recovering: {exc!r}")
        return TransitionCallbackReturn.SUCCESS

    def _stop_output(self, why: str) -> list:
        """No subscriptions, timers or trajectories any more; every base this node drives stopped, every
        controller goal still executing cancelled (returns the cancel futures)."""
        self._send_holds(why)
        self.lifecycle = "inactive"
        for timer in self._lifecycle_timers:
            self.destroy_timer(timer)
        self._lifecycle_timers = []
        self._bases.stop(why, self.robot_set, force=True)
        cancels = self._outputs.cancel_goals(why)
        self._teardown_inputs()
        self._sent = {}
        return cancels

    def _send_holds(self, why: str) -> list[str]:
        """Stop every arm this node sent a trajectory to: a one-point trajectory, at rest HOLD_TIME after
        receipt, where its reference would come to rest decelerating evenly from where it is now (as
        `data/jtc.py` samples the last trajectory). Returns what was sent, for the log and the response."""
        if self.robot_set is None:
            return []
        now, said = self._now(), []
        for name, sent in list(self._sent.items()):
            if name not in self.robot_set or self.robot_set[name].command_type != JOINT_TRAJECTORY_TYPE:
                continue
            robot = self.robot_set[name]
            pos, vel, acc = sent.sample(now)
            stop = pos + 0.5 * HOLD_TIME * vel
            where = self._outputs.hold(robot, stop)
            if not where:
                continue
            zero = np.zeros_like(stop)
            received = ReceivedTrajectory(0.0, np.array([HOLD_TIME]), stop[None, :], zero[None, :], zero[None, :])
            self._sent[name] = ActiveTrajectory(received, now, (pos, vel, acc))
            self._last_outputs[name] = f"held ({why}) on {', '.join(where)}"
            said.append(f"{name} held on {', '.join(where)}")
        if said:
            self.get_logger().info(f"{why}: {'; '.join(said)}")
        return said

    def _unload(self, why: str) -> None:
        self._teardown_inputs()
        self._outputs.cancel_goals(why)
        self._outputs.destroy()
        self._bases.trackers.clear()
        self.model, self.robot_set = None, None
        self.model_error = "not configured"
        self.lifecycle = "unconfigured"
        self._sent = {}
        self._reset()

    def close(self) -> None:
        """On shutdown (common.run): stop any base this node drives and cancel the goals still executing,
        waiting a moment for the controllers to confirm."""
        if self.lifecycle != "active":
            return
        self._send_holds("shutting down")
        self._bases.stop("shutting down", self.robot_set, force=True)
        cancels = self._outputs.cancel_goals("shutting down")
        if cancels:
            from rclpy.executors import SingleThreadedExecutor

            executor = SingleThreadedExecutor(context=self.context)
            executor.add_node(self)
            deadline = time.monotonic() + CANCEL_WAIT
            while not all(f.done() for f in cancels) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            executor.remove_node(self)

    # ----------------------------------------------------------------- model and source

    def _prepare(
        self,
        path: str,
        source: str,
        robots_file: str,
        force: bool = False,
        sources: str | None = None,
        weights: str | None = None,
        device: str | None = None,
    ):
        """(model, path, source, robots file, deployed robot set, sources, source_weights) for these values
        (`sources`, `weights`, `device` None: the node's), loaded and checked; ValueError saying why not.
        Nothing is changed here."""
        sources = self.sources if sources is None else sources
        weights = self.source_weights if weights is None else weights
        device = self.device if device is None else device
        try:
            resolve_device(device)
        except DeviceError as exc:
            raise ValueError(str(exc)) from None
        model = self.model
        if force or path != self.model_path or model is None:
            model = None
            if path:
                try:
                    # Several files, comma-separated: their average (model/ensemble.py).
                    files = [Path(p.strip()).expanduser() for p in path.split(",") if p.strip()]
                    model = load_models(files, device=device)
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
        """Publishers for every target's outputs and the bases' trackers (created at configure; output is
        let out only while active)."""
        targets = self._targets()
        self._outputs.setup(targets, self.publish_std, self.controller_interface)
        self._outputs.prepare(targets, max(2, self.points) + 1)  # a splice may add a point before the first
        self._bases.setup(targets, tracker_settings(self.lookahead_time, self.goal_tolerance))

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
            if name not in wanted or self._target_subs[name][0] != wanted[name].current_state_topic:
                self.destroy_subscription(self._target_subs.pop(name)[1])
                self._current.pop(name, None)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=5, reliability=SENSOR.reliability, durability=SENSOR.durability
        )
        for name, robot in wanted.items():
            if name not in self._target_subs:
                sub = self.create_subscription(
                    message_class(robot.state_type),
                    robot.current_state_topic,
                    lambda msg, r=robot: self._on_target_state(r, msg),
                    qos,
                )
                self._target_subs[name] = (robot.current_state_topic, sub)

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
        elif self.lifecycle == "unconfigured" and self.autostart:  # it waited for this model
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    # ------------------------------------------------------------------- observations

    def _reset(self) -> int:
        count = sum(stream.clear() for stream in self._streams.values())
        self._online_origin = None
        self._counts.reset_skips()
        self._dirty = False
        return count

    def _on_clock_jump(self, jump: TimeJump) -> None:
        count = self._reset()
        self._current.clear()  # the old world's states and times mean nothing now
        self._sent = {}
        self._bases.stop("the clock jumped back", self.robot_set)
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
        problem = stamp_problem(stream, stamp, now, self.max_stamp_age, self.max_stamp_lead)
        if problem is not None:
            self._skip(*problem)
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
            self._counts.skipped += 1
            return
        if robot.kind_spec.angle_dimensions(robot) and len(stream.buffer):  # keep a yaw continuous across +-pi
            state = unwrap_angles(robot, np.stack([stream.buffer.last_state(), state]))[1]
        stream.last_stamp = stamp
        stream.buffer.append(elapsed, state)
        self._dirty = True
        self._counts.received += 1
        # Receive lag (the clock when the message was taken minus its stamp): meaningful when both use one clock.
        self._counts.lags.append(now - stamp)

    def _on_target_state(self, robot: Robot, msg) -> None:
        try:
            stamp, state = state_from_message(robot, msg)
        except Exception as exc:  # StateError, or anything a malformed message causes: skip it
            if robot.joint_state_topic and isinstance(exc, StateError) and exc.kind == "missing joints":
                return  # a shared topic carries other robots' joints too
            text = self._throttle(
                f"target-{robot.name}",
                f"skipped a message on {robot.current_state_topic} (current state of '{robot.name}'): {exc}",
            )
            if text:
                self.get_logger().warning(text)
            return
        frame = robot.kind_spec.state_frame(robot, msg)
        self._current[robot.name] = TargetState(stamp if stamp > 0 else self._now(), state, time.monotonic(), frame)

    def _skip(self, key: str, text: str) -> None:
        self._counts.skip(text)
        text = self._throttle(key, text)
        if text:
            self.get_logger().warning(text)

    def _set_error(self, text: str) -> None:
        self._counts.set_error(text)

    # ---------------------------------------------------------------------- transfer

    def _current_state(self, robot: Robot) -> tuple[np.ndarray | None, str]:
        """The target's current state, or None and why it is not known."""
        entry = self._current.get(robot.name)
        topic = robot.current_state_topic
        if entry is None:
            sub = self._target_subs.get(robot.name)
            quiet = sub is not None and sub[1].get_publisher_count() == 0
            hint = ""
            if quiet:
                hint = " (nothing publishes on it" + (
                    "; ros2_control's joint_state_broadcaster publishes /joint_states: name it as the robot "
                    "set's joint_state_topic)"
                    if "joint_state_topic" in robot.kind_spec.fields and not robot.joint_state_topic
                    else ")"
                )
            return None, f"no current state of '{robot.name}' on {topic} yet{hint}"
        if entry.frame and entry.frame != robot.frame_id:  # a Path in one frame, a position in another
            return None, (
                f"the odometry of '{robot.name}' on {topic} is in frame '{entry.frame}', its Path in "
                f"'{robot.frame_id}' (the robot set's frame_id)"
            )
        age = self._now() - entry.stamp
        if 0 < self.max_state_age < age:
            return None, (
                f"the current state of '{robot.name}' on {topic} is {age:.2f} s old "
                f"(max_state_age {self.max_state_age:g} s)"
            )
        return entry.state, ""

    def _reference(self, robot: Robot):
        """(sampler of where the target's controller reference is, whether that is its current state, why
        the current state is unknown or ''): the last trajectory sent to it, as its controller samples it,
        else a hold at its current state; None when the current state is unknown and required (a robot
        that says nothing may not be there, or not be where the last trajectory put it), or unknown and
        nothing was sent."""
        state, why = self._current_state(robot)
        if state is None and self.require_current_state:
            return None, False, why
        sent = self._sent.get(robot.name)
        if sent is not None:
            return sent, False, ""  # an ActiveTrajectory: splice samples it at all its times at once
        if state is None:
            return None, False, why
        return hold(state), True, ""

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
            skipped = self._counts.skipped
            extra = f" ({skipped} message(s) skipped as unusable; last: {self._counts.last_skip})" if skipped else ""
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
            keep = spread(len(idx), self.max_conditioning)
            if keep is not None:
                idx = idx[keep]
            observations[name] = (phases[idx], states[idx])
            span = f"phase {phases[0]:.2f}..{phases[-1]:.2f}"
            used.append(f"{len(idx)} of {len(stream.buffer)} observation(s) of '{name}' ({span})")
        blend = {n: w for n, w in weights.items() if n in observations} if weights and len(held) > 1 else None
        try:
            trajectories = generate_from(
                model,
                observations,
                max(2, self.points),
                blend,
                targets=[r.name for r in self._targets()],
                knots=self.decode_knots,
            )
        except ConditioningError as exc:
            return False, f"cannot condition: {exc}"
        if len(held) > 1:
            used[-1] += f" ({blend_text(observations, blend, 'source_weights')})"
        silent = [f"'{n}'" for n, s in self._streams.items() if not len(s.buffer)]
        if silent:
            used[-1] += f" (none of {', '.join(silent)} since the last reset: left out)"
        # Where the prediction's time line starts (origin) and the message's stamp: each republication is
        # stamped now and spliced onto the last trajectory, on the time line of the first publication (or
        # of the source's first observation), so the targets keep one time line without a step.
        now = self._now()
        if online and self.online_start == "first_observation":
            origin, stamp = min(float(s.t0) for s in held), now
        elif self._online_origin is not None:  # also ~/condition after online publications: the same run
            origin, stamp = self._online_origin, now
        else:
            origin = stamp = now + self.start_delay
            if online:
                self._online_origin = origin
        _, published, notes = self._check_and_send(self._targets(), trajectories, origin, stamp)
        took = self._count_conditioning(start)
        self._dirty = False
        text = (
            f"conditioned on {', '.join(used)} in {took:.1f} ms; "
            + (f"published {'; '.join(published)}" if published else "published nothing")
            + (f"; {'; '.join(notes)}" if notes else "")
        )
        self._counts.last_result = text
        return bool(published), text

    def _check_and_send(
        self, targets: list[Robot], trajectories: dict, origin: float, stamp: float, publish: bool = True
    ) -> tuple[dict, list[str], list[str]]:
        """Each target's generated trajectory (its times after `origin`) checked and spliced (`_checked`)
        into a trajectory stamped `stamp` and, with `publish`, sent everywhere it goes, unless nothing
        would receive it: the one path of ~/condition, online mode and ~/condition_observations. Returns
        ({robot: (trajectory to send or None, notes)}, [what was published / would be sent], [notes
        prefixed by the robot])."""
        outcomes, published, notes = {}, [], []
        for target in targets:
            trajectory = trajectories.get(target.name)
            if trajectory is None:
                continue
            trajectory, said, reference = self._checked(target, trajectory, origin, stamp)
            if trajectory is not None and publish:
                unready = self._outputs.unready(target)
                if unready:
                    trajectory, said = None, said + [f"not sent: {unready}"]
            outcomes[target.name] = (trajectory, said)
            notes += [f"{target.name} {note}" for note in said]
            if trajectory is None:
                if publish:
                    self._last_outputs[target.name] = said[-1]
                continue
            shape = (
                f"{len(trajectory.times)} points over {trajectory.duration:.2f} s, mean std "
                f"{float(np.mean(trajectory.std)):.3g}"
            )
            if publish:
                where = self._publish_trajectory(target, trajectory, stamp)
                self._remember(target, trajectory, stamp, reference)
                self._last_outputs[target.name] = f"published on {where}"
                published.append(f"{target.name} on {where} ({shape})")
            else:
                published.append(f"{target.name} ({shape})")
        return outcomes, published, notes

    def _remember(self, robot: Robot, trajectory, stamp: float, reference) -> None:
        """Keep what was sent as the controller will sample it: it arrives about now, from the reference."""
        now = self._now()
        received = ReceivedTrajectory(
            stamp, trajectory.times, trajectory.mean, trajectory.velocities, trajectory.accelerations
        )
        self._sent[robot.name] = ActiveTrajectory(received, now, reference(now))

    def _count_conditioning(self, start: float) -> float:
        """Count a conditioning that began at perf_counter() `start`; returns its duration (ms)."""
        return self._counts.count_conditioning(start, self._now())

    def _checked(self, robot: Robot, trajectory, origin: float, stamp: float):
        """(the trajectory to send or None, [what was changed, or last, why it was refused], the reference
        it starts from). The prediction is checked against the joint limits, then spliced onto where the
        controller's reference will be at its first point (`_reference`; data/approach.py `splice`), then
        checked against the velocity limits, and against what a joint_trajectory_controller accepts."""
        check = check_trajectory(robot, trajectory, self.limit_policy)
        if check.refused:
            return None, [check.note], None
        notes = [check.note] if check.note else []
        reference, from_state, why = self._reference(robot)
        if reference is None:
            if self.require_current_state:
                return None, notes + [f"refused: {why} (require_current_state)"], None
            notes.append(f"starts at the generated start, unchecked: {why}")
            reference = prediction(check.trajectory, origin)
        spliced = splice(
            robot, check.trajectory, origin, stamp, reference, self.lead_time, self.approach_time, from_state
        )
        if spliced.trajectory is None:
            return None, notes + [spliced.note], None
        if spliced.note:
            notes.append(spliced.note)
        out = spliced.trajectory
        too_fast = check_velocities(robot, out)
        if too_fast:
            return None, notes + [too_fast + f" (approach_time {self.approach_time:g} s)"], None
        received = ReceivedTrajectory(stamp, out.times, out.mean, out.velocities, out.accelerations)
        rejected = check_received(received, robot.state_size)
        if rejected:  # a bug here, not a bad input: never send what the controller would drop
            return None, notes + [f"refused: a joint_trajectory_controller would reject it: {rejected}"], None
        return out, notes, reference

    def _publish_trajectory(self, robot: Robot, trajectory, start_seconds: float) -> str:
        """Send one target's trajectory everywhere it goes (a base's to its tracker); where, for the response."""
        return ", ".join(self._outputs.publish(robot, trajectory, start_seconds))

    def _control_tick(self) -> None:
        """One velocity command per tracked base, from its latest odometry, and a gripper goal where a
        gripper's learned value has moved on along its trajectory (while active)."""
        if self.lifecycle != "active":
            return
        now = self._now()
        self._bases.tick(now, self.robot_set, self._current, self.odom_timeout)
        for name, sent in self._sent.items():
            robot = self.robot_set[name] if self.robot_set is not None and name in self.robot_set else None
            grippers = self._outputs.grippers(robot) if robot is not None else []
            if grippers:
                position = sent.sample(now)[0]
                for controller in grippers:
                    self._outputs.grip(robot, controller, position[robot.joints.index(controller.joints[0])])

    # ---------------------------------------------------------------------- services

    def _srv_condition(self, request, response):
        try:
            response.success, response.message = self.condition()
        except Exception as exc:  # the contract: a reason, never a crash
            response.success, response.message = False, f"internal error while conditioning: {exc!r}"
            self._set_error(response.message)
        if not response.success:
            self._counts.last_result = response.message
        return log_response(self, "~/condition", response)

    def _srv_reset(self, request, response):
        count = self._reset()
        held = self._send_holds("reset") if self.lifecycle == "active" else []
        self._sent = {}  # held still: the next trajectory starts from the targets' current states
        self._bases.stop("reset", self.robot_set)
        response.success, response.message = (
            True,
            f"forgot {count} observation(s); the next one is phase 0" + (f"; {'; '.join(held)}" if held else ""),
        )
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
            self._counts.last_result = response.message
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
            keep = spread(len(phases), self.max_conditioning)  # as ~/condition: spread evenly, bounded
            if keep is not None:
                condition.observations[name] = (phases[keep], states[keep])
            used[name] = (len(condition.observations[name][0]), len(phases), float(phases.min()), float(phases.max()))
        start = time.perf_counter()
        try:
            generated = interfaces.generate(model, condition, points, self.decode_knots)
        except ConditioningError as exc:
            return False, f"cannot condition: {exc}", []
        start_seconds = (
            stamp_seconds(request.trajectory_start)
            if stamp_seconds(request.trajectory_start) > 0.0
            else self._now() + self.start_delay
        )
        targets = [self.robot_set[n] for n in condition.targets]
        outcomes, done, notes = self._check_and_send(
            targets, generated, start_seconds, start_seconds, publish=bool(request.publish)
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
        self._counts.last_result = text
        return bool(done), text, trajectories

    # ----------------------------------------------------------------------- reports

    def _snapshot(self) -> transfer_reports.Snapshot:
        return transfer_reports.Snapshot(
            lifecycle=self.lifecycle,
            model=self.model,
            model_path=self.model_path,
            model_error=self.model_error,
            source=self._source_label(),
            robots_file=self.robots,
            robot_set=self.robot_set,
            online=self.online,
            held=self._held(),
            decimations=sum(s.buffer.decimations for s in self._streams.values()),
            source_publishers=self._source_publishers(),
            buffer_size=self.buffer_size,
            buffer_capacity=self._capacity,
            queue_depth=self.queue_depth,
        )

    def _publish_status(self) -> None:
        """What the node holds and how far behind it runs, since the last status (for operators, benchmarks)."""
        record, typed = transfer_reports.status_record(self._snapshot(), self._counts)
        self._status_pub.publish(String(data=json.dumps(record)))
        if self._status_typed_pub is not None:  # the same record, typed, with what the JSON leaves out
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
        targets = []
        for robot in self._targets():
            state, why = self._current_state(robot)
            results = self._outputs.results
            targets.append(
                transfer_reports.TargetReport(
                    robot,
                    state,
                    why,
                    self._last_outputs.get(robot.name, "nothing yet"),
                    self._bases.trackers.get(robot.name),
                    self._bases.notes.get(robot.name, ""),
                    {c.action_name: results[c.action_name] for c in robot.controllers if c.action_name in results},
                    self._outputs.failure(robot),
                )
            )
        return transfer_reports.diagnostics(self._snapshot(), self._counts, targets)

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
