"""The closed sets a training setting chooses from, and the network's default sizes.

Kept free of torch so that the settings (model/config.py), and with them the CLI's argument and
file checks, load without it: a typo is answered before torch's second of import. The modules that
use them (device.py, methods.py, network.py) import them from here.
"""

from __future__ import annotations

from typing import Literal, get_args

Device = Literal["auto", "cpu", "cuda"]
DEVICES: tuple[str, ...] = get_args(Device)

Method = Literal["blend", "binary", "acnmp"]
METHODS: tuple[str, ...] = get_args(Method)

# "mean": the paper's. "weighted": a softmax over a learned score of each observation. A plain
# mean divides what one telling observation says by the number of observations, which varies
# from 1 to max_observations in training: the decoder then sees the same task's latent at
# different strengths and falls back towards the demonstrations' mean.
Aggregation = Literal["mean", "weighted"]
AGGREGATIONS: tuple[str, ...] = get_args(Aggregation)

ENCODER_LAYERS = (32, 64, 64, 128, 256, 128)  # the paper's appendix; the last is the latent size
DECODER_LAYERS = (512, 216, 128, 32)
