"""The multi-robot linear-Gaussian head: one joint Gaussian over every robot's trajectory weights.

Each paired demonstration is every robot's trajectory, resampled on a phase grid, scaled per
dimension and written in a basis (the grid itself with linear interpolation, "hat", or normalised
phase bumps); the weights of all robots side by side are one vector w of length P. Over the
demonstrations, w ~ N(mu, Sigma) with

    Sigma = (1 - alpha) U U^T + alpha blockdiag_r(U_r U_r^T)

where U (P x N) holds the demonstrations' centred weights / sqrt(N - 1) and U_r its rows of robot
r: alpha shrinks the correlations between robots (the correspondence) towards independent robots,
each keeping its own motion's covariance. (A plain diagonal target would turn the hat basis into
white noise per grid point.) Sigma is carried as a factor F (P x k, k = N (R + 1)), so conditioning
on any observations of any robots is a k x k solve, never P x P.

Observing robot r's dimension d at phase t reads h^T w with h the basis at t, plus noise of variance
res2[r, d] (the basis fit's residual) + kappa * prior variance there. Conditioning gives every other
robot's mean and standard deviation in closed form: the exact conditional mean C_tO C_OO^-1 o
whose gain depends on the whole observed set, which a mean-pooling network can only approximate.
Several sources are one joint conditioning; blend weights act as observation precisions relative
to the default (by observation counts), so the default is plain joint conditioning.

basis, alpha and kappa are chosen by leave-one-demonstration-out on the training demonstrations
(refitting mu and F without one costs microseconds), scored as the search scores a network:
transfer from each robot in turn, observed at evenly spaced phases, to every other, squared error in
units of each dimension's spread. The standard deviation is then scaled per robot so that 95.45 %
of the leave-one-out points lie within two of it.

With alpha = 0, no residual noise and the hat basis, the posterior mean is the standardised ridge
regression from the observed states to the target trajectories, lambda = kappa * N
(test_linear_gaussian.py checks the identity).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.states import align_turns, unwrap_angles
from corr_transfer.model.errors import HeadError
from corr_transfer.model.head_basis import BASES, BUMPS, GRID_SIZE, basis_fit, basis_matrix, unit_scales
from corr_transfer.robots import RobotSet

# One robot's observations: phases (n,) in [0, 1] and states (n, D) in its own units.
Observations = tuple[np.ndarray, np.ndarray]

ALPHAS = (0.0, 0.1, 0.3, 0.6, 1.0)
KAPPAS = tuple(float(k) for k in np.logspace(-4, 1, 11))
LOO_OBSERVATIONS = (4, 10)  # evenly spaced observations the leave-one-out scores transfer from
NOISE_FLOOR = 1e-12  # observation variance floor (scaled units): keeps the solve defined at zero noise
TWO_SIGMA_SHARE = 0.9545
STD_SCALE_RANGE = (0.1, 10.0)


@dataclass
class LayoutPart:
    """Where one robot's dimensions sit in the weight vector."""

    robot: str
    dims: int
    start: int  # first weight of the robot's dimension 0; dimension d at start + d * B


@dataclass
class LinearGaussianHead:
    """The fitted head (module docstring). Build it with LinearGaussianHead.fit."""

    robots: RobotSet
    durations: dict[str, float]
    basis: str
    alpha: float
    kappa: float
    weights: np.ndarray  # (N, P) every training demonstration's basis weights, scaled units
    scales: dict[str, np.ndarray]  # (D,) per robot: the unit of its scaled states
    residual: dict[str, np.ndarray]  # (D,) per robot: the basis fit's residual variance, scaled units
    std_scale: dict[str, float] = field(default_factory=dict)  # leave-one-out calibration per robot
    grid_size: int = GRID_SIZE
    bumps: int = BUMPS
    selection: dict = field(default_factory=dict)  # what the leave-one-out chose and scored
    _prior: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False, compare=False)

    # -- fitting ----------------------------------------------------------------------------------

    @classmethod
    def fit(
        cls,
        demos: Sequence[Demonstration],
        robots: RobotSet,
        basis: str | None = None,
        alpha: float | None = None,
        kappa: float | None = None,
        grid_size: int = GRID_SIZE,
    ) -> LinearGaussianHead:
        """Fit on paired demonstrations; basis, alpha and kappa left None are chosen by leave-one-out."""
        demos = list(demos)
        if len(demos) < 2:
            raise HeadError(f"the linear-Gaussian head needs at least 2 paired demonstrations, got {len(demos)}")
        grid = np.linspace(0.0, 1.0, grid_size)
        names = robots.names
        states = {
            n: np.stack([unwrap_angles(robots[n], d.trajectories[n].at_phases(grid)) for d in demos]) for n in names
        }
        scales = {n: unit_scales(states[n]) for n in names}
        durations = {n: float(np.mean([d.trajectories[n].duration for d in demos])) for n in names}
        bases = (basis,) if basis is not None else BASES
        candidates = {}
        for kind in bases:
            weights, residual = basis_fit(kind, {n: states[n] / scales[n] for n in names}, names, grid, grid_size)
            candidates[kind] = cls(robots, durations, kind, 0.0, 0.0, weights, scales, residual, grid_size=grid_size)
        alphas = (alpha,) if alpha is not None else ALPHAS
        kappas = (kappa,) if kappa is not None else KAPPAS
        if len(demos) < 3 or len(bases) * len(alphas) * len(kappas) == 1:
            head = candidates[bases[0]]
            head.alpha, head.kappa = float(alphas[0]), float(kappas[0])
            if len(demos) >= 3:
                head.std_scale = head._calibration(demos)
            return head
        scored = []
        for kind in bases:
            for a in alphas:
                head = candidates[kind]
                head.alpha = float(a)
                for k, error in zip(kappas, head._loo_errors(demos, kappas)):
                    scored.append((error, kind, float(a), float(k)))
        error, kind, a, k = min(scored)
        head = candidates[kind]
        head.alpha, head.kappa = a, k
        head._prior = None
        head.std_scale = head._calibration(demos)
        head.selection = {
            "chosen": {"basis": kind, "alpha": a, "kappa": k, "loo_error": error},
            "candidates": len(scored),
            "by": "leave-one-demonstration-out transfer error, each robot the source in turn",
        }
        return head

    def without(self, index: int) -> LinearGaussianHead:
        """The head refitted without demonstration `index`, its settings and calibration kept (a cross-fitted
        head: how it predicts a demonstration it has not seen)."""
        return dataclasses.replace(self, weights=np.delete(self.weights, index, axis=0), selection={})

    # -- the prior --------------------------------------------------------------------------------

    @property
    def layout(self) -> list[LayoutPart]:
        parts, start, width = [], 0, self.basis_size
        for robot in self.robots:
            parts.append(LayoutPart(robot.name, robot.state_size, start))
            start += robot.state_size * width
        return parts

    @property
    def basis_size(self) -> int:
        return self.grid_size if self.basis == "hat" else self.bumps

    def _factor(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mu (P,), F (P, k)) from the demonstrations' weights (N, P): Sigma = F F^T."""
        n = len(weights)
        mu = weights.mean(axis=0)
        centred = (weights - mu).T / np.sqrt(max(n - 1, 1))  # U, (P, N)
        columns = [np.sqrt(1.0 - self.alpha) * centred] if self.alpha < 1.0 else []
        if self.alpha > 0.0:
            for part in self.layout:
                block = np.zeros_like(centred)
                rows = slice(part.start, part.start + part.dims * self.basis_size)
                block[rows] = centred[rows]
                columns.append(np.sqrt(self.alpha) * block)
        return mu, np.concatenate(columns, axis=1)

    def _prior_factor(self) -> tuple[np.ndarray, np.ndarray]:
        if self._prior is None:
            self._prior = self._factor(self.weights)
        return self._prior

    def _read(self, mu: np.ndarray, factor: np.ndarray, robot: str, phases: np.ndarray):
        """The prior of `robot` at `phases`: mean (n, D) and factor rows (n, D, k), scaled units."""
        part = next(p for p in self.layout if p.robot == robot)
        width = self.basis_size
        index = part.start + np.arange(part.dims)[None, :] * width  # (1, D): each dimension's first weight
        if self.basis == "hat":  # two neighbouring grid weights per phase: gather, not a dense product
            position = np.clip(np.asarray(phases, dtype=np.float64), 0.0, 1.0) * (width - 1)
            lower = np.minimum(np.floor(position).astype(int), width - 2)[:, None]
            frac = (position[:, None] - lower)[..., None]  # (n, 1, 1)
            at, above = index + lower, index + lower + 1  # (n, D)
            rows = (1.0 - frac) * factor[at] + frac * factor[above]
            mean = (1.0 - frac[..., 0]) * mu[at] + frac[..., 0] * mu[above]
            return mean, rows
        basis = basis_matrix(self.basis, phases, self.grid_size, self.bumps)  # (n, B)
        columns = index.T + np.arange(width)[None, :]  # (D, B)
        mean = basis @ mu[columns].T
        rows = np.matmul(basis[None], factor[columns]).transpose(1, 0, 2)
        return mean, rows

    # -- conditioning -----------------------------------------------------------------------------

    def _posterior(
        self,
        reads: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
        precision: Mapping[str, float],
        kappa: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The posterior of xi (w = mu + F xi, xi ~ N(0, I)): its mean (k,) and covariance (k, k).
        `reads`: per observed robot (scaled states (n, D), prior mean (n, D), prior factor rows (n, D, k));
        `precision`: each robot's multiplier of its observations' precision."""
        k = next(iter(reads.values()))[2].shape[2]
        a = np.eye(k)
        b = np.zeros(k)
        for name, (states, mean, rows) in reads.items():
            prior_var = np.einsum("ndk,ndk->nd", rows, rows)
            noise = self.residual[name][None, :] + kappa * prior_var + NOISE_FLOOR
            if precision[name] <= 0.0:  # a robot given no weight: its observations say nothing
                continue
            w = precision[name] / noise  # (n, D)
            flat = rows.reshape(-1, k)
            a += flat.T @ (flat * w.reshape(-1, 1))
            b += flat.T @ ((states - mean) * w).reshape(-1)
        cov = np.linalg.inv(a)
        cov = 0.5 * (cov + cov.T)
        return cov @ b, cov

    def _predict_scaled(
        self,
        reads: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
        precision: Mapping[str, float],
        targets: Mapping[str, tuple[np.ndarray, np.ndarray]],
        kappa: float,
        with_std: bool = True,
    ) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """Each target's posterior mean and std (None unless `with_std`), scaled units; `targets`: its prior
        (mean, rows) at the phases."""
        xi, cov = self._posterior(reads, precision, kappa)
        out: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        for name, (mean, rows) in targets.items():
            std = None
            if with_std:
                var = ((rows @ cov) * rows).sum(axis=-1) + self.residual[name][None, :]
                std = np.sqrt(np.maximum(var, 0.0))
            out[name] = (mean + rows @ xi, std)
        return out

    def _observed(
        self, observations: Mapping[str, Observations], mu: np.ndarray, factor: np.ndarray
    ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per observed robot: its states in scaled units (a base's heading put on the prior's turn), and
        the prior's mean and factor rows at the observed phases."""
        out = {}
        for name, (phases, states) in observations.items():
            mean, rows = self._read(mu, factor, name, phases)
            aligned = align_turns(self.robots[name], states, mean * self.scales[name])
            out[name] = (aligned / self.scales[name], mean, rows)
        return out

    def predict(
        self,
        observations: Mapping[str, Observations],
        phases: np.ndarray,
        weights: Mapping[str, float] | None = None,
        robots: Sequence[str] | None = None,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every (named) robot's posterior mean and std (T, D) at `phases`, in its units."""
        checked = self.check_observations(observations)
        names = list(robots) if robots is not None else self.robots.names
        unknown = [n for n in names if n not in self.robots]
        if unknown:
            raise HeadError(f"unknown robot '{unknown[0]}' (model has {', '.join(self.robots.names)})")
        mu, factor = self._prior_factor()
        phases = np.asarray(phases, dtype=np.float64)
        targets = {n: self._read(mu, factor, n, phases) for n in names}
        result = self._predict_scaled(
            self._observed(checked, mu, factor), precisions(checked, weights), targets, self.kappa
        )
        return {
            n: (mean * self.scales[n], cast(np.ndarray, std) * self.scales[n] * self.std_scale.get(n, 1.0))
            for n, (mean, std) in result.items()
        }

    def check_observations(self, observations: Mapping[str, Observations]) -> dict[str, Observations]:
        """The observations as float arrays; HeadError saying what is wrong with them otherwise."""
        if not observations:
            raise HeadError("no observations to condition on")
        out = {}
        for name, (phases, states) in observations.items():
            if name not in self.robots:
                raise HeadError(f"unknown robot '{name}' (model has {', '.join(self.robots.names)})")
            size = self.robots[name].state_size
            p, s = np.asarray(phases, dtype=np.float64), np.asarray(states, dtype=np.float64)
            if p.ndim != 1 or s.shape != (len(p), size) or len(p) == 0:
                raise HeadError(f"robot '{name}': need phases (n,) and states (n, {size}), got {p.shape} and {s.shape}")
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(s))):
                raise HeadError(f"robot '{name}': observations hold NaN or infinite values")
            out[name] = (p, s)
        return out

    # -- leave-one-out ----------------------------------------------------------------------------

    def _loo_transfers(
        self, demos: Sequence[Demonstration], observations: int, kappas: Sequence[float], with_std: bool = True
    ):
        """For each held-out demonstration, source robot, target and kappa: (kappa index, target, mean, std,
        truth), scaled units, the head refitted without that demonstration."""
        grid = np.linspace(0.0, 1.0, self.grid_size)
        seen = grid[np.unique(np.linspace(0, self.grid_size - 1, observations).round().astype(int))]
        names = self.robots.names
        for i, demo in enumerate(demos):
            mu, factor = self._factor(np.delete(self.weights, i, axis=0))
            priors = {n: self._read(mu, factor, n, grid) for n in names}
            truth = {n: unwrap_angles(self.robots[n], demo.trajectories[n].at_phases(grid)) for n in names}
            for source in names:
                reads = self._observed({source: (seen, demo.trajectories[source].at_phases(seen))}, mu, factor)
                targets = {n: priors[n] for n in names if n != source}
                for j, kappa in enumerate(kappas):
                    for name, (mean, std) in self._predict_scaled(
                        reads, {source: 1.0}, targets, kappa, with_std
                    ).items():
                        scale = self.scales[name]
                        # a base's true heading on the prediction's turn: a whole turn is no error
                        aligned = align_turns(self.robots[name], truth[name], mean * scale) / scale
                        yield j, name, mean, std, aligned

    def _loo_errors(self, demos: Sequence[Demonstration], kappas: Sequence[float]) -> list[float]:
        """The leave-one-out transfer error (scaled units) for each of `kappas`."""
        errors: list[list[float]] = [[] for _ in kappas]
        for count in LOO_OBSERVATIONS:
            for j, _, mean, _, truth in self._loo_transfers(demos, count, kappas, with_std=False):
                errors[j].append(float(((mean - truth) ** 2).mean()))
        return [float(np.mean(e)) for e in errors]

    def _calibration(self, demos: Sequence[Demonstration]) -> dict[str, float]:
        """Per robot, the factor that puts TWO_SIGMA_SHARE of the leave-one-out points within 2 std."""
        z: dict[str, list[np.ndarray]] = {n: [] for n in self.robots.names}
        for count in LOO_OBSERVATIONS:
            for _, name, mean, std, truth in self._loo_transfers(demos, count, [self.kappa]):
                z[name].append((np.abs(mean - truth) / np.maximum(cast(np.ndarray, std), 1e-12)).ravel())
        return {
            n: float(np.clip(np.quantile(np.concatenate(v), TWO_SIGMA_SHARE) / 2.0, *STD_SCALE_RANGE))
            for n, v in z.items()
            if v
        }

    # -- storage ----------------------------------------------------------------------------------

    def to_arrays(self, prefix: str = "head.") -> dict[str, np.ndarray]:
        """The head as named arrays (for a safetensors file), with settings_dict() beside them."""
        out = {f"{prefix}weights": self.weights}
        for name in self.robots.names:
            out[f"{prefix}scale.{name}"] = self.scales[name]
            out[f"{prefix}residual.{name}"] = self.residual[name]
        return out

    def settings_dict(self) -> dict:
        return {
            "kind": "linear_gaussian",
            "basis": self.basis,
            "alpha": self.alpha,
            "kappa": self.kappa,
            "grid_size": self.grid_size,
            "bumps": self.bumps,
            "std_scale": self.std_scale,
            "durations": self.durations,
            "selection": self.selection,
        }

    @classmethod
    def from_arrays(
        cls, robots: RobotSet, arrays: Mapping[str, np.ndarray], settings: Mapping, prefix: str = "head."
    ) -> LinearGaussianHead:
        try:
            weights = np.asarray(arrays[f"{prefix}weights"], dtype=np.float64)
            scales = {n: np.asarray(arrays[f"{prefix}scale.{n}"], dtype=np.float64) for n in robots.names}
            residual = {n: np.asarray(arrays[f"{prefix}residual.{n}"], dtype=np.float64) for n in robots.names}
        except KeyError as missing:
            raise HeadError(f"the model file's linear-Gaussian head lacks {missing}") from None
        head = cls(
            robots,
            {n: float(v) for n, v in settings["durations"].items()},
            str(settings["basis"]),
            float(settings["alpha"]),
            float(settings["kappa"]),
            weights,
            scales,
            residual,
            {n: float(v) for n, v in settings.get("std_scale", {}).items()},
            int(settings["grid_size"]),
            int(settings["bumps"]),
            dict(settings.get("selection", {})),
        )
        if weights.shape[1] != sum(p.dims for p in head.layout) * head.basis_size:
            raise HeadError(f"the head's weights {weights.shape} do not fit the robot set and basis")
        return head


def precisions(observations: Mapping[str, Observations], weights: Mapping[str, float] | None) -> dict[str, float]:
    """Each observed robot's multiplier of its observations' precision, from blend weights p.

    Relative to the default weights (by observation counts, c_r = n_r / n; model.correspondence.count_weights):
    m_r = (p_r / c_r) / max_s (p_s / c_s). The default gives 1 to every robot (plain joint conditioning), p = 1
    for one robot conditions on it alone, and no observation is ever taken as more precise than it is."""
    if weights is None:
        return {name: 1.0 for name in observations}
    counts = {name: float(len(obs[0])) for name, obs in observations.items()}
    total = sum(counts.values())
    relative = {n: max(float(weights.get(n, 0.0)), 0.0) / (counts[n] / total) for n in observations}
    top = max(relative.values())
    if not top > 0:
        raise HeadError("blend weights must be non-negative and not all zero")
    return {n: r / top for n, r in relative.items()}
