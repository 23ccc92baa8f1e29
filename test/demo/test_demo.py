"""`corr-transfer demo`, the main job, as a user runs it: the short form, and sections in parallel."""

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from corr_transfer.model.checkpoint import read_metadata

DOCS = Path(__file__).resolve().parents[2] / "docs"
EXE = shutil.which("corr-transfer", path=os.path.dirname(sys.executable)) or "corr-transfer"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One dataset cache for this module: the first demo builds experiment C's bags, the next reuses them."""
    return tmp_path_factory.mktemp("demo_cache")


def run_demo(*args: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([EXE, "demo", *args, "--no-progress"], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def c_case_rows() -> tuple[str, str]:
    """The first and last rows' openings of C's Table I: the case and its drawn test direction."""
    from corr_transfer.sim.experiments import EXPERIMENTS

    angles = [t.desired_angle_deg for t in EXPERIMENTS["C"].test_tasks()]
    return f"| 1 | {angles[0]:.1f} |", f"| {len(angles)} | {angles[-1]:.1f} |"


def test_quick_demo_writes_a_report_with_table_i(tmp_path, cache):
    out = tmp_path / "report"
    run_demo("--quick", "--out", str(out), "--cache", str(cache))
    report = (out / "README.md").read_text()
    first, last = c_case_rows()
    assert "## C: different complexity" in report and first in report and last in report
    # The paper's Table I is quoted as the paper's, on its own directions, not matched to ours.
    assert "| paper case | desired deg |" in report and "| 2 | -60 | -62.082 | 2.082 | 5.9 |" in report
    # The main model trains as a user's `--recipe auto` does, within a budget scaled to the run; the report
    # says what the search chose, with its scores, in C's section and in the table under the goals.
    assert (
        "each section's main model (blend) trains with `--recipe auto` within a search budget of C 9 s "
        "(300/2000 of a default run's); seed 0, sections C," in report
    )
    said = re.search(r"Training of the main model \(blend\): `--recipe auto`.* It chose \*\*([a-z+]+)\*\*", report)
    # The closed form the leave-one-out picked comes first (no network trial completes in C's quick budget).
    scores = re.search(r"cross-validated scores: ((head|gp|mix) [0-9.e+-]+)(, [a-z+]+ [0-9.e+-]+)* ", report)
    assert said and scores, report
    assert "## What `--recipe auto` chose for the main models" in report
    row = re.search(r"^\| C \| ([a-z+]+) \| (.+) \| 9 s, \d+ s used \| (\d+) of (\d+) \|$", report, re.MULTILINE)
    assert row and row.group(1) == said.group(1) and "head " in row.group(2) and "gp " in row.group(2), report
    # ... and that is the predictor the model file holds (a closed-form head, or a network).
    assert read_metadata(out / "C_blend.safetensors")["hyperparameters"]["predictor"] == said.group(1)
    assert "nothing was chosen by looking at errors on them" in report and "TEST_TASK_SEED = 20261220" in report
    assert "| promp | base |" in report and "## Run time" in report
    # The goals table says, per goal, what was achieved and by how much a missed one is missed.
    assert "## Goals" in report and "| C: mean direction error, target base | < 2 deg |" in report
    assert "| run time (--quick) | < 120 s |" in report
    # Beside the run time, how fast the machine was: the same reference step timed before and after.
    speed = re.search(
        r"a reference training step \(B's network, one thread, no section running\) took (\d+) ms "
        r"at the start and (\d+) ms at the end",
        report,
    )
    assert speed and all(int(ms) > 0 for ms in speed.groups()), report[-1500:]
    # Which CPU and kernels computed the figures (corr_transfer/kernels.py pins them where it can).
    assert re.search(r"on this CPU and kernel set: .+, torch CPU kernels [A-Z0-9_]+ \(", report), report[:800]
    for name in ("C_blend.safetensors", "C_blend.loss.png", "C_base_to_grasp_arm.png"):
        assert (out / name).is_file(), name
    # The bags it trained from are real rosbag2 MCAP bags, cached for the next run.
    bags = list(cache.glob("experiment_C_*/train/*/metadata.yaml"))
    assert len(bags) == 7
    # The command the report gives for its training writes the demo's model, to the bit, from those bags
    # (the search's budget is seconds: in 9 s no network trial of C completes, here as in the demo).
    command = shlex.split(next(line for line in report.splitlines() if line.startswith("    corr-transfer train")))
    assert (
        command[command.index("--recipe") + 1] == "auto" and float(command[command.index("--search-budget") + 1]) == 9
    )
    command[command.index("--out") + 1] = str(tmp_path / "by_cli.safetensors")
    proc = subprocess.run([EXE, *command[1:], "--quiet"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    demo_weights, cli_weights = load_file(out / "C_blend.safetensors"), load_file(tmp_path / "by_cli.safetensors")
    assert demo_weights.keys() == cli_weights.keys()
    # (norm.*.constant_std holds NaN where a dimension is learned: NaN equals NaN here.)
    assert all(np.array_equal(demo_weights[k], cli_weights[k], equal_nan=True) for k in demo_weights)
    # The ceiling: each robot executing its own demonstration of the test tasks in PyBullet meets
    # the C goals, so what blend misses is the model's, and the report says where it misses.
    for target in ("base", "grasp_arm"):
        row = re.search(rf"\| demonstrated \| {target} \| ([0-9.]+) \| ([0-9.]+) \|", report)
        assert row and float(row.group(1)) < 2.0 and float(row.group(2)) < 4.0, row
    # Table I gives the base's own demonstration beside each case.
    own = re.findall(
        r"^\| \d \| -?[0-9.]+ \| (?:[-0-9.]+|not moved) \| [0-9.]+ \| [0-9.]+ \| ([0-9.]+) \| [0-9.]+ \|$",
        report,
        re.MULTILINE,
    )
    base_row = re.search(r"\| demonstrated \| base \| ([0-9.]+) \|", report)
    assert len(own) == 4 and abs(np.mean([float(x) for x in own]) - float(base_row.group(1))) < 0.011, own
    assert "own demonstration:" in report and "Where the base's push starts (phase 0.75)" in report
    # Why C misses: blend's transfers re-executed on a training direction (--quick: one), fitting or generalising.
    assert re.search(
        r"Why: blend's transfers re-executed on its own 1 training direction\(s\), .* "
        r"Target base: [0-9.]+ deg / [0-9.]+ cm \(test: "
        r"[0-9.]+ deg / [0-9.]+ cm; worst training direction -?[0-9]+ deg, [0-9.]+ deg off\), .*"
        r"(fitting|generalising to new directions)",
        report,
    ), report


def test_ceiling_is_executed_once_then_read_back_as_it_was(cache, monkeypatch):
    """Each robot executing its own demonstrations (the ceiling B and C report) is stored beside the bags
    and read back, outcome for outcome, by the next section or run instead of executed again."""
    from corr_transfer.demo.ceiling import demonstrated_runs
    from corr_transfer.demo.datasets import experiment_dataset, load_split
    from corr_transfer.sim.experiments import EXPERIMENTS

    exp = EXPERIMENTS["C"]
    folder = experiment_dataset(exp, cache, progress=False)
    test_demos = load_split(exp, folder)[1][:1]
    before = set(folder.glob("demonstrated_*.json"))
    first = demonstrated_runs(exp, folder, test_demos, exp.robot_set(), progress=False)
    assert {(r.source, r.target) for r in first} == {("grasp_arm", "base"), ("base", "grasp_arm")}
    assert len(set(folder.glob("demonstrated_*.json")) - before) == 1
    monkeypatch.setattr(type(exp), "execute", lambda *a, **k: pytest.fail("executed again"))
    again = demonstrated_runs(exp, folder, test_demos, exp.robot_set(), progress=False)

    def scores(runs):
        return [
            {k: v for k, v in vars(r.outcome).items() if k not in ("executed_path", "image", "cpu_seconds")}
            for r in runs
        ]

    assert scores(again) == scores(first) and all(r.outcome.goal_error_m is not None for r in again)
    assert [r.demo_mse for r in again] == [r.demo_mse for r in first]
    # A damaged file is not trusted: the outcomes are executed again and the file replaced.
    monkeypatch.undo()
    (stored,) = set(folder.glob("demonstrated_*.json")) - before
    stored.write_text(f'[{{"task": "{test_demos[0].task}", "robot"')
    repaired = demonstrated_runs(exp, folder, test_demos, exp.robot_set(), progress=False)
    assert scores(repaired) == scores(first) and json.loads(stored.read_text())[0]["task"] == test_demos[0].task


def test_the_bags_built_on_every_core_are_those_this_process_writes(cache, tmp_path):
    """The dataset's demonstrations are simulated in a process pool; one of them, simulated again here,
    reads back the same to the bit (a scripted demonstration does not depend on the process)."""
    from corr_transfer.data.dataset import read_dataset
    from corr_transfer.demo.datasets import _demonstrate, experiment_dataset
    from corr_transfer.sim.experiments import EXPERIMENTS

    exp = EXPERIMENTS["C"]
    folder = experiment_dataset(exp, cache, progress=False)
    task = exp.test_tasks()[-1]
    _demonstrate(exp, task, tmp_path / "again" / task.label)
    (pooled,) = [d for d in read_dataset(folder / "test", exp.robot_set()) if d.task == task.label]
    (again,) = read_dataset(tmp_path / "again", exp.robot_set())
    assert set(pooled.trajectories) == set(again.trajectories) == set(exp.robot_set().names)
    for name, trajectory in pooled.trajectories.items():
        np.testing.assert_array_equal(trajectory.states, again.trajectories[name].states, err_msg=name)
        np.testing.assert_array_equal(trajectory.stamps, again.trajectories[name].stamps, err_msg=name)


def test_sections_run_in_parallel_worker_processes(tmp_path, cache):
    out = tmp_path / "report"
    # --quick: C re-executes one training direction for its Why line, not all of them (this is about the workers).
    proc = run_demo(
        "--quick",
        "--experiments",
        "external,C",
        "--steps",
        "30",
        "--jobs",
        "2",
        "--out",
        str(out),
        "--cache",
        str(cache),
    )
    report = (out / "README.md").read_text()
    assert "in 2 worker processes in parallel" in report
    # Sections come in the order asked for, whichever worker finished first.
    assert report.index("## ACNMP experiment 4") < report.index("## C: different complexity")
    assert re.search(r"\| external \| \d+ \|", report) and re.search(r"\| C \| \d+ \|", report)
    assert "| total (wall) |" in report
    assert (out / "C_blend.safetensors").is_file() and (out / "acnmp4_blend.safetensors").is_file()
    assert "[demo] C done" in proc.stdout and "[demo] external done" in proc.stdout


def test_several_seeds_give_each_goal_per_seed(tmp_path, cache):
    """--seeds: every section once per seed, in the worker pool; each seed's own report in its folder,
    and a summary that gives each goal per seed, by how many seeds it was met, and what the average of
    the seeds' models achieved (transferred and executed after the seeds)."""
    out = tmp_path / "report"
    proc = run_demo("--quick", "--seeds", "0,1", "--steps", "30", "--out", str(out), "--cache", str(cache))
    summary = (out / "README.md").read_text()
    assert (
        "| goal | target | seed 0 | seed 1 | mean of the seeds | spread (lowest to highest) | met by "
        "| average of the models | each seed's mean over |" in summary
    )
    assert "[demo] C (seed 0) done" in proc.stdout and "[demo] C (seed 1) done" in proc.stdout
    assert "run time (--quick)" not in summary  # the run-time goal is a single run's
    rows = {
        line.split(" | ")[0].lstrip("| "): [c.strip() for c in line.strip("|").split("|")]
        for line in summary.splitlines()
        if line.startswith("| C: ")
    }
    assert len(rows) == 4, summary
    values: dict[str, list[float]] = {}
    for seed in (0, 1):
        report = (out / f"seed_{seed}" / "README.md").read_text()
        assert f"seed {seed}, sections C" in report and c_case_rows()[0] in report
        for line in report.splitlines():
            if line.startswith("| C: "):
                name, _, achieved, met = (c.strip() for c in line.strip("|").split("|")[:4])
                assert rows[name][2 + seed] == f"{achieved} ({'met' if met == 'yes' else 'missed'})"
        # Each seed's goals as numbers beside its report, the figure its table shows.
        stored = json.loads((out / f"seed_{seed}" / "goals.json").read_text())
        assert stored["seed"] == seed and len(stored["choices"]) == 1 and stored["choices"][0].startswith("| C | ")
        for goal in stored["goals"]:
            assert rows[goal["name"]][2 + seed].startswith(goal["achieved"])
            assert float(goal["achieved"].split()[0]) == pytest.approx(goal["value"], abs=0.051)
            values.setdefault(goal["name"], []).append(goal["value"])
    for name, cells in rows.items():
        # The seeds' mean and spread, and what each seed's mean is over (C: its 4 test directions).
        unit = cells[2].split()[1]
        digits = 2 if unit == "deg" else 1
        assert cells[4] == f"{np.mean(values[name]):.{digits}f} {unit}", cells
        assert cells[5] == f"{min(values[name]):.{digits}f} {unit} to {max(values[name]):.{digits}f} {unit}", cells
        assert cells[6] == f"{sum(c.endswith('(met)') for c in cells[2:4])} of 2", name
        assert re.fullmatch(r"[0-9.]+ (deg|cm) \((met|missed)\)", cells[7]), cells
        assert cells[8] == "4 test directions, 4 transfers", cells
    # What auto chose, per seed.
    assert "## What `--recipe auto` chose for the main models, per seed" in summary
    assert re.search(r"^\| 0 \| C \| [a-z+]+ \| ", summary, re.MULTILINE), summary
    assert re.search(r"^\| 1 \| C \| [a-z+]+ \| ", summary, re.MULTILINE), summary
    # docs/make_results.py makes the results page from this summary: the per-seed table with its mean,
    # spread and coverage, what auto chose, and the run time; no link into the run's folder.
    page = tmp_path / "results.md"
    make = subprocess.run(
        [sys.executable, str(DOCS / "make_results.py"), str(out), str(page)], capture_output=True, text=True
    )
    assert make.returncode == 0, make.stderr
    text = page.read_text()
    assert "## Goals per seed" in text and "| mean of the seeds |" in text and "## Run time" in text
    assert "## What `--recipe auto` chose for the main models, per seed" in text and "](seed_" not in text
    assert all(f"| {name} |" in text for name in rows)
    # Two seeds, two trainings (a closed-form head's file holds its untrained network, seeded too).
    models = [(out / f"seed_{s}" / "C_blend.safetensors").read_bytes() for s in (0, 1)]
    assert models[0] != models[1]


def test_the_promp_baseline_runs_once_over_several_seeds():
    """The ProMP has no seed: a run over seeds runs B-promp for the first seed only (every seed's
    report gets that result), and every other section once per seed, B's companion right after B."""
    from corr_transfer.demo import parse_sections, plan_work

    sections = parse_sections("B,C", quick=False)
    assert sections == ["B", "B-promp", "C"]
    assert plan_work(sections, [3, 1, 2]) == [
        ("B", 3),
        ("B-promp", 3),
        ("C", 3),
        ("B", 1),
        ("C", 1),
        ("B", 2),
        ("C", 2),
    ]
    assert plan_work(sections, [0]) == [("B", 0), ("B-promp", 0), ("C", 0)]


def test_quick_b_section_scores_four_robots_against_their_ceiling(tmp_path, cache):
    """Experiment B end to end on one test place: B's own training (task normalisation, local mixup),
    every robot as source and target in PyBullet, the ceiling, the per-place table, and its ProMP
    baseline in a second worker process, which waits for the first to build the bags they share."""
    out = tmp_path / "report"
    run_demo("--quick", "--experiments", "B", "--steps", "20", "--out", str(out), "--cache", str(cache))
    report = (out / "README.md").read_text()
    assert "## B: different paths, four robots" in report
    for target in ("base", "hook_arm", "grasp_arm", "kuka"):
        assert f"| B: mean cup error, target {target} | < 3 cm |" in report
        # Each target executing its own demonstration of the test place retrieves the cup.
        row = re.search(rf"\| {target} \| [0-9.]+ / [0-9.]+ \| \d+/3 \| ([0-9.]+) / [0-9.]+ \|", report)
        assert row and float(row.group(1)) < 3.0, (target, row)
    assert re.search(r"\| B-test-00 \| 0.524, -0.037 \| 2.3 \| [0-9.]+ \| \d+ \| [0-9.]+ \|", report)
    # B's main model trains with `--recipe auto` (20/2000 of B's default budget), and the report says what it chose.
    chosen = re.search(
        r"budget of 2\.4 s chosen from the demo's run-time goal alone .* It chose \*\*([a-z+]+)\*\*", report
    )
    assert chosen and re.search(rf"^\| B \| {re.escape(chosen.group(1))} \| ", report, re.MULTILINE), report
    # Fig. 11, the error against training step, for a network; a closed-form head has no steps and says so.
    assert ("| step | mean cup error cm | std cm |" in report) == (chosen.group(1) not in ("head", "gp", "mix"))
    assert (out / "B_blend.safetensors").is_file() and (out / "B_snapshots.png").is_file()
    assert "in 2 worker processes in parallel" in report
    # Why targets miss: the worst source, and its transfers re-executed on a training task.
    assert re.search(
        r"Why: the source whose transfers miss most is \w+ \([0-9.]+ cm mean\)\. .* on its own 1 "
        r"training tasks the errors are",
        report,
    )
    # ... and whether its observations tell the cup places apart (a linear probe on all 7 training bags).
    assert re.search(
        r"A ridge regression from each source's 4 observations to the cup's place, fitted on the "
        r"training demonstrations, places the test cups within base [0-9.]+, hook_arm [0-9.]+, "
        r"grasp_arm [0-9.]+, kuka [0-9.]+ cm \(mean\): \w+'s tell them",
        report,
    )
    # ... and how strongly each source's observations show the cup's distance against its bearing.
    assert re.search(
        r"the 6 cm between their distances against the 15 deg between neighbouring bearings; 1: as "
        r"strongly\): base [0-9.]+, hook_arm [0-9.]+, grasp_arm [0-9.]+, kuka [0-9.]+: \w+'s show it",
        report,
    )
    # ... and each target's own demonstrator planned at the place the probe reads, executed on the real cup.
    landed = r"\w+ [0-9.]+ \(\d missed\)"
    assert re.search(
        r"Planned by each target's own demonstrator at the place that regression reads from \w+'s "
        r"observations \([0-9.]+(-[0-9.]+)? cm off\) and executed on the real cup, the cups end "
        rf"{landed}, {landed}, {landed} cm from the goal: ",
        report,
    )
    # A target that misses its goal and lands 3 cm or more off even planned so says that in the goal table.
    over = re.search(r"cm from the goal: (\w+(?:, \w+)*) lands? 3 cm or more off even so", report)
    for target in over.group(1).split(", ") if over else []:
        row = re.search(
            rf"\| B: mean cup error, target {target} \| < 3 cm \| [0-9.]+ cm \| (yes|no) \|([^\n]*)", report
        )
        assert row.group(1) == "yes" or "even its own demonstrator planned at the place" in row.group(2), row.group(0)
    assert report.index("## B: different paths") < report.index("### B: the joint ProMP baseline")
    for target in ("base", "hook_arm", "grasp_arm", "kuka"):
        assert re.search(rf"\| {target} \| [0-9.]+ / [0-9.]+ \| \d+/3 \|\n", report), target
    assert re.search(r"\| B-promp \| \d+ \|", report)
    assert len(list(cache.glob("experiment_B_*/train/*/metadata.yaml"))) == 7
    assert len(list(cache.glob("experiment_B_*/test/*/metadata.yaml"))) == 10
    # The ceiling, executed once (by whichever of B and B-promp came first) and kept beside the bags.
    assert len(list(cache.glob("experiment_B_*/demonstrated_*.json"))) == 1


def test_a_section_scores_blend_against_its_baselines_and_says_why(tmp_path, cache):
    """Experiment A end to end: three methods, the ProMP and the mean demonstration executed in
    PyBullet, the goals, and the diagnosis (training-task error, error relative to the mean)."""
    out = tmp_path / "report"
    run_demo("--experiments", "A", "--steps", "20", "--out", str(out), "--cache", str(cache))
    report = (out / "README.md").read_text()
    for method in ("blend", "binary", "acnmp", "promp", "mean of training demos"):
        assert re.search(rf"\| {method} \| [0-9.]+ \| [0-9.]+ \| [0-9.]+ \| [0-9.]+ \| \d+/4 \|", report), method
    assert "| A: blend/acnmp test MSE, arm | <= 0.50 |" in report
    assert (
        "Training of the baselines binary and acnmp: the preset `experiment_a` (config/train/experiment_a.yaml), "
        "here for 40 steps" in report
    )
    assert re.search(r"^\| A \| [a-z+]+ \| .*head .*\| 0\.6 s, \d+ s used \| \d+ of \d+ \|$", report, re.MULTILINE)
    why = re.search(
        r"Why: against the mean of training demos, which ignores what it observes, blend's test MSE "
        r"is ([0-9.]+)x \(base\) and ([0-9.]+)x \(arm\).*On its own 6 training tasks",
        report,
    )
    assert why and all(float(x) > 0 for x in why.groups()), report[-3000:]
    assert (out / "A_blend.safetensors").is_file() and (out / "A_latent_pca.png").is_file()


def test_linear_probe_recovers_what_observations_tell_and_nothing_more():
    """demo/probes.py: a linear map from the observations is found from few rows; a constant feature
    (a robot's start pose) does not blow up; features unrelated to the task leave the error of its spread."""
    import numpy as np

    from corr_transfer.demo.probes import linear_probe_errors

    rng = np.random.default_rng(0)
    y = rng.uniform(-0.2, 0.2, (17, 2)) + 0.5
    x = np.column_stack([y @ rng.normal(size=(2, 5)), np.full(17, 3.0)])  # telling, and a constant column
    errors = linear_probe_errors(x[:7], y[:7], x[7:], y[7:], ridge=1e-6)
    assert errors.shape == (10,) and errors.max() < 1e-4
    noise = rng.normal(size=(17, 6))
    blind = linear_probe_errors(noise[:7], y[:7], noise[7:], y[7:])
    assert blind.mean() > 10 * errors.mean() and blind.mean() > 0.05


def test_observation_slopes_measure_how_strongly_each_task_parameter_shows():
    """demo/probes.py: the slopes are the norms of the linear map's rows, whatever the offset; a
    parameter the observations ignore gets a slope near zero."""
    import numpy as np

    from corr_transfer.demo.probes import observation_slopes

    rng = np.random.default_rng(1)
    params = rng.uniform(-1.0, 1.0, (9, 3))
    mapping = np.array([[3.0, 4.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
    features = params @ mapping + 7.0 + 1e-9 * rng.normal(size=(9, 3))
    assert np.allclose(observation_slopes(features, params), [5.0, 0.5, 0.0], atol=1e-6)


def test_a_goal_missed_by_under_a_millimetre_says_so_in_millimetres():
    from corr_transfer.demo.goals import b_goal, c_goals

    assert b_goal("kuka", 0.0302, 0.0).gap.startswith("0.2 mm over")  # was "0.0 cm over"
    assert b_goal("hook_arm", 0.046, 0.016).gap.startswith("1.6 cm over")
    assert c_goals("base", 1.0, 0.0404, 0.5, 0.01)[1].gap.startswith("0.4 mm over")


def test_each_experiment_trains_its_preset_scaled_to_the_run():
    """A default run trains each experiment's preset as the file gives it (A's baselines) and searches each
    main model's settings for its budget; --quick and --steps scale the steps, the squared-error warm-up and
    the budgets by their share of DEFAULT_STEPS. No training setting is kept in the demo's code, and no demo
    module imports the command line's."""
    from pathlib import Path

    import corr_transfer.demo as demo
    from corr_transfer.demo.runner import PRESETS, SEARCH_BUDGETS_S, preset_training, search_budget
    from corr_transfer.model.presets import load_preset

    assert PRESETS == {"A": "experiment_a", "B": "experiment_b", "C": "experiment_c"}
    assert {n: search_budget(n) for n in SEARCH_BUDGETS_S} == SEARCH_BUDGETS_S
    assert set(SEARCH_BUDGETS_S) == set(demo.ALL_SECTIONS)
    assert search_budget("B", demo.QUICK_STEPS) == SEARCH_BUDGETS_S["B"] * 0.15
    for name, preset in PRESETS.items():
        assert preset_training(name) == load_preset(preset)
    assert {n: preset_training(n, demo.QUICK_STEPS)["steps"] for n in PRESETS} == {"A": 600, "B": 900, "C": 600}
    assert {n: preset_training(n, 20)["mse_warmup"] for n in PRESETS} == {"A": 40, "B": 45, "C": 30}
    for module in Path(demo.__file__).parent.glob("*.py"):
        assert "corr_transfer.cli" not in module.read_text(), module.name
