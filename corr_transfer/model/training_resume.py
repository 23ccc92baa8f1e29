"""Whether a training checkpoint may be resumed: made with this config, robot set and dataset."""

from __future__ import annotations

import json
from pathlib import Path

from corr_transfer import settings
from corr_transfer.model.checkpoint import read_training_metadata
from corr_transfer.model.config import TrainConfig
from corr_transfer.robots import RobotSet

# Settings of where a training runs, not of what it computes: a checkpoint resumes under other values.
RUN_ONLY = ("device",)


class CheckpointMismatch(ValueError):
    """A training checkpoint was made with another config, dataset or robot set: resuming would mix."""


def _config_record(config: TrainConfig) -> dict:
    return settings.record(config)


def checkpoint_differences(
    meta: dict, config: TrainConfig, robots: RobotSet | None = None, data_digest: str | None = None
) -> list[str]:
    """Why a checkpoint's record does not fit this training ([] if it does); None skips a check."""

    def as_stored(record: dict) -> dict:  # as the checkpoint's JSON metadata holds it
        return json.loads(json.dumps(record))

    now = as_stored(_config_record(config))
    # An option the checkpoint does not record was added since it was made: it trained with the default.
    saved = {**as_stored(_config_record(TrainConfig())), **meta.get("config", {})}
    diffs = [
        f"{k} {saved.get(k)!r} in the checkpoint, now {now.get(k)!r}"
        for k in sorted(set(saved) | set(now))
        if saved.get(k) != now.get(k) and k not in RUN_ONLY
    ]
    if robots is not None and meta.get("robots") != as_stored(robots.to_dict()):
        diffs.append("another robot set")
    if data_digest is not None and meta.get("data_digest") != data_digest:
        diffs.append(f"another dataset (digest {str(meta.get('data_digest'))[:12]}, now {data_digest[:12]})")
    return diffs


def resume_point(
    checkpoint: str | Path, config: TrainConfig, robots: RobotSet | None = None, data_digest: str | None = None
) -> dict | None:
    """Where train(..., checkpoint, resume=True) would continue: {"stage", "step", "steps"}.

    None if there is no checkpoint. Raises CheckpointMismatch if it was made for another
    config, robot set or dataset (a None argument skips that check), and
    TrainingCheckpointError if the file is damaged.
    """
    path = Path(checkpoint)
    if not path.exists():
        return None
    meta = read_training_metadata(path)
    diffs = checkpoint_differences(meta, config, robots, data_digest)
    if diffs:
        raise CheckpointMismatch(
            f"{path} is a checkpoint of another training ({'; '.join(diffs)}): resuming would mix two trainings"
        )
    return {"stage": meta["stage"], "step": int(meta["step"]), "steps": int(meta["steps"])}
