"""Real data from another group: ACNMP experiment 4 (3-DOF and 4-DOF arms pressing a button).

Converted to MCAP bags, trained through the same pipeline a user runs, and the
3-DOF -> 4-DOF transfer on the published test trajectory scored against the
simple predictors in the data set's README, with training settings chosen by
cross-validation over the training demonstrations alone.
"""

import numpy as np
import pytest
import torch

from corr_transfer import settings
from corr_transfer.data import external
from corr_transfer.data.dataset import read_dataset
from corr_transfer.demo.external_data import external_transfer_mse, simple_predictors
from corr_transfer.model.presets import load_preset, scaled_to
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


def config_for_external(seed: int = 0) -> TrainConfig:
    """The preset experiment_a at 300 steps (presets.scaled_to; 300 is what CI's time allows), evaluated
    every 50 steps.

    How it was chosen: by a 4-fold cross-validation over the 12 training demonstrations only (whole
    demonstrations left out; 3-DOF -> 4-DOF MSE from the same 11 observation steps as the test), each
    candidate at 300 steps: experiment_a 0.147 rad^2, defaults 0.199, paper 0.214, the settings this
    test trained with before (TrainConfig(steps=300), squared error throughout) 0.248; predicting the
    mean of the fold's training demonstrations scored 0.193. The test task was not looked at.
    """
    return settings.build(TrainConfig, scaled_to(load_preset("experiment_a"), 300), {"eval_every": 50, "seed": seed})


def test_train_through_bags_and_transfer_3_to_4_dof(data, tmp_path):
    """Trained through the bags a user records (robots recorded apart, paired by label), the 3-DOF ->
    4-DOF transfer of the published test task must (1) beat copying the nearest training demonstration
    by a clear factor and (2) depend on what was observed: conditioned on the test task's own 11
    observations, its error must be well below its error when conditioned on the observations of the
    training tasks instead (a decoder that ignores its latent scores the same either way).

    Measured with these settings (training seeds 0 / 1 / 2; one torch thread): test MSE 0.0615 /
    0.0477 / 0.0486 rad^2 against 0.098 for the nearest training demonstration (ratios 0.63 / 0.49 /
    0.50); the same model conditioned on each training task's observations is 0.082 / 0.105 / 0.114 from
    the test truth on average (ratios 0.75 / 0.45 / 0.43). Not beaten on this task: the mean of the
    training demonstrations (0.0388) and the ridge regression (0.040); the task lies close to their mean
    (README; benchmarks/bench_leave_one_out.py measures all 13 tasks). Broken on purpose (in a scratch
    copy), a decoder given a zeroed latent scored 0.0397: it passes (1), and fails (2) at a ratio of 1.
    """
    external.write_bags(data, tmp_path / "bags", split_robots=True)  # robots recorded apart, paired by label
    demos = read_dataset(tmp_path / "bags", data.robots)
    assert len(demos) == 12
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = train(demos, data.robots, config_for_external(seed=0), progress=False)
    finally:
        torch.set_num_threads(threads)
    model = result.model
    mse = external_transfer_mse(model, data)
    nearest = simple_predictors(data)["nearest training demo"]
    truth = data.test.trajectories["arm4"]
    steps = external.TEST_OBSERVATION_STEPS
    elsewhere = []
    for demo in data.train:  # the same model, told another task
        src = demo.trajectories["arm3"]
        mean, _ = model.predict({"arm3": (src.phases[steps], src.states[steps])}, truth.phases, robots=["arm4"])["arm4"]
        elsewhere.append(float(((mean - truth.states) ** 2).mean()))
    print(
        f"ACNMP experiment 4: 3->4 DOF test MSE {mse:.4f} rad^2 (kept step {result.summary['kept_step']}); "
        f"nearest demo {nearest:.4f}; conditioned on the training tasks instead {np.mean(elsewhere):.4f}"
    )
    assert mse < 0.75 * nearest
    assert mse < 0.9 * float(np.mean(elsewhere))
