"""A trained correspondence model: the network plus everything needed to use it.

Conditioning on observations of one robot (p = 1 for it) or several (blend weights)
gives a latent; decoding that latent gives every robot's mean and standard deviation
at any phases, in the robots' own units.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from corr_transfer.data.states import align_turns
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.model.device import device_of, resolve_device
from corr_transfer.model.errors import ConditioningError
from corr_transfer.model.knots import MIN_KNOTS, knot_phases, spline_matrix
from corr_transfer.model.linear_gaussian import HeadError
from corr_transfer.model.network import MIN_STD, CorrespondenceNetwork
from corr_transfer.model.normalization import Normalizer
from corr_transfer.model.numpy_inference import NumpyNetwork, interpolated, numpy_network
from corr_transfer.robots import RobotSet

# One robot's observations: phases (n,) in [0, 1] and states (n, D) in its own units.
Observations = tuple[np.ndarray, np.ndarray]
# The decoders' std where their output layer is zero: a residual network's std is this share of the head's.
STD_AT_ZERO = float(np.log(2.0)) + MIN_STD


class Predictor(Protocol):
    """What generate_trajectories and generate_from use of a predictor: its `robots`, `durations` and
    `predict(observations, phases, robots=...)`, as a CorrespondenceModel, a ModelEnsemble and the baselines
    have them (only the models take `weights` as well)."""

    @property
    def robots(self) -> RobotSet: ...

    @property
    def durations(self) -> Mapping[str, float]: ...

    def predict(
        self, observations: Mapping[str, Observations], phases: np.ndarray, *, robots: list[str]
    ) -> Mapping[str, tuple[np.ndarray, np.ndarray]]: ...


@dataclass
class CorrespondenceModel:
    robots: RobotSet
    network: CorrespondenceNetwork
    normalizers: list[Normalizer]
    durations: dict[str, float]  # mean demonstrated duration per robot, seconds
    method: str = "blend"
    hyperparameters: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)  # training summary, data digest, ...
    # A closed-form head (model/heads.py) and what the network does beside it: "alone", the head predicts
    # (the network is not used); "residual", the network's output is added to the head's (its mean to the
    # mean, in units of the normalisers' std; its std as a factor of the head's, 1 where its output is zero).
    head: Any = None
    head_role: str = "alone"
    # On the CPU, inference (latents, decode, predict) runs in numpy on a copy of the network's weights
    # (model/numpy_inference.py): the same sums as torch's, to float rounding, at a fraction of the calls.
    # False: through torch, as on any other device (to compare the two, or time them).
    numpy_inference: bool = field(default=True, compare=False)
    # (phase grid, knots) -> the knots' phases and the spline matrix (model.knots), made once per grid
    _splines: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.network.eval()

    @property
    def device(self) -> torch.device:
        return device_of(self.network)

    def to(self, device: torch.device | str) -> CorrespondenceModel:
        """Run inference on `device` (a torch device, or one of model.device.DEVICES); returns self.
        Observations and results stay numpy arrays on the CPU."""
        self.network.to(resolve_device(device) if isinstance(device, str) else device)
        return self

    def _numpy(self) -> NumpyNetwork | None:
        """The network's numpy inference where it is used (numpy_inference, on the CPU), else None."""
        return numpy_network(self.network) if self.numpy_inference else None

    def _observation_tensors(
        self, robot: int, observations: Sequence[Observations | None]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded (B, O, 1 + D) rows and (B, O) mask for one robot over a batch, on the network's device."""
        rows, mask = self._observation_arrays(robot, observations)
        return torch.from_numpy(rows).to(self.device), torch.from_numpy(mask).to(self.device)

    def _observation_arrays(
        self, robot: int, observations: Sequence[Observations | None]
    ) -> tuple[np.ndarray, np.ndarray]:
        """_observation_tensors' rows and mask as float32 numpy arrays."""
        size = self.robots.robots[robot].state_size
        counts = [0 if o is None else len(o[0]) for o in observations]
        width = max(1, max(counts))
        rows = np.zeros((len(observations), width, 1 + size), dtype=np.float32)
        mask = np.zeros((len(observations), width), dtype=np.float32)
        norm, spec = self.normalizers[robot], self.robots.robots[robot]
        for b, (o, n) in enumerate(zip(observations, counts)):
            if o is not None and n:
                phases = np.asarray(o[0], dtype=np.float64)
                # A base's heading on the turn the model was trained on, whichever turn it was read on.
                states = align_turns(spec, o[1], norm.mean_at(phases))
                rows[b, :n, 0] = phases
                rows[b, :n, 1:] = norm.normalize(states, phases)
                mask[b, :n] = 1.0
        return rows, mask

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

    def _shares(
        self, conditions: Sequence[Mapping[str, Observations]], weights: Sequence[Mapping[str, float]] | None
    ) -> np.ndarray:
        """(B, R) blend weights p per condition, checked and normalised (ConditioningError otherwise)."""
        for cond in conditions:
            self.validate_observations(cond)
        names = self.robots.names
        p = np.zeros((len(conditions), len(names)), dtype=np.float32)
        for b, cond in enumerate(conditions):
            given = weights[b] if weights is not None else count_weights(cond)
            for n, w in given.items():
                if n not in cond:
                    raise ConditioningError(f"weight for robot '{n}', which has no observations")
                if not (np.isfinite(w) and w >= 0):
                    raise ConditioningError(f"blend weight {w} for robot '{n}' is not a non-negative number")
                p[b, names.index(n)] = w
            total = p[b].sum()
            if not total > 0:
                raise ConditioningError("blend weights must be non-negative and not all zero")
            p[b] /= total
        return p

    def latents(
        self, conditions: Sequence[Mapping[str, Observations]], weights: Sequence[Mapping[str, float]] | None = None
    ) -> torch.Tensor:
        """(B, H) common latents, one per condition (on the network's device).

        Each condition maps robot names to observations. Weights (finite, non-negative, not all
        zero; normalised to sum 1) default to count_weights: each observed robot's share of the
        condition's observations (p = 1 for a single source, as in transfer).
        """
        p = self._shares(conditions, weights)
        names = self.robots.names
        fast = self._numpy()
        if fast is None:
            return self._latents_torch(conditions, p)
        # As _latents_torch: the same sums in the same order, in numpy.
        latent = np.zeros((len(conditions), fast.latent_size), dtype=np.float32)
        for r, name in enumerate(names):
            if (p[:, r] > 0).any():
                rows, mask = self._observation_arrays(r, [c.get(name) for c in conditions])
                latent = latent + p[:, r : r + 1] * fast.encode(r, rows, mask)
        return torch.from_numpy(latent)

    @torch.inference_mode()
    def _latents_torch(self, conditions: Sequence[Mapping[str, Observations]], p: np.ndarray) -> torch.Tensor:
        """latents() through the torch network, given the conditions' checked shares p (B, R)."""
        names = self.robots.names
        # Only the encoders of robots with a weight run (as in network.blend_observed, the same sums in
        # the same order); the others' observation tensors are not even built.
        shares = torch.from_numpy(p).to(self.device)
        latent = torch.zeros(len(conditions), self.network.latent_size, device=self.device)
        for r, name in enumerate(names):
            if (p[:, r] > 0).any():
                obs, mask = self._observation_tensors(r, [c.get(name) for c in conditions])
                latent = latent + shares[:, r : r + 1] * self.network.encode(r, obs, mask)
        return latent

    def decode(
        self,
        latents: torch.Tensor | np.ndarray,
        phases: np.ndarray,
        robots: Sequence[str] | None = None,
        knots: int = 0,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Mean and std (B, T, D) of each named robot at phases (T,), in its units, from latents (B, H).

        On the CPU in numpy (numpy_inference), elsewhere every named robot in one batched pass
        (CorrespondenceNetwork.decoder_stack); either equals decode_reference's, robot by robot through
        the training path, to float rounding.
        With `knots` (at least MIN_KNOTS) fewer than the phases, the network runs at that many evenly
        spaced phases only and a natural cubic spline gives the rest (model.knots): the mean through
        the knots' means, the std through their log (so that it stays positive).
        """
        robots = list(robots) if robots is not None else self.robots.names
        phases = np.asarray(phases, dtype=np.float64)
        return {
            name: self.normalizers[self.robots.index(name)].generated(mean, std, phases)
            for name, (mean, std) in self._decode_normalized(latents, phases, robots, knots).items()
        }

    def _decode_normalized(
        self, latents: torch.Tensor | np.ndarray, phases: np.ndarray, robots: Sequence[str], knots: int
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The decoders' own mean and std (B, T, D), in normalised units (decode without the normalisers)."""
        fast = self._numpy()
        if fast is None:
            return self._decode_normalized_torch(torch.as_tensor(latents).to(self.device), phases, robots, knots)
        indices = [self.robots.index(name) for name in robots]
        z = latents.detach().cpu().numpy() if isinstance(latents, torch.Tensor) else np.asarray(latents)
        if knots and len(phases) > knots:
            spline = self._spline(phases, knots)
            decoded = interpolated(spline["matrix"], fast.decode(indices, z, spline["at"]))
        else:
            decoded = fast.decode(indices, z, phases.astype(np.float32))
        return dict(zip(robots, decoded))

    @torch.inference_mode()
    def _decode_normalized_torch(
        self, latents: torch.Tensor, phases: np.ndarray, robots: Sequence[str], knots: int
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """_decode_normalized through the torch network's batched pass (network.DecoderStack)."""
        indices = [self.robots.index(name) for name in robots]
        stack = self.network.decoder_stack()
        if knots and len(phases) > knots:
            spline = self._spline(phases, knots)
            matrix = spline.get(self.device)  # kept per device: the model may move (to())
            if matrix is None:
                matrix = spline[self.device] = torch.from_numpy(spline["matrix"]).to(self.device)
            decoded = _interpolated(matrix, stack(indices, latents, torch.from_numpy(spline["at"])))
        else:
            decoded = stack(indices, latents, torch.from_numpy(phases.astype(np.float32)))
        return {name: (mean.cpu().numpy(), std.cpu().numpy()) for name, (mean, std) in zip(robots, decoded)}

    def _spline(self, phases: np.ndarray, knots: int) -> dict:
        """The knots' phases (K,) "at" and the (T, K) spline "matrix" from them to `phases` (float32 arrays;
        beside them, the matrix as a tensor on each device it was asked for), kept per grid."""
        if knots < MIN_KNOTS:
            raise ConditioningError(f"knots must be 0 (every phase) or at least {MIN_KNOTS}, got {knots}")
        key = (phases.tobytes(), knots)
        kept = self._splines.get(key)
        if kept is None:
            if len(self._splines) >= 8:  # a node asks for one or two grids; bound it anyway
                self._splines.pop(next(iter(self._splines)), None)
            at = knot_phases(phases, knots)
            matrix = spline_matrix(at, phases).astype(np.float32)
            kept = self._splines[key] = {"at": at.astype(np.float32), "matrix": matrix}
        return kept

    @torch.inference_mode()
    def decode_reference(
        self, latents: torch.Tensor, phases: np.ndarray, robots: Sequence[str] | None = None
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """decode() as it was computed before the batched pass: each robot through the network's own
        decode (the training path). Kept to check the fast path against (test_inference.py) and to
        time it (benchmarks/bench_inference.py)."""
        robots = list(robots) if robots is not None else self.robots.names
        phases = np.asarray(phases, dtype=np.float64)
        t = torch.as_tensor(phases.astype(np.float32)).unsqueeze(0).expand(latents.shape[0], -1).to(self.device)
        out = {}
        for name in robots:
            r = self.robots.index(name)
            mean, std = self.network.decode(r, latents, t)
            norm = self.normalizers[r]
            out[name] = norm.generated(mean.cpu().numpy(), std.cpu().numpy(), phases)
        return out

    def predict(
        self,
        observations: Mapping[str, Observations],
        phases: np.ndarray,
        weights: Mapping[str, float] | None = None,
        robots: Sequence[str] | None = None,
        knots: int = 0,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every (named) robot's mean and std (T, D) at phases, from one condition (`knots`: as decode's)."""
        return self.predict_many([observations], phases, None if weights is None else [weights], robots, knots)[0]

    def predict_many(
        self,
        conditions: Sequence[Mapping[str, Observations]],
        phases: np.ndarray,
        weights: Sequence[Mapping[str, float]] | None = None,
        robots: Sequence[str] | None = None,
        knots: int = 0,
    ) -> list[dict[str, tuple[np.ndarray, np.ndarray]]]:
        """predict() for each of `conditions` (one batched pass through the network)."""
        names = list(robots) if robots is not None else self.robots.names
        phases = np.asarray(phases, dtype=np.float64)
        if self.head is None:
            decoded = self.decode(self.latents(conditions, weights), phases, names, knots)
            return [{n: (m[b], s[b]) for n, (m, s) in decoded.items()} for b in range(len(conditions))]
        self._shares(conditions, weights)  # the same checks and messages as the network's
        try:
            heads = [
                self.head.predict(c, phases, None if weights is None else weights[b], names)
                for b, c in enumerate(conditions)
            ]
        except HeadError as exc:
            raise ConditioningError(str(exc)) from None
        if self.head_role != "residual":  # the head's std times the calibration the search chose (1 if none)
            scale = {n: self.normalizers[self.robots.index(n)].std_scale for n in names}
            return [{n: (m, s * scale[n]) for n, (m, s) in h.items()} for h in heads]
        residual = self._decode_normalized(self.latents(conditions, weights), phases, names, knots)
        out: list[dict[str, tuple[np.ndarray, np.ndarray]]] = []
        for b, head in enumerate(heads):
            result = {}
            for name in names:
                norm = self.normalizers[self.robots.index(name)]
                mean, std = residual[name][0][b], residual[name][1][b]
                head_mean, head_std = head[name]
                combined = head_mean + mean * norm.std
                spread = head_std * (std / STD_AT_ZERO) * norm.std_scale
                held = norm.constant  # a dimension taken as constant: the head's, untouched
                result[name] = (np.where(held, head_mean, combined), np.where(held, head_std, spread))
            out.append(result)
        return out

    def transfer(
        self, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100, knots: int = 0
    ) -> dict[str, GeneratedTrajectory]:
        """Trajectories of every robot but `source`, from observations of `source` alone (`knots`: as decode's)."""
        return generate_trajectories(self, source, phases, states, points, knots)

    def phase_of(self, source: str, elapsed_seconds: np.ndarray) -> np.ndarray:
        """Phase of observations `elapsed_seconds` after the first, by the source's demonstrated duration."""
        return np.asarray(elapsed_seconds, dtype=np.float64) / self.durations[source]


def _interpolated(
    spline: torch.Tensor, decoded: list[tuple[torch.Tensor, torch.Tensor]]
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Every robot's (mean, std) at the knots (B, K, D) carried to the grid (B, T, D) by `spline` (T, K):
    the means and the stds' logs of all robots side by side, through one product."""
    columns = torch.cat([part for mean, std in decoded for part in (mean, torch.log(std))], dim=-1)  # (B, K, S)
    batch, knots, width = columns.shape
    grid = (spline @ columns.transpose(0, 1).reshape(knots, batch * width)).view(-1, batch, width).transpose(0, 1)
    out, start = [], 0
    for mean, _ in decoded:
        d = mean.shape[-1]
        out.append((grid[..., start : start + d], torch.exp(grid[..., start + d : start + 2 * d])))
        start += 2 * d
    return out


def count_weights(observations: Mapping[str, Observations]) -> dict[str, float]:
    """The default blend weights: each observed robot's number of observations.

    Normalised, p_r = n_r / sum n, they make L = sum_r p_r L_r the mean of every observation's
    encoding whichever robot made it, as each L_r is the mean over that robot's own (the paper's
    averaging, extended across robots): a robot watched at twice the points counts twice as much,
    and a single source gets p = 1, the paper's transfer.
    """
    return {name: float(len(obs[0])) for name, obs in observations.items()}


def check_weights(weights: Mapping[str, float], sources: Sequence[str], what: str = "weights") -> None:
    """User-given blend weights: one finite, positive number per source robot and none for another
    robot; ConditioningError, prefixed by `what` (a flag or parameter name), saying what is wrong."""
    for name, w in weights.items():
        if name not in sources:
            raise ConditioningError(f"{what}: a weight for '{name}', which is not a source ({', '.join(sources)})")
        if not (np.isfinite(w) and w > 0):
            raise ConditioningError(f"{what}: the weight of '{name}' must be a positive number, got {w:g}")
    missing = [n for n in sources if n not in weights]
    if missing:
        raise ConditioningError(
            f"{what}: no weight for {', '.join(repr(n) for n in missing)}: give every source one, "
            "or none (shares by observation counts)"
        )


def blend_shares(
    observations: Mapping[str, Observations], weights: Mapping[str, float] | None = None
) -> dict[str, float]:
    """The p_r the observed robots' latents blend by, summing to 1: `weights` (check_weights) normalised,
    or count_weights'. What CorrespondenceModel.latents computes, for messages and reports."""
    if weights is not None:
        check_weights(weights, list(observations))
    given = dict(weights) if weights is not None else count_weights(observations)
    total = sum(given.values())
    return {name: given[name] / total for name in observations}


def blend_text(
    observations: Mapping[str, Observations], weights: Mapping[str, float] | None = None, given: str = "weights"
) -> str:
    """'latents blended by observation counts: a 0.75, b 0.25' ('by <given>: ...' with weights), for messages."""
    how = given if weights is not None else "observation counts"
    shares = blend_shares(observations, weights)
    return f"latents blended by {how}: " + ", ".join(f"{n} {p:.3g}" for n, p in shares.items())


def generate_trajectories(
    predictor: Predictor, source: str, phases: np.ndarray, states: np.ndarray, points: int = 100, knots: int = 0
) -> dict[str, GeneratedTrajectory]:
    """Every robot but `source`, spanning phase 0..1 in `points` steps, timed over its demonstrated duration.

    `predictor` is anything with `robots`, `durations` and `predict(observations, phases, robots=...)`:
    a CorrespondenceModel or a baseline.
    """
    if source not in predictor.robots:
        raise ConditioningError(f"unknown source robot '{source}' (model has {', '.join(predictor.robots.names)})")
    return generate_from(predictor, {source: (phases, states)}, points, knots=knots)


def generate_from(
    predictor: Predictor,
    observations: Mapping[str, Observations],
    points: int = 100,
    weights: Mapping[str, float] | None = None,
    targets: Sequence[str] | None = None,
    knots: int = 0,
) -> dict[str, GeneratedTrajectory]:
    """generate_trajectories from the observations of one robot or several, their latents blended by
    `weights` (default: count_weights); `targets` default to every robot not observed; `knots` as
    CorrespondenceModel.decode's. A predictor without blend weights or knots (a baseline) takes neither."""
    names = predictor.robots.names
    unknown = [n for n in observations if n not in predictor.robots]
    if unknown:
        raise ConditioningError(f"unknown source robot '{unknown[0]}' (model has {', '.join(names)})")
    targets = [n for n in names if n not in observations] if targets is None else list(targets)
    if not targets:
        raise ConditioningError(f"no target robot: every robot of the model ({', '.join(names)}) is observed")
    grid = np.linspace(0.0, 1.0, points)
    blend: dict = {} if weights is None else {"weights": weights}
    if knots:
        blend["knots"] = knots
    result = predictor.predict(observations, grid, robots=targets, **blend)
    return {
        n: GeneratedTrajectory(n, grid, grid * predictor.durations[n], mean, std) for n, (mean, std) in result.items()
    }
