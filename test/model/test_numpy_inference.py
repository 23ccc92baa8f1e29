"""The numpy inference path (model/numpy_inference.py), what a CorrespondenceModel on the CPU predicts with,
gives what the torch network gives (the batched pass and the robot-by-robot training path), to float32
rounding, for every architecture option: aggregations, phase features, linear paths, several sources and
blend weights, knots, models grown by extend and networks on a head's residual.

Behaviour only: how fast it is, is benchmarks/bench_inference.py's business.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from test_inference import DECODERS, DEMOS, PHASES, ROBOTS, assert_same, observations, random_model

from corr_transfer.model import numpy_inference
from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.extend import extend_model
from corr_transfer.model.knots import RECOMMENDED_KNOTS
from corr_transfer.model.network import AGGREGATIONS, INFERENCE_CACHES
from corr_transfer.model.numpy_inference import CACHE, WEIGHTED_SUMS, NumpyNetwork, numpy_network
from corr_transfer.model.training import TrainConfig, train
from corr_transfer.robots import robot_set_from_dict

SMALL = {"encoder_layers": (32, 32), "decoder_layers": (48, 32, 16)}
OPTIONS = {
    **DECODERS,
    **{f"aggregation {a}": {"aggregation": a, **SMALL} for a in AGGREGATIONS},
    "weighted with linear paths": {"aggregation": "weighted", "linear_paths": 4, **SMALL},
    "linear paths and phase features": {"linear_paths": 3, "phase_features": 2, **SMALL},
    "method acnmp": {"method": "acnmp", **SMALL},
    "head+network": {"predictor": "head+network", "normalization": "task", **SMALL},
}
CONDITIONS = [
    {"arm2": observations(0, "arm2")},
    {"base": observations(1, "base", 7)},
    {"arm3": observations(2, "arm3", 3), "arm2": observations(3, "arm2")},  # two sources, other counts
    {"base": observations(4, "base", 1), "arm3": observations(5, "arm3", 9), "arm2": observations(1, "arm2", 2)},
]
WEIGHTS = [{"arm2": 1.0}, {"base": 2.0}, {"arm3": 0.2, "arm2": 0.8}, {"base": 0.5, "arm3": 0.0, "arm2": 0.25}]


def twin(model: CorrespondenceModel) -> CorrespondenceModel:
    """The same model (the same network object) with its inference through torch."""
    return dataclasses.replace(model, numpy_inference=False)


def assert_predictions_agree(model: CorrespondenceModel, reference: CorrespondenceModel) -> None:
    """predict_many of both, on every test grid, with knots, robot subsets and blend weights."""
    calls = [{"phases": phases} for phases in PHASES.values()]
    calls += [{"phases": np.linspace(0.0, 1.0, 100), "knots": RECOMMENDED_KNOTS, "robots": ["arm3"]}]
    calls += [{"phases": PHASES["unsorted"], "knots": 4}, {"phases": PHASES["repeated and out of [0, 1]"], "knots": 4}]
    calls += [{"phases": np.linspace(0.0, 1.0, 40), "weights": WEIGHTS, "robots": ["base", "arm2"]}]
    for call in calls:
        for got, want in zip(model.predict_many(CONDITIONS, **call), reference.predict_many(CONDITIONS, **call)):
            assert_same(got, want)


@pytest.mark.parametrize("kind", list(OPTIONS))
def test_the_numpy_path_gives_what_torch_gives(kind):
    settings = dict(OPTIONS[kind])
    model = train(DEMOS, ROBOTS, TrainConfig(steps=8, eval_every=4, **settings), progress=False).model
    assert model.numpy_inference and isinstance(model._numpy(), NumpyNetwork)
    assert (model.head is not None) == (kind == "head+network")
    reference = twin(model)
    latents, expected = model.latents(CONDITIONS, WEIGHTS), reference.latents(CONDITIONS, WEIGHTS)
    np.testing.assert_allclose(latents.numpy(), expected.numpy(), rtol=1e-5, atol=1e-6)
    for phases in PHASES.values():
        for robots in (None, ["arm3"], ["base", "arm2"]):
            assert_same(model.decode(latents, phases, robots), reference.decode(latents, phases, robots))
        assert_same(model.decode(latents, phases), model.decode_reference(latents, phases))
    assert_same(model.decode(latents.numpy(), PHASES["unsorted"]), model.decode(latents, PHASES["unsorted"]))
    assert_predictions_agree(model, reference)


def test_every_aggregation_that_is_a_weighted_sum_runs_in_numpy():
    """The encoders' shortcut is exact for weighted sums only: any other pooling stays in torch."""
    for aggregation in AGGREGATIONS:
        model = random_model(numpy_inference=True, aggregation=aggregation, **SMALL)
        assert (model._numpy() is not None) == (aggregation in WEIGHTED_SUMS)
    network = random_model(numpy_inference=True, **SMALL).network
    network.aggregation = "max"  # a pooling that is not a weighted sum
    assert numpy_network(network) is None


@pytest.mark.parametrize("kind", ["paper", "small layers", "one hidden layer", "linear paths", "phase features"])
def test_random_weights_with_units_switching_anywhere(kind):
    """Untrained random weights put the first layer's switching points anywhere, some on grid phases; both
    decoder paths (the second layer over switching units, and over every unit) on every grid."""
    settings = {k: v for k, v in DECODERS[kind].items() if k != "normalization" and k != "aggregation"}
    model = random_model(numpy_inference=True, **settings)
    latents = torch.randn(4, model.network.latent_size)
    fast = model._numpy()
    assert fast is not None
    for switching_from in (1, 10**9):
        fast.switching_from = switching_from
        for phases in [*PHASES.values(), np.linspace(0.0, 1.0, 200)]:
            assert_same(model.decode(latents, phases), model.decode_reference(latents, phases))
            assert_same(model.decode(latents[:1], phases), model.decode_reference(latents[:1], phases))
    # A first-layer unit whose pre-activation is exactly zero on grid phases, and one constant in t.
    with torch.no_grad():
        first = model.network.decoders[0][0]
        first.weight[0, -1] = 1.0
        first.weight[0, :-1] = 0.0
        first.bias[0] = -0.5  # zero at t = 0.5, a phase of the grid below
        first.weight[1, -1] = 0.0
    grid = np.linspace(0.0, 1.0, 11)
    rebuilt = model._numpy()
    assert rebuilt is not fast  # the edit bumped the weights' versions
    rebuilt.switching_from = 1
    assert_same(model.decode(latents, grid), model.decode_reference(latents, grid))


@pytest.mark.parametrize("kind", ["paper", "phase features", "linear paths"])
def test_non_finite_values_give_what_the_training_path_gives(kind):
    """A NaN (a corrupted model) must stay NaN, never turn into a finite trajectory; infinities likewise."""
    model = random_model(numpy_inference=True, **{k: v for k, v in DECODERS[kind].items() if k != "normalization"})
    latents = torch.randn(3, model.network.latent_size)
    latents[0, 5] = float("nan")
    latents[1, :] = float("nan")
    latents[2, 7] = float("inf")
    for switching_from in (1, 10**9):
        model._numpy().switching_from = switching_from
        fast = model.decode(latents, np.linspace(0.0, 1.0, 40))
        assert_same(fast, model.decode_reference(latents, np.linspace(0.0, 1.0, 40)))
        for name in fast:
            assert np.isnan(fast[name][0][:2]).all(), name
    with torch.no_grad():  # NaN weights in the source's encoder: every output NaN, as through torch
        next(iter(model.network.encoders[ROBOTS.index("arm2")].parameters())).fill_(float("nan"))
    got = model.predict({"arm2": observations(0, "arm2")}, np.linspace(0.0, 1.0, 30))
    assert all(np.isnan(mean).all() and np.isnan(std).all() for mean, std in got.values())


def test_an_extended_model_predicts_its_new_robot_in_numpy():
    names = ["base", "arm2"]
    data = ROBOTS.to_dict()
    old_set = robot_set_from_dict({**data, "robots": [r for r in data["robots"] if r["name"] in names]})
    pair_set = robot_set_from_dict({**data, "robots": [r for r in data["robots"] if r["name"] != "base"]})
    old_demos = [dataclasses.replace(d, trajectories={n: d.trajectories[n] for n in names}) for d in DEMOS]
    paired = [dataclasses.replace(d, trajectories={n: d.trajectories[n] for n in ("arm2", "arm3")}) for d in DEMOS]
    config = TrainConfig(steps=8, eval_every=4, **SMALL)
    old = train(old_demos, old_set, config, progress=False).model
    model = extend_model(old, paired, pair_set, "arm3", config, progress=False).model
    assert model.robots.names == ["base", "arm2", "arm3"]
    assert_predictions_agree(model, twin(model))
    # the old robots' transfers are the old model's, bit for bit: the same weights through the same sums
    grid = np.linspace(0.0, 1.0, 50)
    before = old.predict({"arm2": observations(0, "arm2")}, grid, robots=["base"])
    after = model.predict({"arm2": observations(0, "arm2")}, grid, robots=["base"])
    for got, want in zip(after["base"], before["base"]):
        np.testing.assert_array_equal(got, want)


def test_the_numpy_weights_follow_the_network():
    """After a weight changes (in place, load_state_dict, a training step, to()), predict uses the new weights."""
    model = random_model(numpy_inference=True)
    reference = twin(model)
    cond, grid = {"arm2": observations(0, "arm2")}, np.linspace(0.0, 1.0, 30)
    before = model.predict(cond, grid)
    fast = model._numpy()
    assert model._numpy() is fast  # kept while nothing changes
    with torch.no_grad():
        model.network.decoders[1][2].weight.mul_(1.5)
        model.network.encoders[1][0].bias.add_(0.1)
    assert model._numpy() is not fast
    after = model.predict(cond, grid)
    assert_same(after, reference.predict(cond, grid))
    assert not np.allclose(after["arm2"][0], before["arm2"][0])
    # Adam's fused step changes the weights in place without bumping their versions: train() drops the copy.
    optimizer = torch.optim.Adam(model.network.parameters(), lr=0.1, fused=True)
    model.network.train()
    latent = torch.randn(2, model.network.latent_size)
    loss = sum(m.square().sum() for m, _ in [model.network.decode(r, latent, torch.rand(2, 5)) for r in range(3)])
    loss.backward()
    optimizer.step()
    model.network.eval()
    assert_same(model.predict(cond, grid), reference.predict(cond, grid))
    state = {k: v.clone() for k, v in random_model().network.state_dict().items()}
    model.network.load_state_dict(state)
    assert_same(model.predict(cond, grid), reference.predict(cond, grid))
    # Moving the network drops the copy; off the CPU there is none (the torch path runs there).
    model.predict(cond, grid)
    assert CACHE in INFERENCE_CACHES and CACHE in model.network.__dict__
    model.to(torch.device("meta"))
    assert CACHE not in model.network.__dict__ and model._numpy() is None
    model.network.to_empty(device="cpu")
    model.network.load_state_dict(state)
    assert_same(model.predict(cond, grid), reference.predict(cond, grid))
    copied = copy.deepcopy(model)  # the copy is not copied, but rebuilt by the copy
    assert CACHE not in copied.network.__dict__
    assert_same(copied.predict(cond, grid), model.predict(cond, grid))


def test_predict_on_the_cpu_goes_through_numpy(monkeypatch):
    """The CLI, the nodes and the evaluation all predict through predict: on the CPU that is the numpy path."""
    calls = []
    decode = NumpyNetwork.decode

    def counted(self, *args, **kwargs):
        calls.append(args[0])
        return decode(self, *args, **kwargs)

    monkeypatch.setattr(NumpyNetwork, "decode", counted)
    model = random_model(numpy_inference=True)
    model.predict({"arm2": observations(0, "arm2")}, np.linspace(0.0, 1.0, 20), robots=["base", "arm3"])
    assert calls == [[0, 2]]
    twin(model).predict({"arm2": observations(0, "arm2")}, np.linspace(0.0, 1.0, 20))
    assert len(calls) == 1  # numpy_inference=False: torch


def test_the_products_run_on_torchs_thread_count():
    """A node told to use one thread (torch.set_num_threads) must not have numpy's products take more."""
    threads = torch.get_num_threads()
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            model = random_model(numpy_inference=True)
            model.predict({"arm2": observations(0, "arm2")}, np.linspace(0.0, 1.0, 20))
            assert numpy_inference._threads["count"] == count
            getter = numpy_inference.openblas_function(numpy_inference.GET_THREADS)
            if getter is not None:  # numpy's own OpenBLAS (another BLAS: nothing to check)
                assert getter() == count
    finally:
        torch.set_num_threads(threads)
