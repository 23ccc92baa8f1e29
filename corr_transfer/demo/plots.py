"""The demo report's figures: latent PCA, error against training step, simulator snapshots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure


def plot_latents(snapshots: dict, path: Path) -> Path:
    """One row per method, one column per training snapshot; colours are robots."""
    rows = list(snapshots)
    cols = min(len(s.steps) for s in snapshots.values())
    picks = np.unique(np.linspace(0, cols - 1, min(cols, 4)).astype(int))
    fig = Figure(figsize=(3 * len(picks), 2.8 * len(rows)))
    axes = fig.subplots(len(rows), len(picks), squeeze=False)
    for i, method in enumerate(rows):
        snap = snapshots[method]
        for j, k in enumerate(picks):
            ax = axes[i][j]
            for name, xy in snap.projected(int(k)).items():
                ax.plot(xy[:, 0], xy[:, 1], "o-", ms=3, label=name)
            ax.set_title(f"{method}, step {snap.steps[k]}", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0][0].legend(fontsize=7)
    fig.suptitle("latents of points along a test demonstration (PCA)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


def plot_progress(progress: list[tuple[int, float, float]], history: dict, path: Path) -> Path:
    steps, means, stds = (np.array(v) for v in zip(*progress))
    fig = Figure(figsize=(6.5, 3.8))
    ax = fig.subplots()
    ax.errorbar(
        steps,
        100 * means,
        yerr=100 * stds,
        fmt="o-",
        color="tab:red",
        capsize=3,
        label="final cup error after transfer",
    )
    ax.set_xlabel("training step")
    ax.set_ylabel("cup error from goal (cm)", color="tab:red")
    ax2 = ax.twinx()
    ax2.plot(history["step"], history["loss"], color="tab:blue", alpha=0.6, label="training loss")
    ax2.set_ylabel("training loss", color="tab:blue")
    ax.set_title("experiment B: task error as training goes on (Fig. 11)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


def plot_snapshots(images: list[tuple[str, np.ndarray]], path: Path) -> Path:
    fig = Figure(figsize=(4.2 * len(images), 3.4))
    axes = fig.subplots(1, len(images), squeeze=False)
    for ax, (title, image) in zip(axes[0], images):
        ax.imshow(image)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path
