"""Real data from another group: ACNMP experiment 4 (3-DOF and 4-DOF arms pressing a button).

Converted to MCAP bags, trained through the same pipeline a user runs, and the
3-DOF -> 4-DOF transfer on the published test trajectory scored against the
simple predictors in the data set's README.
"""

import numpy as np
import pytest

from corr_transfer.data import external
from corr_transfer.data.dataset import read_dataset
from corr_transfer.demo.external_data import external_transfer_mse, simple_predictors
from corr_transfer.model.training import TrainConfig, train


@pytest.fixture(scope="module")
def data(external_folder):
    return external.load(external_folder)


def test_embedded_copy_is_the_shared_data(data):
    embedded = external.load()
    for a, b in zip(embedded.train, data.train):
        np.testing.assert_array_equal(a.trajectories["arm4"].states, b.trajectories["arm4"].states)


def test_simple_predictors_match_the_readme(data):
    got = simple_predictors(data)
    assert got["mean of training demos"] == pytest.approx(0.0388, abs=5e-4)
    assert got["nearest training demo"] == pytest.approx(0.098, abs=5e-3)
    assert got["ridge regression (lambda=0.01)"] == pytest.approx(0.040, abs=5e-4)


def test_train_through_bags_and_transfer_3_to_4_dof(data, tmp_path):
    external.write_bags(data, tmp_path / "bags", split_robots=True)  # robots recorded apart, paired by label
    demos = read_dataset(tmp_path / "bags", data.robots)
    assert len(demos) == 12
    result = train(demos, data.robots, TrainConfig(steps=300, eval_every=50, seed=0), progress=False)
    mse = external_transfer_mse(result.model, data)
    print(f"ACNMP experiment 4: 3->4 DOF test MSE {mse:.4f} rad^2 (kept step {result.summary['kept_step']})")
    # What the model honestly achieves with this short CI training (benchmarks/ reports the full run):
    # better than predicting nothing (the test trajectory's own variance), in the range of the baselines.
    truth = data.test.trajectories["arm4"].states
    assert mse < 0.12
    assert mse < float(truth.var(axis=0).mean())
