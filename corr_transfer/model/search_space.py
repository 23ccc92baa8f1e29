"""The settings `--recipe auto` searches, declared once as data: what Optuna draws for each, how the draw
becomes training settings, how a preset's value becomes a draw (the presets are the search's first trials),
and the sentence docs/settings.md and the search record show for it."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import optuna

from corr_transfer.model.choices import DECODER_LAYERS, ENCODER_LAYERS
from corr_transfer.model.config import TrainConfig

# Network shapes the search chooses between: the paper's, and a smaller one (a third of the cost).
NETWORKS = {
    "paper": (ENCODER_LAYERS, DECODER_LAYERS),
    "small": ((64, 64, 64, 16), (128, 128, 128)),
}
STEPS = (500, 1000, 2000, 4000, 6000)
BATCH_SIZES = (16, 32, 48, 64)
NETWORK_PREDICTORS = ("network", "head+network")  # what the network trials choose between
PRESET_TRIALS = ("defaults", "paper", "experiment_a", "experiment_b", "experiment_c")


@dataclass(frozen=True)
class Searched:
    """One searched setting: drawn from `choices`, or from [low, high] (log-uniform if `log`)."""

    name: str  # the setting, as the search record and docs/settings.md list it
    choices: tuple = ()
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    param: str = ""  # the Optuna parameter, when not `name`
    fixed_by: tuple[str, ...] = ()  # the settings that, given by the user, leave it undrawn (default: `name`)
    only: str = ""  # drawn for this method alone
    never: str = ""  # never drawn for this method
    # the drawn value and the settings known so far -> training settings (default: {name: drawn})
    to_settings: Callable[[Any, Mapping[str, Any]], dict[str, Any]] | None = None
    # (this, a preset's config) -> the draw that reproduces it, None if none does (default: its value as it is)
    from_config: Callable[[Searched, TrainConfig], Any] = field(default=lambda s, c: getattr(c, s.name))
    about: str = ""  # the text's opening words
    joined: str = " or "  # how the text joins the last of several named choices
    note: str = ""  # the text's closing remark, in brackets

    @property
    def parameter(self) -> str:
        return self.param or self.name

    def drawn_for(self, method: str, fixed: Mapping[str, Any]) -> bool:
        if (self.only and method != self.only) or (self.never and method == self.never):
            return False
        return not any(name in fixed for name in self.fixed_by or (self.name,))

    def draw(self, trial: optuna.Trial) -> Any:
        if self.choices:
            return trial.suggest_categorical(self.parameter, self.choices)
        return trial.suggest_float(self.parameter, self.low, self.high, log=self.log)

    @property
    def text(self) -> str:
        """How it is drawn, in words."""
        if all(isinstance(c, bool) for c in self.choices) and self.choices:
            drawn = "true or false"
        elif self.choices and all(isinstance(c, int) for c in self.choices):
            drawn = f"one of {list(self.choices)}"
        elif self.choices:
            drawn = ", ".join(self.choices[:-1]) + self.joined + self.choices[-1]
        else:
            drawn = f"{'log-uniform' if self.log else 'uniform'} in [{_number(self.low)}, {_number(self.high)}]"
        note = self.note or (f"{self.only} only" if self.only else "")
        return self.about + drawn + (f" ({note})" if note else "")


def _number(value: float) -> str:
    """3e-4 for the small, 0.3 and 10 for the others."""
    return f"{value:g}" if value == 0 or value >= 1e-2 else f"{value:.0e}".replace("e-0", "e-")


def _nearest(setting: Searched, config: TrainConfig) -> Any:
    return min(setting.choices, key=lambda c: abs(c - getattr(config, setting.name)))


def _clipped(setting: Searched, config: TrainConfig) -> float:
    return float(np.clip(getattr(config, setting.name), setting.low, setting.high))


def _on_or_off(setting: Searched, config: TrainConfig) -> Any:
    """The nonzero choice if the preset uses the feature at all, else 0."""
    return setting.choices[-1] if getattr(config, setting.name) else setting.choices[0]


def _network_name(setting: Searched, config: TrainConfig) -> str | None:
    shapes = (tuple(config.encoder_layers), tuple(config.decoder_layers))
    return next((name for name, (enc, dec) in NETWORKS.items() if shapes == (enc, dec)), None)


def _network_layers(name: str, known: Mapping[str, Any]) -> dict[str, Any]:
    encoder, decoder = NETWORKS[name]
    return {"encoder_layers": encoder, "decoder_layers": decoder}


def _warmup_steps(share: float, known: Mapping[str, Any]) -> dict[str, Any]:
    return {"mse_warmup": round(share * known.get("steps", TrainConfig().steps))}


# In the order Optuna draws them (a seeded sampler's draws depend on it).
SEARCHED = (
    Searched("steps", STEPS, from_config=_nearest),
    Searched(
        "predictor",
        NETWORK_PREDICTORS,
        never="acnmp",  # acnmp decodes each robot's own latent: no head conditioning to be the residual of
        from_config=lambda s, c: c.predictor if c.predictor in s.choices else s.choices[0],
        note="blend and binary; the head, the GP and their mix are scored apart, first",
    ),
    Searched(
        "network",
        tuple(NETWORKS),
        fixed_by=("encoder_layers", "decoder_layers"),
        to_settings=_network_layers,
        from_config=_network_name,
        about="encoder and decoder sizes, one of ",
        joined=", ",
    ),
    Searched("batch_size", BATCH_SIZES, from_config=_nearest),
    Searched("learning_rate", low=3e-4, high=3e-3, log=True, from_config=_clipped),
    Searched("lr_decay", low=0.0, high=0.3, from_config=_clipped),
    Searched("normalization", ("state", "task", "centred")),
    Searched("mixup", low=0.0, high=1.0),
    Searched("mixup_neighbours", (0, 2, 4), from_config=_nearest),
    Searched(
        "mse_warmup",
        low=0.0,
        high=1.0,
        param="warmup_share",
        to_settings=_warmup_steps,
        from_config=lambda s, c: min(1.0, c.mse_warmup / c.steps),
        about="a share of the steps, ",
    ),
    Searched("isolate_std", (False, True)),
    Searched("aggregation", ("mean", "weighted")),
    Searched("phase_features", (0, 3), from_config=_on_or_off),
    Searched("linear_paths", (0, 8), from_config=_on_or_off),
    Searched("acnmp_lambda", low=0.01, high=10.0, log=True, only="acnmp", from_config=_clipped),
)
# The space searched, for docs/settings.md and the search record: setting -> how it is drawn (the predictor,
# drawn second, listed last, where it has always been).
SPACE = {s.name: s.text for s in sorted(SEARCHED, key=lambda s: s.name == "predictor")}


def suggest(trial: optuna.Trial, fixed: Mapping[str, Any], method: str) -> dict[str, Any]:
    """Values for every searched setting the user did not fix."""
    values: dict[str, Any] = {}
    for setting in SEARCHED:
        if setting.drawn_for(method, fixed):
            drawn = setting.draw(trial)
            if setting.to_settings is None:
                values[setting.name] = drawn
            else:
                values.update(setting.to_settings(drawn, {**fixed, **values}))
    return values


def preset_params(values: Mapping[str, Any], fixed: Mapping[str, Any]) -> dict[str, Any]:
    """A preset as the trial parameters that reproduce it (for enqueue_trial), its values moved into
    the space; the settings the user fixed are left to the user."""
    config = TrainConfig().model_copy(update={k: v for k, v in values.items() if k in TrainConfig.model_fields})
    params = {s.parameter: s.from_config(s, config) for s in SEARCHED if s.name not in fixed}
    return {name: value for name, value in params.items() if value is not None}


def training_cost(config: TrainConfig) -> float:
    """A training's work, in multiply-adds of its layers over all steps (up to a constant): the presets
    run cheapest first, so that a short budget tries as many of them as it can."""
    layers = sum(a * b for sizes in (config.encoder_layers, config.decoder_layers) for a, b in zip(sizes, sizes[1:]))
    return float(config.steps * config.batch_size * layers)
