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
