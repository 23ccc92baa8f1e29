"""The GP option (model/gp_regression.py): exact leave-one-out, worlds against ridge, storage, bad input."""

import numpy as np
import pytest

from corr_transfer.data.conditioning import nearest_indices
from corr_transfer.data.worlds import world
from corr_transfer.model import gp_regression
from corr_transfer.model.baselines import RidgeRegression
from corr_transfer.model.correspondence import ConditioningError
from corr_transfer.model.gp_regression import GaussianProcessTransfer, Hyperparameters, kernel_matrix, loo_residuals

PAPER_PHASES = np.array([0, 29, 59, 127]) / 127.0
# Worlds drawn for these tests alone: no setting of the GP (its grid, its calibration) was chosen on them.
FRESH_SEED = 20261224


def observe(demo, source, phases=PAPER_PHASES):
    traj = demo.trajectories[source]
    idx = nearest_indices(traj.phases, phases)
    return traj.phases[idx], traj.states[idx]


def gp_predict(x_train, y_train, x_new, hyper):
    """A GP fitted on (x_train, y_train) from scratch: its mean and variance at x_new (one row)."""
    k = kernel_matrix(x_train, x_train, hyper) + hyper.noise * np.eye(len(x_train))
    k_new = kernel_matrix(x_new, x_train, hyper)
    mean = k_new @ np.linalg.solve(k, y_train)
    var = kernel_matrix(x_new, x_new, hyper) + hyper.noise - k_new @ np.linalg.solve(k, k_new.T)
    return mean[0], float(var[0, 0])


def brute_loo(x, y, hyper):
    residuals, variances = [], []
    for i in range(len(x)):
        keep = np.arange(len(x)) != i
        mean, var = gp_predict(x[keep], y[keep], x[i : i + 1], hyper)
        residuals.append(y[i] - mean)
        variances.append(var)
    return np.array(residuals), np.array(variances)


@pytest.mark.parametrize("hyper", [Hyperparameters(0.3, 1.0, 1e-3), Hyperparameters(1.0, 1.0, 1e-6)])
def test_the_leave_one_out_shortcut_equals_refits_without_each_row(hyper):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(9, 4))
    y = np.tanh(x @ rng.normal(size=(4, 3))) + 0.01 * rng.normal(size=(9, 3))
    kernel = kernel_matrix(x, x, hyper)
    residuals, variances = loo_residuals(kernel, y, hyper.noise)
    expected_r, expected_v = brute_loo(x, y, hyper)
    np.testing.assert_allclose(residuals, expected_r, atol=1e-8)
    np.testing.assert_allclose(variances, expected_v, atol=1e-8, rtol=1e-8)


def test_fit_target_chooses_by_refits_and_scales_by_nested_refits(monkeypatch):
    """The setting chosen is the grid's least brute-force leave-one-out error; the std's scale per column is the
    likelihood's of each row predicted by the setting chosen (by brute-force leave-one-out) without it."""
    monkeypatch.setattr(gp_regression, "LINEAR_SHARES", (0.2, 1.0))
    monkeypatch.setattr(gp_regression, "LENGTH_SCALES", (0.7, 3.0))
    monkeypatch.setattr(gp_regression, "NOISES", (1e-6, 1e-3, 1e-1))
    kernels = [(a, ell) for a in (0.2, 1.0) for ell in ((0.7, 3.0) if a < 1 else (0.7,))]
    grid = [Hyperparameters(a, ell, nu) for a, ell in kernels for nu in (1e-6, 1e-3, 1e-1)]
    rng = np.random.default_rng(1)
    x = rng.normal(size=(8, 3))
    outputs = np.column_stack([np.sin(2 * x[:, 0]), x[:, 1] ** 2, x @ rng.normal(size=3)]) * [1.0, 3.0, 0.2]
    fit = gp_regression.fit_target(x, outputs)
    y = (outputs - outputs.mean(axis=0)) / outputs.std(axis=0)

    def score(rows, targets, h):
        return float((brute_loo(rows, targets, h)[0] ** 2).mean())

    scores = [score(x, y, h) for h in grid]
    assert fit.hyper == grid[int(np.argmin(scores))]
    assert fit.loo_mse == pytest.approx(min(scores), rel=1e-8)
    expected = np.zeros(y.shape[1])
    for i in range(len(x)):
        keep = np.arange(len(x)) != i
        inner = [score(x[keep], y[keep], h) for h in grid]
        chosen = grid[int(np.argmin(inner))]
        mean, var = gp_predict(x[keep], y[keep], x[i : i + 1], chosen)
        expected += (y[i] - mean) ** 2 / var / len(x)
    np.testing.assert_allclose(fit.variance_scale, expected, rtol=1e-7)


def test_the_std_spreads_over_the_settings_most_likely_by_brute_force_leave_one_out(monkeypatch):
    """fit_target keeps the SPREAD_SETTINGS settings with the best leave-one-out likelihood (one scale for
    all columns, a row's columns one draw), weighed by it; a new point's spread is their means' weighted
    squared distance from the chosen setting's, each mean that of a GP refitted with the setting."""
    monkeypatch.setattr(gp_regression, "LINEAR_SHARES", (0.2, 1.0))
    monkeypatch.setattr(gp_regression, "LENGTH_SCALES", (0.7, 3.0))
    monkeypatch.setattr(gp_regression, "NOISES", (1e-6, 1e-3, 1e-1))
    monkeypatch.setattr(gp_regression, "SPREAD_SETTINGS", 3)
    kernels = [(a, ell) for a in (0.2, 1.0) for ell in ((0.7, 3.0) if a < 1 else (0.7,))]
    grid = [Hyperparameters(a, ell, nu) for a, ell in kernels for nu in (1e-6, 1e-3, 1e-1)]
    rng = np.random.default_rng(2)
    x = rng.normal(size=(9, 3))
    outputs = np.column_stack([np.sin(2 * x[:, 0]), x[:, 1] ** 2]) + 0.05 * rng.normal(size=(9, 2))
    fit = gp_regression.fit_target(x, outputs)
    y = (outputs - outputs.mean(axis=0)) / outputs.std(axis=0)
    logs = []
    for h in grid:
        r, v = brute_loo(x, y, h)
        scale = float((r**2 / v[:, None]).sum() / y.size)
        logs.append(-0.5 * (np.log(2 * np.pi * scale * v).sum() + len(x)))
    top = np.argsort(logs)[::-1][:3]
    weights = np.exp(np.array(logs)[top] - max(logs))
    weights /= weights.sum()
    assert {h for _, h, _ in fit.likely} == {grid[i] for i in top}
    by_setting = {h: w for w, h, _ in fit.likely}
    for i, w in zip(top, weights):
        assert by_setting[grid[i]] == pytest.approx(w, rel=1e-6)
    new = rng.normal(size=(1, 3)) * 2.0
    chosen_mean = gp_predict(x, y, new, fit.hyper)[0]
    expected = sum(w * (gp_predict(x, y, new, grid[i])[0] - chosen_mean) ** 2 for i, w in zip(top, weights))
    k_rows = {h: kernel_matrix(new, x, h)[0] for _, h, _ in fit.likely}
    np.testing.assert_allclose(fit.spread(k_rows, chosen_mean), expected, rtol=1e-6, atol=1e-12)
    assert np.all(expected > 0)  # the settings disagree away from the rows: the check can fail


def held_out_mse(predictor, w):
    errors = []
    for demo in w.test:
        for source in w.robots.names:
            for target, traj in predictor.transfer(source, *observe(demo, source)).items():
                errors.append(((traj.mean - demo.trajectories[target].at_phases(traj.phases)) ** 2).mean())
    return float(np.mean(errors))


def test_on_a_linear_world_it_is_near_ridge():
    w = world("planar", FRESH_SEED, train=10, test=4)
    gp = GaussianProcessTransfer.from_demonstrations(w.train, w.robots)
    ridge = RidgeRegression(w.train, w.robots)
    assert held_out_mse(gp, w) < 2.0 * held_out_mse(ridge, w)


def test_on_a_nonlinear_world_it_beats_ridge():
    w = world("reaching", FRESH_SEED, train=10, test=4)
    gp = GaussianProcessTransfer.from_demonstrations(w.train, w.robots)
    ridge = RidgeRegression(w.train, w.robots)
    assert held_out_mse(gp, w) < 0.5 * held_out_mse(ridge, w)


@pytest.fixture(scope="module")
def small():
    w = world("reaching", 5, train=6, test=1)
    return w, GaussianProcessTransfer.from_demonstrations(w.train, w.robots, grid_size=32)


def test_round_trip_through_arrays_predicts_the_same(small):
    w, gp = small
    arrays = gp.to_arrays()
    stored = {f"gp.{kind}.{n}" for kind in ("trajectory", "grid_variance") for n in w.robots.names}
    assert set(arrays) == {"gp.grid", "gp.durations", *stored}
    again = GaussianProcessTransfer.from_arrays(w.robots, {k: v.copy() for k, v in arrays.items()})
    assert again.durations == gp.durations
    obs = {"base": observe(w.test[0], "base"), "arm2": observe(w.test[0], "arm2")}
    phases = np.linspace(0.0, 1.0, 17)
    expected, got = gp.predict(obs, phases), again.predict(obs, phases, weights={"base": 0.5, "arm2": 0.5})
    assert set(got) == set(w.robots.names)
    for name, (mean, std) in expected.items():
        np.testing.assert_array_equal(got[name][0], mean)
        np.testing.assert_array_equal(got[name][1], std)
        assert mean.shape == std.shape == (17, w.robots[name].state_size)
        # Never below what the grid misses of the recorded samples (it is not in the leave-one-out residuals).
        assert np.all(gp.grid_variance[name] > 0) and np.all(std >= np.sqrt(gp.grid_variance[name]) * (1 - 1e-12))
    # Arrays written without the grid variances read as a grid that misses nothing: the same means.
    plain = GaussianProcessTransfer.from_arrays(w.robots, {k: v for k, v in arrays.items() if "grid_variance" not in k})
    for name, (mean, _) in plain.predict(obs, phases).items():
        np.testing.assert_array_equal(mean, expected[name][0])
    with pytest.raises(ValueError, match="lack gp.trajectory.arm3"):
        GaussianProcessTransfer.from_arrays(w.robots, {k: v for k, v in arrays.items() if k != "gp.trajectory.arm3"})
    bad = dict(arrays, **{"gp.trajectory.arm3": arrays["gp.trajectory.arm3"][:, :, :2]})
    with pytest.raises(ValueError, match="robot 'arm3': need"):
        GaussianProcessTransfer.from_arrays(w.robots, bad)


def test_an_observed_robot_is_predicted_near_its_observations_and_a_turn_changes_nothing(small):
    w, gp = small
    phases, states = observe(w.test[0], "base")
    mean, _ = gp.predict({"base": (phases, states)}, phases, robots=["base"])["base"]
    assert np.abs(mean - states).max() < 0.1 * np.ptp(states, axis=0).max()
    turned = states.copy()
    turned[:, 2] += 2 * np.pi
    expected = gp.transfer("base", phases, states)
    for name, traj in gp.transfer("base", phases, turned).items():
        np.testing.assert_allclose(traj.mean, expected[name].mean, atol=1e-9)
        np.testing.assert_allclose(traj.times[-1], gp.durations[name])


@pytest.mark.parametrize(
    ("observations", "kwargs", "message"),
    [
        ({}, {}, "no observations"),
        ({"gripper": (np.zeros(2), np.zeros((2, 2)))}, {}, "unknown robot 'gripper'"),
        ({"arm2": (np.zeros(2), np.zeros((2, 3)))}, {}, r"robot 'arm2': need phases \(n,\) and states \(n, 2\)"),
        ({"arm2": (np.zeros(0), np.zeros((0, 2)))}, {}, "n >= 1"),
        ({"arm2": (np.array([0.0, np.nan]), np.zeros((2, 2)))}, {}, "NaN or infinite"),
        ({"arm2": (np.zeros(2), np.zeros((2, 2)))}, {"weights": {"base": 1.0}}, "weight for robot 'base'"),
        ({"arm2": (np.zeros(2), np.zeros((2, 2)))}, {"weights": {"arm2": -1.0}}, "not a non-negative"),
        ({"arm2": (np.zeros(2), np.zeros((2, 2)))}, {"robots": ["arm9"]}, "unknown robot 'arm9'"),
    ],
)
def test_bad_observations_raise_a_conditioning_error(small, observations, kwargs, message):
    _, gp = small
    cached = dict(gp._fits)
    with pytest.raises(ConditioningError, match=message):
        gp.predict(observations, np.linspace(0.0, 1.0, 5), **kwargs)
    assert gp._fits.keys() == cached.keys()


def test_bad_construction_is_refused(small):
    w, gp = small
    with pytest.raises(ValueError, match="at least two training demonstrations"):
        GaussianProcessTransfer.from_demonstrations(w.train[:1], w.robots)
    with pytest.raises(ValueError, match="run from 0 to 1"):
        GaussianProcessTransfer(w.robots, gp.trajectories, gp.durations, gp.grid * 0.5)
    with pytest.raises(ValueError, match="duration"):
        GaussianProcessTransfer(w.robots, gp.trajectories, dict(gp.durations, base=0.0), gp.grid)
