"""transfer_node: watch the source robot, drive every other robot to do the same task.

The ROS side of CorrespondenceModel.transfer (docs/design.md, "ROS interface"): a lifecycle node, as
nav2's are (`configure` loads the model and checks it against the robot set, `activate` subscribes and
enables the outputs, `deactivate` holds what it drove, `cleanup` unloads; `autostart` does the first two).
Its topics, services and lifecycle are described in docs/interfaces/transfer_node.txt, its parameters
by their one definition (corr_transfer/model/transfer_settings.py). A set-parameters call is validated
as a whole before anything is applied (SetParametersAtomically: all or nothing) and applied once rclpy
has committed it; should applying fail, the old model, outputs and values are put back.

The node class holds its state and its parameter changes; its parts are mixins in modules beside this
one: its lifecycle transitions (transfer_lifecycle), its model, sources and their wiring
(transfer_wiring), its observations and online tick (transfer_observations), its conditioning flow
(transfer_conditioning) and its services and reports (transfer_responses). Their helpers: its parameters
(transfer_parameters), observations (observation_streams), outputs to the controllers
(controller_outputs: one class per output, their messages serialised from a template per robot:
message_templates), base drivers (base_tracking) and reports (transfer_reports).
"""

from __future__ import annotations

import sys

from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.parameter import Parameter
from std_msgs.msg import String
from std_srvs.srv import Trigger

from corr_transfer.data.jtc import ActiveTrajectory
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.device import resolve_device
from corr_transfer.model.ensemble import ModelEnsemble
from corr_transfer.nodes import interfaces, transfer_parameters, transfer_reports
from corr_transfer.nodes.base_tracking import tracker_settings
from corr_transfer.nodes.common import (
    LATCHED,
    RELIABLE,
    SERVICE_QOS,
    Diagnostics,
    Throttle,
    ros_types,
    run,
    wall_timer,
)
from corr_transfer.nodes.controller_outputs import ControllerOutputs
from corr_transfer.nodes.observation_streams import ObservationBuffer, SourceStream, TargetState
from corr_transfer.nodes.transfer_conditioning import TransferConditioning
from corr_transfer.nodes.transfer_lifecycle import TransferLifecycle
from corr_transfer.nodes.transfer_observations import TransferObservations
from corr_transfer.nodes.transfer_parameters import NAME, SOURCE_PARAMETERS
from corr_transfer.nodes.transfer_responses import TransferResponses
from corr_transfer.nodes.transfer_wiring import TransferWiring
from corr_transfer.robots import RobotSet


def on_device(model, device: str):
    """The model (or each model of an ensemble) moved to `device` for inference; returns it."""
    where = resolve_device(device)
    for member in getattr(model, "members", [model]):
        member.to(where)
    return model


class TransferNode(
    TransferLifecycle, TransferWiring, TransferObservations, TransferConditioning, TransferResponses, LifecycleNode
):
    """The node: its state, made here, and its parameter changes; the rest in its parts (the mixins, each
    in its own module), which LifecycleNode's transitions reach through TransferLifecycle."""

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


def main(args: list[str] | None = None) -> int:
    return run(TransferNode, args)


if __name__ == "__main__":
    sys.exit(main())
