"""trainer_node's Train action (~/train_model): a goal's settings, the run a goal follows, and the
goal, cancel and execute callbacks (TrainActionServer, a base of TrainerNode in nodes/trainer_node.py)."""

from __future__ import annotations

from collections import deque

import yaml

from corr_transfer import settings
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.nodes import interfaces

STARTED, BUSY, INVALID = "started", "busy", "invalid"


class TrainingRun:
    """One training, as the Train action follows it: progress records not yet sent as feedback,
    the final record, and the training summary once a model is written."""

    def __init__(self, for_goal: bool) -> None:
        self.for_goal = for_goal
        self.records: deque[dict] = deque()
        self.final: dict | None = None
        self.summary: dict | None = None
        self.carried: dict = {}


class NextCycle:
    """Awaitable that hands control back to the executor once: the execute coroutine polls with it.

    The node spins a SingleThreadedExecutor (nodes/common.run). rclpy resumes a pending coroutine
    task at each spin, after waiting on the wait set (at most run()'s 0.1 s, or until the training
    thread triggers the node's guard condition): feedback and the result go out from the executor's
    thread, and the node keeps serving ~/train, ~/cancel, parameters and cancel requests meanwhile.
    """

    def __await__(self):
        yield


def config_yaml_settings(text: str) -> dict:
    """A goal's config_yaml: a mapping of settings, checked like a --config file's (values by build)."""
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise settings.SettingsError(f"config_yaml is not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise settings.SettingsError("config_yaml holds a mapping of setting: value")
    known = set(TrainConfig.model_fields) | set(SearchConfig.model_fields)
    unknown = sorted(set(map(str, data)) - known)
    if unknown:
        raise settings.SettingsError(f"config_yaml: unknown setting{'s' * (len(unknown) > 1)} {', '.join(unknown)}")
    return {str(k): tuple(v) if isinstance(v, list) else v for k, v in data.items()}


class TrainActionServer:
    """The Train action's callbacks, for TrainerNode: it starts a goal's training with _start, as ~/train
    does, and the training thread fills the goal's TrainingRun."""

    def _on_goal(self, goal):
        """Accept a goal unless a training runs; a goal with bad settings is accepted and aborted with
        the reason in its result (a rejection could not say why)."""
        from rclpy.action import GoalResponse

        outcome, message = self._start(goal)
        if outcome == BUSY:
            self.get_logger().warning(f"~/train_model: goal rejected: {message}")
            return GoalResponse.REJECT
        self._goal = (self._run if outcome == STARTED else None, message)
        log = self.get_logger()
        if outcome == STARTED:
            log.info(f"~/train_model: goal accepted: {message}")
        else:
            log.warning(f"~/train_model: goal accepted, to be aborted: {message}")
        return GoalResponse.ACCEPT

    def _on_cancel_request(self, goal_handle):
        from rclpy.action import CancelResponse

        run = self._run
        if run is None or not run.for_goal or run.final is not None or not self._running():
            return CancelResponse.REJECT  # nothing of this goal runs any more: its result is on the way
        self._cancel.set()
        self.get_logger().info("~/train_model: cancel requested: training stops at its next evaluation")
        return CancelResponse.ACCEPT

    async def _execute_goal(self, goal_handle):
        iface = self._iface
        run, message = self._goal if self._goal is not None else (None, "no training was started for this goal")
        self._goal = None
        if run is None:
            goal_handle.abort()
            return iface.action.Train.Result(
                success=False,
                message=message,
                held_out_error=float("nan"),
                final_loss=float("nan"),
                resumed_from_step=-1,
            )
        while True:
            final = run.final  # read before sending: every feedback record came before it
            while run.records:
                goal_handle.publish_feedback(interfaces.train_feedback(iface, run.records.popleft(), run.carried))
            if final is not None:
                break
            await NextCycle()
        result = interfaces.train_result(iface, final, run.summary)
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        elif final["state"] == "done":
            goal_handle.succeed()
        else:  # failed, or cancelled by ~/cancel or the node stopping
            goal_handle.abort()
        self.get_logger().info(f"~/train_model: goal {final['state']}: {result.message}")
        return result
