"""trainer_node: train a correspondence model from a folder of demonstration bags, in the background.

Services (std_srvs/Trigger)
    ~/train    start training (corr_transfer.model.training.train) on the bags in `dataset`
               for the robot set in `robots`, in a background thread: the node keeps
               answering while it runs. Refused (success=false) while a training runs.
    ~/cancel   stop the running training at its next evaluation (every `eval_every` steps)
               and end it: its checkpoint is deleted, and no model is written unless
               `save_on_cancel` is true. (Stopping the node, SIGINT/SIGTERM, keeps the checkpoint.)

Action (corr_transfer_interfaces/action/Train, where that package is built: see nodes/interfaces.py)
    ~/train_model  the same training as ~/train, with the dataset, robot set, output, recipe and
               settings (a YAML mapping and KEY=VALUE items, over the node's parameters) in the goal;
               empty goal fields take the parameters. A goal is rejected while any training runs
               (from ~/train or another goal). Feedback: each ~/progress record but the last, typed
               (state, stage, step/steps, trial/trials, fold/folds, score, best score, loss). Cancel
               stops it as ~/cancel does (no model written, checkpoint deleted) and ends the goal
               CANCELED; the result holds the model path, held-out error, final loss and steps run.
               ~/cancel on a goal's training ends the goal ABORTED with the same message. Without the
               package the node logs once that the typed interfaces are unavailable and runs without.

Adding a robot: with `extend` (a model file) and `new_robot` set, as parameters or in the goal, ~/train and
~/train_model add that robot to the model instead of training one (corr_transfer.model.extend, as
`corr-transfer extend`): the bags in `dataset` pair it with the model's robots, `robots` is their robot set,
and the written model keeps every existing weight bit for bit.

Settings: `recipe` (auto: settings chosen by cross-validation over the bags, model/search.py; or a
preset name or YAML file), then one parameter per training and search setting, of the same name,
range and help as `corr-transfer train`'s flags (corr_transfer/model/config.py). With auto, the
parameters set away from their defaults are kept and the others searched.

Publishes
    ~/progress  std_msgs/String, one small JSON object per event:
                {"state": "reading"|"searching"|"training"|"saving"|"done"|"failed"|"cancelled",
                 "trial", "trials", "fold", "folds", "score", "best" (while searching),
                 "step", "steps", "loss", "val_error", "model", "message", "elapsed"}
                and, when ~/train continued a checkpoint, "resumed": the step it resumed at
                (in the first "training" message, whose message says "resumed at step N", and in "done").
    ~/model     std_msgs/String (reliable, transient local): the path of each finished model.
                transfer_node's `model_topic` parameter follows it.

The model is written by corr_transfer.model.checkpoint.save_model, atomically (a temporary
file renamed over `output`): a reader sees the old model or the new one, never half.

Crash-safe and resumable: at every evaluation the whole training state goes atomically to
`<output>.training` beside the model (corr_transfer.model.training.train's checkpoint). If
the node is killed (SIGKILL, power loss), `output` still holds the previous model, and with
`resume` true (the default: after a crash a roboticist wants the hours of training back,
and a resumed training ends with exactly the weights of an uninterrupted one) the next
~/train continues from the checkpoint and says "resumed at step N". Stopping the node
(SIGINT/SIGTERM) mid-training keeps the checkpoint too; ~/cancel deletes it (the operator
ended that training, and a later ~/train with new settings must not trip over it). A
checkpoint made with other settings, robots or bags is never mixed in: ~/train refuses
(success=false, or a "failed" progress message for a changed dataset) and says how to start
afresh (resume:=false, which replaces it). The checkpoint is deleted once the model is written.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger

from corr_transfer import settings
from corr_transfer.model.checkpoint import TrainingCheckpointError, training_checkpoint_path
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.presets import resolve_settings
from corr_transfer.model.training import CheckpointMismatch, resume_point
from corr_transfer.nodes import interfaces
from corr_transfer.nodes.common import (
    DIAG_ERROR,
    DIAG_OK,
    LATCHED,
    RELIABLE,
    SERVICE_QOS,
    Diagnostics,
    Throttle,
    declare_parameters,
    declare_settings,
    log_response,
    run,
    setting_values,
)
from corr_transfer.nodes.node_parameters import TrainerParameters
from corr_transfer.nodes.trainer_action import (
    BUSY,
    INVALID,
    STARTED,
    TrainActionServer,
    TrainingRun,
    config_yaml_settings,
)
from corr_transfer.nodes.trainer_background import BackgroundTraining

NAME = "trainer_node"
_FINAL = ("done", "failed", "cancelled")


class TrainerNode(TrainActionServer, BackgroundTraining, Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NAME, **kwargs)
        declare_parameters(self, TrainerParameters)
        # Every `corr-transfer train` setting, as a parameter of the same name, range and help.
        self._train_specs, self._search_specs = settings.specs(TrainConfig), settings.specs(SearchConfig)
        declare_settings(self, self._train_specs + self._search_specs)
        self._progress = self.create_publisher(String, "~/progress", RELIABLE)
        self._announce = self.create_publisher(String, "~/model", LATCHED)
        self.create_service(Trigger, "~/train", self._srv_train, qos_profile=SERVICE_QOS)
        self.create_service(Trigger, "~/cancel", self._srv_cancel, qos_profile=SERVICE_QOS)
        self._thread: threading.Thread | None = None
        self._cancel = threading.Event()
        self._ended = threading.Event()  # the final progress message is out; the thread is about to end
        self._closing = False  # a cancel from close() (node shutdown) keeps the checkpoint; ~/cancel does not
        self._throttle = Throttle(5.0)
        self._started = 0.0
        self._last_record: dict = {}
        self.diagnostics = Diagnostics(self, self._diagnostics, 1.0)
        self._run: TrainingRun | None = None
        self._goal: tuple[TrainingRun | None, str] | None = None  # what the last accepted goal started, or why not
        self._iface = interfaces.typed(self.get_logger())
        self._action = None
        if self._iface is not None:
            from rclpy.action import ActionServer

            # Wakes the executor when the training thread has feedback or a result for a goal.
            self._wake = self.create_guard_condition(lambda: None)
            self._action = ActionServer(
                self,
                self._iface.action.Train,
                "~/train_model",
                self._execute_goal,
                goal_callback=self._on_goal,
                cancel_callback=self._on_cancel_request,
            )
        self.get_logger().info(
            "ready: ~/train to start, ~/cancel to stop; progress on ~/progress"
            + ("; action ~/train_model" if self._action is not None else "")
        )

    def _p(self, name: str):
        return self.get_parameter(name).value

    def _config(self, goal=None) -> tuple[dict, TrainConfig | None, SearchConfig]:
        """(the settings set here, a fixed recipe's config or None for auto, the search's settings), checked.

        A Train goal's recipe replaces the parameter; its config_yaml, then its settings, go over the
        parameters set here."""
        layers = [setting_values(self, self._train_specs + self._search_specs)]
        recipe = str(self._p("recipe"))
        if goal is not None:
            recipe = goal.recipe.strip() or recipe
            layers.append(config_yaml_settings(goal.config_yaml) if goal.config_yaml.strip() else {})
            try:
                layers.append(settings.parse_assignments(list(goal.settings), TrainConfig, SearchConfig))
            except settings.SettingsError as exc:  # it names the item as a --set flag: name the goal's field
                raise settings.SettingsError(str(exc).replace("--set ", "settings item ", 1)) from None
        return resolve_settings(recipe, *layers)

    def _diagnostics(self) -> list[tuple[str, int, str, dict]]:
        """/diagnostics: the training's state and its last progress record (a failed one is an error)."""
        record = dict(self._last_record)
        state = str(record.get("state", "idle"))
        running = self._thread is not None and self._thread.is_alive()
        level = DIAG_ERROR if state == "failed" else DIAG_OK
        message = record.get("message") or (f"{state}" if running else f"idle (last: {state})")
        values = {k: v for k, v in record.items() if k != "message" and isinstance(v, (int, float, str, bool))}
        return [("training", level, str(message), {"running": running, **values, "state": state})]

    def _publish(self, state: str, **fields) -> None:
        record = {"state": state, "elapsed": round(time.monotonic() - self._started, 3), **fields}
        self._progress.publish(String(data=json.dumps(record)))
        self._last_record = record
        run = self._run  # runs never overlap: a new one starts only once this thread has ended
        if run is not None and run.for_goal:
            if state in _FINAL:
                run.final = record  # after every feedback record: the goal sees them all first
            else:
                run.records.append(record)
            self._wake.trigger()
        if state in _FINAL:
            self._ended.set()

    # --------------------------------------------------------------------- services

    def _srv_train(self, request, response):
        outcome, response.message = self._start()
        response.success = outcome == STARTED
        return log_response(self, "~/train", response)

    def _running(self) -> bool:
        if self._thread is not None and self._thread.is_alive() and self._ended.is_set():
            # A client that saw "done"/"cancelled" and calls again at once must not be refused.
            self._thread.join(5.0)
        return self._thread is not None and self._thread.is_alive()

    def _start(self, goal=None) -> tuple[str, str]:
        """Start a training in the background (for ~/train, or a Train goal): (STARTED, BUSY or
        INVALID, what was started or why not)."""
        if self._running():
            return BUSY, "a training is already running; ~/cancel it first"
        try:
            fixed, config, search = self._config(goal)
            robots = (goal.robots.strip() if goal is not None else "") or str(self._p("robots"))
            dataset = (goal.dataset.strip() if goal is not None else "") or str(self._p("dataset"))
            output = Path((goal.output.strip() if goal is not None else "") or str(self._p("output"))).expanduser()
            extend = self._extend_target(goal)
            if not robots:
                raise ValueError(
                    "no robot set: set the 'robots' parameter" + (" or the goal's robots" if goal is not None else "")
                )
            if not dataset:
                raise ValueError(
                    "no dataset: set the 'dataset' parameter to a folder of bags"
                    + (" or the goal's dataset" if goal is not None else "")
                )
            if output.is_dir():
                raise ValueError(f"output {output} is a folder; give a model file path")
            resuming = self._resume_note(config, output) if config is not None and extend is None else ""
        except ValueError as exc:
            return INVALID, str(exc)
        self._cancel.clear()
        self._ended.clear()
        self._started = time.monotonic()
        self._run = TrainingRun(for_goal=goal is not None)
        self._thread = threading.Thread(
            target=self._work,
            name="training",
            daemon=True,
            args=(fixed, config, search, robots, dataset, output, extend),
        )
        self._thread.start()
        if extend is not None:
            what = f"'{extend[1]}' into the model {extend[0]}"
        elif config is not None:
            what = f"'{config.method}' for {config.steps} steps"
        else:
            what = (
                f"with settings chosen by {search.folds}-fold cross-validation (at most "
                f"{search.search_budget:g} s, {search.search_trials} trials)"
            )
        return STARTED, (
            f"training {what} on {dataset} into {output}{resuming}; progress on {self._progress.topic_name}"
        )

    def _extend_target(self, goal=None) -> tuple[Path, str] | None:
        """(the model to extend, the robot to add) when the goal or the parameters ask for an extension."""
        model = (goal.extend.strip() if goal is not None else "") or str(self._p("extend")).strip()
        robot = (goal.new_robot.strip() if goal is not None else "") or str(self._p("new_robot")).strip()
        if not model:
            if robot:
                raise ValueError(f"new_robot '{robot}' is given without a model to extend (set 'extend')")
            return None
        path = Path(model).expanduser()
        if not path.is_file():
            raise ValueError(f"the model to extend, {path}, is not a file")
        if not robot:
            raise ValueError("extend names a model but not the robot to add: set 'new_robot'")
        return path, robot

    def _resume_note(self, config: TrainConfig, output: Path) -> str:
        """What ~/train will do with a checkpoint left beside `output`; raises if it must refuse.

        Only the settings are checked here (cheap); the dataset digest once the bags are read.
        """
        ckpt = training_checkpoint_path(output)
        if not ckpt.exists():
            return ""
        if not bool(self._p("resume")):
            return f"; starting afresh (resume is false): replaces the checkpoint {ckpt}"
        try:
            point = resume_point(ckpt, config)
        except (CheckpointMismatch, TrainingCheckpointError) as exc:
            raise ValueError(f"{exc}; resume:=false starts afresh (replacing it)") from None
        return f"; resuming from the checkpoint at {point['stage']} step {point['step']} ({ckpt})"

    def _srv_cancel(self, request, response):
        if self._thread is None or not self._thread.is_alive():
            response.success, response.message = False, "no training is running"
        else:
            self._cancel.set()
            response.success, response.message = True, "cancelling: training stops at its next evaluation"
        self.get_logger().info(f"~/cancel: {response.message}")
        return response

    def close(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            self.get_logger().info("cancelling the running training (its checkpoint is kept)")
            self._closing = True
            self._cancel.set()
            self._thread.join(30.0)


def main(args: list[str] | None = None) -> int:
    return run(TrainerNode, args)


if __name__ == "__main__":
    sys.exit(main())
