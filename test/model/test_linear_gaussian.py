"""The multi-robot linear-Gaussian head (corr_transfer/model/linear_gaussian.py): its conditioning against
brute-force Gaussian algebra, the ridge identity, joint against sequential conditioning, and calibration on a
world that is linear-Gaussian by construction."""

import numpy as np
import pytest

from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.data.worlds import world
from corr_transfer.model.baselines import RidgeRegression
from corr_transfer.model.linear_gaussian import NOISE_FLOOR, HeadError, LinearGaussianHead
from corr_transfer.robots import robot_set_from_dict

ROBOTS = robot_set_from_dict(
    {
        "robots": [
            {
                "name": "a",
                "kind": "manipulator",
                "joints": ["a1", "a2"],
                "state_topic": "/a/js",
                "command_topic": "/a/c",
            },
            {"name": "b", "kind": "manipulator", "joints": ["b1"], "state_topic": "/b/js", "command_topic": "/b/c"},
            {
                "name": "c",
                "kind": "manipulator",
                "joints": ["c1", "c2"],
                "state_topic": "/c/js",
                "command_topic": "/c/c",
            },
        ]
    }
)
GRID = 16


def linear_world(count: int, seed: int, noise: float = 0.05, grid: int = GRID) -> list[Demonstration]:
    """Every robot's every dimension at every phase a fixed linear function of a 2-d task z ~ N(0, I),
    plus independent noise: a linear-Gaussian world, recorded on the head's own grid."""
    maps = np.random.default_rng(12345)  # the world's fixed maps; the tasks come from `seed`
    phases = np.linspace(0.0, 1.0, grid)
    shapes = {r.name: maps.normal(size=(grid, r.state_size, 2)) * 0.3 for r in ROBOTS}
    offsets = {r.name: np.sin(np.outer(phases, np.arange(1, r.state_size + 1))) for r in ROBOTS}
    rng = np.random.default_rng(seed)
    demos = []
    for i in range(count):
        z = rng.normal(size=2)
        trajectories = {
            n: RobotTrajectory.uniform(offsets[n] + shapes[n] @ z + noise * rng.normal(size=offsets[n].shape), 2.0)
            for n in ROBOTS.names
        }
        demos.append(Demonstration(f"lin-{seed}-{i}", trajectories))
    return demos


def dense_prior(head: LinearGaussianHead):
    mu, factor = head._prior_factor()
    return mu, factor @ factor.T


def dense_rows(head: LinearGaussianHead, robot: str, phases: np.ndarray) -> np.ndarray:
    """(n * D, P) the linear map from the weights to `robot`'s scaled states at `phases`."""
    mu, _ = head._prior_factor()
    eye = np.eye(len(mu))
    _, rows = head._read(mu, eye, robot, phases)  # with F = I the factor rows are the map itself
    return rows.reshape(-1, len(mu))


def head_noise(head: LinearGaussianHead, robot: str, phases: np.ndarray, precision: float = 1.0) -> np.ndarray:
    mu, factor = head._prior_factor()
    _, rows = head._read(mu, factor, robot, phases)
    prior_var = np.einsum("ndk,ndk->nd", rows, rows)
    return ((head.residual[robot][None, :] + head.kappa * prior_var + NOISE_FLOOR) / precision).reshape(-1)


def condition_dense(mean, cov, h, noise, y):
    """One Kalman update of N(mean, cov) by y = h w + e, e ~ N(0, diag(noise))."""
    gain = cov @ h.T @ np.linalg.inv(h @ cov @ h.T + np.diag(noise))
    return mean + gain @ (y - h @ mean), cov - gain @ h @ cov


@pytest.mark.parametrize("basis,alpha", [("hat", 0.3), ("bumps", 0.6), ("bumps", 0.0)])
def test_low_rank_conditioning_equals_brute_force_gaussian_conditioning(basis, alpha):
    demos = linear_world(8, seed=1)
    head = LinearGaussianHead.fit(demos, ROBOTS, basis=basis, alpha=alpha, kappa=0.05, grid_size=GRID)
    phases = np.array([0.1, 0.45, 0.8])
    states = demos[0].trajectories["a"].at_phases(phases)
    got = head.predict({"a": (phases, states)}, np.linspace(0, 1, 7), robots=["b", "c"])
    mu, cov = dense_prior(head)
    h = dense_rows(head, "a", phases)
    y = (states / head.scales["a"]).reshape(-1)
    post_mean, post_cov = condition_dense(mu, cov, h, head_noise(head, "a", phases), y)
    for target in ("b", "c"):
        ht = dense_rows(head, target, np.linspace(0, 1, 7))
        size = ROBOTS[target].state_size
        mean = (ht @ post_mean).reshape(-1, size) * head.scales[target]
        var = np.diag(ht @ post_cov @ ht.T).reshape(-1, size) + head.residual[target]
        std = np.sqrt(var) * head.scales[target] * head.std_scale.get(target, 1.0)
        np.testing.assert_allclose(got[target][0], mean, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(got[target][1], std, rtol=1e-6, atol=1e-9)


def test_joint_conditioning_on_two_sources_equals_sequential_conditioning():
    demos = linear_world(8, seed=2)
    head = LinearGaussianHead.fit(demos, ROBOTS, basis="bumps", alpha=0.3, kappa=0.1, grid_size=GRID)
    pa, pb = np.array([0.0, 0.5]), np.array([0.3, 0.9, 1.0])
    obs = {"a": (pa, demos[1].trajectories["a"].at_phases(pa)), "b": (pb, demos[1].trajectories["b"].at_phases(pb))}
    grid = np.linspace(0, 1, 9)
    joint = head.predict(obs, grid, robots=["c"])["c"]
    mean, cov = dense_prior(head)
    for name, (phases, states) in obs.items():  # one robot after the other, each with the noise it has jointly
        h = dense_rows(head, name, phases)
        mean, cov = condition_dense(mean, cov, h, head_noise(head, name, phases), (states / head.scales[name]).ravel())
    ht = dense_rows(head, "c", grid)
    np.testing.assert_allclose(joint[0], (ht @ mean).reshape(-1, 2) * head.scales["c"], rtol=1e-7, atol=1e-9)
    # Blend weights by observation counts are the default: the same conditioning.
    counted = head.predict(obs, grid, weights={"a": 2.0, "b": 3.0}, robots=["c"])["c"]
    np.testing.assert_allclose(counted[0], joint[0], rtol=1e-10)
    # Weights act as precisions: all weight on a leaves b's observations (nearly) unused.
    only_a = head.predict({"a": obs["a"]}, grid, robots=["c"])["c"]
    nearly = head.predict(obs, grid, weights={"a": 1.0, "b": 1e-9}, robots=["c"])["c"]
    np.testing.assert_allclose(nearly[0], only_a[0], atol=1e-6)


def test_with_no_shrinkage_or_residual_and_the_hat_basis_it_is_the_standardised_ridge_regression():
    demos = linear_world(9, seed=3)
    kappa = 0.02
    head = LinearGaussianHead.fit(demos, ROBOTS, basis="hat", alpha=0.0, kappa=kappa, grid_size=GRID)
    assert all(np.all(r == 0) for r in head.residual.values())
    grid = np.linspace(0.0, 1.0, GRID)
    seen = grid[[0, 5, 11]]  # on the grid: the hat basis reads the demonstrations exactly there
    x = np.stack([d.trajectories["a"].at_phases(seen).ravel() for d in demos])
    y = np.stack([d.trajectories["c"].at_phases(grid).ravel() for d in demos])
    x_mean, x_scale, y_mean = x.mean(axis=0), x.std(axis=0), y.mean(axis=0)
    xs = (x - x_mean) / x_scale
    lam = kappa * len(demos)
    beta = np.linalg.solve(xs.T @ xs + lam * np.eye(xs.shape[1]), xs.T @ (y - y_mean))
    test = linear_world(3, seed=33)
    for demo in test:
        obs = demo.trajectories["a"].at_phases(seen)
        ridge = ((obs.ravel() - x_mean) / x_scale) @ beta + y_mean
        got = head.predict({"a": (seen, obs)}, grid, robots=["c"])["c"][0]
        np.testing.assert_allclose(got.ravel(), ridge, rtol=1e-8, atol=1e-10)


def test_on_a_linear_gaussian_world_it_matches_the_analytic_posterior_and_its_two_sigma_band_holds_95_percent():
    noise = 0.05
    train, test = linear_world(150, seed=4, noise=noise), linear_world(150, seed=5, noise=noise)
    head = LinearGaussianHead.fit(train, ROBOTS, basis="hat", alpha=0.0, grid_size=GRID)
    grid = np.linspace(0.0, 1.0, GRID)
    seen = grid[[0, 7, 15]]
    # The analytic posterior of the true model: y = offset + A z + e, z ~ N(0, I), e ~ N(0, noise^2).
    maps = np.random.default_rng(12345)
    shapes = {r.name: maps.normal(size=(GRID, r.state_size, 2)) * 0.3 for r in ROBOTS}
    offsets = {r.name: np.sin(np.outer(grid, np.arange(1, r.state_size + 1))) for r in ROBOTS}
    a_obs = shapes["b"][[0, 7, 15]].reshape(-1, 2)
    a_t = shapes["c"].reshape(-1, 2)
    s_oo = a_obs @ a_obs.T + noise**2 * np.eye(len(a_obs))
    inside, gaps = [], []
    for demo in test:
        obs = demo.trajectories["b"].at_phases(seen)
        mean, std = head.predict({"b": (seen, obs)}, grid, robots=["c"])["c"]
        analytic = offsets["c"].ravel() + a_t @ a_obs.T @ np.linalg.solve(
            s_oo, obs.ravel() - offsets["b"][[0, 7, 15]].ravel()
        )
        analytic_std = np.sqrt(np.diag(a_t @ a_t.T - a_t @ a_obs.T @ np.linalg.solve(s_oo, a_obs @ a_t.T)) + noise**2)
        gaps.append(np.abs(mean.ravel() - analytic) / analytic_std)
        inside.append(np.abs(mean - demo.trajectories["c"].at_phases(grid)) <= 2 * std)
    assert np.mean(np.concatenate(gaps)) < 0.15  # within a small share of the analytic predictive std
    coverage = float(np.mean(np.concatenate([i.ravel() for i in inside])))
    assert 0.935 <= coverage <= 0.965, coverage


def test_on_fresh_worlds_it_is_at_ridge_level_or_better_and_bad_input_is_refused():
    w = world("planar", 90210)
    head = LinearGaussianHead.fit(w.train, w.robots)
    ridge = RidgeRegression(w.train, w.robots)
    phases = np.array([0, 29, 59, 127]) / 127.0
    grid = np.linspace(0, 1, 50)
    errors = {"head": [], "ridge": []}
    for demo in w.test[:5]:
        obs = {"rover": (phases, demo.trajectories["rover"].at_phases(phases))}
        for name, model in (("head", head), ("ridge", ridge)):
            for target in ("arm_a", "arm_b"):
                mean = model.predict(obs, grid, robots=[target])[target][0]
                errors[name].append(np.mean((mean - demo.trajectories[target].at_phases(grid)) ** 2))
    assert np.mean(errors["head"]) < 1.5 * np.mean(errors["ridge"])
    assert head.selection["chosen"]["basis"] in ("hat", "bumps")
    with pytest.raises(HeadError, match="unknown robot 'nobody'"):
        head.predict({"nobody": (phases, np.zeros((4, 3)))}, grid)
    with pytest.raises(HeadError, match=r"need phases \(n,\) and states \(n, 3\)"):
        head.predict({"rover": (phases, np.zeros((4, 2)))}, grid)
    with pytest.raises(HeadError, match="NaN"):
        head.predict({"rover": (phases, np.full((4, 3), np.nan))}, grid)
    with pytest.raises(HeadError, match="at least 2"):
        LinearGaussianHead.fit(w.train[:1], w.robots)


def test_round_trip_through_arrays_predicts_the_same():
    demos = linear_world(6, seed=7)
    head = LinearGaussianHead.fit(demos, ROBOTS, grid_size=GRID)
    again = LinearGaussianHead.from_arrays(ROBOTS, head.to_arrays(), head.settings_dict())
    phases = np.array([0.2, 0.6])
    obs = {"b": (phases, demos[0].trajectories["b"].at_phases(phases))}
    for (m1, s1), (m2, s2) in zip(
        head.predict(obs, np.linspace(0, 1, 5)).values(), again.predict(obs, np.linspace(0, 1, 5)).values()
    ):
        np.testing.assert_array_equal(m1, m2)
        np.testing.assert_array_equal(s1, s2)
