"""The blended CNMP: shapes, masking, the three methods, reproducibility, inference, model files."""

import copy
import dataclasses

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from corr_transfer.data import synthetic
from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.callbacks import TrainingCallbacks
from corr_transfer.model.checkpoint import ModelFileError, load_model, read_metadata, save_model
from corr_transfer.model.choices import AGGREGATIONS
from corr_transfer.model.correspondence import ConditioningError
from corr_transfer.model.ensemble import ModelEnsemble
from corr_transfer.model.methods import blend_weights, training_loss
from corr_transfer.model.network import CorrespondenceNetwork, phase_bumps, phase_encoding
from corr_transfer.model.normalization import Normalizer
from corr_transfer.model.training import TrainConfig, constant_dimensions_note, train
from corr_transfer.robots import robot_set_from_dict


def assert_same_predictions(model, loaded, demo) -> None:
    """`loaded` (a saved and reloaded `model`) predicts what `model` does from 3 observations of arm2."""
    src = demo.trajectories["arm2"]
    cond, grid = {"arm2": (src.phases[[0, 40, 90]], src.states[[0, 40, 90]])}, np.linspace(0, 1, 30)
    for name, (mean, _) in model.predict(cond, grid).items():
        np.testing.assert_allclose(loaded.predict(cond, grid)[name][0], mean, rtol=1e-6, atol=1e-6)


def test_paper_layer_sizes():
    net = CorrespondenceNetwork([3, 6])
    enc = [m.out_features for m in net.encoders[0] if isinstance(m, torch.nn.Linear)]
    dec = [(m.in_features, m.out_features) for m in net.decoders[1] if isinstance(m, torch.nn.Linear)]
    assert enc == [32, 64, 64, 128, 256, 128]
    assert net.encoders[1][0].in_features == 7  # (t, 6 joints)
    assert [d[1] for d in dec] == [512, 216, 128, 32, 12] and dec[0][0] == 129  # latent + t


def test_decode_matches_plain_forward_and_masks_ignore_padding():
    torch.manual_seed(0)
    net = CorrespondenceNetwork([2, 3])
    latent, phases = torch.randn(4, 128), torch.rand(4, 7)
    mean, std = net.decode(1, latent, phases)
    inputs = torch.cat([latent.unsqueeze(1).expand(-1, 7, -1), phases.unsqueeze(-1)], dim=-1)
    plain = net.decoders[1](inputs)
    torch.testing.assert_close(mean, plain[..., :3], rtol=1e-5, atol=1e-5)
    assert torch.all(std > 0)
    obs = torch.randn(1, 5, 3)
    padded = torch.cat([obs, torch.full((1, 3, 3), 99.0)], dim=1)
    mask = torch.tensor([[1.0] * 5 + [0.0] * 3])
    torch.testing.assert_close(net.encode(0, obs, torch.ones(1, 5)), net.encode(0, padded, mask))


def test_blend_weights_are_convex_and_binary_one_hot():
    g = torch.Generator().manual_seed(0)
    p = blend_weights("blend", 1000, 4, g)
    assert torch.all(p >= 0) and torch.allclose(p.sum(1), torch.ones(1000))
    assert p.max(1).values.mean() < 0.9  # genuinely mixed, not one-hot
    b = blend_weights("binary", 1000, 4, g)
    assert torch.all(b.sum(1) == 1) and set(b.unique().tolist()) == {0.0, 1.0}
    assert torch.all(b.sum(0) > 150)  # every robot gets its turn


def _batch(robots, demos, generator):
    names = robots.names
    grid = np.linspace(0, 1, 32)
    norms = [Normalizer.fit(np.stack([d.trajectories[n].at_phases(grid) for d in demos])) for n in names]
    return DemonstrationTensors(demos, names, norms, 32).sample(8, 5, 4, generator)


def test_batch_shapes_and_acnmp_counts_every_pair(synthetic_robots, synthetic_demos):
    g = torch.Generator().manual_seed(0)
    batch = _batch(synthetic_robots, synthetic_demos, g)
    assert [o.shape for o in batch.obs] == [(8, 5, 4), (8, 5, 3), (8, 5, 4)]
    assert batch.target_phases.shape == (8, 4) and batch.targets[1].shape == (8, 4, 2)
    assert torch.all(batch.masks[0].sum(1) >= 1)
    net = CorrespondenceNetwork([3, 2, 3])
    for method in ("blend", "binary"):
        loss, parts = training_loss(net, batch, method, g)
        assert torch.isfinite(loss) and "align" not in parts
    loss, parts = training_loss(net, batch, "acnmp", g, acnmp_lambda=2.0)
    assert loss.item() == pytest.approx(parts["nll"] + 2.0 * parts["align"], rel=1e-5)
    with pytest.raises(ValueError, match="unknown method"):
        training_loss(net, batch, "dropout", g)


SMALL = TrainConfig(steps=60, eval_every=20, batch_size=8, targets_per_sample=4, seed=3)


@pytest.fixture(scope="module")
def trained(synthetic_robots, synthetic_demos):
    return train(synthetic_demos, synthetic_robots, SMALL, progress=False)


def test_training_is_seeded_and_selects_by_held_out_error(trained, synthetic_robots, synthetic_demos):
    again = train(synthetic_demos, synthetic_robots, SMALL, progress=False)
    for a, b in zip(trained.model.network.parameters(), again.model.network.parameters()):
        assert torch.equal(a, b)
    s = trained.summary
    assert len(s["validation_demos"]) == 2 and not set(s["validation_demos"]) & set(s["train_demos"])
    best = int(np.argmin(trained.history["val_error"]))
    assert s["kept_step"] == trained.history["val_step"][best]
    assert s["held_out_error"] == pytest.approx(min(trained.history["val_error"]))
    assert trained.history["loss"][-1] < trained.history["loss"][0]


def test_inference_is_batched_and_in_robot_units(trained, synthetic_demos):
    model = trained.model
    demo = synthetic_demos[0]
    src = demo.trajectories["arm2"]
    idx = [0, 50, 100, 200]
    single = model.predict({"arm2": (src.phases[idx], src.states[idx])}, np.linspace(0, 1, 200))
    assert set(single) == {"base", "arm2", "arm3"}
    assert single["base"][0].shape == (200, 3) and np.all(single["base"][1] > 0)
    conds = [
        {"arm2": (src.phases[idx], src.states[idx])},
        {"base": (demo.trajectories["base"].phases[:3], demo.trajectories["base"].states[:3])},
    ]
    batched = model.decode(model.latents(conds), np.linspace(0, 1, 200))
    np.testing.assert_allclose(batched["arm3"][0][0], single["arm3"][0], rtol=1e-5, atol=1e-5)
    blended = model.predict(
        {
            "arm2": (src.phases[idx], src.states[idx]),
            "base": (demo.trajectories["base"].phases[:3], demo.trajectories["base"].states[:3]),
        },
        np.linspace(0, 1, 5),
        weights={"arm2": 0.7, "base": 0.3},
    )
    assert blended["arm3"][0].shape == (5, 3)
    out = model.transfer("arm2", src.phases[idx], src.states[idx], points=50)
    assert set(out) == {"base", "arm3"}
    assert out["base"].times[-1] == pytest.approx(synthetic.TIMING["base"][1])


@pytest.mark.parametrize(
    "bad, message",
    [
        ({}, "no observations"),
        ({"drone": (np.zeros(2), np.zeros((2, 3)))}, "unknown robot 'drone'"),
        ({"arm2": (np.zeros(2), np.zeros((2, 3)))}, r"states \(n, 2\)"),
        ({"arm2": (np.array([0.0, np.nan]), np.zeros((2, 2)))}, "NaN"),
    ],
)
def test_bad_conditions_are_refused(trained, bad, message):
    with pytest.raises(ConditioningError, match=message):
        trained.model.predict(bad, np.linspace(0, 1, 3))


def test_model_file_round_trip_and_refusals(tmp_path, trained, synthetic_robots):
    path = save_model(trained.model, tmp_path / "m.safetensors")
    meta = read_metadata(path)
    assert meta["method"] == "blend" and meta["robots"] == synthetic_robots.to_dict()
    loaded = load_model(path, expected_robots=synthetic_robots)
    for a, b in zip(loaded.network.parameters(), trained.model.network.parameters()):
        assert torch.equal(a, b)
    assert loaded.durations == trained.model.durations
    # The std calibrated on the held-out demonstrations (calibrate_std) is kept, and scales the std alone.
    factors = [norm.std_scale for norm in trained.model.normalizers]
    assert [norm.std_scale for norm in loaded.normalizers] == factors and all(f != 1.0 for f in factors)
    assert factors == [trained.summary["std_scale"][n] for n in synthetic_robots.names]
    src = trained.model.robots.names[0]
    cond = {src: (np.array([0.0, 0.5, 1.0]), np.zeros((3, synthetic_robots[src].state_size)))}
    grid = np.linspace(0, 1, 9)
    raw = copy.copy(loaded)
    raw.normalizers = [dataclasses.replace(norm, std_scale=1.0) for norm in loaded.normalizers]
    for name, (mean, std) in loaded.predict(cond, grid).items():
        raw_mean, raw_std = raw.predict(cond, grid)[name]
        r = synthetic_robots.index(name)
        np.testing.assert_array_equal(mean, raw_mean)
        held = loaded.normalizers[r].constant
        np.testing.assert_allclose(std[:, ~held], raw_std[:, ~held] * factors[r], rtol=1e-12)
    # A file written before the calibration has no factor: 1, as it was; a damaged one is refused.
    with safe_open(str(path), "pt") as f:
        header = f.metadata()
    tensors = load_file(str(path))
    old = {k: v for k, v in tensors.items() if not k.endswith(".std_scale")}
    save_file(old, str(tmp_path / "old.safetensors"), metadata=header)
    assert [n.std_scale for n in load_model(tmp_path / "old.safetensors").normalizers] == [1.0] * len(factors)
    tensors[f"norm.{src}.std_scale"] = torch.tensor(-1.0, dtype=torch.float64)
    save_file(tensors, str(tmp_path / "bad.safetensors"), metadata=header)
    with pytest.raises(ModelFileError, match=f"norm.{src}.std_scale must be one positive finite number"):
        load_model(tmp_path / "bad.safetensors")
    other = synthetic_robots.to_dict()
    other["robots"][2]["joints"] = ["j1", "j2"]
    with pytest.raises(ModelFileError, match=r"another robot set: arm3.joints"):
        load_model(path, expected_robots=robot_set_from_dict(other))
    truncated = tmp_path / "t.safetensors"
    truncated.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ModelFileError, match="not a readable model file"):
        load_model(truncated)
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "none.safetensors")


def test_a_pickle_with_code_is_never_run(tmp_path):
    import pickle

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(pickle.dumps(Payload()))
    with pytest.raises(ModelFileError):
        load_model(evil)
    assert not marker.exists()


def test_a_joint_that_only_jitters_is_not_blown_up_to_unit_scale():
    """A joint moved only by simulator noise (the xArm's joint 4: 7e-5 rad in every demonstration)
    must not reach the encoders as loud as a real difference between tasks, in either kind."""
    grid = np.linspace(0.0, 1.0, 11)
    rng = np.random.default_rng(0)
    demos = np.stack([np.sin(3 * grid + k) for k in range(4)])[..., None] * np.array([1.0, 0.0])
    demos[..., 1] = 0.3 + 3e-5 * rng.standard_normal((4, 11))
    for norm in (Normalizer.fit(demos), Normalizer.fit_task(demos)):
        assert norm.std[1] == 1.0
        assert np.abs(norm.normalize(demos, grid)[..., 1]).max() < 1e-3
        np.testing.assert_allclose(norm.denormalize(norm.normalize(demos, grid), grid), demos, atol=1e-12)
        assert norm.std[0] != 1.0  # the moving joint is still scaled


def test_training_names_the_dimensions_it_takes_as_constant(tmp_path, synthetic_robots, synthetic_demos):
    """A joint that only jitters in every demonstration is taken as constant, and the summary (which the
    CLI and the trainer node print) says so by name, so the user knows the model will not follow it."""
    rng = np.random.default_rng(0)
    robot = synthetic_robots.robots[1]
    demos = copy.deepcopy(synthetic_demos)
    for demo in demos:
        states = demo.trajectories[robot.name].states
        states[:, 0] = 0.25 + 2e-5 * rng.standard_normal(len(states))
    result = train(
        demos, synthetic_robots, TrainConfig(steps=20, eval_every=10, validation_fraction=0.0), progress=False
    )
    assert result.summary["constant_dimensions"] == {robot.name: [robot.dimensions[0]]}
    note = constant_dimensions_note(result.summary)
    assert robot.name in note and robot.dimensions[0] in note and "0.001" in note
    assert result.model.normalizers[1].std[0] == 1.0  # not scaled up: its jitter stays 2e-5
    # It is generated as its mean with the demonstrations' std, whatever the network outputs there,
    # and so after a round trip through the model file; the moving joints are the network's.
    src = demos[0].trajectories["arm2"]
    cond, grid = {"arm2": (src.phases[[0, 40, 90]], src.states[[0, 40, 90]])}, np.linspace(0, 1, 30)
    held = np.concatenate([d.trajectories[robot.name].states[:, 0] for d in demos])
    for model in (result.model, load_model(save_model(result.model, tmp_path / "m.safetensors"))):
        mean, std = model.predict(cond, grid)[robot.name]
        norm = model.normalizers[1]
        assert np.all(mean[:, 0] == norm.mean[0]) and np.all(std[:, 0] == norm.constant_std[0])
        assert abs(norm.mean[0] - held.mean()) < 1e-6  # the demonstrations' (on the grid)
        assert held.std() / 2 < norm.constant_std[0] < 2 * held.std()
        assert mean[:, 1:].std(axis=0).min() > 1e-3 and std[:, 1:].min() > 0
    # A file written before constant dimensions were held has no constant_std: it loads, and generates
    # what its network outputs in every dimension.
    old = copy.deepcopy(result.model)
    old.normalizers[1].constant_std = None
    mean = load_model(save_model(old, tmp_path / "old.safetensors")).predict(cond, grid)[robot.name][0]
    assert np.abs(mean[:, 0] - held.mean()).max() > 1e-6
    assert (
        train(
            synthetic_demos,
            synthetic_robots,
            TrainConfig(steps=10, eval_every=10, validation_fraction=0.0),
            progress=False,
        ).summary["constant_dimensions"]
        == {}
    )


def test_task_normalization_is_the_deviation_from_the_mean_demonstration():
    grid = np.linspace(0.0, 1.0, 11)
    shared = np.sin(3 * grid)[None, :, None] * np.array([1.0, 1.0, 0.0])  # every task sweeps this arc
    offsets = np.array([-0.04, 0.0, 0.04])[:, None, None] * np.array([1.0, 0.0, 0.0])
    noise = 1e-9 * np.random.default_rng(0).standard_normal((3, 11, 3))
    demos = shared + offsets + noise  # dim 0 differs by tasks, dim 1 only by noise, dim 2 never moves
    norm = Normalizer.fit_task(demos)
    assert norm.per_phase and norm.mean.shape == (11, 3)
    z = norm.normalize(demos, grid)
    np.testing.assert_allclose(norm.denormalize(z, grid), demos, atol=1e-12)
    assert z[..., 0].std() == pytest.approx(1.0)  # the tasks' difference at unit scale
    state = Normalizer.fit(demos)
    assert state.normalize(demos)[..., 0].std(axis=0).mean() < 0.15  # ... where "state" leaves it at a tenth
    # A dimension that only differs by noise is scaled by 5 % of its overall std, not blown up.
    assert np.abs(z[..., 1]).max() < 1e-6 and norm.std[2] == 1.0
    ends = [demos[:, :2].mean(axis=(0, 1)), demos[:, -1].mean(0)]  # halfway between grid 0 and 1; past the end
    np.testing.assert_allclose(norm.mean_at(np.array([0.05, 2.0])), ends)
    with pytest.raises(ValueError, match="needs the phases"):
        norm.normalize(demos[0])
    with pytest.raises(ValueError, match="unknown normalization 'z'"):
        Normalizer.fit_kind("z", demos)


def test_centred_normalization_keeps_each_dimensions_overall_scale():
    grid = np.linspace(0.0, 1.0, 11)
    shared = np.sin(3 * grid)[None, :, None] * np.array([1.0, 0.0])  # a wide arc in every task
    offsets = np.array([-0.04, 0.0, 0.04])[:, None, None] * np.array([1.0, 1.0])  # both differ by 4 cm
    demos = shared + offsets
    norm = Normalizer.fit_kind("centred", demos)
    assert norm.per_phase
    np.testing.assert_allclose(norm.mean, demos.mean(axis=0))  # the shared arc is taken out exactly
    np.testing.assert_allclose(norm.std, demos.reshape(-1, 2).std(axis=0))  # ... at the state's scale
    z = norm.normalize(demos, grid)
    np.testing.assert_allclose(norm.denormalize(z, grid), demos, atol=1e-12)
    # The 4 cm differ by little against the arc's scale, and are the whole of dimension 1's.
    assert z[..., 0].std() < 0.1 and z[..., 1].std() == pytest.approx(1.0)
    task = Normalizer.fit_kind("task", demos)
    assert task.normalize(demos, grid)[..., 0].std() == pytest.approx(1.0)  # where "task" scales them up


def test_task_normalized_model_round_trips(tmp_path, synthetic_robots, synthetic_demos):
    config = TrainConfig(
        steps=40, eval_every=20, batch_size=8, targets_per_sample=4, seed=2, normalization="task", mixup_neighbours=2
    )
    centred = train(synthetic_demos, synthetic_robots, config.replace(normalization="centred"), progress=False).model
    assert_same_predictions(centred, load_model(save_model(centred, tmp_path / "c.safetensors")), synthetic_demos[0])
    model = train(synthetic_demos, synthetic_robots, config, progress=False).model
    assert model.normalizers[0].per_phase
    loaded = load_model(save_model(model, tmp_path / "m.safetensors"))
    assert loaded.normalizers[0].mean.shape == (config.grid_size, 3)
    assert loaded.hyperparameters["normalization"] == "task"
    assert_same_predictions(model, loaded, synthetic_demos[0])
    for bad in ({"normalization": "z"}, {"mixup_neighbours": -1}):
        with pytest.raises(ValueError):
            TrainConfig(**bad)


def test_local_mixup_mixes_only_nearest_demonstrations(synthetic_robots):
    # Tasks along one line: each demonstration's nearest are the ones beside it on the line.
    tasks = [synthetic.Task((0.36 + 0.02 * i, 0.05), (0.3, 0.3)) for i in range(6)]
    demos = [synthetic.demonstrate(t) for t in tasks]
    names = synthetic_robots.names
    grid = np.linspace(0, 1, 32)
    norms = [Normalizer.fit_task(np.stack([d.trajectories[n].at_phases(grid) for d in demos])) for n in names]
    data = DemonstrationTensors(demos, names, norms, 32, neighbours=2)
    assert [sorted(row) for row in data.neighbours.tolist()] == [[1, 2], [0, 2], [1, 3], [2, 4], [3, 5], [3, 4]]

    # Every mixed sample is a demonstration moved towards one of its two nearest; with any
    # demonstration allowed, some samples mix far-apart ones.
    def fits_a_near_pair(sampler: DemonstrationTensors) -> float:
        batch = sampler.sample(64, 3, 8, torch.Generator().manual_seed(0), mixup=1.0)
        states = sampler.states[0]  # the base's (N, G, 3)
        idx = torch.searchsorted(sampler.phases, batch.target_phases).clamp_max(31)
        fitted = 0
        for b in range(batch.size):
            target = batch.targets[0][b]
            for i in range(6):
                for j in data.neighbours[i].tolist():
                    a, d = states[i, idx[b]], states[j, idx[b]] - states[i, idx[b]]
                    lam = float((d * (target - a)).sum() / (d * d).sum())
                    if -1e-4 <= lam <= 1 + 1e-4 and torch.allclose(a + lam * d, target, atol=1e-4):
                        fitted += 1
                        break
                else:
                    continue
                break
        return fitted / batch.size

    assert fits_a_near_pair(data) == 1.0
    every = DemonstrationTensors(demos, names, norms, 32)
    assert every.neighbours is None and fits_a_near_pair(every) < 0.8


def test_weighted_aggregation_pools_by_learned_scores_and_round_trips(tmp_path, synthetic_robots, synthetic_demos):
    torch.manual_seed(0)
    net = CorrespondenceNetwork([3, 2], aggregation="weighted")
    obs = torch.randn(2, 4, 4)
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    pooled = net.encode(0, obs, mask)
    latents = net.encoders[0](obs)
    weights = torch.softmax(net.scorers[0](obs[0, :3]).squeeze(-1), dim=0)
    torch.testing.assert_close(pooled[0], (weights.unsqueeze(-1) * latents[0, :3]).sum(0))
    torch.testing.assert_close(pooled[1], latents[1, 0])  # one observation: its own latent, undiluted
    padded = obs.clone()
    padded[0, 3] = 99.0  # a padding row changes nothing
    torch.testing.assert_close(net.encode(0, padded, mask), pooled)
    assert torch.equal(net.encode(0, obs, torch.zeros(2, 4)), torch.zeros(2, 128))  # no observation: zero, not NaN
    # The plain mean draws the same initial weights with or without the option existing.
    torch.manual_seed(0)
    plain = CorrespondenceNetwork([3, 2])
    assert not hasattr(plain, "scorers") and torch.equal(plain.encoders[0][0].weight, net.encoders[0][0].weight)

    config = TrainConfig(steps=40, eval_every=20, batch_size=8, targets_per_sample=4, seed=2, aggregation="weighted")
    model = train(synthetic_demos, synthetic_robots, config, progress=False).model
    path = save_model(model, tmp_path / "w.safetensors")
    assert read_metadata(path)["aggregation"] == "weighted"
    loaded = load_model(path)
    assert_same_predictions(model, loaded, synthetic_demos[0])
    with pytest.raises(ValueError, match="aggregation"):
        TrainConfig(aggregation="max")


def test_isolated_std_gets_the_same_values_but_trains_only_its_own_weights(synthetic_robots, synthetic_demos):
    net = CorrespondenceNetwork([r.state_size for r in synthetic_robots])
    names = synthetic_robots.names
    from corr_transfer.model.normalization import Normalizer

    grid = np.linspace(0, 1, 32)
    normalizers = [
        Normalizer.fit(np.stack([d.trajectories[n].at_phases(grid) for d in synthetic_demos])) for n in names
    ]
    batch = DemonstrationTensors(synthetic_demos, names, normalizers, 32).sample(
        4, 3, 5, torch.Generator().manual_seed(0)
    )
    latent = net.blend(net.encode_all(batch.obs, batch.masks), torch.full((4, len(names)), 1.0 / len(names)))
    shared = net.decode(0, latent, batch.target_phases)
    isolated = net.decode(0, latent, batch.target_phases, detach_std=True)
    for a, b in zip(shared, isolated):
        torch.testing.assert_close(a, b)
    # A loss on the isolated std moves only the std's half of the last layer.
    isolated[1].sum().backward()
    last = net.decoders[0][-1]
    d = last.out_features // 2
    assert last.weight.grad[d:].abs().sum() > 0 and last.weight.grad[:d].abs().sum() == 0
    assert net.decoders[0][0].weight.grad is None and net.encoders[0][0].weight.grad is None
    # Through the warm-up's loss, with isolate_std, the std still learns and the mean still gets its gradient.
    net.zero_grad()
    loss, _ = training_loss(net, batch, "blend", torch.Generator().manual_seed(1), mse_mean=True, isolate_std=True)
    loss.backward()
    assert net.encoders[0][0].weight.grad.abs().sum() > 0 and last.weight.grad[d:].abs().sum() > 0


def test_phase_features_feed_the_decoder_sinusoids_of_the_phase_and_round_trip(
    tmp_path, synthetic_robots, synthetic_demos
):
    phases = torch.tensor([[0.0, 0.25, 1.0]])
    encoded = phase_encoding(phases, 2)  # t, sin(pi t), sin(2 pi t), cos(pi t), cos(2 pi t)
    expected = torch.tensor(
        [[[0.0, 0.0, 0.0, 1.0, 1.0], [0.25, 2**-0.5, 1.0, 2**-0.5, 0.0], [1.0, 0.0, 0.0, -1.0, 1.0]]]
    )
    torch.testing.assert_close(encoded, expected, atol=1e-6, rtol=0)
    torch.manual_seed(0)
    net = CorrespondenceNetwork([2, 3], phase_features=3)
    assert net.decoders[1][0].in_features == 128 + 7
    latent, grid = torch.randn(4, 128), torch.rand(4, 7)
    mean, _ = net.decode(1, latent, grid)
    inputs = torch.cat([latent.unsqueeze(1).expand(-1, 7, -1), phase_encoding(grid, 3)], dim=-1)
    torch.testing.assert_close(mean, net.decoders[1](inputs)[..., :3], rtol=1e-5, atol=1e-5)
    for bad in (lambda: CorrespondenceNetwork([2], phase_features=-1), lambda: TrainConfig(phase_features=-1)):
        with pytest.raises(ValueError, match="phase_features"):
            bad()

    config = TrainConfig(steps=40, eval_every=20, batch_size=8, targets_per_sample=4, seed=2, phase_features=3)
    model = train(synthetic_demos, synthetic_robots, config, progress=False).model
    path = save_model(model, tmp_path / "p.safetensors")
    assert read_metadata(path)["phase_features"] == 3
    assert_same_predictions(model, load_model(path), synthetic_demos[0])


def test_linear_paths_add_a_phase_varying_linear_map_beside_each_mlp_and_round_trip(
    tmp_path, synthetic_robots, synthetic_demos
):
    bumps = phase_bumps(torch.tensor([0.0, 0.5, 1.0]), 3)
    torch.testing.assert_close(bumps.sum(-1), torch.ones(3))
    assert bumps.argmax(-1).tolist() == [0, 1, 2]  # each centre's own bump is the largest there
    torch.manual_seed(0)
    plain = CorrespondenceNetwork([2, 3], encoder_layers=(16, 8), decoder_layers=(16,))
    torch.manual_seed(0)
    net = CorrespondenceNetwork([2, 3], encoder_layers=(16, 8), decoder_layers=(16,), linear_paths=4)
    obs, mask = torch.randn(2, 5, 3), torch.ones(2, 5)
    latent, grid = torch.randn(2, 8), torch.rand(2, 6)
    # Switched off at the start: the same initial MLPs (the paths draw nothing) and the same outputs.
    assert torch.equal(net.encode(0, obs, mask), plain.encode(0, obs, mask))
    assert torch.equal(net.decode(1, latent, grid)[0], plain.decode(1, latent, grid)[0])
    with torch.no_grad():
        net.encoder_paths[0].normal_()
        net.decoder_paths[1].normal_()
    b = phase_bumps(obs[..., 0], 4)  # (2, 5, 4)
    expected = plain.encode(0, obs, mask) + torch.einsum("bok,bod,kdh->bh", b, obs[..., 1:], net.encoder_paths[0]) / 5
    torch.testing.assert_close(net.encode(0, obs, mask), expected)
    mean, std = net.decode(1, latent, grid)
    base_mean, base_std = plain.decode(1, latent, grid)
    torch.testing.assert_close(
        mean - base_mean, torch.einsum("btk,bh,khd->btd", phase_bumps(grid, 4), latent, net.decoder_paths[1])
    )
    assert torch.equal(std, base_std)  # the paths are the mean's
    for bad in (lambda: CorrespondenceNetwork([2], linear_paths=1), lambda: TrainConfig(linear_paths=-2)):
        with pytest.raises(ValueError, match="linear_paths"):
            bad()

    config = TrainConfig(steps=40, eval_every=20, batch_size=8, targets_per_sample=4, seed=2, linear_paths=4)
    model = train(synthetic_demos, synthetic_robots, config, progress=False).model
    assert all(p.abs().sum() > 0 for p in model.network.decoder_paths)  # trained, not left at zero
    path = save_model(model, tmp_path / "l.safetensors")
    assert read_metadata(path)["linear_paths"] == 4
    assert_same_predictions(model, load_model(path), synthetic_demos[0])


def test_an_ensemble_averages_its_models_means_and_adds_their_spread(trained, synthetic_robots, synthetic_demos):
    other = train(synthetic_demos, synthetic_robots, SMALL.replace(seed=SMALL.seed + 1), progress=False).model
    members = [trained.model, other]
    src = synthetic_demos[0].trajectories["arm2"]
    cond, grid = {"arm2": (src.phases[[0, 40, 90]], src.states[[0, 40, 90]])}, np.linspace(0, 1, 30)
    alone = [m.predict(cond, grid, robots=["arm3"])["arm3"] for m in members]
    mean, std = ModelEnsemble(members).predict(cond, grid, robots=["arm3"])["arm3"]
    np.testing.assert_allclose(mean, (alone[0][0] + alone[1][0]) / 2)
    between = ((alone[0][0] - alone[1][0]) / 2) ** 2  # the variance of two means
    np.testing.assert_allclose(std**2, (alone[0][1] ** 2 + alone[1][1] ** 2) / 2 + between, rtol=1e-6)
    assert not np.allclose(alone[0][0], alone[1][0])  # two seeds, two models: the average is not either
    # One model is itself; generated trajectories span its durations; another robot set is refused.
    one = ModelEnsemble([trained.model]).transfer("arm2", *cond["arm2"], points=50)
    direct = trained.model.transfer("arm2", *cond["arm2"], points=50)
    for name, traj in direct.items():
        np.testing.assert_array_equal(one[name].mean, traj.mean)
        np.testing.assert_array_equal(one[name].times, traj.times)
    spec = synthetic_robots.to_dict()
    spec["robots"][0]["name"] = "renamed"
    stranger = copy.copy(trained.model)
    stranger.robots = robot_set_from_dict(spec, "other")
    with pytest.raises(ValueError, match="another robot set"):
        ModelEnsemble([trained.model, stranger])


def test_learning_rate_falls_by_a_half_cosine_over_the_last_share():
    from corr_transfer.model.training import learning_rate_at

    rates = [learning_rate_at(step, 100, 1e-3, 0.25) for step in range(1, 101)]
    assert rates[:75] == [1e-3] * 75  # constant until the last quarter
    assert rates[87 - 1] == pytest.approx(1e-3 * 0.5 * (1 + np.cos(np.pi * 12 / 25)))
    assert all(a > b for a, b in zip(rates[75:], rates[76:])) and rates[-1] == pytest.approx(0.0, abs=1e-18)
    assert [learning_rate_at(s, 100, 1e-3, 0.0) for s in (1, 100)] == [1e-3, 1e-3]
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="lr_decay"):
            TrainConfig(lr_decay=bad)


def test_a_base_observed_a_full_turn_away_transfers_the_same(trained, synthetic_demos):
    """Observations of a base whose heading was read a full turn from the training data's
    (+pi read as -pi) condition the model on the turn it was trained on: the same trajectories."""
    demo = synthetic_demos[0]
    traj = demo.trajectories["base"]
    idx = np.linspace(0, len(traj.stamps) - 1, 5).round().astype(int)
    phases, states = traj.phases[idx], traj.states[idx]
    model = trained.model
    expected = model.transfer("base", phases, states)
    for turns in (-1, 1, 3):
        shifted = states.copy()
        shifted[:, 2] += 2 * np.pi * turns
        for name, got in model.transfer("base", phases, shifted).items():
            np.testing.assert_allclose(got.mean, expected[name].mean, atol=1e-5)


def test_training_flushes_denormal_floats_and_leaves_the_cpu_as_it_found_it(synthetic_robots, synthetic_demos):
    # A stalled weight's Adam moment decays into the denormal range, where the CPU is many times slower
    # (benchmarks/bench_training.py): training reads and writes those values as zero, and only training.
    denormal = torch.tensor([1e-39])
    seen = []

    class Probe(TrainingCallbacks):
        def on_evaluation(self, total_steps: int, status: dict) -> None:
            seen.append(float(denormal * 1.0))

    train(
        synthetic_demos,
        synthetic_robots,
        SMALL.replace(steps=40, eval_every=20),
        progress=False,
        callbacks=Probe(),
    )
    assert seen and all(v == 0.0 for v in seen)
    assert float(denormal * 1.0) == pytest.approx(1e-39, rel=1e-6)


@pytest.mark.parametrize("aggregation", AGGREGATIONS)
def test_encoders_skip_padding_rows_with_the_same_latents_and_gradients(aggregation):
    # Only real rows go through the encoders; the latents and every weight's gradient are those of
    # running every row and letting the mask zero the padding, and a NaN in a padding row stays out.
    torch.manual_seed(0)
    net = CorrespondenceNetwork(
        [3], encoder_layers=(16, 8), decoder_layers=(16,), aggregation=aggregation, linear_paths=4
    )
    with torch.no_grad():
        net.encoder_paths[0].normal_()
    obs = torch.randn(3, 5, 4)
    mask = torch.tensor([[1.0, 1, 0, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 0, 0]])

    def every_row() -> torch.Tensor:  # the encoder over all rows, the mask applied after
        latents = net.encoders[0](obs)
        bumps = phase_bumps(obs[..., 0], 4)
        latents = latents + torch.einsum("bok,bod,kdh->boh", bumps, obs[..., 1:], net.encoder_paths[0])
        if aggregation == "weighted":
            scores = net.scorers[0](obs).squeeze(-1).masked_fill(mask <= 0, -1e9)
            weights = torch.softmax(scores, dim=1) * mask
        else:
            weights = mask / mask.sum(dim=1, keepdim=True).clamp_min(1.0)
        return (latents * weights.unsqueeze(-1)).sum(dim=1)

    def gradients(latent: torch.Tensor) -> list[torch.Tensor]:
        net.zero_grad()
        latent.square().sum().backward()
        return [p.grad.clone() for p in net.parameters() if p.grad is not None]

    expected = every_row()
    expected_grads = gradients(expected)
    packed = net.encode(0, obs, mask)
    torch.testing.assert_close(packed, expected)
    for got, want in zip(gradients(packed), expected_grads, strict=True):
        torch.testing.assert_close(got, want)
    assert torch.equal(packed[2], torch.zeros(8))  # no observation: a zero latent
    poisoned = obs.clone()
    poisoned[0, 2:] = float("nan")
    assert torch.equal(net.encode(0, poisoned, mask), net.encode(0, obs, mask))
