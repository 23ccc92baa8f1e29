"""Per-robot, per-dimension normalisation learned from the training data.

Joint angles in radians and base positions in metres differ in scale; the network
sees zero-mean, unit-variance states so that no robot dominates the loss.

Three kinds (TrainConfig.normalization):

- "state": each dimension's mean and std over all samples of all demonstrations.
- "task": each dimension's deviation from the demonstrations' mean trajectory at the
  same phase, scaled by how much the demonstrations differ from one another. What
  tells the tasks apart is then what the network sees at unit scale. With "state" a
  joint that sweeps a wide arc in every task but differs by a few centimetres of reach
  between tasks carries that difference at a few percent of its scale, and the
  network, like any regression under a loss on the whole state, learns it last: in
  experiment B the grasping arms' shoulder and elbow (the cup's distance) were left at
  the mean while the base yaw (its bearing) was learned.
- "centred": the same deviation from the mean trajectory, scaled by the dimension's
  std over all samples as in "state". The shared motion is then exact for free, and
  each dimension's differences between tasks keep the share of the loss their size
  gives them. In experiment A the arm's base and wrist joints sweep 0.47 rad (std) in
  every task and differ by 0.015 rad between tasks: with "state" the paper's decoder
  missed that sweep by 0.018 rad (RMS) on the training tasks, more than the tasks
  differ; with "task" every dimension's differences were scaled to unit size (the
  base's position along its route 20-fold), and the network fitted the six training
  tasks' small differences in them better than it transferred to new ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, cast, get_args

import numpy as np

# A dimension whose std over all states is under this (1 mrad, 1 mm) is taken as constant and
# keeps unit scale: what varies it is simulator or IK noise, and scaled to unit variance that noise
# reaches the encoders as loud as any real difference between tasks (measured: the xArm's joint 4
# moves by 7e-5 rad in every B and C demonstration, std 1e-5 to 1e-4).
CONSTANT_STD = 1e-3
# "task": a dimension whose demonstrations hardly differ is scaled by at least this share of
# its overall std, so that simulator noise in it is not blown up to the scale of real differences.
TASK_SPREAD_FLOOR = 0.05
Normalization = Literal["state", "task", "centred"]
NORMALIZATIONS: tuple[str, ...] = get_args(Normalization)


def constant_dimensions(samples: np.ndarray) -> np.ndarray:
    """(D,) True where states of shape (..., D) vary by less than CONSTANT_STD: such a dimension
    keeps unit scale in either kind, so its jitter reaches the network as the few micro-units it is."""
    x = np.asarray(samples, dtype=np.float64)
    return x.reshape(-1, x.shape[-1]).std(axis=0) < CONSTANT_STD


@dataclass
class Normalizer:
    mean: np.ndarray  # (D,), or (G, D): a mean trajectory on G evenly spaced phases over [0, 1]
    std: np.ndarray  # (D,)
    # (D,) the demonstrations' own std where a dimension is taken as constant (constant_dimensions),
    # NaN where it is learned; None: none is. A constant dimension is generated as its mean with
    # this std: the network's output there is its residual (measured: the xArm's joint 4, which
    # moves by 7e-5 rad, came out moving 3-8 mrad), not anything the demonstrations show.
    constant_std: np.ndarray | None = None
    # The predicted std's factor, chosen on demonstrations held out from training (training.calibrate_std):
    # the likelihood fits the demonstrations trained on, whose errors are smaller than a new task's.
    std_scale: float = 1.0

    @classmethod
    def fit(cls, samples: np.ndarray) -> Normalizer:
        """Fit on states of shape (..., D)."""
        flat = np.asarray(samples, dtype=np.float64).reshape(-1, samples.shape[-1])
        std = flat.std(axis=0)
        constant = constant_dimensions(flat)
        return cls(flat.mean(axis=0), np.where(constant, 1.0, std), _constant_std(std, constant))

    @classmethod
    def fit_task(cls, trajectories: np.ndarray, spread_floor: float = TASK_SPREAD_FLOOR) -> Normalizer:
        """Fit on (N, G, D) demonstrations on G evenly spaced phases: deviations from their mean
        trajectory, scaled by their spread across demonstrations (pooled over phases), and by at
        least `spread_floor` times the dimension's overall std."""
        x = np.asarray(trajectories, dtype=np.float64)
        if x.ndim != 3:
            raise ValueError(f"need (demonstrations, phases, dimensions), got shape {x.shape}")
        overall = x.reshape(-1, x.shape[-1]).std(axis=0)
        spread = np.sqrt(x.var(axis=0).mean(axis=0))
        constant = constant_dimensions(x)
        std = np.where(constant, 1.0, np.maximum(spread, spread_floor * overall))
        return cls(x.mean(axis=0), std, _constant_std(overall, constant))

    @classmethod
    def fit_centred(cls, trajectories: np.ndarray) -> Normalizer:
        """Deviations of (N, G, D) demonstrations from their mean trajectory, at each dimension's
        overall scale (the spread across demonstrations never exceeds it)."""
        return cls.fit_task(trajectories, spread_floor=1.0)

    @classmethod
    def fit_kind(cls, kind: str, trajectories: np.ndarray) -> Normalizer:
        if kind == "state":
            return cls.fit(trajectories)
        if kind == "task":
            return cls.fit_task(trajectories)
        if kind == "centred":
            return cls.fit_centred(trajectories)
        raise ValueError(f"unknown normalization '{kind}' (choose from {', '.join(NORMALIZATIONS)})")

    @property
    def per_phase(self) -> bool:
        """Whether the mean is a trajectory over phase ("task", "centred") or one state ("state")."""
        return np.ndim(self.mean) == 2

    def mean_at(self, phases: np.ndarray | None) -> np.ndarray:
        """The mean at `phases` (..., D), or the constant mean; phases outside [0, 1] take the ends'."""
        if not self.per_phase:
            return self.mean
        if phases is None:
            raise ValueError("a per-phase normalisation needs the phases of the states")
        grid = np.linspace(0.0, 1.0, self.mean.shape[0])
        t = np.asarray(phases, dtype=np.float64)
        flat = np.stack([np.interp(t.ravel(), grid, self.mean[:, d]) for d in range(self.mean.shape[1])], axis=-1)
        return flat.reshape(*t.shape, self.mean.shape[1])

    def normalize(self, states: np.ndarray, phases: np.ndarray | None = None) -> np.ndarray:
        return (np.asarray(states) - self.mean_at(phases)) / self.std

    @property
    def constant(self) -> np.ndarray:
        """(D,) True where the dimension is taken as constant and generated as its mean."""
        if self.constant_std is None:
            return np.zeros(np.shape(self.std), dtype=bool)
        return ~np.isnan(self.constant_std)

    def denormalize(self, states: np.ndarray, phases: np.ndarray | None = None) -> np.ndarray:
        return np.asarray(states) * self.std + self.mean_at(phases)

    def denormalize_std(self, std: np.ndarray) -> np.ndarray:
        return np.asarray(std) * (self.std * self.std_scale)

    def generated(
        self, mean: np.ndarray, std: np.ndarray, phases: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """A model's normalised mean and std (..., T, D) at `phases` in the robot's units, each
        constant dimension held at its mean with the demonstrations' std."""
        centre = self.mean_at(phases)  # interpolated once: decode runs on every transfer
        out_mean, out_std = np.asarray(mean) * self.std + centre, self.denormalize_std(std)
        held = self.constant
        if not held.any():
            return out_mean, out_std
        return np.where(held, centre, out_mean), np.where(held, cast(np.ndarray, self.constant_std), out_std)


def _constant_std(overall: np.ndarray, constant: np.ndarray) -> np.ndarray | None:
    """(D,) each `constant` dimension's std over all samples (`overall`), NaN elsewhere; None if none is."""
    return np.where(constant, overall, np.nan) if constant.any() else None
