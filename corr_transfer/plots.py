"""PNG plots for training runs and reports (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_training(history: dict[str, list[float]], path: str | Path, title: str = "training") -> Path:
    """Training loss and held-out transfer error against step, side by side."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(7, 4))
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
    plt.close(fig)
    return path
