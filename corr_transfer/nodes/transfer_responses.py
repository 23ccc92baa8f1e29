"""What transfer_node answers: its services (~/condition, ~/reset, ~/reload and, with the typed
interfaces, ~/condition_observations), its ~/status (JSON, and typed on ~/status_typed) and /diagnostics
(transfer_reports builds the records).

A part of TransferNode (a mixin: its methods use the node's state, made in TransferNode.__init__).
"""

from __future__ import annotations

import json
import time

import numpy as np
from std_msgs.msg import String

from corr_transfer.data.states import stamp_seconds
from corr_transfer.model.correspondence import ConditioningError, blend_text
from corr_transfer.nodes import interfaces, transfer_reports
from corr_transfer.nodes.common import log_response
from corr_transfer.nodes.observation_streams import spread
from corr_transfer.nodes.transfer_parameters import MAX_POINTS, NAME


class TransferResponses:
    """TransferNode's service callbacks and reports."""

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
