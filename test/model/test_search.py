"""`--recipe auto`: the settings search by cross-validation, in process and as `corr-transfer train` runs it."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import optuna
import pytest
import torch

from corr_transfer.model.callbacks import TrainingCallbacks
from corr_transfer.model.config import SearchConfig
from corr_transfer.model.search import (
    PRESET_TRIALS,
    RICHER_MARGIN,
    Search,
    SearchError,
    choose_predictor,
    folds,
    search_and_train,
)

EXE = shutil.which("corr-transfer", path=os.path.dirname(sys.executable)) or "corr-transfer"
# Small trainings: the search's choices are what is tested, not the network's accuracy. The network alone:
# these tests are of the network trials' mechanics (the closed-form candidates have tests of their own).
FIXED = {"steps": 40, "eval_every": 20, "targets_per_sample": 4, "predictor": "network"}
SMALL_CLI = [
    *("--steps", "40", "--eval-every", "20", "--targets-per-sample", "4", "--predictor", "network"),
    *("--threads", "1", "--quiet"),
]


class Trials(TrainingCallbacks):
    """Every status the search reports."""

    def __init__(self) -> None:
        self.statuses: list[dict] = []

    def on_trial(self, status: dict) -> None:
        self.statuses.append(status)


class StopAfter(TrainingCallbacks):
    """Asked to stop: no `after` times, then yes."""

    def __init__(self, after: int) -> None:
        self.after, self.asked = after, 0

    def should_stop(self) -> bool:
        self.asked += 1
        return self.asked > self.after


def test_folds_cover_every_demonstration_once():
    split = folds(8, 3, seed=5)
    assert sorted(i for fold in split for i in fold) == list(range(8))
    assert [len(f) for f in split] == [3, 3, 2] and split == folds(8, 3, seed=5) and split != folds(8, 3, seed=6)
    with pytest.raises(SearchError, match="at least 4 paired demonstrations"):
        folds(3, 4, seed=0)


def test_the_search_tries_the_presets_first_keeps_the_fixed_settings_and_records_every_trial(
    synthetic_demos, synthetic_robots
):
    torch.set_num_threads(1)
    search = SearchConfig(search_trials=len(PRESET_TRIALS) + 2, folds=2)
    trials = Trials()
    result = search_and_train(synthetic_demos, synthetic_robots, search, FIXED, progress=False, callbacks=trials)
    statuses = trials.statuses
    record = result.summary["search"]
    trials = record["trials"]
    assert len(trials) == search.search_trials
    # The presets first, cheapest first: at the fixed 40 steps, A's small network, then the paper's network in
    # batches of 32 (defaults, paper), 48 (B) and 64 (C).
    assert [t["preset"] for t in trials[: len(PRESET_TRIALS)]] == [
        "experiment_a",
        "defaults",
        "paper",
        "experiment_b",
        "experiment_c",
    ]
    assert all(t["preset"] is None for t in trials[len(PRESET_TRIALS) :])  # then TPE's own proposals
    complete = [t for t in trials if t["state"] == "COMPLETE"]
    assert complete and all(len(t["fold_scores"]) == 2 and np.isfinite(t["score"]) for t in complete)
    # The presets run all their folds; another trial is pruned only by whole folds, never within its first.
    assert all(t["state"] == "COMPLETE" for t in trials[: len(PRESET_TRIALS)])
    assert all(len(t["fold_scores"]) == 1 for t in trials if t["state"] == "PRUNED")
    # The best 3 (search_confirm) are scored again on a second split; the winner is the best on the mean of
    # both, and the model is its settings refit on everything, to the step where that mean is lowest.
    confirmation = record["confirmation"]
    ranked = sorted(complete, key=lambda t: (t["score"], t["number"]))
    assert [e["number"] for e in confirmation["trials"]] == [t["number"] for t in ranked[:3]]
    assert [e["first"] for e in confirmation["trials"]] == [t["score"] for t in ranked[:3]]
    assert sorted(map(sorted, confirmation["fold_members"])) != sorted(map(sorted, record["fold_members"]))
    chosen = min(confirmation["trials"], key=lambda e: (e["combined"], e["number"]))
    assert confirmation["winner"] == record["winner"]["number"] == chosen["number"]
    # Progress goes on through the second split: one status per finalist, its score the mean of both.
    assert [(s["trial"], s["score"]) for s in statuses[-3:]] == [
        (e["number"], e["combined"]) for e in confirmation["trials"]
    ]
    assert statuses[-1]["best"] == chosen["combined"] and statuses[-1]["fold"] == statuses[-1]["folds"] == 2
    assert all(t["settings"]["steps"] == 40 and t["settings"]["eval_every"] == 20 for t in trials)
    hyper = result.model.hyperparameters
    for key, value in record["winner"]["settings"].items():
        assert hyper[key] == value, key
    assert result.summary["kept_step"] == chosen["best_step"] == result.summary["steps_run"]
    assert result.summary["held_out_error"] == chosen["combined"]
    # Without the second split, the winner is the best completed trial at its own step.
    plain = Search(
        synthetic_demos, synthetic_robots, search.model_copy(update={"search_confirm": 0}), FIXED, progress=False
    ).run()
    assert plain.record["confirmation"] is None
    assert plain.record["winner"]["number"] == ranked[0]["number"] and plain.stop_at == ranked[0]["best_step"]
    assert result.model.info["search"] is record
    # The std is calibrated by the winner's folds at its step (the refit holds nothing out to do it on).
    factors = {n: norm.std_scale for n, norm in zip(synthetic_robots.names, result.model.normalizers)}
    assert factors == result.summary["std_scale"] == pytest.approx(record["winner"]["std_scale"])
    assert all(0.1 <= f <= 10 and f != 1.0 for f in factors.values())
    # The trials differ in what was searched: normalisation, network, mixup ...
    assert len({(t["settings"].get("normalization"), t["settings"].get("mixup")) for t in trials}) > 3


def test_the_search_is_deterministic_for_a_seed(synthetic_demos, synthetic_robots):
    torch.set_num_threads(1)
    # Half the other tests' steps: what is compared is every trial's draws and scores, not their quality.
    search = SearchConfig(search_trials=len(PRESET_TRIALS) + 1, folds=2)
    fixed = {**FIXED, "steps": 20, "eval_every": 10}
    runs = [
        Search(synthetic_demos, synthetic_robots, search, {**fixed, "seed": 3}, progress=False).run() for _ in range(2)
    ]
    first, second = ([(t["params"], t["score"], t["state"]) for t in r.record["trials"]] for r in runs)
    assert first == second
    assert runs[0].record["confirmation"] == runs[1].record["confirmation"]
    assert runs[0].config == runs[1].config and runs[0].stop_at == runs[1].stop_at
    # Another seed: only the sampler's first own draw is compared, so no second split is needed.
    unconfirmed = search.model_copy(update={"search_confirm": 0})
    other = Search(synthetic_demos, synthetic_robots, unconfirmed, {**fixed, "seed": 4}, progress=False).run()
    assert other.record["trials"][-1]["params"] != first[-1][0]  # the sampler's first own draw follows the seed


def test_a_richer_predictor_must_beat_a_simpler_one_by_the_margin():
    assert choose_predictor({"head": 1.0, "gp": 0.9, "network": 0.85}) == "head"  # within 20 % of the best
    assert choose_predictor({"head": 1.0, "gp": 0.7, "network": 0.65}) == "gp"
    assert choose_predictor({"head": 1.0, "gp": 1.0, "network": 1.0 / (1 + RICHER_MARGIN) - 0.01}) == "network"
    assert choose_predictor({"network": 2.0}) == "network"


def test_the_closed_form_heads_are_scored_first_and_a_network_must_beat_them():
    """Without a fixed predictor the head, the GP and their mix are scored on the same folds before any network,
    reported as trials -1 to -3, and leave-one-out picks the one of them the margin rule considers. On a linear
    world a 40-step network does not come within the margin of it, so it is the model, fitted on every
    demonstration, and the record says which won and by how much."""
    from corr_transfer.data.worlds import world
    from corr_transfer.model.heads import fit_head

    torch.set_num_threads(1)
    robots, demos, _ = world("planar", 4242)
    trials = Trials()
    fixed = {k: v for k, v in FIXED.items() if k != "predictor"}
    search = SearchConfig(search_trials=2, folds=2)
    result = search_and_train(demos, robots, search, fixed, False, callbacks=trials)
    statuses = trials.statuses
    record = result.summary["search"]
    assert [s["trial"] for s in statuses[:3]] == [-1, -2, -3]
    closed = {"head", "gp", "mix"}
    assert set(record["closed_form"]) == closed and set(record["choice"]["scores"]) == closed | {"network"}
    scores, loo = record["choice"]["scores"], record["choice"]["loo"]
    chosen = record["choice"]["chosen"]
    # The leave-one-out scores are the mix's (fitted on every demonstration); its weight names the closed form.
    mix = fit_head("mix", demos, robots, 128)
    assert loo["weight"] == mix.weight and loo["scores"]["head"] == mix.selection["head_loo"]
    kept = {1.0: "head", 0.0: "gp"}.get(mix.weight, "mix")
    assert chosen == choose_predictor({kept: scores[kept], "network": scores["network"]}) == kept
    assert scores["network"] > scores[kept] * (1 + RICHER_MARGIN)
    assert chosen in result.summary["selection"] and "20%" in result.summary["selection"]
    assert "leave-one-out" in record["choice"]["rule"] and "leave-one-out" in result.summary["selection"]
    model = result.model
    assert model.head is not None and model.head_role == "alone"
    alone = mix if chosen == "mix" else fit_head(chosen, demos, robots, 128)
    phases = np.linspace(0, 1, 5)
    obs = {"rover": (phases, demos[0].trajectories["rover"].at_phases(phases))}
    got, want = model.predict(obs, phases), alone.predict(obs, phases)
    # A closed form's std is its own leave-one-out's: the folds' calibration is recorded, not applied.
    assert set(record["closed_form"][chosen]["std_scale"]) == set(robots.names) and not result.summary["std_scale"]
    for name in robots.names:
        np.testing.assert_allclose(got[name][0], want[name][0])
        np.testing.assert_allclose(got[name][1], want[name][1], rtol=1e-12)


def test_a_cancelled_search_ends_at_once(synthetic_demos, synthetic_robots):
    search, fixed = SearchConfig(search_trials=50, folds=2, search_budget=600_000), {**FIXED, "steps": 200}
    with pytest.raises(SearchError, match="cancelled before any trial completed"):
        Search(synthetic_demos, synthetic_robots, search, fixed, progress=False, callbacks=StopAfter(3)).run()
    # The first trial is 2 folds of 10 evaluations: cancelled in the second trial's first fold.
    outcome = Search(synthetic_demos, synthetic_robots, search, fixed, progress=False, callbacks=StopAfter(25)).run()
    assert outcome.record["cancelled"] and [t["state"] for t in outcome.record["trials"]] == ["COMPLETE", "PRUNED"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=900)


def test_train_searches_by_default_and_inspect_shows_the_record(synthetic_bags, robots_yaml, tmp_path):
    """No --recipe: `corr-transfer train` searches; the model file holds the record; inspect shows it."""
    from corr_transfer.model.checkpoint import read_metadata

    out = tmp_path / "auto.safetensors"
    proc = run(
        "train",
        str(synthetic_bags),
        "--robots",
        str(robots_yaml),
        "--out",
        str(out),
        *SMALL_CLI,
        "--search-trials",
        "6",
        "--folds",
        "2",
    )
    assert proc.returncode == 0, proc.stderr
    assert "settings chosen by 2-fold cross-validation" in proc.stderr
    assert "6 trials" in proc.stdout and "winner: trial" in proc.stdout
    info = read_metadata(out)["info"]
    assert len(info["search"]["trials"]) == 6 and info["search"]["folds"] == 2
    shown = run("inspect", str(out))
    assert shown.returncode == 0, shown.stderr
    assert "search" in shown.stdout and "defaults" in shown.stdout and "experiment_a" in shown.stdout
    assert shown.stdout.count("COMPLETE") + shown.stdout.count("PRUNED") >= 6
    assert "* steps                      40" in shown.stdout  # the resolved settings, marked where not default


def test_two_processes_share_one_study_and_write_one_model(synthetic_bags, robots_yaml, tmp_path):
    """--study-storage: two `train` processes work on one SQLite study, both run trials, and both refit
    the study's one winner: the same weights."""
    from corr_transfer.model.checkpoint import load_model, read_metadata

    storage = f"sqlite:///{tmp_path / 'study.db'}"
    common = [
        str(synthetic_bags),
        "--robots",
        str(robots_yaml),
        *SMALL_CLI,
        "--search-trials",
        "8",
        "--folds",
        "2",
        "--study-storage",
        storage,
        "--study-name",
        "shared",
    ]
    procs = [
        subprocess.Popen(
            [EXE, "train", *common, "--out", str(tmp_path / f"m{i}.safetensors")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err
    study = optuna.load_study(study_name="shared", storage=storage)
    finished = [t for t in study.trials if t.state.is_finished()]
    assert len(finished) >= 8
    workers = {t.user_attrs["worker"] for t in finished}
    assert len(workers) == 2, workers  # both processes ran trials
    winners = [read_metadata(tmp_path / f"m{i}.safetensors")["info"]["search"]["winner"]["number"] for i in range(2)]
    assert winners[0] == winners[1]
    models = [load_model(tmp_path / f"m{i}.safetensors") for i in range(2)]
    for (name, a), (_, b) in zip(models[0].network.state_dict().items(), models[1].network.state_dict().items()):
        assert torch.equal(a, b), name
    assert len({t.params.get("normalization") for t in finished if t.user_attrs.get("preset")}) >= 2
    assert Path(tmp_path / "study.db").stat().st_size > 0


def test_folds_in_worker_processes_score_as_in_one(synthetic_demos, synthetic_robots):
    """search_jobs only changes where a fold trains: the trials' scores are the same to the bit."""
    fixed = {**FIXED, "seed": 2}
    one, two = (
        Search(
            synthetic_demos,
            synthetic_robots,
            SearchConfig(search_trials=3, folds=2, search_jobs=jobs),
            fixed,
            progress=False,
        ).run()
        for jobs in (1, 2)
    )
    assert [t["fold_scores"] for t in one.record["trials"]] == [t["fold_scores"] for t in two.record["trials"]]
    assert one.std_scale == two.std_scale
    assert one.config == two.config


def _children(pid: int) -> list[int]:
    """The pids of `pid`'s child processes, from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_fold_workers_end_when_the_search_process_is_killed(synthetic_bags, robots_yaml, tmp_path):
    """A `train` killed mid-search (SIGKILL: no clean-up runs) leaves no fold worker training on."""
    proc = subprocess.Popen(
        [EXE, "train", str(synthetic_bags), "--robots", str(robots_yaml), "--out", str(tmp_path / "m.safetensors")]
        + ["--steps", "100000", "--search-jobs", "2", "--folds", "2", "--search-budget", "600"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 300
        workers: list[int] = []
        while not workers:
            assert proc.poll() is None and time.monotonic() < deadline, "no fold worker started"
            workers = [
                c
                for c in _children(proc.pid)
                if b"multiprocessing" in (Path("/proc") / str(c) / "cmdline").read_bytes()
                and b"resource_tracker" not in (Path("/proc") / str(c) / "cmdline").read_bytes()
            ]
            time.sleep(0.5)
        time.sleep(2.0)  # the worker is past its start-up
    finally:
        proc.kill()
        proc.wait(30)
    deadline = time.monotonic() + 60
    while any(_alive(w) for w in workers):
        assert time.monotonic() < deadline, f"fold workers {workers} outlived the killed search"
        time.sleep(0.5)
