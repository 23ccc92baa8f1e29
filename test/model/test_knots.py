"""Decoding at knot phases (model/knots.py, CorrespondenceModel.decode(knots=...)): the spline is exact at
its knots and on straight lines, and on a trained model it stays within a tenth of the predicted std of
the exact decode at the recommended count of knots."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from corr_transfer.data import synthetic
from corr_transfer.model.correspondence import ConditioningError
from corr_transfer.model.knots import MIN_KNOTS, RECOMMENDED_KNOTS, knot_phases, spline_matrix
from corr_transfer.model.training import TrainConfig, train


def test_the_spline_goes_through_its_knots_and_keeps_straight_lines():
    knots = np.linspace(0.2, 0.9, 9)
    phases = np.concatenate([knots, np.random.default_rng(0).uniform(0.2, 0.9, 50)])
    matrix = spline_matrix(knots, phases)
    np.testing.assert_allclose(matrix[: len(knots)], np.eye(len(knots)), atol=1e-12)
    np.testing.assert_allclose(matrix.sum(axis=1), 1.0, atol=1e-12)  # constants
    np.testing.assert_allclose(matrix @ (3.0 * knots - 1.0), 3.0 * phases - 1.0, atol=1e-12)  # lines
    smooth = spline_matrix(knot_phases(phases, 24), phases) @ np.sin(3 * knot_phases(phases, 24))
    assert np.max(np.abs(smooth - np.sin(3 * phases))) < 1e-3  # natural ends: zero curvature there
    # outside the knots: the ends' values
    np.testing.assert_allclose(spline_matrix(knots, np.array([0.0, 1.0])) @ knots, [0.2, 0.9])


def test_bad_knots_are_refused():
    with pytest.raises(ValueError, match="at least 2 knots"):
        spline_matrix(np.array([0.5]), np.array([0.5]))
    with pytest.raises(ValueError, match="increasing"):
        spline_matrix(np.array([0.5, 0.5]), np.array([0.5]))


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    robots = synthetic.robot_set()
    demos = [synthetic.demonstrate(t) for t in synthetic.tasks(8, seed=0)]
    config = TrainConfig(steps=600, eval_every=100, encoder_layers=(64, 64, 32), decoder_layers=(128, 128, 64))
    return train(demos, robots, config, progress=False).model, [
        synthetic.demonstrate(t) for t in synthetic.tasks(3, seed=5)
    ]


def test_knots_stay_within_a_tenth_of_the_predicted_std(trained):
    model, tasks = trained
    phases = np.linspace(0.0, 1.0, 100)
    worst_mean = worst_std = 0.0
    for demo in tasks:
        source = demo.trajectories["arm2"]
        idx = np.linspace(0, len(source.phases) - 1, 5).astype(int)
        observations = {"arm2": (source.phases[idx], source.states[idx])}
        exact = model.predict(observations, phases)
        fast = model.predict(observations, phases, knots=RECOMMENDED_KNOTS)
        at_knots = model.predict(observations, knot_phases(phases, RECOMMENDED_KNOTS))
        for name in exact:
            mean, std = exact[name]
            worst_mean = max(worst_mean, float(np.max(np.abs(fast[name][0] - mean) / std)))
            worst_std = max(worst_std, float(np.max(np.abs(fast[name][1] / std - 1.0))))
            # the knots themselves are decoded, not interpolated
            np.testing.assert_allclose(fast[name][0][[0, -1]], at_knots[name][0][[0, -1]], rtol=1e-5, atol=1e-6)
    assert worst_mean < 0.1
    assert worst_std < 0.1
    assert worst_mean > 0.0  # it did interpolate


def test_knots_that_cannot_interpolate_are_refused_and_enough_knots_decode_every_phase(trained):
    model, tasks = trained
    source = tasks[0].trajectories["arm2"]
    observations = {"arm2": (source.phases[:3], source.states[:3])}
    with pytest.raises(ConditioningError, match=f"at least {MIN_KNOTS}"):
        model.predict(observations, np.linspace(0, 1, 50), knots=MIN_KNOTS - 1)
    grid = np.linspace(0, 1, 20)
    exact, same = model.predict(observations, grid), model.predict(observations, grid, knots=20)
    for name in exact:
        np.testing.assert_array_equal(same[name][0], exact[name][0])
