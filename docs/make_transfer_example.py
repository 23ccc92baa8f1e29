"""Regenerate docs/transfer_example.png (the README's picture): train on ACNMP experiment 4's 12 training
tasks with `--recipe auto` (settings and predictor chosen by cross-validation over those tasks alone), then
transfer the test task 3-DOF -> 4-DOF on its 11 original observation points, measured once, beside the
simple predictors on the same transfer: the mean training demonstration, ridge regression and the
linear-Gaussian head (fitted on the same 12 tasks).

    .venv/bin/python docs/make_transfer_example.py
"""

import torch

from corr_transfer.data import external
from corr_transfer.demo.external_data import external_transfer
from corr_transfer.model.baselines import MeanDemonstration, RidgeRegression
from corr_transfer.model.linear_gaussian import LinearGaussianHead
from corr_transfer.model.search import search_and_train
from corr_transfer.plots import plot_transfer


def main() -> None:
    # In main(): the search's fold workers are spawned processes, which import this file.
    data = external.load()
    torch.set_num_threads(1)
    result = search_and_train(data.train, data.robots, progress=True)
    truth, src = data.test.trajectories["arm4"], data.test.trajectories["arm3"]

    def mse(predictor) -> float:
        mean, _ = external_transfer(predictor, data)
        return float(((mean - truth.states) ** 2).mean())

    mean, std = external_transfer(result.model, data)
    chosen = result.summary["search"]["choice"]["chosen"]
    baselines = {
        "mean demo": MeanDemonstration(data.train, data.robots),
        "ridge": RidgeRegression(data.train, data.robots),
        "head": LinearGaussianHead.fit(data.train, data.robots),
    }
    errors = ", ".join(f"{name} {mse(p):.4f}" for name, p in baselines.items())
    obs = external.TEST_OBSERVATION_STEPS
    plot_transfer(
        truth.phases,
        truth.states,
        mean,
        std,
        list(data.robots["arm4"].joints),
        "docs/transfer_example.png",
        f"3-DOF arm observed at 11 points -> 4-DOF arm generated (unseen task; recorded in CoppeliaSim)\n"
        f"auto ({chosen}) MSE {mse(result.model):.4f} rad^2; same task: {errors}",
        observed=(src.phases[obs], src.states[obs], list(data.robots["arm3"].joints)),
        source_label="3-DOF",
    )
    print(f"test MSE {mse(result.model):.4f} rad^2 ({chosen}); {errors}; {result.summary['selection']}")


if __name__ == "__main__":
    main()
