"""A stacked closed-form predictor: the linear-Gaussian head's and the GP's predictions mixed by one weight.

Both closed forms predict every robot's mean and std from observations of any of them. Where the
correspondence is near linear they score alike and miss in partly different ways, so their average is
about as good as the better or better; where it is nonlinear the GP is far better and the head only
adds its bias. So the mix predicts, per robot,

    mean = w m_head + (1 - w) m_gp
    std  = sqrt(w s_head^2 + (1 - w) s_gp^2 + w (1 - w) (m_head - m_gp)^2)

(the mean and std of the two-component mixture with weights w, 1 - w). w is chosen on the training
demonstrations by leave-one-demonstration-out: for each demonstration, a head and a GP fitted on the
others (each choosing its own settings by its own leave-one-out) transfer it as the search's folds score
a model (evaluation.held_out_scores: every robot the source in turn, observed at evenly spaced phases,
every other robot the target, squared error in units of each dimension's spread over the training part).
Both parts' held-out predictions are kept, so every w on a grid is scored by combining them, with no
refit; the scores of w = 1 (the head alone) and w = 0 (the GP alone) are those the search would give the
head and the GP on leave-one-out folds.

The weight is not the grid's lowest score: leave-one-out over ten demonstrations is noisy (on the
development worlds it scored the head 2x better than the GP on worlds where the GP was the better on
test tasks), so when the two parts score within MARGIN of each other it cannot tell them apart, nor a
weight between them. The mix is then even (w = 1/2), whose squared error is at most the mean of the
parts' (it is convex in the mean), so at most MARGIN / 2 above the better part's, and below it where
their errors differ. Otherwise the part that scored lower predicts alone: the other is a clearly worse
model, and a share of it costs more than its score shows (on a development world a tenth of a head that
scored 4x the GP's made the GP's test error 1.5x). The grid's lowest score is recorded beside.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.correspondence import generate_trajectories
from corr_transfer.model.evaluation import held_out_scores, state_scales
from corr_transfer.model.gp_regression import GaussianProcessTransfer
from corr_transfer.model.linear_gaussian import GRID_SIZE, LinearGaussianHead
from corr_transfer.robots import RobotSet

Observations = tuple[np.ndarray, np.ndarray]
Prediction = dict[str, tuple[np.ndarray, np.ndarray]]
HEAD_PREFIX = "mix.head."
GP_PREFIX = "mix."  # before the GP's own "gp.": its arrays are stored as "mix.gp.*"
WEIGHT_POINTS = 11  # w on 0, 0.1, ..., 1: the recorded leave-one-out curve
# Scores within this share of each other are taken as equal (module docstring): the search's RICHER_MARGIN
# (fixed a priori), for the same reason.
MARGIN = 0.2
# Observations per source in the leave-one-out: TrainConfig.eval_observations' default, as the folds score.
LOO_OBSERVATIONS = 5


def mixture(head: Prediction, gp: Prediction, weight: float) -> Prediction:
    """Per robot, the mean and std of the mixture `weight` * head + (1 - `weight`) * GP of two predictions."""
    out = {}
    for name, (mh, sh) in head.items():
        mg, sg = gp[name]
        mean = weight * mh + (1.0 - weight) * mg
        variance = weight * sh**2 + (1.0 - weight) * sg**2 + weight * (1.0 - weight) * (mh - mg) ** 2
        out[name] = (mean, np.sqrt(variance))
    return out


def weight_grid(points: int = WEIGHT_POINTS) -> list[float]:
    """`points` weights evenly from 0 (the GP alone) to 1 (the head alone), rounded so 0.1 reads as 0.1, and
    always 0, 1/2 and 1 (the weights the mix chooses between)."""
    if points < 2:
        raise ValueError(f"the weight grid needs at least 2 points (0 and 1), got {points}")
    return sorted({round(float(w), 10) for w in np.linspace(0.0, 1.0, points)} | {0.0, 0.5, 1.0})


def choose_weight(head_score: float, gp_score: float, margin: float = MARGIN) -> float:
    """1/2 when the head's and the GP's leave-one-out scores are within `margin` of each other (equal ones
    too), else 1 (the head alone) or 0 (the GP alone), whichever scored lower (module docstring)."""
    low, high = sorted((head_score, gp_score))
    if high <= low * (1.0 + margin):
        return 0.5
    return 1.0 if head_score < gp_score else 0.0


class _BothParts:
    """held_out_scores' model for a head and a GP fitted on the same part: predicts their mixture at
    `weight`, each part's prediction of a condition made once and kept for every other weight."""

    def __init__(self, head: LinearGaussianHead, gp: GaussianProcessTransfer) -> None:
        self.robots = head.robots
        self.head, self.gp = head, gp
        self.weight = 1.0
        self._kept: dict[tuple, tuple[Prediction, Prediction]] = {}

    def _parts(
        self, condition: Mapping[str, Observations], phases: np.ndarray, robots: Sequence[str]
    ) -> tuple[Prediction, Prediction]:
        key = (
            tuple((n, np.asarray(p).tobytes(), np.asarray(s).tobytes()) for n, (p, s) in sorted(condition.items())),
            np.asarray(phases).tobytes(),
            tuple(robots),
        )
        if key not in self._kept:
            self._kept[key] = (
                self.head.predict(condition, phases, robots=robots),
                self.gp.predict(condition, phases, robots=robots),
            )
        return self._kept[key]

    def predict_many(
        self,
        conditions: Sequence[Mapping[str, Observations]],
        phases: np.ndarray,
        weights: Sequence[Mapping[str, float]] | None = None,
        robots: Sequence[str] | None = None,
    ) -> list[Prediction]:
        names = list(robots) if robots is not None else self.robots.names
        return [mixture(*self._parts(c, phases, names), self.weight) for c in conditions]


def loo_scores(
    demos: Sequence[Demonstration],
    robots: RobotSet,
    grid_size: int = GRID_SIZE,
    weights: Sequence[float] | None = None,
    observations: int = LOO_OBSERVATIONS,
) -> dict[float, float]:
    """Per weight, the leave-one-demonstration-out transfer error of the mix (module docstring)."""
    demos = list(demos)
    if len(demos) < 3:
        raise ValueError(f"leave-one-out over the mix needs at least 3 demonstrations, got {len(demos)}")
    weights = list(weights) if weights is not None else weight_grid()
    grid = np.linspace(0.0, 1.0, grid_size)
    errors: dict[float, list[float]] = {w: [] for w in weights}
    for i, demo in enumerate(demos):
        part = demos[:i] + demos[i + 1 :]
        both = _BothParts(
            LinearGaussianHead.fit(part, robots, grid_size=grid_size),
            GaussianProcessTransfer.from_demonstrations(part, robots, grid_size=grid_size),
        )
        scales = state_scales(part, robots.names, grid)
        for w in weights:
            both.weight = w
            errors[w].append(held_out_scores(both, [demo], scales, observations, grid).error)  # type: ignore[arg-type]
    return {w: float(np.mean(e)) for w, e in errors.items()}


class MixedHead:
    """A fitted linear-Gaussian head and GP, and the weight their predictions are mixed by (module docstring).
    Build it with MixedHead.fit."""

    def __init__(
        self,
        head: LinearGaussianHead,
        gp: GaussianProcessTransfer,
        weight: float,
        selection: Mapping[str, Any] | None = None,
    ) -> None:
        if not (np.isfinite(weight) and 0.0 <= weight <= 1.0):
            raise ValueError(f"the mix's weight must be in [0, 1], got {weight}")
        if head.robots.names != gp.robots.names:
            raise ValueError(
                f"the head's robots ({', '.join(head.robots.names)}) are not the GP's ({', '.join(gp.robots.names)})"
            )
        self.head, self.gp, self.weight = head, gp, float(weight)
        self.robots = head.robots
        self.durations = head.durations
        self.grid_size = head.grid_size
        self.selection = dict(selection or {})

    @classmethod
    def fit(
        cls,
        demos: Sequence[Demonstration],
        robots: RobotSet,
        grid_size: int = GRID_SIZE,
        points: int = WEIGHT_POINTS,
    ) -> MixedHead:
        """Fit the head and the GP on `demos`, the weight chosen from `points` on [0, 1] by leave-one-out."""
        demos = list(demos)
        head = LinearGaussianHead.fit(demos, robots, grid_size=grid_size)
        gp = GaussianProcessTransfer.from_demonstrations(demos, robots, grid_size=grid_size)
        if len(demos) < 3:  # every part of a leave-one-out would hold one demonstration: nothing to fit on
            return cls(head, gp, 1.0, {"by": "too few demonstrations to choose by leave-one-out: the head alone"})
        scores = loo_scores(demos, robots, grid_size, weight_grid(points))
        weight = choose_weight(scores[1.0], scores[0.0])
        lowest = min(scores, key=lambda w: (scores[w], -w))
        selection = {
            "by": f"leave-one-demonstration-out over {len(demos)} demonstrations, each robot the source in turn "
            f"at {LOO_OBSERVATIONS} evenly spaced phases (the search's fold score): an even mix when the head's "
            f"and the GP's scores are within {MARGIN:.0%} of each other, else the lower alone",
            "loo": {f"{w:g}": s for w, s in scores.items()},
            "loo_error": scores[weight],
            "head_loo": scores[1.0],
            "gp_loo": scores[0.0],
            "lowest": {"weight": lowest, "loo_error": scores[lowest]},
        }
        return cls(head, gp, weight, selection)

    def predict(
        self,
        observations: Mapping[str, Observations],
        phases: np.ndarray,
        weights: Mapping[str, float] | None = None,
        robots: Sequence[str] | None = None,
    ) -> Prediction:
        """Every (named) robot's mixture mean and std (T, D) at `phases`, in its units. At w = 1 or 0 the one
        part that counts predicts alone (the other is not asked): exactly the head's or the GP's prediction."""
        if self.weight == 1.0:
            return dict(self.head.predict(observations, phases, weights, robots))
        gp = self.gp.predict(observations, phases, weights, robots)
        if self.weight == 0.0:
            return gp
        return mixture(self.head.predict(observations, phases, weights, robots), gp, self.weight)

    def transfer(
        self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100
    ) -> dict[str, GeneratedTrajectory]:
        """Trajectories of every robot but `source`, from observations of `source` alone."""
        return generate_trajectories(self, source, phases, states, points)

    # -- storage ----------------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Both parts' arrays, the head's under "mix.head.", the GP's under "mix.gp."."""
        arrays = dict(self.head.to_arrays(prefix=HEAD_PREFIX))
        arrays.update({GP_PREFIX + k: v for k, v in self.gp.to_arrays().items()})
        return arrays

    def settings_dict(self) -> dict:
        """The JSON-able record beside the arrays: the weight, how it was chosen, the head's settings."""
        return {"weight": self.weight, "selection": self.selection, "head": self.head.settings_dict()}

    @classmethod
    def from_arrays(cls, robots: RobotSet, arrays: Mapping[str, np.ndarray], settings: Mapping) -> MixedHead:
        """to_arrays and settings_dict's inverse, for `robots` (the robot set it was fitted on)."""
        if "weight" not in settings or "head" not in settings:
            raise ValueError("the mix's record lacks its weight or its head's settings")
        head = LinearGaussianHead.from_arrays(robots, arrays, settings["head"], prefix=HEAD_PREFIX)
        gp_arrays = {k[len(GP_PREFIX) :]: v for k, v in arrays.items() if k.startswith(GP_PREFIX + "gp.")}
        gp = GaussianProcessTransfer.from_arrays(robots, gp_arrays)
        return cls(head, gp, float(settings["weight"]), settings.get("selection"))
