"""`corr-transfer demo`: the main job on the embedded default.

Builds the paper's three experiments' datasets in PyBullet (cached), trains blend
and the baselines, transfers in both directions, executes in simulation, and
writes a report folder (README.md + PNG plots) with the paper's figures beside ours.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from corr_transfer.demo.sections import run_sections

# The demo's unit of training length: a default run trains A, B and C's presets at their own steps, the
# external section for this many; --quick and --steps scale all of them by their share of it.
DEFAULT_STEPS = 2000
QUICK_STEPS = 300


def eval_every(steps: int) -> int:
    """The demo's evaluation period for a training of `steps` steps: about 30 evaluations (loss
    curve points, checkpoints), and none closer than 10 steps apart."""
    return max(10, steps // 30)


TIME_GOAL_S = {False: 600.0, True: 120.0}  # the run-time goals: default, --quick
ALL_SECTIONS = ("A", "B", "C", "external")
QUICK_SECTIONS = ("C",)


# A section that runs as two, so that the second can go to another worker: B's ProMP baseline.
COMPANION_SECTIONS = {"B": "B-promp"}
# Sections whose results do not depend on the seed (the ProMP has none): a run over several seeds
# runs them for its first seed only and gives every seed's report that result.
SEEDLESS_SECTIONS = ("B-promp",)


def parse_sections(text: str | None, quick: bool) -> list[str]:
    """The sections to run, in report order (a section's companion right after it)."""
    if not text:
        asked = list(QUICK_SECTIONS if quick else ALL_SECTIONS)
    else:
        asked = [s.strip() for s in text.split(",") if s.strip()]
        unknown = [s for s in asked if s not in ALL_SECTIONS]
        if unknown:
            raise ValueError(f"--experiments: unknown {unknown} (choose from {', '.join(ALL_SECTIONS)})")
    return [part for s in asked for part in (s, COMPANION_SECTIONS.get(s)) if part]


def parse_seeds(seeds: str | None, seed: int | None) -> list[int]:
    """The seeds to run: --seeds '0,1,2' (distinct integers) or the one --seed (default 0)."""
    if seeds is None:
        return [0 if seed is None else seed]
    if seed is not None:
        raise ValueError("give either --seed or --seeds, not both")
    try:
        parsed = [int(part) for part in seeds.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"--seeds: expected comma-separated integers, got '{seeds}'") from None
    if not parsed or len(set(parsed)) != len(parsed):
        raise ValueError(f"--seeds: expected distinct comma-separated integers, got '{seeds}'")
    return parsed


def plan_work(sections: list[str], seeds: list[int]) -> list[tuple[str, int]]:
    """(section, seed) pairs to run: every section for every seed, a seedless one for the first seed."""
    return [
        (section, seed)
        for seed in seeds
        for section in sections
        if seed == seeds[0] or section not in SEEDLESS_SECTIONS
    ]


def default_jobs(work: int) -> int:
    """One worker process per CPU, no more than there are sections to run."""
    return max(1, min(os.cpu_count() or 1, work))


def run_demo(args: argparse.Namespace) -> int:
    sections = parse_sections(args.experiments, args.quick)
    seeds = parse_seeds(args.seeds, args.seed)
    several = len(seeds) > 1
    planned = plan_work(sections, seeds)
    work_count = len(planned)
    jobs = default_jobs(work_count) if args.jobs is None else args.jobs
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    jobs = min(jobs, work_count)
    how = "one after another in one process" if jobs == 1 else f"in {jobs} worker processes in parallel"
    # PyBullet, torch: after the checks.
    from corr_transfer.demo.goals import Goal
    from corr_transfer.demo.machine import reference_step_ms
    from corr_transfer.demo.report import SeedReport, section_seconds, seeds_summary
    from corr_transfer.demo.runner import PRESETS, SEARCH_BUDGETS_S, DemoSettings, preset_steps, search_budget
    from corr_transfer.kernels import cpu_model, kernel_description

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else Path.home() / ".cache" / "corr_transfer"
    cache.mkdir(parents=True, exist_ok=True)
    steps = args.steps or (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    settings = {
        seed: DemoSettings(
            steps=steps,
            seed=seed,
            out=out / f"seed_{seed}" if several else out,
            cache=cache,
            progress=not args.no_progress,
            task_cap=1 if args.quick else None,
        )
        for seed in seeds
    }
    command = f"`corr-transfer demo{' --quick' if args.quick else ''}`"
    machine = (
        f"on this CPU and kernel set: {cpu_model()}, {kernel_description()}. Other kernels round "
        "differently and train other models (corr_transfer/kernels.py)."
    )
    reports = {}
    scaled = "" if steps == DEFAULT_STEPS else f" ({steps}/{DEFAULT_STEPS} of a default run's)"
    baselines = (
        f"; A's baselines binary and acnmp train with the preset `{PRESETS['A']}`, {preset_steps('A', steps)} steps"
        if "A" in sections
        else ""
    )
    for seed, st in settings.items():
        st.out.mkdir(parents=True, exist_ok=True)
        reports[seed] = SeedReport(
            st.out / "README.md",
            seed,
            [
                "# corr_transfer demo report",
                "",
                f"{command}: each section's main model (blend) trains with `--recipe auto` within a search "
                "budget of "
                + ", ".join(f"{n} {search_budget(n, steps):g} s" for n in SEARCH_BUDGETS_S if n in sections)
                + scaled
                + baselines
                + f"; seed {seed}, sections {', '.join(sections)}, run {how}. "
                f"Every figure below was measured in this run, {machine}",
                "",
            ],
            sections,
        )

    step_at_start = reference_step_ms()  # before any section: how fast the machine is now (demo/machine.py)
    start, load_at_start = time.perf_counter(), _load()
    work = [(section, settings[seed]) for section, seed in planned]
    for i, result in run_sections(work, jobs):
        section, st = work[i]
        print(f"[demo] {section}{f' (seed {st.seed})' if several else ''} done ({result.seconds:.0f} s)", flush=True)
        for seed in seeds if section in SEEDLESS_SECTIONS else [st.seed]:
            reports[seed].done[section] = result
            reports[seed].write()
    total = time.perf_counter() - start
    step_at_end = reference_step_ms()
    speed = (
        f"a reference training step (B's network, one thread, no section running) took "
        f"{step_at_start:.0f} ms at the start and {step_at_end:.0f} ms at the end"
    )
    limit = TIME_GOAL_S[bool(args.quick)]
    if (
        not several
        and set(sections) == set(parse_sections(None, args.quick))
        and steps == (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    ):
        reports[seeds[0]].extra_goals.append(
            Goal(
                f"run time ({'--quick' if args.quick else 'default'})",
                f"< {limit:.0f} s",
                f"{total:.0f} s",
                total < limit,
                f"{total - limit:.0f} s over; {speed}",
                total,
                "one run",
                "s",
            )
        )
    machine_time = (
        f"Machine load (1-minute average): {load_at_start} at the start, {_load()} at the end "
        "(the machine may be shared: other work slows this run). "
        f"Sections ran {how}, one torch thread each; the total is wall time. The machine's speed "
        f"varies by itself, whatever its load: {speed} (demo/machine.py)."
    )
    for report in reports.values():
        timing = [
            "## Run time",
            "",
            machine_time
            if not several
            else f"This seed's sections, out of a run of seeds {', '.join(map(str, seeds))} "
            f"({total:.0f} s of wall time in all: ../README.md).",
            "",
            "| section | seconds |",
            "|---|---|",
        ]
        timing += [f"| {s} | {section_seconds(report, s, seeds[0])} |" for s in sections]
        timing += [f"| total (wall) | {total:.0f} |", ""] if not several else [""]
        lines = report.write(timing)
    if several:
        from corr_transfer.demo.ensemble import ENSEMBLE_SECTIONS, ensemble_goals

        begun = time.perf_counter()
        averaged = [
            g
            for section in sections
            if section in ENSEMBLE_SECTIONS
            for g in ensemble_goals(section, [settings[s].out for s in seeds], settings[seeds[0]])
        ]
        lines = seeds_summary(
            out / "README.md",
            command,
            seeds,
            reports,
            averaged,
            machine,
            machine_time,
            total,
            time.perf_counter() - begun,
        )
    print("\n".join(lines))
    print(f"[demo] report written to {out / 'README.md'} ({total:.0f} s)")
    return 0


def _load() -> str:
    """The 1-minute load average (the run time depends on what else the machine runs)."""
    try:
        return f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    except (OSError, AttributeError):
        return "unknown"
