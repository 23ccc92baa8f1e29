"""The mix of the linear-Gaussian head and the GP (model/closed_form_mix.py): its ends are its parts, its std is
the mixture's, its weight is chosen by leave-one-out as the search scores folds, and model files carry it."""

import numpy as np
import pytest

from corr_transfer.data.worlds import world
from corr_transfer.model.checkpoint import load_model, read_metadata, save_model
from corr_transfer.model.closed_form_mix import MARGIN, MixedHead, choose_weight, loo_scores, mixture, weight_grid
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.gp_regression import GaussianProcessTransfer
from corr_transfer.model.heads import describe_head, head_kind
from corr_transfer.model.linear_gaussian import LinearGaussianHead
from corr_transfer.model.search import _closed_form_scores, held_out_parts
from corr_transfer.model.training import train

GRID = 32  # a coarse phase grid: the tests are of the mix, not of its parts' accuracy


@pytest.fixture(scope="module")
def reaching():
    """A nonlinear world (inverse kinematics between arms): the GP is far better than the linear head."""
    return world("reaching", 515151, train=6, test=2)


@pytest.fixture(scope="module")
def parts(reaching):
    robots, demos, _ = reaching
    return (
        LinearGaussianHead.fit(demos, robots, grid_size=GRID),
        GaussianProcessTransfer.from_demonstrations(demos, robots, grid_size=GRID),
    )


def observed(demo, source, phases=np.array([0.0, 0.3, 0.7, 1.0])):
    return {source: (phases, demo.trajectories[source].at_phases(phases))}


def test_its_ends_are_its_parts_and_between_them_the_mixture_of_their_gaussians(reaching, parts):
    robots, _, test = reaching
    head, gp = parts
    obs, phases = observed(test[0], "arm2"), np.linspace(0, 1, 9)
    h, g = head.predict(obs, phases), gp.predict(obs, phases)
    for weight, part in ((1.0, h), (0.0, g)):
        for got in (MixedHead(head, gp, weight).predict(obs, phases), mixture(h, g, weight)):
            for name in robots.names:
                np.testing.assert_allclose(got[name][0], part[name][0], rtol=0, atol=1e-12)
                np.testing.assert_allclose(got[name][1], part[name][1], rtol=1e-12, atol=1e-12)
    w = 0.3
    mixed = MixedHead(head, gp, w).predict(obs, phases)
    for name in robots.names:
        (mh, sh), (mg, sg) = h[name], g[name]
        mean = w * mh + (1 - w) * mg
        # The mixture's variance as E[x^2] - E[x]^2 of its two components: another way to the same number.
        second = w * (sh**2 + mh**2) + (1 - w) * (sg**2 + mg**2)
        np.testing.assert_allclose(mixed[name][0], mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(mixed[name][1] ** 2, second - mean**2, rtol=1e-9, atol=1e-12)
        assert np.all(mixed[name][1] ** 2 >= w * sh**2 + (1 - w) * sg**2 - 1e-15)  # disagreement only widens
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        MixedHead(head, gp, 1.5)


def test_the_weight_is_even_when_the_parts_score_alike_else_the_better_part_alone():
    assert choose_weight(1.0, 1.0) == 0.5 and choose_weight(1.0, 1.0 + MARGIN) == 0.5
    assert choose_weight(1.0 + MARGIN, 1.0) == 0.5
    assert choose_weight(1.0, 1.3) == 1.0 and choose_weight(1.3, 1.0) == 0.0
    assert weight_grid(11)[:3] == [0.0, 0.1, 0.2] and {0.0, 0.5, 1.0} <= set(weight_grid(2))


def test_its_leave_one_out_scores_its_ends_as_the_search_scores_the_head_and_the_gp_on_leave_one_out_folds(reaching):
    robots, demos, _ = reaching
    demos = demos[:4]
    scores = loo_scores(demos, robots, GRID, [0.0, 0.5, 1.0])
    grid = np.linspace(0, 1, GRID)
    folds = held_out_parts(demos, [[i] for i in range(len(demos))], robots.names, grid)
    for kind, weight in (("head", 1.0), ("gp", 0.0)):
        searched = _closed_form_scores(kind, demos, robots, {"grid_size": GRID}, folds, grid, "")["score"]
        assert scores[weight] == pytest.approx(searched, rel=1e-9)
    assert scores[0.5] < (scores[0.0] + scores[1.0]) / 2  # convex in the mean, and the parts' errors differ


def test_on_a_nonlinear_world_leave_one_out_picks_the_gp_end(reaching):
    robots, demos, _ = reaching
    mix = MixedHead.fit(demos, robots, grid_size=GRID)
    chosen = mix.selection
    assert chosen["gp_loo"] * (1 + MARGIN) < chosen["head_loo"] and mix.weight == 0.0
    assert chosen["loo"]["0"] == chosen["gp_loo"] and chosen["loo"]["1"] == chosen["head_loo"]
    assert set(chosen["loo"]) == {f"{w:g}" for w in weight_grid()}
    assert "weight 0 on the head" in describe_head(mix) and head_kind(mix) == "mix"


def test_a_mix_model_saves_and_loads_to_the_same_predictions(reaching, tmp_path):
    robots, demos, test = reaching
    model = train(demos, robots, TrainConfig(predictor="mix", grid_size=GRID), progress=False).model
    assert head_kind(model.head) == "mix" and "mix of the linear-Gaussian head and the GP" in model.info["head"]
    model.head.weight = 0.4  # a weight strictly between the ends: both parts' arrays count
    path = save_model(model, tmp_path / "mix.safetensors")
    meta = read_metadata(path)
    assert meta["format"] == "corr_transfer.model/2" and meta["head"]["kind"] == "mix"
    assert meta["head"]["settings"]["weight"] == 0.4
    again = load_model(path)
    obs, phases = observed(test[1], "base"), np.linspace(0, 1, 7)
    got, want = again.predict(obs, phases), model.predict(obs, phases)
    for name in robots.names:
        np.testing.assert_array_equal(got[name][0], want[name][0])
        np.testing.assert_array_equal(got[name][1], want[name][1])


@pytest.mark.parametrize("kind", ["head", "gp"])
def test_a_model_file_with_the_head_or_the_gp_still_loads(reaching, tmp_path, kind):
    """The head's and the GP's records are as they were before the mix: such a file loads to the same model."""
    robots, demos, test = reaching
    model = train(demos, robots, TrainConfig(predictor=kind, grid_size=GRID), progress=False).model
    path = save_model(model, tmp_path / f"{kind}.safetensors")
    meta = read_metadata(path)
    assert meta["format"] == "corr_transfer.model/2" and meta["head"]["kind"] == kind
    again = load_model(path)
    assert head_kind(again.head) == kind
    obs, phases = observed(test[0], "arm3"), np.linspace(0, 1, 5)
    got, want = again.predict(obs, phases), model.predict(obs, phases)
    for name in robots.names:
        np.testing.assert_array_equal(got[name][0], want[name][0])
        np.testing.assert_array_equal(got[name][1], want[name][1])
