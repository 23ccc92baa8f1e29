"""What a training tells its caller and asks it, as one object (as Lightning's Callback): train(),
search_and_train() and extend_model() take a TrainingCallbacks and call its hooks; a caller overrides
the ones it needs, the others do nothing."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from corr_transfer.model.correspondence import CorrespondenceModel


class TrainingCallbacks:
    """The hooks of a training and a settings search. Each default does nothing (should_stop: never)."""

    def on_evaluation(self, total_steps: int, status: dict) -> None:
        """At every evaluation, once that step's checkpoint is on disk: status has "step", "loss", "stage"
        ("select" while the step is chosen on held-out data, "refit" after, "extend"), and "val_error"
        where there is held-out data."""

    def on_model(self, step: int, model: CorrespondenceModel) -> None:
        """The model being trained at every evaluation of the first stage (step 0 for a closed-form head)."""

    def on_trial(self, status: dict) -> None:
        """The settings search, after every fold: {"trial", "trials", "fold", "folds", "score", "best"}
        (the closed forms are trials -1, -2 and -3)."""

    def should_stop(self) -> bool:
        """Asked after every evaluation (and by the search at every fold's): True ends the training, keeping
        the best model so far, and the search's running trial and the search itself (a cancel)."""
        return False


class WatchModels(TrainingCallbacks):
    """Hands every evaluated model to one function (a live plot, a measurement along the training)."""

    def __init__(self, see: Callable[[int, CorrespondenceModel], None]) -> None:
        self._see = see

    def on_model(self, step: int, model: CorrespondenceModel) -> None:
        self._see(step, model)


NO_CALLBACKS = TrainingCallbacks()
