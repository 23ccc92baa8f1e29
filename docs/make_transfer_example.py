"""Regenerate docs/transfer_example.png (the README's picture): train on ACNMP experiment 4's 12 training
tasks with `--recipe auto` (settings chosen by cross-validation over those tasks alone), then transfer
the test task 3-DOF -> 4-DOF on its 11 original observation points, measured once.

    .venv/bin/python docs/make_transfer_example.py
"""

import torch

from corr_transfer.data import external
from corr_transfer.demo.external_data import external_transfer
from corr_transfer.model.search import search_and_train
from corr_transfer.plots import plot_transfer

data = external.load()
torch.set_num_threads(1)
result = search_and_train(data.train, data.robots, progress=True)
mean, std = external_transfer(result.model, data)
truth, src = data.test.trajectories["arm4"], data.test.trajectories["arm3"]
obs = external.TEST_OBSERVATION_STEPS
mse = float(((mean - truth.states) ** 2).mean())
plot_transfer(
    truth.phases,
    truth.states,
    mean,
    std,
    list(data.robots["arm4"].joints),
    "docs/transfer_example.png",
    f"3-DOF arm observed at 11 points -> 4-DOF arm generated (unseen task), MSE {mse:.4f} rad^2",
    observed=(src.phases[obs], src.states[obs], list(data.robots["arm3"].joints)),
    source_label="3-DOF",
)
print(f"test MSE {mse:.4f} rad^2; {result.summary['selection']}")
