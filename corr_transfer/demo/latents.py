"""The paper's latent-space analysis (Fig. 6/10): PCA of each robot's latents over training.

At a few training steps, every robot encodes single points along one test
demonstration; all latents are projected on their common first two principal
components. With a convex blend the robots' latents for the same phase come
together; with binary p they need not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from corr_transfer.data.demonstration import Demonstration

if TYPE_CHECKING:
    from corr_transfer.model.correspondence import CorrespondenceModel


@dataclass
class LatentSnapshots:
    demo: Demonstration
    phases: np.ndarray = field(default_factory=lambda: np.linspace(0.05, 0.95, 8))
    steps: list[int] = field(default_factory=list)
    latents: list[dict[str, np.ndarray]] = field(default_factory=list)  # per step: robot -> (P, H)

    def record(self, step: int, model: CorrespondenceModel) -> None:
        out = {}
        for name in model.robots.names:
            traj = self.demo.trajectories[name]
            states = traj.at_phases(self.phases)
            conds = [{name: (self.phases[i : i + 1], states[i : i + 1])} for i in range(len(self.phases))]
            out[name] = model.latents(conds).numpy().copy()
        self.steps.append(step)
        self.latents.append(out)

    def projected(self, index: int) -> dict[str, np.ndarray]:
        """2-D PCA projection of one snapshot's latents, robot by robot."""
        snap = self.latents[index]
        stacked = np.concatenate(list(snap.values()))
        centred = stacked - stacked.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        proj = centred @ vt[:2].T
        out, start = {}, 0
        for name, lat in snap.items():
            out[name] = proj[start : start + len(lat)]
            start += len(lat)
        return out

    def spread(self, index: int) -> float:
        """Mean distance between robots' latents of the same phase, over the latents' overall spread."""
        snap = list(self.latents[index].values())
        stacked = np.concatenate(snap)
        scale = float(np.linalg.norm(stacked - stacked.mean(axis=0), axis=1).mean()) or 1.0
        gaps = [np.linalg.norm(a - b, axis=1).mean() for i, a in enumerate(snap) for b in snap[i + 1 :]]
        return float(np.mean(gaps)) / scale
