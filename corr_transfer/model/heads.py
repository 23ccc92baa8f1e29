"""Closed-form predictors a correspondence model can carry: fitted, stored in its file, loaded back.

A head is fitted on the paired demonstrations in seconds and predicts every robot's mean and std
from observations of any of them. A model with a head predicts with it alone ("alone") or adds its
network's output to it ("residual", the network trained on the head's cross-fitted residual).

- "head": the multi-robot linear-Gaussian head (model/linear_gaussian.py);
- "gp": Gaussian-process regression from the source's observations (model/gp_regression.py);
- "mix": the two predictions mixed by a weight chosen by leave-one-out (model/closed_form_mix.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from corr_transfer.data.demonstration import Demonstration
from corr_transfer.model.head_extend import ExtendedHead, is_extended_record
from corr_transfer.model.linear_gaussian import LinearGaussianHead
from corr_transfer.robots import RobotSet

# Observations: per robot, phases (n,) and states (n, D) in its own units.
Observations = tuple[np.ndarray, np.ndarray]
HEAD_KINDS = ("head", "gp", "mix")
ROLES = ("alone", "residual")


class TransferHead(Protocol):
    robots: RobotSet

    def predict(
        self,
        observations: Mapping[str, Observations],
        phases: np.ndarray,
        weights: Mapping[str, float] | None = None,
        robots: Sequence[str] | None = None,
    ) -> Mapping[str, tuple[np.ndarray, np.ndarray]]: ...


def fit_head(kind: str, demos: Sequence[Demonstration], robots: RobotSet, grid_size: int) -> Any:
    """The head of `kind` fitted on `demos` (its own settings chosen by leave-one-out on them)."""
    if kind == "head":
        return LinearGaussianHead.fit(demos, robots, grid_size=grid_size)
    if kind == "gp":
        from corr_transfer.model.gp_regression import GaussianProcessTransfer

        return GaussianProcessTransfer.from_demonstrations(list(demos), robots, grid_size=grid_size)
    if kind == "mix":
        from corr_transfer.model.closed_form_mix import MixedHead

        return MixedHead.fit(demos, robots, grid_size=grid_size)
    raise ValueError(f"unknown head '{kind}' (choose from {', '.join(HEAD_KINDS)})")


def head_kind(head: Any) -> str:
    if isinstance(head, LinearGaussianHead | ExtendedHead):  # a linear-Gaussian head, robots added or not
        return "head"
    from corr_transfer.model.gp_regression import GaussianProcessTransfer

    if isinstance(head, GaussianProcessTransfer):
        return "gp"
    from corr_transfer.model.closed_form_mix import MixedHead

    if isinstance(head, MixedHead):
        return "mix"
    raise TypeError(f"not a head: {type(head).__name__}")


def head_record(head: Any) -> tuple[dict[str, np.ndarray], dict]:
    """The head as (named float arrays, a JSON-able record of its kind and settings) for a model file."""
    kind = head_kind(head)
    if kind in ("head", "mix"):
        return head.to_arrays(), {"kind": kind, "settings": head.settings_dict()}
    return dict(head.to_arrays()), {"kind": kind}


def head_from_record(robots: RobotSet, arrays: Mapping[str, np.ndarray], record: Mapping) -> Any:
    """head_record's inverse; ValueError naming what does not fit."""
    kind = record.get("kind")
    if kind == "head":
        if is_extended_record(record["settings"]):  # robots added by extend (model/head_extend.py)
            return ExtendedHead.from_arrays(robots, arrays, record["settings"])
        return LinearGaussianHead.from_arrays(robots, arrays, record["settings"])
    if kind == "gp":
        from corr_transfer.model.gp_regression import GaussianProcessTransfer

        return GaussianProcessTransfer.from_arrays(robots, dict(arrays))
    if kind == "mix":
        from corr_transfer.model.closed_form_mix import MixedHead

        return MixedHead.from_arrays(robots, arrays, record["settings"])
    raise ValueError(f"unknown head kind {kind!r} (this version knows {', '.join(HEAD_KINDS)})")


def describe_head(head: Any) -> str:
    """One line for `inspect` and the training summary."""
    kind = head_kind(head)
    if kind == "head":
        return (
            f"linear-Gaussian head: {head.basis} basis, alpha {head.alpha:g}, kappa {head.kappa:.3g} "
            f"(chosen by leave-one-out over {len(head.weights)} demonstrations)"
        )
    if kind == "mix":
        scores = head.selection
        loo = (
            f" (leave-one-out: mix {scores['loo_error']:.4g}, head {scores['head_loo']:.4g}, GP {scores['gp_loo']:.4g})"
            if "loo_error" in scores
            else f" ({scores.get('by', 'given')})"
        )
        return (
            f"mix of the linear-Gaussian head and the GP: weight {head.weight:g} on the head, "
            f"{1 - head.weight:g} on the GP{loo}"
        )
    return "Gaussian-process regression from the source's observations (linear + RBF kernel, leave-one-out)"
