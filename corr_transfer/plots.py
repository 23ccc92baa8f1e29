"""PNG plots for training runs and reports (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from matplotlib.figure import Figure

if TYPE_CHECKING:
    import numpy as np


def plot_training(history: dict[str, list[float]], path: str | Path, title: str = "training") -> Path:
    """Training loss and held-out transfer error against step, side by side."""
    path = Path(path)
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    ax.plot(history["step"], history["loss"], label="training loss (NLL)", color="tab:blue")
    ax.set_xlabel("step")
    ax.set_ylabel("loss", color="tab:blue")
    if history.get("val_error"):
        ax2 = ax.twinx()
        ax2.plot(history["val_step"], history["val_error"], label="held-out transfer error", color="tab:red")
        best = min(range(len(history["val_error"])), key=history["val_error"].__getitem__)
        ax2.axvline(history["val_step"][best], color="tab:red", linestyle=":", label="kept")
        ax2.set_ylabel("held-out transfer MSE (normalised)", color="tab:red")
        ax2.legend(loc="upper right")
    ax.legend(loc="upper left")
    ax.set_title(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def plot_transfer(
    phases: np.ndarray,
    truth: np.ndarray | None,
    mean: np.ndarray,
    std: np.ndarray,
    names: list[str],
    path: str | Path,
    title: str,
    observed: tuple | None = None,
    source_label: str = "source",
) -> Path:
    """Generated mean +- 2 std against the demonstrated truth, one panel per state dimension.

    `observed` = (source phases, source states, source dimension names) adds the
    conditioning points in an extra panel row.
    """
    path = Path(path)
    dims = len(names)
    rows = 2 if observed is not None else 1
    fig = Figure(figsize=(3.2 * dims, 2.8 * rows))
    axes = fig.subplots(rows, dims, squeeze=False)
    for d in range(dims):
        ax = axes[-1][d]
        ax.fill_between(
            phases,
            mean[:, d] - 2 * std[:, d],
            mean[:, d] + 2 * std[:, d],
            color="tab:blue",
            alpha=0.2,
            label="generated +-2 std",
        )
        ax.plot(phases, mean[:, d], color="tab:blue", label="generated")
        if truth is not None:
            ax.plot(phases, truth[:, d], "k--", label="demonstrated")
        ax.set_title(names[d], fontsize=9)
        ax.set_xlabel("phase")
    if observed is not None:
        ph, st, src_names = observed
        for d in range(dims):
            ax = axes[0][d]
            if d < st.shape[1]:
                ax.plot(ph, st[:, d], "o", color="tab:orange", label="observed")
                ax.set_title(f"{source_label}: {src_names[d]}", fontsize=9)
            else:
                ax.axis("off")
        axes[0][0].legend(fontsize=7)
    axes[-1][0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
