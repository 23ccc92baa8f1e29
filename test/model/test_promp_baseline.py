"""The joint ProMP baseline conditions on the source robot and transfers to the others; its noise and ridge are
chosen by leave-one-demonstration-out unless given."""

import numpy as np
import pytest

from corr_transfer.data import synthetic
from corr_transfer.model import promp_baseline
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


def test_leave_one_out_scores_equal_refits_without_each_demonstration(synthetic_robots, synthetic_demos):
    """Each fold of the closed-form leave-one-out is what fitting without that demonstration and conditioning
    through predict (the library's sequential conditioning) gives."""
    noises, ridges = (1e-3, 1e-1), (1e-6, 1e-2)
    demos, phases = synthetic_demos[:5], np.array([0.0, 0.4, 1.0])
    promp = JointProMP(synthetic_robots, grid_size=30, tuning_phases=phases).fit(demos)
    per_robot = [np.stack([d.trajectories[n].at_phases(promp.grid) for d in demos]) for n in synthetic_robots.names]
    scores = promp.leave_one_out(demos, per_robot, noises, ridges)
    names = synthetic_robots.names
    expected = np.zeros_like(scores)
    for r, ridge in enumerate(ridges):
        for k, noise in enumerate(noises):
            errors = []
            for i, left_out in enumerate(demos):
                rest = [d for j, d in enumerate(demos) if j != i]
                fold = JointProMP(synthetic_robots, observation_noise=noise, weight_ridge=ridge, grid_size=30).fit(rest)
                for source in names:
                    observed = {source: (phases, left_out.trajectories[source].at_phases(phases))}
                    targets = [n for n in names if n != source]
                    for target, (mean, _) in fold.predict(observed, promp.grid, robots=targets).items():
                        scale = promp.normalizers[names.index(target)].std
                        truth = left_out.trajectories[target].at_phases(promp.grid)
                        errors.append((((mean - truth) / scale) ** 2).mean())
            expected[r, k] = np.mean(errors)
    np.testing.assert_allclose(scores, expected, rtol=1e-5)
    assert not np.allclose(scores, scores[0, 0])  # the grid's settings differ: the comparison can fail


def test_weights_are_the_library_least_squares(synthetic_robots, synthetic_demos):
    from movement_primitives.promp import ProMP

    promp = JointProMP(synthetic_robots)
    per_robot = [np.stack([d.trajectories[n].at_phases(promp.grid) for d in synthetic_demos]) for n in promp.slices]
    normalizers, weights = promp._weights(per_robot)
    stacked = np.concatenate([nm.normalize(x) for nm, x in zip(normalizers, per_robot)], axis=2)
    expected = np.stack([ProMP(promp.n_dims, promp.n_weights).weights(promp.grid.copy(), y) for y in stacked])
    np.testing.assert_allclose(weights, expected, atol=1e-9)


def test_given_values_stay_fixed_and_none_is_chosen(synthetic_robots, synthetic_demos):
    fixed = JointProMP(synthetic_robots, observation_noise=1e-3, weight_ridge=1e-4).fit(synthetic_demos)
    assert (fixed.observation_noise, fixed.weight_ridge, fixed.loo_scores) == (1e-3, 1e-4, None)
    half = JointProMP(synthetic_robots, weight_ridge=1e-4).fit(synthetic_demos)
    assert half.weight_ridge == 1e-4 and half.loo_scores.shape == (1, len(promp_baseline.OBSERVATION_NOISES))
    assert half.observation_noise == promp_baseline.OBSERVATION_NOISES[int(np.argmin(half.loo_scores[0]))]
    tuned = JointProMP(synthetic_robots).fit(synthetic_demos)
    shape = (len(promp_baseline.WEIGHT_RIDGES), len(promp_baseline.OBSERVATION_NOISES))
    assert tuned.loo_scores.shape == shape
    r, k = np.unravel_index(np.argmin(tuned.loo_scores), shape)
    assert (tuned.weight_ridge, tuned.observation_noise) == (
        promp_baseline.WEIGHT_RIDGES[r],
        promp_baseline.OBSERVATION_NOISES[k],
    )
    with pytest.raises(ValueError, match="observation_noise must be a positive number"):
        JointProMP(synthetic_robots, observation_noise=0.0)


def test_predicting_at_some_phases_gives_those_rows_and_leaves_the_phases_alone(synthetic_robots, synthetic_demos):
    promp = JointProMP(synthetic_robots).fit(synthetic_demos[:4])
    src = synthetic_demos[5].trajectories["arm2"]
    observed = {"arm2": (src.phases[[0, 20, -1]], src.states[[0, 20, -1]])}
    grid = np.linspace(0.0, 1.0, 11)
    some = grid[[2, 5]].copy()
    full, part = promp.predict(observed, grid), promp.predict(observed, some)
    np.testing.assert_array_equal(some, grid[[2, 5]])
    for name, (mean, std) in part.items():
        np.testing.assert_allclose(mean, full[name][0][[2, 5]], atol=1e-12)
        np.testing.assert_allclose(std, full[name][1][[2, 5]], atol=1e-12)
