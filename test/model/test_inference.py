"""The batched inference pass (CorrespondenceModel.decode over network.DecoderStack, what a model on
another device than the CPU decodes with) gives what the robot-by-robot training path gives
(decode_reference), to float rounding, for every decoder kind. The models here run it on the CPU
(numpy_inference=False); test_numpy_inference.py checks the numpy path the CPU uses by default.

Behaviour only: how fast it is, is benchmarks/bench_inference.py's business.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from corr_transfer.data import synthetic
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.network import SWITCHING_MIN_PHASES, CorrespondenceNetwork
from corr_transfer.model.normalization import Normalizer
from corr_transfer.model.training import TrainConfig, train

ROBOTS = synthetic.robot_set()
DEMOS = [synthetic.demonstrate(t) for t in synthetic.tasks(6, seed=0)]
# float32 sums in another order: a few units in the last place, relative to the outputs' scale
ATOL, RTOL = 2e-5, 1e-5

DECODERS = {
    "paper": {},
    "small layers": {"decoder_layers": (64, 32, 16), "encoder_layers": (32, 64)},
    "one hidden layer": {"decoder_layers": (64,), "encoder_layers": (32, 64)},
    "phase features": {"phase_features": 3},
    "linear paths": {"linear_paths": 8},
    "experiment C-like": {"phase_features": 3, "linear_paths": 8, "normalization": "task", "aggregation": "weighted"},
    "per-phase normalisation": {"normalization": "centred", "aggregation": "weighted"},
}


def random_model(numpy_inference: bool = False, **network_kwargs) -> CorrespondenceModel:
    """An untrained network whose decoders' first-layer units switch anywhere in [0, 1] (their phase
    weights scaled up from the initial ones), not only where training put them; its inference through
    torch unless `numpy_inference`."""
    torch.manual_seed(len(network_kwargs))
    network = CorrespondenceNetwork([r.state_size for r in ROBOTS], **network_kwargs)
    with torch.no_grad():
        for decoder in network.decoders:
            decoder[0].weight[:, network.latent_size :] *= 30.0
        if network.linear_paths:
            for p in network.decoder_paths:
                p.normal_(0.0, 0.1)
    normalizers = [Normalizer(np.zeros(r.state_size), np.ones(r.state_size)) for r in ROBOTS]
    return CorrespondenceModel(
        ROBOTS, network, normalizers, {n: 2.0 for n in ROBOTS.names}, numpy_inference=numpy_inference
    )


def observations(demo_index: int, robot: str, count: int = 5):
    traj = DEMOS[demo_index].trajectories[robot]
    idx = np.linspace(0, len(traj.phases) - 1, count).astype(int)
    return traj.phases[idx], traj.states[idx]


def assert_same(fast: dict, reference: dict) -> None:
    assert list(fast) == list(reference)
    for name in reference:
        for got, want in zip(fast[name], reference[name]):
            assert got.shape == want.shape, name
            scale = max(1.0, float(np.abs(want).max()))
            np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL * scale, err_msg=name)


PHASES = {
    "grid of 200": np.linspace(0.0, 1.0, 200),
    "unsorted": np.random.default_rng(1).permutation(np.linspace(0.0, 1.0, 57)),
    "repeated and out of [0, 1]": np.array([0.5, 0.5, -0.1, 1.2, 0.0, 0.5]),
    "one phase": np.array([0.3]),
}


@pytest.mark.parametrize("kind", list(DECODERS))
def test_batched_decode_equals_the_robot_by_robot_path(kind):
    settings = DECODERS[kind]
    config = TrainConfig(steps=8, eval_every=4, **settings)
    model = train(DEMOS, ROBOTS, config, progress=False).model
    model.numpy_inference = False  # the torch batched pass
    conditions = [
        {"arm2": observations(0, "arm2")},
        {"base": observations(1, "base", 7)},
        {"arm3": observations(2, "arm3"), "arm2": observations(3, "arm2")},
    ]
    latents = model.latents(conditions)
    for phases in PHASES.values():
        for robots in (None, ["arm3"], ["base", "arm2"]):
            assert_same(model.decode(latents, phases, robots), model.decode_reference(latents, phases, robots))
    # predict and transfer go through it too
    grid = np.linspace(0, 1, 50)
    reference = model.decode_reference(model.latents([conditions[0]]), grid, ["base", "arm3"])
    got = model.predict(conditions[0], grid, robots=["base", "arm3"])
    for name in reference:
        np.testing.assert_allclose(got[name][0], reference[name][0][0], rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("kind", ["paper", "small layers", "one hidden layer", "linear paths", "phase features"])
def test_random_weights_with_units_switching_anywhere(kind):
    """Untrained random weights put the first layer's switching points anywhere, including on grid phases."""
    model = random_model(
        **{
            k: v
            for k, v in DECODERS[kind].items()
            if k in ("decoder_layers", "encoder_layers", "phase_features", "linear_paths")
        }
    )
    latents = torch.randn(4, model.network.latent_size)
    net = model.network
    first = net.decoders[0][0]
    with torch.no_grad():
        switch = -(latents @ first.weight[:, : net.latent_size].T + first.bias) / first.weight[:, -1]
    assert 0.1 < float(((switch > 0) & (switch < 1)).float().mean()) < 0.9  # many units switch inside the grid
    assert net.decoder_stack().switching == (
        net.phase_features == 0 and len(DECODERS[kind].get("decoder_layers", (1, 2))) > 1
    )
    for switching_from in (1, SWITCHING_MIN_PHASES):  # the switching units' path on every grid, then as used
        net.decoder_stack().switching_from = switching_from
        for phases in PHASES.values():
            assert_same(model.decode(latents, phases), model.decode_reference(latents, phases))
    # A first-layer unit whose pre-activation is exactly zero on grid phases, and one that does not move.
    with torch.no_grad():
        first = model.network.decoders[0][0]
        first.weight[0, -1] = 1.0
        first.weight[0, :-1] = 0.0
        first.bias[0] = -0.5  # zero at t = 0.5, a phase of the grid below
        first.weight[1, -1] = 0.0  # constant in t
    grid = np.linspace(0.0, 1.0, 11)
    net.decoder_stack().switching_from = 1  # the new weights' stack: its switching path on this small grid
    assert_same(model.decode(latents, grid), model.decode_reference(latents, grid))


@pytest.mark.parametrize("kind", ["paper", "phase features"])
def test_non_finite_latents_give_what_the_training_path_gives(kind):
    """A NaN (a corrupted model) must stay NaN, never turn into a finite trajectory; infinities likewise."""
    model = random_model(**{k: v for k, v in DECODERS[kind].items() if k == "phase_features"})
    latents = torch.randn(3, model.network.latent_size)
    latents[0, 5] = float("nan")
    latents[1, :] = float("nan")
    latents[2, 7] = float("inf")
    grid = np.linspace(0.0, 1.0, 40)
    fast, reference = model.decode(latents, grid), model.decode_reference(latents, grid)
    assert_same(fast, reference)  # NaN where the reference has NaN (assert_allclose: NaN equals NaN)
    for name in fast:
        assert np.isnan(fast[name][0][:2]).all(), name


def test_the_stack_follows_the_weights():
    """After a weight changes (a training step, load_state_dict), decode uses the new weights."""
    model = random_model()
    latents = torch.randn(2, model.network.latent_size)
    grid = np.linspace(0, 1, 30)
    before = model.decode(latents, grid)
    stack = model.network.decoder_stack()
    assert model.network.decoder_stack() is stack  # kept while nothing changes
    with torch.no_grad():
        model.network.decoders[1][2].weight.mul_(1.5)
    assert model.network.decoder_stack() is not stack
    after = model.decode(latents, grid)
    assert_same(after, model.decode_reference(latents, grid))
    assert not np.allclose(after["arm2"][0], before["arm2"][0])
    # Adam's fused step changes the weights in place without bumping their versions: training mode
    # (train(), as every training step calls it) drops the stack.
    optimizer = torch.optim.Adam(model.network.parameters(), lr=0.1, fused=True)
    model.network.train()
    loss = sum(m.square().sum() for m, _ in [model.network.decode(r, latents, torch.rand(2, 5)) for r in range(3)])
    loss.backward()
    optimizer.step()
    model.network.eval()
    assert_same(model.decode(latents, grid), model.decode_reference(latents, grid))
    copied = copy.deepcopy(model)  # the stack (and its lock) is not copied, but rebuilt by the copy
    assert_same(copied.decode(latents, grid), model.decode(latents, grid))
    state = {k: v.clone() for k, v in random_model().network.state_dict().items()}
    model.network.load_state_dict(state)
    assert_same(model.decode(latents, grid), model.decode_reference(latents, grid))


def test_latents_are_the_blend_of_the_observed_encoders():
    model = random_model()
    cond = {"arm2": observations(0, "arm2"), "base": observations(1, "base")}
    weights = {"arm2": 0.25, "base": 0.75}
    got = model.latents([cond], [weights])
    names = ROBOTS.names
    obs, masks = zip(*(model._observation_tensors(r, [cond.get(n)]) for r, n in enumerate(names)))
    p = torch.tensor([[weights.get(n, 0.0) for n in names]])
    expected = model.network.blend_observed(list(obs), list(masks), p / p.sum())
    assert torch.equal(got, expected)
