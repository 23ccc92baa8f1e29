"""A new robot joins a fitted linear-Gaussian head without changing what the head says of its old robots.

The head (model/linear_gaussian.py) carries every robot's basis weights as w = mu + F xi, xi ~ N(0, I):
xi is its closed-form common latent. A robot added later has demonstrations paired (by task) with some
of the old robots only, so it cannot be refitted into mu and F. Instead its weights are regressed on the
common latent:

    w_new = b + A xi + e,   e ~ N(0, residual)

where, for each paired demonstration i, xi_i is the head's posterior mean of xi given the old robots'
demonstration of that task (every paired old robot, on the whole phase grid), and (b, A) the ridge
regression of the new robot's weights on those xi_i, its ridge chosen by exact leave-one-demonstration-out.
That is a joint Gaussian again: [w_old; w_new] = [mu; b] + [F; A] xi + [0; e]. Conditioning on any
observations of any robots, old or new, is the same k x k solve over xi as the head's; observing the new
robot reads its rows A (its noise: the regression's leave-one-out residual, which includes its basis fit's,
plus kappa times its prior variance, as the head's robots have theirs).

When only old robots are observed, their predictions are the head's own predict, call for call: an
extension leaves every transfer among the old robots bit-identical. The new robot's std is calibrated as
the head's are (TWO_SIGMA_SHARE of the leave-one-out points within two of it), each paired old robot the
source in turn, observed at LOO_OBSERVATIONS evenly spaced phases, the regression refitted without the
demonstration predicted (the old head is not refitted: it was fitted on other demonstrations).

extend_head(head, demos, paired, robot) returns an ExtendedHead; extending an ExtendedHead again adds
one more robot on the same common latent (its paired robots may include robots added before).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.data.states import align_turns, unwrap_angles
from corr_transfer.model.head_basis import basis_fit, basis_matrix, unit_scales
from corr_transfer.model.linear_gaussian import (
    LOO_OBSERVATIONS,
    NOISE_FLOOR,
    STD_SCALE_RANGE,
    TWO_SIGMA_SHARE,
    HeadError,
    LinearGaussianHead,
    Observations,
    precisions,
)
from corr_transfer.robots import RobotSet

RIDGES = tuple(float(r) for r in np.logspace(-6, 2, 17))  # times the latents' mean squared norm


@dataclass
class AddedRobot:
    """One robot regressed on the head's common latent: its weights (scaled units) b + A xi."""

    robot: str
    mean: np.ndarray  # (P_r,) b
    loading: np.ndarray  # (P_r, k) A
    scale: np.ndarray  # (D,) the unit of its scaled states
    residual: np.ndarray  # (D,) leave-one-out residual variance of its trajectories, scaled units
    duration: float  # its mean demonstrated duration, seconds
    ridge: float
    std_scale: float = 1.0
    selection: dict = field(default_factory=dict)


@dataclass
class ExtendedHead:
    """A LinearGaussianHead (`base`) and robots added on its common latent (module docstring)."""

    robots: RobotSet  # the base's robots, then the added ones in the order they were added
    base: LinearGaussianHead
    added: list[AddedRobot]

    # -- what describe_head and the model read of a head --------------------------------------------

    @property
    def basis(self) -> str:
        return self.base.basis

    @property
    def alpha(self) -> float:
        return self.base.alpha

    @property
    def kappa(self) -> float:
        return self.base.kappa

    @property
    def weights(self) -> np.ndarray:
        return self.base.weights

    @property
    def durations(self) -> dict[str, float]:
        return {**self.base.durations, **{a.robot: a.duration for a in self.added}}

    def _added(self, name: str) -> AddedRobot | None:
        return next((a for a in self.added if a.robot == name), None)

    # -- the prior ------------------------------------------------------------------------------------

    def _read(self, name: str, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The prior of robot `name` at `phases`: mean (n, D) and rows (n, D, k) over xi, scaled units."""
        added = self._added(name)
        if added is None:
            mu, factor = self.base._prior_factor()
            return self.base._read(mu, factor, name, phases)
        width = self.base.basis_size
        basis = basis_matrix(self.base.basis, phases, self.base.grid_size, self.base.bumps)  # (n, B)
        dims = len(added.scale)
        mean = basis @ added.mean.reshape(dims, width).T  # (n, D)
        rows = np.einsum("nb,dbk->ndk", basis, added.loading.reshape(dims, width, -1))
        return mean, rows

    def _residual(self, name: str) -> np.ndarray:
        added = self._added(name)
        return self.base.residual[name] if added is None else added.residual

    def _scale(self, name: str) -> np.ndarray:
        added = self._added(name)
        return self.base.scales[name] if added is None else added.scale

    def _std_scale(self, name: str) -> float:
        added = self._added(name)
        return self.base.std_scale.get(name, 1.0) if added is None else added.std_scale

    # -- conditioning ---------------------------------------------------------------------------------

    def _posterior(
        self, observations: Mapping[str, Observations], precision: Mapping[str, float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """The posterior of xi given `observations` (checked, own units): mean (k,) and covariance (k, k)."""
        _, factor = self.base._prior_factor()
        k = factor.shape[1]
        a, b = np.eye(k), np.zeros(k)
        for name, (phases, states) in observations.items():
            if precision[name] <= 0.0:
                continue
            mean, rows = self._read(name, phases)
            scale = self._scale(name)
            scaled = align_turns(self.robots[name], states, mean * scale) / scale
            prior_var = np.einsum("ndk,ndk->nd", rows, rows)
            noise = self._residual(name)[None, :] + self.base.kappa * prior_var + NOISE_FLOOR
            w = precision[name] / noise
            flat = rows.reshape(-1, k)
            a += flat.T @ (flat * w.reshape(-1, 1))
            b += flat.T @ ((scaled - mean) * w).reshape(-1)
        cov = np.linalg.inv(a)
        cov = 0.5 * (cov + cov.T)
        return cov @ b, cov

    def _target(
        self, name: str, phases: np.ndarray, xi: np.ndarray, cov: np.ndarray, calibrated: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Robot `name`'s posterior mean and std (n, D) at `phases`, in its units."""
        mean, rows = self._read(name, phases)
        var = ((rows @ cov) * rows).sum(axis=-1) + self._residual(name)[None, :]
        scale = self._scale(name)
        factor = self._std_scale(name) if calibrated else 1.0
        return (mean + rows @ xi) * scale, np.sqrt(np.maximum(var, 0.0)) * scale * factor

    def predict(
        self,
        observations: Mapping[str, Observations],
        phases: np.ndarray,
        weights: Mapping[str, float] | None = None,
        robots: Sequence[str] | None = None,
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every (named) robot's posterior mean and std (T, D) at `phases`, in its units. With only old robots
        observed, the old robots' are the base head's own prediction (bit for bit)."""
        checked = self.check_observations(observations)
        names = list(robots) if robots is not None else self.robots.names
        unknown = [n for n in names if n not in self.robots]
        if unknown:
            raise HeadError(f"unknown robot '{unknown[0]}' (model has {', '.join(self.robots.names)})")
        phases = np.asarray(phases, dtype=np.float64)
        old_only = all(self._added(n) is None for n in checked)
        old_targets = [n for n in names if self._added(n) is None] if old_only else []
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if old_targets:
            out.update(self.base.predict(checked, phases, weights, old_targets))
        rest = [n for n in names if n not in out]
        if rest:
            xi, cov = self._posterior(checked, precisions(checked, weights))
            for name in rest:
                out[name] = self._target(name, phases, xi, cov)
        return {n: out[n] for n in names}

    def check_observations(self, observations: Mapping[str, Observations]) -> dict[str, Observations]:
        """The observations as float arrays; HeadError saying what is wrong with them otherwise."""
        if not observations:
            raise HeadError("no observations to condition on")
        old = {n: o for n, o in observations.items() if n in self.base.robots}
        out = self.base.check_observations(old) if old else {}
        for name, (phases, states) in observations.items():
            if name in old:
                continue
            if self._added(name) is None:
                raise HeadError(f"unknown robot '{name}' (model has {', '.join(self.robots.names)})")
            size = self.robots[name].state_size
            p, s = np.asarray(phases, dtype=np.float64), np.asarray(states, dtype=np.float64)
            if p.ndim != 1 or s.shape != (len(p), size) or len(p) == 0:
                raise HeadError(f"robot '{name}': need phases (n,) and states (n, {size}), got {p.shape} and {s.shape}")
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(s))):
                raise HeadError(f"robot '{name}': observations hold NaN or infinite values")
            out[name] = (p, s)
        return {n: out[n] for n in observations}

    # -- storage --------------------------------------------------------------------------------------

    def to_arrays(self, prefix: str = "head.") -> dict[str, np.ndarray]:
        out = self.base.to_arrays(prefix)
        for a in self.added:
            for part in ("mean", "loading", "scale", "residual"):
                out[f"{prefix}added.{a.robot}.{part}"] = getattr(a, part)
        return out

    def settings_dict(self) -> dict:
        """The base head's settings, and under "added" each added robot's (its arrays are in to_arrays)."""
        added = [
            {
                "robot": a.robot,
                "duration": a.duration,
                "ridge": a.ridge,
                "std_scale": a.std_scale,
                "selection": a.selection,
            }
            for a in self.added
        ]
        return {**self.base.settings_dict(), "added": added}

    @classmethod
    def from_arrays(
        cls, robots: RobotSet, arrays: Mapping[str, np.ndarray], settings: Mapping, prefix: str = "head."
    ) -> ExtendedHead:
        entries = list(settings.get("added") or [])
        names = [str(e["robot"]) for e in entries]
        if names != robots.names[len(robots.names) - len(names) :]:
            raise HeadError(f"the head's added robots {names} are not the last of the model's ({robots.names})")
        base_robots = RobotSet(robots.robots[: len(robots.robots) - len(names)])
        base = LinearGaussianHead.from_arrays(base_robots, arrays, settings, prefix)
        k = base._prior_factor()[1].shape[1]
        added = []
        for entry in entries:
            name = str(entry["robot"])
            try:
                parts = {p: np.asarray(arrays[f"{prefix}added.{name}.{p}"], dtype=np.float64) for p in ADDED_ARRAYS}
            except KeyError as missing:
                raise HeadError(f"the model file's extended head lacks {missing}") from None
            dims, width = robots[name].state_size, base.basis_size
            shapes = {"mean": (dims * width,), "loading": (dims * width, k), "scale": (dims,), "residual": (dims,)}
            for part, shape in shapes.items():
                if parts[part].shape != shape:
                    raise HeadError(f"the added robot '{name}''s {part} is {parts[part].shape}, not {shape}")
            added.append(
                AddedRobot(
                    name,
                    parts["mean"],
                    parts["loading"],
                    parts["scale"],
                    parts["residual"],
                    float(entry["duration"]),
                    float(entry["ridge"]),
                    float(entry.get("std_scale", 1.0)),
                    dict(entry.get("selection") or {}),
                )
            )
        return cls(robots, base, added)


ADDED_ARRAYS = ("mean", "loading", "scale", "residual")


def is_extended_record(settings: Mapping) -> bool:
    """Whether a stored linear-Gaussian head's settings are an ExtendedHead's (robots added by extend)."""
    return bool(settings.get("added"))


def extend_head(
    head: LinearGaussianHead | ExtendedHead, demos: Sequence[Demonstration], robots: RobotSet, new_robot: str
) -> ExtendedHead:
    """`head` with robot `new_robot` of `robots` added: `robots` is the head's robot set plus the new robot
    (in that order; model.extend.extended_robot_set), and `demos` pair the new robot with some of the
    head's robots (each demonstration holds the new robot and the same old robots)."""
    current = head if isinstance(head, ExtendedHead) else ExtendedHead(head.robots, head, [])
    if new_robot in current.robots:
        raise HeadError(f"the head already has a robot '{new_robot}'")
    if robots.names != [*current.robots.names, new_robot]:
        raise HeadError(f"the extended robot set must be the head's robots, then '{new_robot}': got {robots.names}")
    demos = list(demos)
    if len(demos) < 3:
        raise HeadError(f"adding a robot to the head needs at least 3 paired demonstrations, got {len(demos)}")
    paired = [n for n in current.robots.names if n in demos[0].trajectories]
    if not paired:
        raise HeadError(f"the demonstrations pair '{new_robot}' with none of the head's robots")
    for demo in demos:
        have = [n for n in current.robots.names if n in demo.trajectories]
        if have != paired or new_robot not in demo.trajectories:
            raise HeadError(
                f"demonstration '{demo.task}' holds {sorted(demo.trajectories)}; every one must hold "
                f"'{new_robot}' and {', '.join(paired)}"
            )
    base = current.base
    grid = np.linspace(0.0, 1.0, base.grid_size)
    robot = robots[new_robot]
    # Each task's place in the common latent, from the old robots' demonstration of it.
    ones = {n: 1.0 for n in paired}
    latents = np.stack(
        [current._posterior({n: (grid, d.trajectories[n].at_phases(grid)) for n in paired}, ones)[0] for d in demos]
    )
    states = np.stack([unwrap_angles(robot, d.trajectories[new_robot].at_phases(grid)) for d in demos])  # (N, G, D)
    scale = unit_scales(states)
    scaled = states / scale
    weights, _ = basis_fit(base.basis, {new_robot: scaled}, [new_robot], grid, base.grid_size)  # (N, P_r)
    basis = basis_matrix(base.basis, grid, base.grid_size, base.bumps)  # (G, B)
    dims = robot.state_size

    def trajectories(w: np.ndarray) -> np.ndarray:  # (N, P_r) weights -> (N, G, D) scaled trajectories
        return np.einsum("gb,ndb->ngd", basis, w.reshape(len(w), dims, -1))

    centred = latents - latents.mean(axis=0)
    gram = centred @ centred.T
    unit = max(float(np.trace(gram)) / len(demos), 1e-12)
    scored = []
    for ridge in RIDGES:
        hat = np.full((len(demos), len(demos)), 1.0 / len(demos)) + gram @ np.linalg.inv(
            gram + ridge * unit * np.eye(len(demos))
        )
        leverage = 1.0 - np.diag(hat)
        if np.min(leverage) < 1e-9:  # interpolating: no leave-one-out to speak of
            continue
        loo = weights - (weights - hat @ weights) / leverage[:, None]  # each demonstration's weights, fitted without it
        residual = ((scaled - trajectories(loo)) ** 2).mean(axis=(0, 1))
        scored.append((float(residual.mean()), ridge, residual, loo))
    if not scored:
        raise HeadError("the paired demonstrations' latents leave nothing to regress the new robot's weights on")
    error, ridge, residual, _ = min(scored, key=lambda s: s[0])
    mean, loading = _ridge(latents, weights, ridge * unit)
    durations = float(np.mean([d.trajectories[new_robot].duration for d in demos]))
    added = AddedRobot(new_robot, mean, loading, scale, residual, durations, ridge)
    extended = ExtendedHead(robots, base, [*current.added, added])
    added.std_scale = _calibration(current, extended, demos, paired, new_robot, latents, weights, ridge * unit)
    added.selection = {
        "ridge": ridge,
        "loo_error": error,
        "paired_with": paired,
        "demonstrations": len(demos),
        "by": "exact leave-one-demonstration-out of the regression on the common latent",
    }
    return extended


def _ridge(latents: np.ndarray, weights: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray]:
    """(b (P_r,), A (P_r, k)) of the ridge regression weights ~ b + A xi (intercept not penalised), in its
    dual form (k may exceed the number of demonstrations)."""
    centre = latents.mean(axis=0)
    x = latents - centre
    w = weights - weights.mean(axis=0)
    loading = (np.linalg.solve(x @ x.T + ridge * np.eye(len(x)), w)).T @ x  # (P_r, k)
    return weights.mean(axis=0) - loading @ centre, loading


def _calibration(
    current: ExtendedHead,
    extended: ExtendedHead,
    demos: Sequence[Demonstration],
    paired: Sequence[str],
    new_robot: str,
    latents: np.ndarray,
    weights: np.ndarray,
    ridge: float,
) -> float:
    """The new robot's std factor that puts TWO_SIGMA_SHARE of the leave-one-out points within 2 std: each
    demonstration predicted by the regression fitted without it, from each paired robot in turn."""
    grid = np.linspace(0.0, 1.0, current.base.grid_size)
    added = extended.added[-1]
    z = []
    for i, demo in enumerate(demos):
        keep = np.arange(len(demos)) != i
        mean, loading = _ridge(latents[keep], weights[keep], ridge)
        fold = ExtendedHead(extended.robots, extended.base, [*current.added, _with(added, mean, loading)])
        truth = unwrap_angles(extended.robots[new_robot], demo.trajectories[new_robot].at_phases(grid))
        for count in LOO_OBSERVATIONS:
            seen = grid[np.unique(np.linspace(0, len(grid) - 1, count).round().astype(int))]
            for source in paired:
                xi, cov = fold._posterior({source: (seen, demo.trajectories[source].at_phases(seen))}, {source: 1.0})
                predicted, std = fold._target(new_robot, grid, xi, cov, calibrated=False)
                aligned = align_turns(extended.robots[new_robot], truth, predicted)
                z.append((np.abs(predicted - aligned) / np.maximum(std, 1e-12)).ravel())
    return float(np.clip(np.quantile(np.concatenate(z), TWO_SIGMA_SHARE) / 2.0, *STD_SCALE_RANGE))


def _with(added: AddedRobot, mean: np.ndarray, loading: np.ndarray) -> AddedRobot:
    return AddedRobot(added.robot, mean, loading, added.scale, added.residual, added.duration, added.ridge)
