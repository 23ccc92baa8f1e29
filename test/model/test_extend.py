"""Adding a robot to a trained model (corr_transfer.model.extend, `corr-transfer extend`).

A model of the base and the 2-link arm (corr_transfer.data.synthetic) is extended with the 3-link arm
from demonstrations that pair it with the 2-link arm only; measured on held-out tasks from another seed.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from corr_transfer.data import synthetic
from corr_transfer.data.dataset import write_demonstration
from corr_transfer.model.checkpoint import load_model, read_metadata, save_model
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.extend import ExtendError, extend_model
from corr_transfer.model.training import train
from corr_transfer.robots import robot_set_from_dict

FULL = synthetic.robot_set()
CONFIG = TrainConfig(
    steps=400, eval_every=50, encoder_layers=(64, 64, 32), decoder_layers=(128, 128), mse_warmup=100, seed=0
)
GRID, OBSERVED = np.linspace(0.0, 1.0, 50), np.linspace(0.0, 1.0, 5)


def subset(names: list[str]):
    data = FULL.to_dict()
    data["robots"] = [r for r in data["robots"] if r["name"] in names]
    return robot_set_from_dict(data)


def demonstrations(count: int, seed: int, names: list[str]) -> list:
    out = []
    for i, task in enumerate(synthetic.tasks(count, seed=seed)):
        demo = synthetic.demonstrate(task, start_time=10.0 * i)
        demo.trajectories = {k: v for k, v in demo.trajectories.items() if k in names}
        out.append(demo)
    return out


@pytest.fixture(scope="module")
def models():
    """(the base + arm2 model, its extension with arm3, the demonstrations the extension saw)."""
    torch.set_num_threads(1)
    old = train(demonstrations(12, 2701, ["base", "arm2"]), subset(["base", "arm2"]), CONFIG, progress=False).model
    pairing = demonstrations(12, 2703, ["arm2", "arm3"])
    result = extend_model(old, pairing, subset(["arm2", "arm3"]), "arm3", CONFIG, progress=False)
    return old, result.model, pairing


def error(model, demos, source: str, target: str) -> float:
    values = []
    for d in demos:
        mean = model.predict({source: (OBSERVED, d.trajectories[source].at_phases(OBSERVED))}, GRID, robots=[target])
        values.append(float(((mean[target][0] - d.trajectories[target].at_phases(GRID)) ** 2).mean()))
    return float(np.mean(values))


def mean_demonstration_error(train_demos, demos, target: str) -> float:
    mean = np.mean([d.trajectories[target].at_phases(GRID) for d in train_demos], axis=0)
    return float(np.mean([((mean - d.trajectories[target].at_phases(GRID)) ** 2).mean() for d in demos]))


def test_the_old_robots_are_left_exactly_as_they_were(models):
    old, new, _ = models
    assert new.robots.names == ["base", "arm2", "arm3"]
    before, after = old.network.state_dict(), new.network.state_dict()
    assert all(torch.equal(tensor, after[key]) for key, tensor in before.items())
    for d in demonstrations(3, 2702, ["base", "arm2"]):
        for source, target in (("arm2", "base"), ("base", "arm2")):
            condition = {source: (OBSERVED, d.trajectories[source].at_phases(OBSERVED))}
            a, b = old.predict(condition, GRID)[target], new.predict(condition, GRID, robots=[target])[target]
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_transfers_to_and_from_the_new_robot_beat_the_mean_demonstration(models):
    """Held-out squared error as a ratio to the mean demonstration's, training seed 0, 400 steps each.
    Measured with CONFIG: arm2 -> arm3 0.56, arm3 -> arm2 0.55, and through the common latent between the
    base and arm3, never demonstrated together, base -> arm3 0.84, arm3 -> base 0.95 (with evaluations
    every 100 steps and a 200-step warm-up instead: 0.53, 0.41, 0.71, 0.66). Asserted: below 0.7 for the
    paired robots, below 1 (better than the mean demonstration) through the latent. Without the pull of
    the new latent towards the paired demonstration's common latent (extend.ALIGNMENT_WEIGHT 0)
    arm3 -> arm2 measured 3.5."""
    _, new, pairing = models
    held_out = demonstrations(10, 2702, ["base", "arm2", "arm3"])
    base_demos = demonstrations(12, 2701, ["base", "arm2"])
    means = {
        "arm3": mean_demonstration_error(pairing, held_out, "arm3"),
        "arm2": mean_demonstration_error(pairing, held_out, "arm2"),
        "base": mean_demonstration_error(base_demos, held_out, "base"),
    }
    ratios = {
        f"{s}->{t}": error(new, held_out, s, t) / means[t]
        for s, t in (("arm2", "arm3"), ("arm3", "arm2"), ("base", "arm3"), ("arm3", "base"))
    }
    print({k: round(v, 3) for k, v in ratios.items()})
    assert ratios["arm2->arm3"] < 0.7 and ratios["arm3->arm2"] < 0.7, ratios
    assert ratios["base->arm3"] < 1.0 and ratios["arm3->base"] < 1.0, ratios


def test_the_extended_model_file_records_its_lineage(models, tmp_path):
    _, new, _ = models
    path = save_model(new, tmp_path / "extended.safetensors")
    lineage = read_metadata(path)["info"]["lineage"]
    assert [step["added"] for step in lineage] == ["arm3"] and lineage[0]["paired_with"] == ["arm2"]
    assert load_model(path).robots.names == ["base", "arm2", "arm3"]


def test_what_cannot_be_extended_is_refused(models):
    old, _, pairing = models
    with pytest.raises(ExtendError, match="already has a robot 'arm2'"):
        extend_model(old, pairing, subset(["arm2", "arm3"]), "arm2", CONFIG, progress=False)
    stranger = subset(["arm2", "arm3"]).to_dict()
    stranger["robots"][0]["name"] = "drone"
    with pytest.raises(ExtendError, match="robot 'drone' of the demonstrations' robot set is neither in the model"):
        extend_model(old, pairing, robot_set_from_dict(stranger), "arm3", CONFIG, progress=False)
    changed = subset(["arm2", "arm3"]).to_dict()
    changed["robots"][0]["joints"] = list(reversed(changed["robots"][0]["joints"]))
    with pytest.raises(ExtendError, match="robot 'arm2' is defined differently"):
        extend_model(old, pairing, robot_set_from_dict(changed), "arm3", CONFIG, progress=False)


def test_the_extend_command(models, tmp_path):
    """`corr-transfer extend` from bags, as a user runs it; a bad robot name is one line and status 2."""
    old, _, pairing = models
    model_path = save_model(old, tmp_path / "old.safetensors")
    paired = subset(["arm2", "arm3"])
    robots_file = tmp_path / "paired.yaml"
    robots_file.write_text(yaml.safe_dump(paired.to_dict(), sort_keys=False))
    bags = tmp_path / "bags"
    for i, demo in enumerate(pairing[:6]):
        write_demonstration(bags / f"demo_{i:02d}", demo, paired)
    out = tmp_path / "extended.safetensors"
    base = [sys.executable, "-m", "corr_transfer.cli.main", "extend", str(model_path), "--bags", str(bags)]
    run = subprocess.run(
        [*base, "--robot", "arm3", "--robots", str(robots_file), "--out", str(out), "--steps", "20", "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert "robots base, arm2, arm3" in run.stderr and out.exists()
    bad = subprocess.run(
        [*base, "--robot", "arm9", "--robots", str(robots_file), "--out", str(tmp_path / "x.safetensors")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "robot 'arm9' is not in the demonstrations' robot set" in bad.stderr, bad.stderr


# -- a model that predicts with its linear-Gaussian head alone (model/head_extend.py) ----------------------

HEAD_CONFIG = TrainConfig(predictor="head", seed=0)


@pytest.fixture(scope="module")
def head_models():
    """(a head model of the base and arm2, its extension with arm3, the demonstrations that paired arm3)."""
    old = train(demonstrations(12, 2701, ["base", "arm2"]), subset(["base", "arm2"]), HEAD_CONFIG, progress=False).model
    pairing = demonstrations(12, 2703, ["arm2", "arm3"])
    result = extend_model(old, pairing, subset(["arm2", "arm3"]), "arm3", HEAD_CONFIG, progress=False)
    return old, result.model, pairing


def test_a_head_extension_leaves_every_old_transfer_bit_identical(head_models, tmp_path):
    """From the old robots, to the old robots: the same bits whichever other targets are asked for, before
    and after the model file's round trip; the old head itself is untouched."""
    old, new, _ = head_models
    assert new.robots.names == ["base", "arm2", "arm3"] and new.head_role == "alone"
    assert new.head.base is old.head and new.head.weights.shape == old.head.weights.shape
    loaded = load_model(save_model(new, tmp_path / "extended.safetensors"))
    assert loaded.robots.names == new.robots.names
    for d in demonstrations(3, 2702, ["base", "arm2", "arm3"]):
        for condition in (
            {"arm2": (OBSERVED, d.trajectories["arm2"].at_phases(OBSERVED))},
            {"base": (OBSERVED, d.trajectories["base"].at_phases(OBSERVED))},
            {n: (OBSERVED[:3], d.trajectories[n].at_phases(OBSERVED[:3])) for n in ("base", "arm2")},
        ):
            before = old.predict(condition, GRID)
            for model in (new, loaded):
                for targets in (["base", "arm2"], ["arm3", "arm2", "base"]):
                    after = model.predict(condition, GRID, robots=targets)
                    for name in ("base", "arm2"):
                        assert np.array_equal(before[name][0], after[name][0])
                        assert np.array_equal(before[name][1], after[name][1])
            new_arm3, loaded_arm3 = (m.predict(condition, GRID, robots=["arm3"])["arm3"] for m in (new, loaded))
            assert np.array_equal(new_arm3[0], loaded_arm3[0]) and np.array_equal(new_arm3[1], loaded_arm3[1])


def test_transfers_to_and_from_the_robot_added_to_the_head(head_models):
    """Held-out squared error as a ratio to the mean demonstration's, on tasks of another seed. Measured: arm2
    -> arm3 0.064, arm3 -> arm2 0.045; through the common latent (the base and arm3 never demonstrated
    together) base -> arm3 0.117, arm3 -> base 0.175 (the network extension above: 0.56, 0.55, 0.84, 0.95).
    Two-sigma coverage of arm3's held-out points from arm2 measured 0.86 (the std calibrated by leave-one-out
    on 12 demonstrations)."""
    _, new, pairing = head_models
    held_out = demonstrations(10, 2702, ["base", "arm2", "arm3"])
    base_demos = demonstrations(12, 2701, ["base", "arm2"])
    means = {
        "arm3": mean_demonstration_error(pairing, held_out, "arm3"),
        "arm2": mean_demonstration_error(pairing, held_out, "arm2"),
        "base": mean_demonstration_error(base_demos, held_out, "base"),
    }
    ratios = {
        f"{s}->{t}": error(new, held_out, s, t) / means[t]
        for s, t in (("arm2", "arm3"), ("arm3", "arm2"), ("base", "arm3"), ("arm3", "base"))
    }
    print({k: round(v, 3) for k, v in ratios.items()})
    assert ratios["arm2->arm3"] < 0.15 and ratios["arm3->arm2"] < 0.15, ratios
    assert ratios["base->arm3"] < 0.3 and ratios["arm3->base"] < 0.3, ratios
    inside = []
    for d in held_out:
        mean, std = new.predict({"arm2": (OBSERVED, d.trajectories["arm2"].at_phases(OBSERVED))}, GRID)["arm3"]
        assert np.all(np.isfinite(std)) and np.all(std > 0)
        inside.append(float((np.abs(mean - d.trajectories["arm3"].at_phases(GRID)) <= 2 * std).mean()))
    assert 0.75 < np.mean(inside) <= 1.0, inside


def test_a_head_extension_can_be_extended_again_and_records_its_lineage(head_models, tmp_path):
    """A second robot added on the same common latent, paired with the one added first; the file says both."""
    from dataclasses import replace

    old, new, pairing = head_models
    arm3 = next(r for r in FULL.to_dict()["robots"] if r["name"] == "arm3")
    renamed = {**arm3, "name": "arm3b", "state_topic": "/arm3b/joint_states", "command_topic": "/arm3b/jt"}
    paired = robot_set_from_dict({"robots": [arm3, renamed]})
    demos = [replace(d, trajectories={**d.trajectories, "arm3b": d.trajectories["arm3"]}) for d in pairing]
    demos = [replace(d, trajectories={k: v for k, v in d.trajectories.items() if k != "arm2"}) for d in demos]
    twice = extend_model(new, demos, paired, "arm3b", HEAD_CONFIG, progress=False).model
    assert twice.robots.names == ["base", "arm2", "arm3", "arm3b"]
    d = demonstrations(1, 2702, ["arm2", "arm3"])[0]
    condition = {"arm2": (OBSERVED, d.trajectories["arm2"].at_phases(OBSERVED))}
    both = twice.predict(condition, GRID, robots=["arm3", "arm3b"])
    assert np.array_equal(both["arm3"][0], new.predict(condition, GRID, robots=["arm3"])["arm3"][0])
    # arm3b is arm3 by another name: regressed on the same latent, it predicts what arm3 does
    assert np.abs(both["arm3b"][0] - both["arm3"][0]).max() < 0.05 * np.ptp(both["arm3"][0])
    path = save_model(twice, tmp_path / "twice.safetensors")
    meta = read_metadata(path)
    assert [step["added"] for step in meta["info"]["lineage"]] == ["arm3", "arm3b"]
    assert [a["robot"] for a in meta["head"]["settings"]["added"]] == ["arm3", "arm3b"]
    assert load_model(path).predict(condition, GRID, robots=["arm3b"])["arm3b"][0].shape == (len(GRID), 3)


def test_a_gp_mix_or_head_plus_network_model_refuses_extension(head_models):
    from dataclasses import replace

    from corr_transfer.model.heads import fit_head

    old, _, pairing = head_models
    from corr_transfer.model.closed_form_mix import MixedHead

    gp = fit_head("gp", demonstrations(6, 2701, ["base", "arm2"]), old.robots, old.head.grid_size)
    for model, says in (
        (replace(old, head=gp), "no common latent to regress a new robot on"),
        (replace(old, head=MixedHead(old.head, gp, 0.5)), "extend supports the linear-Gaussian head"),
        (replace(old, head_role="residual"), "adds its residual to its linear-Gaussian head"),
    ):
        with pytest.raises(ExtendError, match=says):
            extend_model(model, pairing, subset(["arm2", "arm3"]), "arm3", HEAD_CONFIG, progress=False)
    with pytest.raises(ExtendError, match="at least 3 paired demonstrations"):
        extend_model(old, pairing[:2], subset(["arm2", "arm3"]), "arm3", HEAD_CONFIG, progress=False)
    assert old.robots.names == ["base", "arm2"] and old.head.robots.names == ["base", "arm2"]


def test_the_extend_command_on_a_head_model_and_inspect(head_models, tmp_path):
    """`corr-transfer extend` on a head model from bags, as a user runs it; `inspect` shows the added robot."""
    old, _, pairing = head_models
    model_path = save_model(old, tmp_path / "old.safetensors")
    paired = subset(["arm2", "arm3"])
    robots_file = tmp_path / "paired.yaml"
    robots_file.write_text(yaml.safe_dump(paired.to_dict(), sort_keys=False))
    bags = tmp_path / "bags"
    for i, demo in enumerate(pairing[:6]):
        write_demonstration(bags / f"demo_{i:02d}", demo, paired)
    out = tmp_path / "extended.safetensors"
    cli = [sys.executable, "-m", "corr_transfer.cli.main"]
    args = ["extend", str(model_path), "--bags", str(bags), "--robot", "arm3", "--robots", str(robots_file)]
    run = subprocess.run([*cli, *args, "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "regressed on the head's common latent" in run.stderr and "robots base, arm2, arm3" in run.stderr
    extended = load_model(out)
    d = demonstrations(1, 2702, ["base", "arm2"])[0]
    condition = {"base": (OBSERVED, d.trajectories["base"].at_phases(OBSERVED))}
    assert np.array_equal(old.predict(condition, GRID)["arm2"][0], extended.predict(condition, GRID)["arm2"][0])
    shown = subprocess.run([*cli, "inspect", str(out)], capture_output=True, text=True, timeout=300)
    assert shown.returncode == 0, shown.stderr
    line = next(x for x in shown.stdout.splitlines() if x.startswith("added"))
    assert "arm3: its weights regressed on the head's common latent given arm2 (ridge" in line, line
