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

from corr_transfer.demo.sections import SectionResult, run_sections

# Training steps per experiment: chosen so the default run fits in ~10 minutes on
# 2 cores (model selection on held-out demonstrations keeps the best step anyway).
DEFAULT_STEPS = 2000
QUICK_STEPS = 300
TIME_GOAL_S = {False: 600.0, True: 120.0}  # the run-time goals: default, --quick
ALL_SECTIONS = ("A", "B", "C", "external")
QUICK_SECTIONS = ("C",)


# A section that runs as two, so that the second can go to another worker: B's ProMP baseline.
COMPANION_SECTIONS = {"B": "B-promp"}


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


def default_jobs(sections: list[str]) -> int:
    """One worker process per CPU, no more than there are sections."""
    return max(1, min(os.cpu_count() or 1, len(sections)))


def run_demo(args: argparse.Namespace) -> int:
    sections = parse_sections(args.experiments, args.quick)
    jobs = default_jobs(sections) if args.jobs is None else args.jobs
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    jobs = min(jobs, len(sections))
    how = "one after another in one process" if jobs == 1 else f"in {jobs} worker processes in parallel"
    from corr_transfer.demo.experiments import (  # PyBullet, torch: after the checks
        B_STEPS_FACTOR,
        C_STEPS_FACTOR,
        DemoSettings,
        Goal,
        goal_table,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else Path.home() / ".cache" / "corr_transfer"
    cache.mkdir(parents=True, exist_ok=True)
    steps = args.steps or (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    settings = DemoSettings(steps=steps, seed=args.seed, out=out, cache=cache, progress=not args.no_progress,
                            task_cap=1 if args.quick else None)
    from corr_transfer.demo.machine import reference_step_ms
    from corr_transfer.kernels import cpu_model, kernel_description

    step_at_start = reference_step_ms()  # before any section: how fast the machine is now (demo/machine.py)
    start, load_at_start = time.perf_counter(), _load()
    head = ["# corr_transfer demo report", "",
            f"`corr-transfer demo{' --quick' if args.quick else ''}`: {steps} training steps per model "
            f"(B: {B_STEPS_FACTOR}x that, C: {C_STEPS_FACTOR}x), seed {args.seed}, sections {', '.join(sections)}, "
            f"run {how}. "
            "Every figure below was measured in this run, on this CPU and kernel set: "
            f"{cpu_model()}, {kernel_description()}. Other kernels round differently and train other models "
            "(corr_transfer/kernels.py).", ""]
    done: dict[str, SectionResult] = {}
    extra_goals: list[Goal] = []
    report = out / "README.md"

    def write_report(extra: list[str] = ()) -> list[str]:
        goals = [g for s in sections if s in done for g in done[s].goals]
        body = [line for s in sections if s in done for line in done[s].lines]
        lines = head + ["## Goals (the issue's) and what this run achieved", "",
                        "Means over this run's test transfers (one seed); a missed goal says by how much.", "",
                        *goal_table(goals + list(extra_goals))] + body + list(extra)
        report.write_text("\n".join(lines))  # keep what is done if a later section fails
        return lines

    for section, result in run_sections(sections, settings, jobs):
        done[section] = result
        print(f"[demo] {section} done ({result.seconds:.0f} s)", flush=True)
        write_report()
    total = time.perf_counter() - start
    step_at_end = reference_step_ms()
    speed = (f"a reference training step (B's network, one thread, no section running) took "
             f"{step_at_start:.0f} ms at the start and {step_at_end:.0f} ms at the end")
    limit = TIME_GOAL_S[bool(args.quick)]
    if set(sections) == set(parse_sections(None, args.quick)) and steps == (
            QUICK_STEPS if args.quick else DEFAULT_STEPS):
        extra_goals.append(Goal(f"run time ({'--quick' if args.quick else 'default'})", f"< {limit:.0f} s",
                                f"{total:.0f} s", total < limit, f"{total - limit:.0f} s over; {speed}"))
    timing = ["## Run time", "",
              f"Machine load (1-minute average): {load_at_start} at the start, {_load()} at the end "
              "(the machine may be shared: other work slows this run). "
              f"Sections ran {how}, one torch thread each; the total is wall time. The machine's speed "
              f"varies by itself, whatever its load: {speed} (demo/machine.py).", "",
              "| section | seconds |", "|---|---|"]
    timing += [f"| {s} | {done[s].seconds:.0f} |" for s in sections] + [f"| total (wall) | {total:.0f} |", ""]
    lines = write_report(timing)
    print("\n".join(lines))
    print(f"[demo] report written to {report} ({total:.0f} s)")
    return 0


def _load() -> str:
    """The 1-minute load average (the run time depends on what else the machine runs)."""
    try:
        return f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    except (OSError, AttributeError):
        return "unknown"
