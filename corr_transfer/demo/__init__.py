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

# Training steps per experiment: chosen so the default run fits in ~10 minutes on
# 2 cores (model selection on held-out demonstrations keeps the best step anyway).
DEFAULT_STEPS = 2000
QUICK_STEPS = 300
TIME_GOAL_S = {False: 600.0, True: 120.0}  # the run-time goals: default, --quick
ALL_SECTIONS = ("A", "B", "C", "external")
QUICK_SECTIONS = ("C",)


def parse_sections(text: str | None, quick: bool) -> list[str]:
    if not text:
        return list(QUICK_SECTIONS if quick else ALL_SECTIONS)
    sections = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in sections if s not in ALL_SECTIONS]
    if unknown:
        raise ValueError(f"--experiments: unknown {unknown} (choose from {', '.join(ALL_SECTIONS)})")
    return sections


def run_demo(args: argparse.Namespace) -> int:
    import torch

    from corr_transfer.demo.experiments import DemoSettings, Goal, goal_table, run_experiment
    from corr_transfer.demo.external_data import run_external

    # One thread: these networks are small, and on a shared 2-core machine two threads
    # wait on each other (measured under load: 78-154 ms per B training step with one thread,
    # 266-701 ms with two; at load ~2 one thread trained C at 33 steps/s, two threads 35 on a quiet machine).
    torch.set_num_threads(1)
    sections = parse_sections(args.experiments, args.quick)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else Path.home() / ".cache" / "corr_transfer"
    cache.mkdir(parents=True, exist_ok=True)
    steps = args.steps or (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    settings = DemoSettings(steps=steps, seed=args.seed, out=out, cache=cache, progress=not args.no_progress,
                            b_test_tasks=1 if args.quick else None)
    start, load_at_start = time.perf_counter(), _load()
    head = ["# corr_transfer demo report", "",
            f"`corr-transfer demo{' --quick' if args.quick else ''}`: {steps} training steps per model, seed "
            f"{args.seed}, sections {', '.join(sections)}. Every figure below was measured in this run.", ""]
    lines: list[str] = []
    goals: list[Goal] = []
    timings = []
    report = out / "README.md"

    def goals_section() -> list[str]:
        return ["## Goals (the issue's) and what this run achieved", "",
                "Means over this run's test transfers (one seed); a missed goal says by how much.", "",
                *goal_table(goals)]

    for section in sections:
        t0 = time.perf_counter()
        print(f"[demo] {section} ...", flush=True)
        if section == "external":
            lines += run_external(out, cache, steps, args.seed, not args.no_progress)
        else:
            section_lines, _, section_goals = run_experiment(section, settings)
            lines += section_lines
            goals += section_goals
        timings.append((section, time.perf_counter() - t0))
        report.write_text("\n".join(head + goals_section() + lines))  # keep what is done if a later stage fails
    total = time.perf_counter() - start
    limit = TIME_GOAL_S[bool(args.quick)]
    if set(sections) == set(QUICK_SECTIONS if args.quick else ALL_SECTIONS) and steps == (
            QUICK_STEPS if args.quick else DEFAULT_STEPS):
        goals.append(Goal(f"run time ({'--quick' if args.quick else 'default'})", f"< {limit:.0f} s",
                          f"{total:.0f} s", total < limit, f"{total - limit:.0f} s over"))
    lines += ["## Run time", "", f"Machine load (1-minute average): {load_at_start} at the start, {_load()} at the end "
              "(the machine may be shared: other work slows this run).", "",
              "| section | seconds |", "|---|---|"]
    lines += [f"| {s} | {t:.0f} |" for s, t in timings] + [f"| total | {total:.0f} |", ""]
    lines = head + goals_section() + lines
    report.write_text("\n".join(lines))
    print("\n".join(lines))
    print(f"[demo] report written to {report} ({total:.0f} s)")
    return 0


def _load() -> str:
    """The 1-minute load average (the run time depends on what else the machine runs)."""
    try:
        return f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    except (OSError, AttributeError):
        return "unknown"
