"""The blended CNMP on the linear-Gaussian head's residual (model/residual.py, TrainConfig.predictor
"head+network"): cross-fitted targets, a start that is the head exactly, and the model file that carries both."""

import numpy as np
import pytest
import torch

from corr_transfer.data.worlds import world
from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.checkpoint import load_model, read_metadata, save_model
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.correspondence import STD_AT_ZERO, CorrespondenceModel
from corr_transfer.model.linear_gaussian import LinearGaussianHead
from corr_transfer.model.methods import blend_weights
from corr_transfer.model.residual import MIN_FACTOR, ResidualTargets
from corr_transfer.model.training import _network, fit_normalizers, train

SMALL = {"encoder_layers": (32, 32), "decoder_layers": (32, 32), "eval_every": 20, "targets_per_sample": 4}


@pytest.fixture(scope="module")
def reaching():
    return world("reaching", 60606)


def test_the_residual_targets_are_the_demonstration_minus_the_head_fitted_without_it(reaching):
    robots, demos, _ = reaching
    config = TrainConfig(normalization="task", grid_size=32)
    head = LinearGaussianHead.fit(demos, robots, grid_size=32)
    normalizers, _ = fit_normalizers(demos, robots.names, config)
    data = DemonstrationTensors(demos, robots.names, normalizers, 32)
    generator = torch.Generator().manual_seed(3)
    batch = data.sample(6, 5, 4, generator, mixup=0.0)
    weights = blend_weights("blend", batch.size, len(robots), generator)
    got = ResidualTargets(head, len(demos), robots.names, normalizers, 32).apply(batch, weights)
    for b in range(batch.size):
        n, held = int(batch.counts[b]), int(batch.demos[b])
        seen = batch.obs[0][b, :n, 0].double().numpy()
        at = batch.target_phases[b].double().numpy()
        observed = {
            name: (seen, norm.denormalize(batch.obs[r][b, :n, 1:].double().numpy(), seen))
            for r, (name, norm) in enumerate(zip(robots.names, normalizers))
        }
        shares = {name: float(weights[b, r]) for r, name in enumerate(robots.names)}
        predicted = head.without(held).predict(observed, at, shares)
        for r, (name, norm) in enumerate(zip(robots.names, normalizers)):
            truth = demos[held].trajectories[name].at_phases(at)
            mean, std = predicted[name]
            np.testing.assert_allclose(got.targets[r][b].numpy(), (truth - mean) / norm.std, rtol=1e-4, atol=1e-4)
            factor = np.maximum(std / norm.std / STD_AT_ZERO, MIN_FACTOR)
            np.testing.assert_allclose(got.std_factors[r][b].numpy(), factor, rtol=1e-4, atol=1e-6)
    # Cross-fitted: the head fitted on every demonstration would predict its own demonstrations far better.
    inside = head.predict(observed, at)
    assert not np.allclose(inside[robots.names[0]][0], predicted[robots.names[0]][0])


def test_a_residual_network_starts_as_the_head_exactly(reaching):
    robots, demos, test = reaching
    config = TrainConfig(predictor="head+network", **SMALL)
    head = LinearGaussianHead.fit(demos, robots)
    normalizers, _ = fit_normalizers(demos, robots.names, config)
    durations = {n: 1.0 for n in robots.names}
    model = CorrespondenceModel(
        robots, _network(robots, config), normalizers, durations, head=head, head_role="residual"
    )
    phases = np.array([0.0, 0.3, 1.0])
    obs = {"arm2": (phases, test[0].trajectories["arm2"].at_phases(phases))}
    grid = np.linspace(0, 1, 20)
    got, want = model.predict(obs, grid), head.predict(obs, grid)
    for name in robots.names:
        np.testing.assert_allclose(got[name][0], want[name][0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[name][1], want[name][1], rtol=1e-6)


def test_head_and_network_train_save_and_load_as_one_model(reaching, tmp_path):
    robots, demos, test = reaching
    config = TrainConfig(predictor="head+network", steps=60, validation_fraction=0.2, **SMALL)
    result = train(demos, robots, config, progress=False)
    model = result.model
    assert model.head is not None and model.head_role == "residual" and "linear-Gaussian" in result.summary["head"]
    phases = np.array([0.0, 0.5, 1.0])
    obs = {"base": (phases, test[1].trajectories["base"].at_phases(phases))}
    grid = np.linspace(0, 1, 30)
    out, alone = model.predict(obs, grid), model.head.predict(obs, grid)
    for name in robots.names:
        assert np.all(np.isfinite(out[name][0])) and np.all(out[name][1] >= 0)
    assert not np.allclose(out["arm3"][0], alone["arm3"][0])  # the network adds something after training
    path = save_model(model, tmp_path / "m.safetensors")
    assert (
        read_metadata(path)["format"] == "corr_transfer.model/2" and read_metadata(path)["head"]["role"] == "residual"
    )
    again = load_model(path).predict(obs, grid)
    for name in robots.names:
        np.testing.assert_array_equal(again[name][0], out[name][0])
        np.testing.assert_array_equal(again[name][1], out[name][1])
    # A model without a head keeps the old format, which older readers load.
    plain = train(demos, robots, TrainConfig(steps=20, **SMALL), progress=False).model
    assert read_metadata(save_model(plain, tmp_path / "p.safetensors"))["format"] == "corr_transfer.model/1"
    with pytest.raises(ValueError, match="method blend or binary"):
        train(demos, robots, config.replace(method="acnmp"), progress=False)
