"""transfer_node's wiring: the model, robot set and sources that parameter values load (checked, with
nothing changed: `_prepare`) and that are then applied (`_apply`), the robots it drives, and the
subscriptions and outputs made for them; a model announced on `model_topic` is followed here.

A part of TransferNode (a mixin: its methods use the node's state, made in TransferNode.__init__).
"""

from __future__ import annotations

from pathlib import Path

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile
from std_msgs.msg import String

from corr_transfer.data.conditioning import parse_names, parse_weights
from corr_transfer.model.checkpoint import ModelFileError
from corr_transfer.model.correspondence import check_weights
from corr_transfer.model.device import DeviceError, resolve_device
from corr_transfer.model.ensemble import load_models
from corr_transfer.nodes.base_tracking import tracker_settings
from corr_transfer.nodes.common import SENSOR, message_class, resolve_config
from corr_transfer.nodes.observation_streams import ObservationBuffer, SourceStream
from corr_transfer.robots import Robot, RobotSet, RobotSetError, load_robot_set


class TransferWiring:
    """TransferNode's model, sources and targets, and their subscriptions and outputs."""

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
