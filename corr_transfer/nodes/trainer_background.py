"""trainer_node's background work: one training (or extension) run in its own thread, its progress
published as it goes (BackgroundTraining, a base of TrainerNode in nodes/trainer_node.py)."""

from __future__ import annotations

from pathlib import Path

from std_msgs.msg import String

from corr_transfer.model.checkpoint import TrainingCheckpointError, training_checkpoint_path
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.training import CheckpointMismatch, constant_dimensions_note, resume_point
from corr_transfer.nodes.common import resolve_config


class BackgroundTraining:
    """TrainerNode's training thread: reads the bags, trains (or searches, or extends), writes the model."""

    def _work(
        self,
        fixed: dict,
        config: TrainConfig | None,
        search: SearchConfig,
        robots_file: str,
        dataset: str,
        output: Path,
        extend: tuple[Path, str] | None = None,
    ) -> None:
        import torch

        from corr_transfer.data.dataset import dataset_digest, read_dataset
        from corr_transfer.model.callbacks import TrainingCallbacks
        from corr_transfer.model.checkpoint import (
            load_model,
            remove_stale_temporaries,
            remove_training_state,
            save_model,
        )
        from corr_transfer.model.extend import extend_config, extend_model
        from corr_transfer.model.search import search_and_train
        from corr_transfer.model.training import train
        from corr_transfer.robots import load_robot_set

        log = self.get_logger()
        try:
            torch.set_num_threads(max(1, int(self._p("threads"))))
            self._publish("reading", message=f"reading {dataset}")
            robots = load_robot_set(resolve_config(robots_file))
            demos = read_dataset(dataset, robots)
            text = f"{len(demos)} paired demonstrations of {', '.join(robots.names)}"
            digest = dataset_digest(demos, robots)
            ckpt, resume = training_checkpoint_path(output), bool(self._p("resume"))
            for stale in remove_stale_temporaries(output):
                log.info(f"removed {stale}, left by a node killed while writing")
            point = None
            if extend is not None:
                resume = False  # an extension keeps no checkpoint: the one beside `output` is not its own
            if resume and config is not None and extend is None:
                try:
                    point = resume_point(ckpt, config, robots, digest)
                except (CheckpointMismatch, TrainingCheckpointError) as exc:
                    raise ValueError(f"{exc}; resume:=false starts afresh (replacing it)") from None
            if point is not None:
                text += f"; resumed at step {point['step']} ({point['stage']}) from {ckpt}"
                self._publish(
                    "training",
                    step=point["step"],
                    steps=point["steps"],
                    stage=point["stage"],
                    resumed=point["step"],
                    message=text,
                )
            elif extend is not None:
                base = load_model(extend[0])
                extend_settings = extend_config(base, fixed)
                text += f"; adding '{extend[1]}' to {extend[0]} ({', '.join(base.robots.names)})"
                self._publish("training", step=0, steps=extend_settings.steps, message=text)
            elif config is not None:
                self._publish("training", step=0, steps=config.steps, message=text)
            else:
                self._publish("searching", trial=0, trials=search.search_trials, message=text)
            log.info(f"training on {text}")

            node = self

            class Progress(TrainingCallbacks):
                """Evaluations and search trials as ~/status messages and throttled log lines; the cancel."""

                def on_evaluation(self, total_steps: int, status: dict) -> None:
                    fields = {
                        k: v if isinstance(v, str) else int(v) if k == "step" else float(v) for k, v in status.items()
                    }
                    node._publish("training", steps=total_steps, **fields)
                    line = node._throttle(
                        "step",
                        f"step {status['step']}/{total_steps}: "
                        + ", ".join(f"{k} {v:.4g}" for k, v in status.items() if k not in ("step", "stage"))
                        + f" ({status['stage']})",
                    )
                    if line:
                        log.info(line)

                def on_trial(self, status: dict) -> None:
                    node._publish(
                        "searching", **{k: float(v) if k in ("score", "best") else int(v) for k, v in status.items()}
                    )
                    line = node._throttle(
                        "trial",
                        f"search trial {status['trial']}, fold {status['fold']}/"
                        f"{status['folds']}: score {status['score']:.4g}, best {status['best']:.4g}",
                    )
                    if line:
                        log.info(line)

                def should_stop(self) -> bool:
                    return node._cancel.is_set()

            if extend is not None:
                result = extend_model(
                    base, demos, robots, extend[1], extend_settings, progress=False, callbacks=Progress()
                )
            elif config is None:
                result = search_and_train(
                    demos,
                    robots,
                    search,
                    fixed,
                    progress=False,
                    data_digest=digest,
                    callbacks=Progress(),
                    checkpoint=ckpt,
                    resume=resume,
                )
            else:
                result = train(
                    demos,
                    robots,
                    config,
                    progress=False,
                    callbacks=Progress(),
                    data_digest=digest,
                    checkpoint=ckpt,
                    resume=resume,
                )
            cancelled, closing = self._cancel.is_set(), self._closing
            if cancelled:
                if extend is not None:
                    note = "an extension keeps no checkpoint"
                elif closing:
                    note = f"node stopping: checkpoint kept in {ckpt}, ~/train resumes from it after a restart"
                else:
                    remove_training_state(ckpt)
                    note = "its checkpoint is deleted"
                if not bool(self._p("save_on_cancel")):
                    message = f"cancelled; no model written; {note}"
                    self._publish("cancelled", step=result.summary["steps_run"], message=message)
                    log.info(f"training cancelled at step {result.summary['steps_run']}: {message}")
                    return
                log.info(f"training cancelled at step {result.summary['steps_run']}: saving the best so far; {note}")
            self._publish("saving", model=str(output))
            save_model(result.model, output)
            if not closing and extend is None:
                # Only now: a kill between the end of training and the rename must still find it.
                remove_training_state(ckpt)
            s = result.summary
            if self._run is not None:
                self._run.summary = s
            message = (
                f"{s['steps_run']} steps in {s['seconds']:.1f} s, final loss {s['final_loss']:.4g}; {s['selection']}"
            )
            if note := constant_dimensions_note(s):
                message += f"; {note}"
            self._publish(
                "done",
                model=str(output),
                step=s["steps_run"],
                steps=result.model.hyperparameters["steps"],
                loss=s["final_loss"],
                val_error=s["held_out_error"],
                message=message,
                **({"resumed": s["resumed_from"]["step"]} if s["resumed_from"] else {}),
            )
            self._announce.publish(String(data=str(output)))
            log.info(f"wrote {output}: {message}")
        except Exception as exc:  # a bad dataset or setting: report it, keep the node up
            if self._cancel.is_set():  # cancelled during the search, before any trial completed
                self._publish("cancelled", message=f"cancelled during the settings search; no model written ({exc})")
                return
            reason = str(exc) if isinstance(exc, (ValueError, OSError)) else repr(exc)
            self._publish("failed", message=reason)
            log.error(f"training failed: {reason}")
