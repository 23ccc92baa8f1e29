"""Fresh worlds (corr_transfer/data/worlds.py) and the simple baselines (corr_transfer/model/baselines.py)."""

import numpy as np
import pytest

from corr_transfer.data.conditioning import nearest_indices
from corr_transfer.data.worlds import WORLDS, world
from corr_transfer.model.baselines import MeanDemonstration, NearestDemonstration, RidgeRegression, fit_ridge

PAPER_PHASES = np.array([0, 29, 59, 127]) / 127.0


def observe(demo, source, phases=PAPER_PHASES):
    traj = demo.trajectories[source]
    idx = nearest_indices(traj.phases, phases)
    return traj.phases[idx], traj.states[idx]


def flat(w):
    return [(d.task, n, t.stamps, t.states) for d in w.train + w.test for n, t in d.trajectories.items()]


@pytest.mark.parametrize("name", WORLDS)
def test_world_is_reproducible_from_its_seed_and_differs_across_seeds(name):
    a, b, c = world(name, 3), world(name, 3), world(name, 4)
    robots, train, test = a
    assert len(train) == 10 and len(test) == 10 and len(robots) == 3
    for (ta, na, sa, xa), (tb, nb, sb, xb) in zip(flat(a), flat(b), strict=True):
        assert (ta, na) == (tb, nb)
        np.testing.assert_array_equal(sa, sb)
        np.testing.assert_array_equal(xa, xb)
    assert {d.task for d in a.train + a.test}.isdisjoint(d.task for d in c.train + c.test)
    assert not np.allclose(
        a.test[0].trajectories[robots.names[1]].states[-1], c.test[0].trajectories[robots.names[1]].states[-1]
    )
    # Robots recorded at different rates and for different durations, as real recordings are.
    demo = train[0]
    assert len({round((len(t.stamps) - 1) / t.duration) for t in demo.trajectories.values()}) == 3
    assert len({round(t.duration, 3) for t in demo.trajectories.values()}) == 3
    # The demonstrations do their task exactly: zero task-space error.
    for d in train[:3]:
        for n, t in d.trajectories.items():
            err = a.task_error(d.task, n, t.phases, t.states)
            assert err.path_cm < 1e-9 and err.end_cm < 1e-9


def test_world_counts_and_unknown_name():
    robots, train, test = world("reaching", 1, train=4, test=2)
    assert len(train) == 4 and len(test) == 2
    with pytest.raises(ValueError, match="unknown world"):
        world("nowhere", 1)


def test_ridge_transfers_the_planar_world_nearly_exactly():
    # The planar world's correspondence is near-linear: a ridge regression from 4 observations of one
    # robot lands the others within a fraction of a millimetre (measured, seed 3: arms 0.028 cm on
    # average, max 0.11; rover 0.17 cm on average, on the floor), where the mean demonstration misses
    # the arms by 2.8 cm.
    w = world("planar", 3)
    ridge, mean = RidgeRegression(w.train, w.robots), MeanDemonstration(w.train, w.robots)
    ends = {"ridge_arm": [], "ridge_rover": [], "mean_arm": []}
    for demo in w.test:
        for source in w.robots.names:
            obs = observe(demo, source)
            for target, traj in ridge.transfer(source, *obs).items():
                err = w.task_error(demo.task, target, traj.phases, traj.mean).end_cm
                ends["ridge_rover" if target == "rover" else "ridge_arm"].append(err)
            for target, traj in mean.transfer(source, *obs).items():
                if target != "rover":
                    ends["mean_arm"].append(w.task_error(demo.task, target, traj.phases, traj.mean).end_cm)
    assert np.mean(ends["ridge_arm"]) < 0.1 and np.max(ends["ridge_arm"]) < 0.4
    assert np.mean(ends["ridge_rover"]) < 0.5
    assert np.mean(ends["mean_arm"]) > 20 * np.mean(ends["ridge_arm"])


def test_ridge_chooses_its_penalty_by_leave_one_out():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(12, 5))
    linear = x @ rng.normal(size=(5, 3)) + 0.5
    exact = fit_ridge(x, linear)
    np.testing.assert_allclose((x - exact.x_mean) / exact.x_scale @ exact.weights + exact.y_mean, linear, atol=1e-4)
    noise = fit_ridge(x, rng.normal(size=(12, 3)))  # nothing to learn: shrunk to (nearly) the mean
    assert noise.penalty > 1e3 * exact.penalty
    assert np.abs(noise.weights).max() < 0.2


def test_mean_baseline_ignores_the_observations():
    w = world("reaching", 2, train=6, test=2)
    mean = MeanDemonstration(w.train, w.robots)
    a = mean.transfer("arm2", *observe(w.test[0], "arm2"))
    b = mean.transfer("arm2", *observe(w.test[1], "arm2"))
    grid = a["base"].phases
    for target in ("arm3", "base"):
        np.testing.assert_array_equal(a[target].mean, b[target].mean)
        truth = np.mean([d.trajectories[target].at_phases(grid) for d in w.train], axis=0)
        np.testing.assert_allclose(a[target].mean, truth)
    assert a["base"].times[-1] == pytest.approx(mean.durations["base"])
    # The nearest demonstration copies the training demonstration nearest what it observed.
    nearest = NearestDemonstration(w.train, w.robots)
    for demo in w.train[:2]:
        copied = nearest.transfer("arm2", *observe(demo, "arm2"))["arm3"].mean
        np.testing.assert_allclose(copied, demo.trajectories["arm3"].at_phases(grid))
