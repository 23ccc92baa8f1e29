"""The joint ProMP baseline conditions on the source robot and transfers to the others."""

import numpy as np

from corr_transfer.data import synthetic
from corr_transfer.model.promp_baseline import JointProMP


def test_conditioning_on_the_source_improves_the_other_robots(synthetic_robots, synthetic_demos):
    promp = JointProMP(synthetic_robots).fit(synthetic_demos)
    test = synthetic.demonstrate(synthetic.tasks(1, seed=42)[0])
    src = test.trajectories["arm2"]
    idx = np.linspace(0, len(src.phases) - 1, 5).astype(int)
    truth = test.trajectories["arm3"]
    prior = promp.predict({}, truth.phases, robots=["arm3"])["arm3"]
    post = promp.predict({"arm2": (src.phases[idx], src.states[idx])}, truth.phases, robots=["arm3", "arm2"])
    prior_err = ((prior[0] - truth.states) ** 2).mean()
    post_err = ((post["arm3"][0] - truth.states) ** 2).mean()
    assert post_err < 0.5 * prior_err
    # The observed robot passes near its observations, with a smaller spread there than the prior's.
    at_obs = promp.predict({"arm2": (src.phases[idx], src.states[idx])}, src.phases[idx], robots=["arm2"])["arm2"]
    np.testing.assert_allclose(at_obs[0], src.states[idx], atol=0.05)
    assert np.all(post["arm3"][1] <= prior[1] + 1e-9)


def test_mean_demonstration_ignores_observations_and_transfer_mse_scores_it(synthetic_robots, synthetic_demos):
    from corr_transfer.demo.transfers import MeanDemonstration, transfer_mse

    mean_demo = MeanDemonstration(synthetic_demos, synthetic_robots)
    grid = np.linspace(0.0, 1.0, 50)
    expected = np.mean([d.trajectories["arm3"].at_phases(grid) for d in synthetic_demos], axis=0)
    test = synthetic.demonstrate(synthetic.tasks(1, seed=42)[0])
    src = test.trajectories["arm2"]
    generated = mean_demo.transfer("arm2", src.phases[:3], src.states[:3], points=50)
    assert "arm2" not in generated
    np.testing.assert_allclose(generated["arm3"].mean, expected)
    np.testing.assert_allclose(generated["arm3"].times[-1], mean_demo.durations["arm3"])
    # Scored against the demonstrations, the mean beats nothing; the ProMP that conditions on them does.
    errors = transfer_mse(mean_demo, synthetic_demos, synthetic_robots)
    assert set(errors) == set(synthetic_robots.names) and all(e > 0 for e in errors.values())
    promp = transfer_mse(JointProMP(synthetic_robots).fit(synthetic_demos), synthetic_demos, synthetic_robots)
    assert all(promp[n] < 0.5 * errors[n] for n in errors)


def test_a_base_observed_a_full_turn_away_conditions_the_same(synthetic_robots, synthetic_demos):
    """As the correspondence model: a base's heading read a full turn off is put on the fitted turn."""
    promp = JointProMP(synthetic_robots).fit(synthetic_demos)
    src = synthetic.demonstrate(synthetic.tasks(1, seed=42)[0]).trajectories["base"]
    idx = np.linspace(0, len(src.phases) - 1, 5).astype(int)
    expected = promp.transfer("base", src.phases[idx], src.states[idx])
    shifted = src.states[idx].copy()
    shifted[:, 2] -= 2 * np.pi
    for name, got in promp.transfer("base", src.phases[idx], shifted).items():
        np.testing.assert_allclose(got.mean, expected[name].mean, atol=1e-9)
