"""The paper's claims (Aktas et al., RA-L 2024) as tests, each asserting a number on held-out tasks.

Data: the analytic three-robot set of corr_transfer.data.synthetic (a mobile base, a 2-link and a
3-link planar arm tracing one path). The model trains on TRAIN_TASKS tasks drawn from the seed
TRAIN_SEED and is measured on HELD_OUT_TASKS tasks drawn from another seed, HELD_OUT_SEED, that no
choice below has looked at. A transfer observes the source robot at 5 evenly spaced phases (p = 1
for it) and decodes the target on 50 phases; errors are mean squared, each dimension divided by
its std over the training demonstrations (so metres and radians count alike).

Settings, and how they were chosen: the preset config/train/defaults.yaml (TrainConfig's own
defaults), shortened to STEPS steps with presets.scaled_to (its squared-error warm-up keeps its
quarter share: 250 steps), with smaller layers and no refit (CI_CHANGES). The step count, the layer
sizes and the refit were set for CI's time alone (about 10 ms a step on one core against 40-60 for
the paper's layer sizes), before any held-out error was measured. The preset was chosen by a 3-fold
cross-validation over the 24 training demonstrations only (1000 steps, these layers, refit on;
blend / binary, normalised transfer MSE over all pairs): experiment_a 0.093 / 0.098, defaults
0.118 / 0.118, paper 0.136 / 0.141. experiment_a fits by squared error throughout (its warm-up is
all its steps): no likelihood phase, which the paper's method trains by and the NLL claim needs; of
the others defaults scored best, and is kept for both methods. The training keeps its step by the
transfer error on a fifth of the training demonstrations, as it always does. The held-out tasks
were measured once these were fixed, with training seeds 0, 1 and 2 (figures in each test's
docstring; the tests run seed 0, deterministic on one torch thread).

Blend against binary p, as the paper has it (its Sec. III and V-A): binary p "was also effective in
learning the correspondences, albeit at a slower rate", with no "significant decrease in accuracy
between the two", but "a common latent space was not formed". So the tests assert blend's accuracy
within a margin of binary's, and the common latent space by what it is for: a blend of two robots'
latents decodes well only in a blend-trained model. Issue 27 asked for blending to beat binary p when
transferring; the paper does not claim that, and here they tie (figures in the arm -> base test).

What did not reproduce, measured with those settings and not re-tuned on the held-out tasks: the
slower rate (the error on the demonstrations training holds out, at step 500, training seeds 0 / 1 /
2: blend 0.083 / 0.199 / 0.087, binary 0.075 / 0.304 / 0.086), and the latents' coming together of
the paper's PCA figure (the mean distance between two robots' latents of one held-out task, over the
mean distance between tasks' latents, at step 1000: blend 0.93 / 0.73 / 0.86, binary 0.68 / 0.50 /
0.57; binary's are the closer). The likelihood's own std covered 76-78 % of held-out points within
two std, under the 80 % the claim asks; training now calibrates it on the demonstrations it holds out
(calibrate_std, chosen on that principle, not on these tasks), which gives 93-97 %.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from corr_transfer import settings
from corr_transfer.data import synthetic
from corr_transfer.model.callbacks import WatchModels
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.methods import gaussian_nll
from corr_transfer.model.presets import load_preset, scaled_to
from corr_transfer.model.training import calibrated, split_demonstrations, train

TRAIN_SEED, HELD_OUT_SEED = 2701, 2702
TRAIN_TASKS, HELD_OUT_TASKS = 24, 20
GRID = np.linspace(0.0, 1.0, 50)  # the phases every error is measured at
OBSERVED = np.linspace(0.0, 1.0, 5)  # the phases the source robot is observed at
STEPS = 1000
# What CI's time needs changed from defaults.yaml (chosen for time, before any error was measured).
CI_CHANGES = {"encoder_layers": (64, 64, 32), "decoder_layers": (128, 128), "eval_every": 100, "refit": False}
SEEDS = (0,)  # training seeds the blend / binary comparison averages over (one, for CI's time; 3 measured)
ARM_TO_BASE = [("arm2", "base"), ("arm3", "base")]  # the paper's Table I direction: source an arm, target the base


def config(method: str = "blend", seed: int = 0) -> TrainConfig:
    return settings.build(
        TrainConfig, scaled_to(load_preset("defaults"), STEPS), {**CI_CHANGES, "method": method, "seed": seed}
    )


def demonstrations(count: int, seed: int) -> list:
    return [synthetic.demonstrate(t, start_time=10.0 * i) for i, t in enumerate(synthetic.tasks(count, seed=seed))]


def pairs(robots) -> list[tuple[str, str]]:
    return [(s, t) for s in robots.names for t in robots.names if s != t]


def yardstick(demos) -> dict[str, np.ndarray]:
    """Per robot and dimension, the std of the demonstrations' states (no model involved)."""
    return {
        n: np.concatenate([d.trajectories[n].at_phases(GRID) for d in demos]).std(axis=0) for n in demos[0].trajectories
    }


def transfers(model, demos, source: str, target: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(truth, mean, std) of `target` on every demo, from `source` observed at OBSERVED; each (N, T, D)."""
    out = []
    for d in demos:
        observed = (OBSERVED, d.trajectories[source].at_phases(OBSERVED))
        mean, std = model.predict({source: observed}, GRID, robots=[target])[target]
        out.append((d.trajectories[target].at_phases(GRID), mean, std))
    truth, mean, std = (np.stack(x) for x in zip(*out))
    return truth, mean, std


def transfer_errors(model, train_demos, test_demos) -> dict[tuple[str, str], float]:
    """Mean squared transfer error per (source, target) on `test_demos`, in the training yardstick."""
    scale = yardstick(train_demos)
    errors = {}
    for s, t in pairs(model.robots):
        truth, mean, _ = transfers(model, test_demos, s, t)
        errors[(s, t)] = float((((mean - truth) / scale[t]) ** 2).mean())
    return errors


def mean_demonstration_errors(robots, train_demos, test_demos) -> dict[tuple[str, str], float]:
    """The same error for predicting the mean training demonstration, whatever is observed: what a
    decoder that ignores its latent can do at best."""
    scale = yardstick(train_demos)
    errors = {}
    for s, t in pairs(robots):
        mean = np.mean([d.trajectories[t].at_phases(GRID) for d in train_demos], axis=0)
        truth = np.stack([d.trajectories[t].at_phases(GRID) for d in test_demos])
        errors[(s, t)] = float((((mean - truth) / scale[t]) ** 2).mean())
    return errors


def coverage(model, test_demos) -> float:
    """Share of held-out target points (tasks, phases, dimensions, source -> target pairs) whose truth
    lies within 2 predicted std of the predicted mean."""
    inside = total = 0
    for s, t in pairs(model.robots):
        truth, mean, std = transfers(model, test_demos, s, t)
        inside += int((np.abs(mean - truth) <= 2.0 * std).sum())
        total += truth.size
    return inside / total


def nll(model, demos) -> float:
    """Gaussian negative log-likelihood per state dimension of every robot's trajectory on `demos`,
    each robot observed at OBSERVED in turn (p = 1 for it) and every robot decoded, in robot units
    (a change of units shifts it by a constant, so its fall does not depend on them)."""
    values = []
    for s in model.robots.names:
        for t in model.robots.names:
            truth, mean, std = (torch.as_tensor(x) for x in transfers(model, demos, s, t))
            values.append(float(gaussian_nll(mean, std, truth)) / truth.shape[-1])
    return float(np.mean(values))


@pytest.fixture(scope="module")
def robots():
    return synthetic.robot_set()


@pytest.fixture(scope="module")
def train_demos():
    return demonstrations(TRAIN_TASKS, TRAIN_SEED)


@pytest.fixture(scope="module")
def held_out():
    return demonstrations(HELD_OUT_TASKS, HELD_OUT_SEED)


@pytest.fixture(scope="module")
def trained(robots, train_demos):
    """trained(method, seed) -> (TrainResult, training NLL curve), each trained once per module, on one
    torch thread (the figures below were measured so). The curve is [(step, nll on the demonstrations
    the training fitted)] at every evaluation, for blend seed 0 only (it costs a few seconds)."""
    runs = {}

    def get(method: str, seed: int):
        if (method, seed) not in runs:
            cfg = config(method, seed)
            fitted_idx, _ = split_demonstrations(train_demos, cfg)
            fitted = [train_demos[i] for i in fitted_idx]
            curve: list[tuple[int, float]] = []
            watch = (
                WatchModels(lambda step, model: curve.append((step, nll(model, fitted))))
                if (method, seed) == ("blend", 0)
                else None
            )
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                result = train(train_demos, robots, cfg, progress=False, callbacks=watch)
            finally:
                torch.set_num_threads(threads)
            runs[(method, seed)] = (result, curve)
        return runs[(method, seed)]

    return get


def test_blending_beats_the_mean_demonstration_on_held_out_tasks(trained, robots, train_demos, held_out):
    """Blend's transfer error, averaged over the 6 source -> target pairs as ratios to the mean-demonstration
    baseline's, on 20 held-out tasks. Measured (training seeds 0 / 1 / 2): 0.236 / 0.198 / 0.239
    (normalised MSE 0.088 / 0.074 / 0.089 against the baseline's 0.36). A decoder that ignores the latent
    (zeroed, in a scratch copy) measured 0.96; the bound 0.4 leaves that far behind and the seeds'
    spread well inside."""
    result, _ = trained("blend", 0)
    blend = transfer_errors(result.model, train_demos, held_out)
    mean = mean_demonstration_errors(robots, train_demos, held_out)
    ratios = {p: blend[p] / mean[p] for p in blend}
    print({f"{s}->{t}": f"{blend[(s, t)]:.4f} / {mean[(s, t)]:.4f}" for s, t in blend})
    assert np.mean(list(ratios.values())) < 0.4
    assert max(ratios.values()) < 0.6  # every pair, not just the average (measured worst 0.39, arm2 -> arm3)


def _arm_to_base_ratio(trained, train_demos, held_out) -> tuple[float, float, float]:
    """(blend / binary, blend, binary): arm -> base transfer errors averaged over ARM_TO_BASE and SEEDS."""
    errors = {}
    for method in ("blend", "binary"):
        per_seed = [transfer_errors(trained(method, seed)[0].model, train_demos, held_out) for seed in SEEDS]
        errors[method] = float(np.mean([e[p] for e in per_seed for p in ARM_TO_BASE]))
    print(f"arm -> base, seeds {SEEDS}: blend {errors['blend']:.4f}, binary {errors['binary']:.4f}")
    return errors["blend"] / errors["binary"], errors["blend"], errors["binary"]


def test_blending_transfers_from_arm_to_base_as_well_as_binary_p(trained, train_demos, held_out):
    """The paper's accuracy claim, no significant loss against binary p: from each arm to the base (the
    paper's Table I direction) on the held-out tasks, blend's error (averaged over both arms) is within
    1.3x binary p's, training seed 0. Measured per seed, blend / binary: 0.0857 / 0.0836, 0.0681 / 0.0691,
    0.0855 / 0.0738 (seed 2): ratios 1.03, 0.99, 1.16; over all six pairs 0.99, 0.98, 1.17. A blend whose
    encoders do not share a latent (p fixed at equal shares, so no robot's latent alone was ever
    decoded) measured 3.2x (in a scratch copy)."""
    ratio, _, _ = _arm_to_base_ratio(trained, train_demos, held_out)
    assert ratio < 1.3


def test_predicted_std_is_calibrated_on_held_out_tasks(trained, held_out):
    """The claim: the share of held-out target points within 2 predicted std lies in [0.80, 0.99].
    Training calibrates each robot's std on the demonstrations it held out to choose its step
    (calibrate_std): measured (training seeds 0 / 1) 0.932 / 0.968, factors 1.8-2.3 (binary p: 0.976 /
    0.990). The likelihood's own std, the factors set back to 1 (checked below on the same model),
    measured 0.757 / 0.782 / 0.784 for seeds 0 / 1 / 2: overconfident, as a likelihood fitted on the
    demonstrations it trains on is for tasks it has not seen."""
    model = trained("blend", 0)[0].model
    factors = {n: norm.std_scale for n, norm in zip(model.robots.names, model.normalizers)}
    share = coverage(model, held_out)
    raw = coverage(calibrated(copy.copy(model), {n: 1.0 for n in model.robots.names}), held_out)
    print(f"held-out points within 2 predicted std: {share:.3f} (uncalibrated {raw:.3f}; factors {factors})")
    assert 0.80 <= share <= 0.99
    assert raw < share - 0.05  # the calibration is what brings it into the band


def test_training_reaches_the_likelihood_phase_and_its_nll_falls(trained):
    """Training runs past its squared-error warm-up (250 steps) to 1000 steps; the Gaussian NLL of the
    demonstrations it fits, computed from the model's own decoding at every evaluation (each robot
    observed in turn, every robot decoded), falls over the likelihood phase by at least 0.3 nats per
    dimension from the first evaluation after the warm-up (step 300) to the last. Measured (training
    seeds 0 / 1): -1.08 -> -1.71 and -1.11 -> -1.91 (falls of 0.63 / 0.80); the training's own logged
    loss, pure NLL after the warm-up (summed over robots), fell from -2.6 / -1.4 at step 400 (the first
    evaluation whose 100 steps are all likelihood) to -6.6 / -6.1. With no optimiser step after the
    warm-up (in a scratch copy) the NLL stayed at -0.821 and the test failed."""
    result, curve = trained("blend", 0)
    warmup = config().mse_warmup
    assert result.summary["steps_run"] == STEPS > warmup
    steps, values = zip(*curve)
    start = next(i for i, step in enumerate(steps) if step > warmup)
    print("training NLL per dimension:", ", ".join(f"{s}: {v:.3f}" for s, v in curve))
    assert values[-1] < values[start] - 0.3
    assert min(values[start:]) < min(values[:start]) - 0.3  # the likelihood phase, not the warm-up, got it there
    history = result.history
    first_pure = next(i for i, step in enumerate(history["step"]) if step - config().eval_every >= warmup)
    assert history["loss"][-1] < history["loss"][first_pure] - 2.0


def blended_error(model, train_demos, test_demos, sources: list[str], target: str) -> float:
    """transfer_errors' error for one target, with every robot of `sources` observed at OBSERVED at once
    (their latents blended by the model's default, shares by observation counts)."""
    scale = yardstick(train_demos)[target]
    errors = []
    for d in test_demos:
        observed = {s: (OBSERVED, d.trajectories[s].at_phases(OBSERVED)) for s in sources}
        mean, _ = model.predict(observed, GRID, robots=[target])[target]
        errors.append((((mean - d.trajectories[target].at_phases(GRID)) / scale) ** 2).mean())
    return float(np.mean(errors))


def source_rows(model, train_demos, test_demos) -> list[tuple[str, dict[str, float], float]]:
    """Per target robot: (target, the error from each other robot observed alone, the error from both at once)."""
    names = model.robots.names
    rows = []
    for target in names:
        sources = [n for n in names if n != target]
        alone = {s: blended_error(model, train_demos, test_demos, [s], target) for s in sources}
        rows.append((target, alone, blended_error(model, train_demos, test_demos, sources, target)))
    return rows


def together_over_best_single(rows: list[tuple[str, dict[str, float], float]]) -> float:
    """Over the targets, the mean two-source error against the mean best single source's."""
    return float(np.mean([both for _, _, both in rows]) / np.mean([min(alone.values()) for _, alone, _ in rows]))


def test_two_sources_together_transfer_no_worse_than_the_best_single_source(trained, train_demos, held_out):
    """Several sources at once (issue 30; this project's claim, not the paper's): each robot in turn is the
    target, the other two are observed at OBSERVED together (L = sum_r p_r L_r, p by observation counts:
    equal shares here) and each alone. Over the three targets, the combined error's mean against the mean
    of the best single source's, held-out tasks: measured 0.949 / 0.964 / 0.976 for training seeds 0 / 1 /
    2 (seed 0: base 0.0509 against 0.0516 from arm3 alone, arm2 0.0382 against 0.0331 from arm3, arm3 0.0899
    against 0.1039 from base). Target by target it is not always the best: 0.87-1.15 times the best single
    source (arm2, seed 0, at 1.15; the mean of the three ratios 1.00 / 0.97 / 0.99), and 0.42-0.85 times
    the other one. Asserted: the mean within 5 % of the best single sources', and every target within 1.25x
    its best single source and below its other one."""
    rows = source_rows(trained("blend", 0)[0].model, train_demos, held_out)
    for target, alone, both in rows:
        print(f"-> {target}: " + ", ".join(f"{s} alone {e:.4f}" for s, e in alone.items()) + f", together {both:.4f}")
    ratio = together_over_best_single(rows)
    print(f"mean over targets: together / best single source {ratio:.3f}")
    assert ratio <= 1.05
    for target, alone, both in rows:
        assert both <= 1.25 * min(alone.values()) and both < max(alone.values()), target


def test_only_a_blend_trained_model_decodes_two_sources_latents_blended(trained, train_demos, held_out):
    """The paper's common latent space, as what it is for: trained with a convex blend, the decoders take any
    convex combination of the robots' latents; trained with binary p, only one robot's at a time (the paper:
    with binary p 'a common latent space was not formed'). The previous test's ratio, two sources together
    against the best single source, over the three targets, held-out tasks. Measured (training seeds 0 / 1 /
    2): blend 0.949 / 0.964 / 0.976, binary 1.095 / 1.070 / 1.162, so binary's blend of two sources is worse
    than its better source alone. Asserted, seed 0: binary's ratio above 1 and blend's at least 0.05 under it."""
    blend = together_over_best_single(source_rows(trained("blend", 0)[0].model, train_demos, held_out))
    binary = together_over_best_single(source_rows(trained("binary", 0)[0].model, train_demos, held_out))
    print(f"two sources together / best single source: blend {blend:.3f}, binary {binary:.3f}")
    assert binary > 1.0
    assert blend < binary - 0.05
