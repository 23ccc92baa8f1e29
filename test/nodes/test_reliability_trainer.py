"""Trainer reliability: a training killed mid-way leaves the previous model intact and resumes.

Unit tests interrupt train() in-process at a checkpoint (an exception from on_evaluation, which
comes after the checkpoint is written, stands in for the kill) and check that resuming ends
with exactly the weights of an uninterrupted run, that another config, dataset or a damaged
file is refused, and the CLI's resume. The node test SIGKILLs a real trainer_node process
mid-training over DDS, checks the previous model file, restarts the node and resumes.
"""

from __future__ import annotations

import json
import os
import signal
import time

import pytest
import torch
from safetensors import safe_open

from corr_transfer.data import synthetic
from corr_transfer.data.dataset import dataset_digest, read_dataset
from corr_transfer.model.callbacks import TrainingCallbacks
from corr_transfer.model.checkpoint import (
    TrainingCheckpointError,
    load_model,
    read_training_metadata,
    remove_stale_temporaries,
    remove_training_state,
    training_checkpoint_path,
)
from corr_transfer.model.training import (
    CheckpointMismatch,
    TrainConfig,
    _config_record,
    checkpoint_differences,
    resume_point,
    train,
)

from ros_helpers import NodeProcess, RosClient, pick_domain_id, write_params

NODE = "trainer_node"
SMALL = {"encoder_layers": [32, 64, 64], "decoder_layers": [64, 64], "batch_size": 8, "eval_every": 10}
# lr_decay: the learning rate at a resumed step must be the uninterrupted run's (a function of the step).
TINY = TrainConfig(
    steps=30,
    eval_every=10,
    batch_size=8,
    targets_per_sample=4,
    seed=2,
    encoder_layers=(32, 64, 64),
    decoder_layers=(64, 64),
    lr_decay=0.5,
)


class Killed(Exception):
    """Raised from on_evaluation: the training stops right after a checkpoint, as a kill there would."""


class KillAt(TrainingCallbacks):
    def __init__(self, stage: str, step: int) -> None:
        self.stage, self.step = stage, step

    def on_evaluation(self, total_steps: int, status: dict) -> None:
        if status["stage"] == self.stage and status["step"] == self.step:
            raise Killed


def same_weights(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.network.state_dict().values(), b.network.state_dict().values()))


@pytest.fixture(scope="module")
def demos():
    return [synthetic.demonstrate(t, start_time=10.0 * i) for i, t in enumerate(synthetic.tasks(6, seed=4))]


@pytest.fixture(scope="module")
def uninterrupted(demos, synthetic_robots):
    torch.set_num_threads(1)  # bit-equality needs the same reduction order in both runs
    return train(demos, synthetic_robots, TINY, progress=False, data_digest=dataset_digest(demos, synthetic_robots))


# ------------------------------------------------------------------- in-process


@pytest.mark.parametrize("stage, step", [("select", 20), ("select", 30), ("refit", 10)])
def test_resumed_training_ends_with_the_uninterrupted_weights(
    tmp_path, demos, synthetic_robots, uninterrupted, stage, step
):
    digest = dataset_digest(demos, synthetic_robots)
    ckpt = training_checkpoint_path(tmp_path / "model.safetensors")
    with pytest.raises(Killed):
        train(
            demos,
            synthetic_robots,
            TINY,
            progress=False,
            callbacks=KillAt(stage, step),
            data_digest=digest,
            checkpoint=ckpt,
        )
    assert resume_point(ckpt, TINY, synthetic_robots, digest) == {
        "stage": stage,
        "step": step,
        "steps": 30 if stage == "select" else uninterrupted.summary["kept_step"],
    }
    # The file is safetensors tensors plus a JSON record: nothing to unpickle.
    with safe_open(str(ckpt), framework="pt") as f:
        keys = set(f.keys())
        record = json.loads(f.metadata()["corr_transfer"])
    assert {"rng.generator", "rng.torch", "adam.0.exp_avg", "adam.0.exp_avg_sq", "adam.0.step"} <= keys
    assert any(k.startswith("net.") for k in keys) and any(k.startswith("norm.arm2.") for k in keys)
    assert any(k.startswith("best.") for k in keys) == (stage == "select")  # refit keeps its last, not a best
    assert record["config"]["steps"] == 30 and record["data_digest"] == digest and record["step"] == step

    resumed = train(demos, synthetic_robots, TINY, progress=False, data_digest=digest, checkpoint=ckpt)
    assert resumed.summary["resumed_from"] == {"stage": stage, "step": step}
    assert same_weights(resumed.model, uninterrupted.model)
    assert resumed.history == uninterrupted.history
    assert resumed.summary["kept_step"] == uninterrupted.summary["kept_step"]
    assert ckpt.exists()  # train() leaves it: the caller removes it once the model is saved
    assert remove_training_state(ckpt) and not ckpt.exists()


def test_another_config_or_dataset_is_refused_and_no_resume_starts_afresh(
    tmp_path, demos, synthetic_robots, uninterrupted
):
    digest = dataset_digest(demos, synthetic_robots)
    ckpt = tmp_path / "m.safetensors.training"
    with pytest.raises(Killed):
        train(
            demos,
            synthetic_robots,
            TINY,
            progress=False,
            callbacks=KillAt("select", 10),
            data_digest=digest,
            checkpoint=ckpt,
        )
    before = ckpt.read_bytes()
    longer = TrainConfig(**{**TINY.__dict__, "steps": 50})
    with pytest.raises(CheckpointMismatch, match=r"steps 30 in the checkpoint, now 50"):
        train(demos, synthetic_robots, longer, progress=False, data_digest=digest, checkpoint=ckpt)
    with pytest.raises(CheckpointMismatch, match="another dataset"):
        train(
            demos[:-1],
            synthetic_robots,
            TINY,
            progress=False,
            checkpoint=ckpt,
            data_digest=dataset_digest(demos[:-1], synthetic_robots),
        )
    assert ckpt.read_bytes() == before  # refusing touches nothing
    # resume=False: the old checkpoint goes at once, the training is a fresh one.
    fresh = train(demos, synthetic_robots, TINY, progress=False, data_digest=digest, checkpoint=ckpt, resume=False)
    assert fresh.summary["resumed_from"] is None and same_weights(fresh.model, uninterrupted.model)
    assert read_training_metadata(ckpt)["stage"] == "refit"  # its own, written as it went


def test_damaged_checkpoint_is_refused_and_a_stray_temporary_is_harmless(
    tmp_path, demos, synthetic_robots, uninterrupted
):
    digest = dataset_digest(demos, synthetic_robots)
    ckpt = tmp_path / "m.safetensors.training"
    with pytest.raises(Killed):
        train(
            demos,
            synthetic_robots,
            TINY,
            progress=False,
            callbacks=KillAt("select", 20),
            data_digest=digest,
            checkpoint=ckpt,
        )
    # A kill in the middle of writing the next checkpoint leaves half a temporary beside it.
    stray = tmp_path / ".m.safetensors.training.tmp"
    stray.write_bytes(ckpt.read_bytes()[:500])
    resumed = train(demos, synthetic_robots, TINY, progress=False, data_digest=digest, checkpoint=ckpt)
    assert same_weights(resumed.model, uninterrupted.model)
    assert not stray.exists()  # the next checkpoint write reused (and renamed) that name
    remove_training_state(ckpt)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    # save_model's temporaries: an old one is a kill's leftover, a fresh one may be a save in progress.
    old, fresh = tmp_path / ".m.safetensors.a1.tmp", tmp_path / ".m.safetensors.b2.tmp"
    old.write_bytes(b"x")
    fresh.write_bytes(b"x")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    assert remove_stale_temporaries(tmp_path / "m.safetensors") == [old] and fresh.exists()
    fresh.unlink()
    # Damage from outside (atomic writes never truncate): refused, with what it is.
    ckpt.write_bytes(b"\x00" * 64)
    with pytest.raises(TrainingCheckpointError, match="not a readable training checkpoint"):
        train(demos, synthetic_robots, TINY, progress=False, data_digest=digest, checkpoint=ckpt)


# The CLI with a small network, so that its path runs in seconds.
SMALL_CLI = ["--eval-every", "10", "--batch-size", "8", "--encoder-layers", "32,64,64", "--decoder-layers", "64,64"]


def test_cli_train_resumes_refuses_and_cleans_up(tmp_path, capsys, synthetic_bags, robots_yaml, synthetic_robots):
    from corr_transfer.cli import main as cli

    torch.set_num_threads(1)
    demos = read_dataset(synthetic_bags, synthetic_robots)
    digest = dataset_digest(demos, synthetic_robots)
    config = TrainConfig(
        steps=30, seed=1, eval_every=10, batch_size=8, encoder_layers=(32, 64, 64), decoder_layers=(64, 64)
    )
    reference = train(demos, synthetic_robots, config, progress=False, data_digest=digest)
    out = tmp_path / "model.safetensors"
    ckpt = training_checkpoint_path(out)
    with pytest.raises(Killed):  # what `corr-transfer train` leaves when killed at select step 20
        train(
            demos,
            synthetic_robots,
            config,
            progress=False,
            callbacks=KillAt("select", 20),
            data_digest=digest,
            checkpoint=ckpt,
        )
    args = [
        "train",
        str(synthetic_bags),
        "--robots",
        str(robots_yaml),
        "--out",
        str(out),
        "--recipe",
        "defaults",
        "--steps",
        "30",
        "--quiet",
        *SMALL_CLI,
    ]
    capsys.readouterr()
    assert cli.main([*args, "--seed", "2"]) == 2  # another seed: refused in one line, nothing written
    err = capsys.readouterr().err
    assert "seed 1 in the checkpoint, now 2" in err and "--no-resume" in err and "Traceback" not in err
    assert not out.exists() and ckpt.exists()
    assert cli.main([*args, "--seed", "1"]) == 0
    err = capsys.readouterr().err
    assert "resuming from the checkpoint at select step 20" in err
    assert same_weights(load_model(out), reference.model)
    assert not ckpt.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["model.loss.png", "model.safetensors"]


# ------------------------------------------------------------ a real trainer_node


def progress_client(name: str) -> RosClient:
    c = RosClient(name)
    from std_msgs.msg import String

    from corr_transfer.nodes.common import RELIABLE

    c.subscribe(f"/{NODE}/progress", String, RELIABLE)
    return c


def messages(client, predicate=lambda p: True) -> list[dict]:
    return [p for p in (json.loads(m.data) for m in client.wait_for(f"/{NODE}/progress", 0)) if predicate(p)]


def wait_progress(client, predicate, timeout=120.0) -> dict:
    client.wait_for(f"/{NODE}/progress", 1, timeout, predicate=lambda m: predicate(json.loads(m.data)))
    return messages(client, predicate)[-1]


def start(folder, dataset, steps: int, tag: str) -> NodeProcess:
    params = write_params(
        folder / f"{tag}.yaml",
        NODE,
        {
            "dataset": str(dataset[0]),
            "robots": str(dataset[1]),
            "output": str(folder / "out" / "model.safetensors"),
            "recipe": "defaults",
            "steps": steps,
            "threads": 1,
            **SMALL,
        },
    )
    proc = NodeProcess.module(NODE, folder / f"{tag}.log", params_file=params)
    assert proc.wait_for_log("ready"), proc.log()
    return proc


def test_sigkill_mid_training_keeps_the_old_model_and_resume_finishes(tmp_path, dataset):
    pick_domain_id()
    client = progress_client("trainer_reliability_client")
    model_path = tmp_path / "out" / "model.safetensors"
    ckpt = training_checkpoint_path(model_path)
    proc = start(tmp_path, dataset, 40, "first")
    try:
        client.clear(f"/{NODE}/progress")
        assert client.trigger(f"/{NODE}/train").success
        assert wait_progress(client, lambda p: p["state"] in ("done", "failed"))["state"] == "done", proc.log()
        first = load_model(model_path)
        assert not ckpt.exists()  # removed once the model was written

        # A second, longer training into the same output, killed once it is past a checkpoint.
        assert all(r.successful for r in client.set_parameters(NODE, steps=200))
        client.clear(f"/{NODE}/progress")
        r = client.trigger(f"/{NODE}/train")
        assert r.success and "resuming" not in r.message, r.message
        seen = wait_progress(
            client, lambda p: p["state"] == "training" and p.get("stage") == "select" and p.get("step", 0) >= 20
        )
        proc.proc.kill()
        proc.proc.wait(10)
    finally:
        proc.stop()
        # The killed node's DDS endpoints linger until their lease runs out, and a service call
        # matched to them is lost; a new participant only ever sees the restarted node.
        client.close()
    assert proc.proc.returncode == -signal.SIGKILL

    # The previous model is untouched and loads; the checkpoint is at least as far as the progress said.
    assert same_weights(load_model(model_path), first)
    saved = read_training_metadata(ckpt)
    assert saved["stage"] == "select" and saved["step"] >= seen["step"] and saved["step"] % 10 == 0
    leftovers = {p.name for p in model_path.parent.iterdir()} - {"model.safetensors", "model.safetensors.training"}
    assert leftovers <= {".model.safetensors.training.tmp"}, leftovers  # at most a half-written checkpoint
    # As a kill inside save_model would leave (its temporary has a random name): cleaned up by the next ~/train.
    stale = model_path.parent / ".model.safetensors.k1ll3d.tmp"
    stale.write_bytes(b"half a model")
    os.utime(stale, (time.time() - 3600, time.time() - 3600))

    proc = start(tmp_path, dataset, 200, "second")
    client = progress_client("trainer_reliability_client_2")
    try:
        # Other settings than the checkpoint's: refused, saying how to start afresh.
        assert all(r.successful for r in client.set_parameters(NODE, steps=201))
        r = client.trigger(f"/{NODE}/train")
        assert not r.success and "steps 200 in the checkpoint, now 201" in r.message and "resume:=false" in r.message
        assert all(r.successful for r in client.set_parameters(NODE, steps=200))
        client.clear(f"/{NODE}/progress")
        r = client.trigger(f"/{NODE}/train")
        assert r.success and f"resuming from the checkpoint at select step {saved['step']}" in r.message, r.message
        resumed = wait_progress(client, lambda p: "resumed" in p and p["state"] == "training")
        assert resumed["resumed"] == resumed["step"] == saved["step"] > 0
        assert f"resumed at step {saved['step']}" in resumed["message"]
        done = wait_progress(client, lambda p: p["state"] in ("done", "failed"))
        assert done["state"] == "done", done
        assert done["resumed"] == saved["step"] and "resumed from a checkpoint" in done["message"]
        steps = [
            p["step"]
            for p in messages(client, lambda p: p["state"] == "training" and "loss" in p and p["stage"] == "select")
        ]
        assert steps[0] == saved["step"] + 10 and steps[-1] == 200  # continued, not restarted
        final = load_model(model_path)
        assert final.info["resumed_from"] == {"stage": "select", "step": saved["step"]}
        assert sorted(p.name for p in model_path.parent.iterdir()) == ["model.safetensors"]  # no checkpoint, no temp

        # ~/cancel ends a training: its checkpoint goes too, so new settings later are not refused.
        client.clear(f"/{NODE}/progress")
        assert client.trigger(f"/{NODE}/train").success
        wait_progress(client, lambda p: p["state"] == "training" and p.get("step", 0) >= 10)
        assert ckpt.exists() and client.trigger(f"/{NODE}/cancel").success
        assert "checkpoint is deleted" in wait_progress(client, lambda p: p["state"] == "cancelled")["message"]
        assert not ckpt.exists()
        # Stopping the node (SIGTERM) mid-training keeps it, for ~/train after the restart.
        client.clear(f"/{NODE}/progress")
        assert client.trigger(f"/{NODE}/train").success
        wait_progress(client, lambda p: p["state"] == "training" and p.get("step", 0) >= 10)
    finally:
        client.close()
        assert proc.stop(signal.SIGTERM) == 0, proc.log()
    assert read_training_metadata(ckpt)["step"] >= 10
    assert same_weights(load_model(model_path), final)

    # Exactly what an uninterrupted training of the same bags gives.
    robots = synthetic.robot_set()
    demos = read_dataset(dataset[0], robots)
    torch.set_num_threads(1)
    config = TrainConfig(steps=200, batch_size=8, eval_every=10, encoder_layers=(32, 64, 64), decoder_layers=(64, 64))
    assert same_weights(final, train(demos, robots, config, progress=False).model)


def test_a_checkpoint_from_before_an_option_existed_counts_as_trained_with_its_default():
    # A checkpoint written before lr_decay existed trained at a constant rate: lr_decay 0.
    constant = TrainConfig(**{**TINY.__dict__, "lr_decay": 0.0})
    meta = {"config": {k: v for k, v in _config_record(constant).items() if k != "lr_decay"}}
    assert checkpoint_differences(meta, constant) == []
    assert checkpoint_differences(meta, TINY) == ["lr_decay 0.0 in the checkpoint, now 0.5"]
