"""How much a source robot's conditioning observations say about the task: a linear probe.

A model may transfer badly from one source because that robot's observations at the conditioning
phases do not tell the tasks apart, or because it does not use what they tell. A ridge regression
from the observed states to the task's parameters (a cup's place), fitted on the training
demonstrations, separates the two: where it places the test tasks well, the information is there.
How strongly the observations change with each of the task's parameters (observation_slopes) tells
which of them a source shows only faintly.
"""

from __future__ import annotations

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.demo.transfers import PAPER_OBSERVATIONS, observe

# On standardised features; the probe's verdict did not depend on it over 1e-3 to 1 (CHANGELOG.md).
PROBE_RIDGE = 0.1


def observed_features(demos: list[Demonstration], source: str, phases: np.ndarray = PAPER_OBSERVATIONS) -> np.ndarray:
    """(N, O * D): each demonstration's source states at the observation phases, flattened."""
    return np.stack([observe(demo, source, phases)[1].ravel() for demo in demos])


def linear_probe(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, ridge: float = PROBE_RIDGE
) -> np.ndarray:
    """The test rows' y predicted by a ridge regression y ~ x fitted on the training rows.

    Features are standardised and targets centred by the training rows (so the ridge shrinks the
    slopes, not the mean); a feature that never varies there (a robot's start pose) is left at zero
    instead of being divided by nothing.
    """
    mean, std = train_x.mean(axis=0), train_x.std(axis=0)
    std = np.where(std > 1e-12, std, 1.0)
    x, y_mean = (train_x - mean) / std, train_y.mean(axis=0)
    weights = np.linalg.solve(x.T @ x + ridge * np.eye(x.shape[1]), x.T @ (train_y - y_mean))
    return (test_x - mean) / std @ weights + y_mean


def linear_probe_errors(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray, ridge: float = PROBE_RIDGE
) -> np.ndarray:
    """Euclidean error per test row of linear_probe."""
    return np.linalg.norm(linear_probe(train_x, train_y, test_x, ridge) - test_y, axis=1)


def observation_slopes(features: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(P,) how far the observed features move per unit of each task parameter.

    The norm of each parameter's slope in the least-squares fit features ~ params + constant (rows:
    demonstrations). The features keep the robot's own units (metres and radians for a base), so
    compare the slopes of one robot with each other, not across robots.
    """
    design = np.column_stack([params, np.ones(len(params))])
    slopes = np.linalg.lstsq(design, features, rcond=None)[0][:-1]
    return np.linalg.norm(slopes, axis=1)
