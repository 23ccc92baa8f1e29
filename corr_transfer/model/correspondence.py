"""A trained correspondence model: the network plus everything needed to use it.

Conditioning on observations of one robot (p = 1 for it) or several (blend weights)
gives a latent; decoding that latent gives every robot's mean and standard deviation
at any phases, in the robots' own units.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from corr_transfer.data.states import align_yaw
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.normalization import Normalizer
from corr_transfer.robots import RobotSet

# One robot's observations: phases (n,) in [0, 1] and states (n, D) in its own units.
Observations = tuple[np.ndarray, np.ndarray]


class ConditioningError(ValueError):
    """Observations cannot condition the model (unknown robot, wrong shape, non-finite)."""


@dataclass
class CorrespondenceModel:
    robots: RobotSet
    network: CorrespondenceNetwork
    normalizers: list[Normalizer]
    durations: dict[str, float]  # mean demonstrated duration per robot, seconds
    method: str = "blend"
    hyperparameters: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)  # training summary, data digest, ...

    def __post_init__(self) -> None:
        self.network.eval()

    def _observation_tensors(self, robot: int, observations: Sequence[Observations | None]):
        """Padded (B, O, 1 + D) rows and (B, O) mask for one robot over a batch."""
        size = self.robots.robots[robot].state_size
        counts = [0 if o is None else len(o[0]) for o in observations]
        width = max(1, max(counts))
        rows = np.zeros((len(observations), width, 1 + size), dtype=np.float32)
        mask = np.zeros((len(observations), width), dtype=np.float32)
        norm, spec = self.normalizers[robot], self.robots.robots[robot]
        for b, (o, n) in enumerate(zip(observations, counts)):
            if n:
                phases = np.asarray(o[0], dtype=np.float64)
                # A base's heading on the turn the model was trained on, whichever turn it was read on.
                states = align_yaw(spec, o[1], norm.mean_at(phases))
                rows[b, :n, 0] = phases
                rows[b, :n, 1:] = norm.normalize(states, phases)
                mask[b, :n] = 1.0
        return torch.from_numpy(rows), torch.from_numpy(mask)

    def validate_observations(self, observations: Mapping[str, Observations]) -> None:
        if not observations:
            raise ConditioningError("no observations to condition on")
        for name, (phases, states) in observations.items():
            if name not in self.robots:
                raise ConditioningError(f"unknown robot '{name}' (model has {', '.join(self.robots.names)})")
            size = self.robots[name].state_size
            phases, states = np.asarray(phases, dtype=np.float64), np.asarray(states, dtype=np.float64)
            if phases.ndim != 1 or states.shape != (len(phases), size):
                raise ConditioningError(
                    f"robot '{name}': need phases (n,) and states (n, {size}), got {phases.shape} and {states.shape}"
                )
            if len(phases) == 0:
                raise ConditioningError(f"robot '{name}': no observations")
            if not (np.all(np.isfinite(phases)) and np.all(np.isfinite(states))):
                raise ConditioningError(f"robot '{name}': observations hold NaN or infinite values")

    @torch.inference_mode()
    def latents(
        self, conditions: Sequence[Mapping[str, Observations]], weights: Sequence[Mapping[str, float]] | None = None
    ) -> torch.Tensor:
        """(B, H) common latents, one per condition.

        Each condition maps robot names to observations. Weights default to equal
        shares among the observed robots (p = 1 for a single source, as in transfer).
        """
        for cond in conditions:
            self.validate_observations(cond)
        names = self.robots.names
        p = np.zeros((len(conditions), len(names)), dtype=np.float32)
        for b, cond in enumerate(conditions):
            given = weights[b] if weights is not None else {n: 1.0 for n in cond}
            for n, w in given.items():
                if n not in cond:
                    raise ConditioningError(f"weight for robot '{n}', which has no observations")
                p[b, names.index(n)] = w
            total = p[b].sum()
            if not total > 0:
                raise ConditioningError("blend weights must be non-negative and not all zero")
            p[b] /= total
        # Only the encoders of robots with a weight run (as in network.blend_observed, the same sums in
        # the same order); the others' observation tensors are not even built.
        shares = torch.from_numpy(p)
        latent = torch.zeros(len(conditions), self.network.latent_size)
        for r, name in enumerate(names):
            if (p[:, r] > 0).any():
                obs, mask = self._observation_tensors(r, [c.get(name) for c in conditions])
                latent = latent + shares[:, r : r + 1] * self.network.encode(r, obs, mask)
        return latent

    @torch.inference_mode()
    def decode(
        self, latents: torch.Tensor, phases: np.ndarray, robots: Sequence[str] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Mean and std (B, T, D) of each named robot at phases (T,), in its units.

        Every named robot is decoded in one batched pass (CorrespondenceNetwork.decoder_stack); the
        result equals decode_reference's, robot by robot through the training path, to float rounding.
        """
        robots = list(robots) if robots is not None else self.robots.names
        phases = np.asarray(phases, dtype=np.float64)
        indices = [self.robots.index(name) for name in robots]
        decoded = self.network.decoder_stack()(indices, latents, torch.from_numpy(phases.astype(np.float32)))
        return {
            name: self.normalizers[r].generated(mean.numpy(), std.numpy(), phases)
            for name, r, (mean, std) in zip(robots, indices, decoded)
        }

    @torch.inference_mode()
    def decode_reference(
        self, latents: torch.Tensor, phases: np.ndarray, robots: Sequence[str] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """decode() as it was computed before the batched pass: each robot through the network's own
        decode (the training path). Kept to check the fast path against (test_inference.py) and to
        time it (benchmarks/bench_inference.py)."""
        robots = list(robots) if robots is not None else self.robots.names
        phases = np.asarray(phases, dtype=np.float64)
        t = torch.as_tensor(phases.astype(np.float32)).unsqueeze(0).expand(latents.shape[0], -1)
        out = {}
        for name in robots:
            r = self.robots.index(name)
            mean, std = self.network.decode(r, latents, t)
            norm = self.normalizers[r]
            out[name] = norm.generated(mean.numpy(), std.numpy(), phases)
        return out

    def predict(
        self,
        observations: Mapping[str, Observations],
        phases: np.ndarray,
        weights: Mapping[str, float] | None = None,
        robots: Sequence[str] | None = None,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every (named) robot's mean and std (T, D) at phases, from one condition."""
        latent = self.latents([observations], None if weights is None else [weights])
        return {n: (m[0], s[0]) for n, (m, s) in self.decode(latent, phases, robots).items()}

    def transfer(
        self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100
    ) -> dict[str, GeneratedTrajectory]:
        """Trajectories of every robot but `source`, from observations of `source` alone."""
        return generate_trajectories(self, source, phases, states, points)

    def phase_of(self, source: str, elapsed_seconds: np.ndarray) -> np.ndarray:
        """Phase of observations `elapsed_seconds` after the first, by the source's demonstrated duration."""
        return np.asarray(elapsed_seconds, dtype=np.float64) / self.durations[source]


def generate_trajectories(
    predictor, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100
) -> dict[str, GeneratedTrajectory]:
    """Every robot but `source`, spanning phase 0..1 in `points` steps, timed over its demonstrated duration.

    `predictor` is anything with `robots`, `durations` and `predict(observations, phases, robots=...)`:
    a CorrespondenceModel or a baseline.
    """
    if source not in predictor.robots:
        raise ConditioningError(f"unknown source robot '{source}' (model has {', '.join(predictor.robots.names)})")
    grid = np.linspace(0.0, 1.0, points)
    targets = [n for n in predictor.robots.names if n != source]
    result = predictor.predict({source: (phases, states)}, grid, robots=targets)
    return {
        n: GeneratedTrajectory(n, grid, grid * predictor.durations[n], mean, std) for n, (mean, std) in result.items()
    }
