"""`corr-transfer demo`: the main job on the embedded default.

Builds the paper's three experiments' datasets in PyBullet (cached), trains blend
and the baselines, transfers in both directions, executes in simulation, and
writes a report folder (README.md + PNG plots) with the paper's figures beside ours.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

# Training steps per experiment: chosen so the default run fits in ~10 minutes on
# 2 cores (model selection on held-out demonstrations keeps the best step anyway).
DEFAULT_STEPS = 2000
QUICK_STEPS = 300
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
    from corr_transfer.demo.experiments import DemoSettings, run_experiment
    from corr_transfer.demo.external_data import run_external

    sections = parse_sections(args.experiments, args.quick)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else Path.home() / ".cache" / "corr_transfer"
    cache.mkdir(parents=True, exist_ok=True)
    steps = args.steps or (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    settings = DemoSettings(steps=steps, seed=args.seed, out=out, cache=cache, progress=not args.no_progress,
                            b_test_tasks=1 if args.quick else None)
    start = time.perf_counter()
    lines = ["# corr_transfer demo report", "",
             f"`corr-transfer demo{' --quick' if args.quick else ''}`: {steps} training steps per model, seed "
             f"{args.seed}, sections {', '.join(sections)}. Every figure below was measured in this run.", ""]
    timings = []
    for section in sections:
        t0 = time.perf_counter()
        print(f"[demo] {section} ...", flush=True)
        if section == "external":
            lines += run_external(out, cache, steps, args.seed, not args.no_progress)
        else:
            lines += run_experiment(section, settings)[0]
        timings.append((section, time.perf_counter() - t0))
        (out / "README.md").write_text("\n".join(lines))  # keep what is done if a later stage fails
    total = time.perf_counter() - start
    lines += ["## Run time", "", "| section | seconds |", "|---|---|"]
    lines += [f"| {s} | {t:.0f} |" for s, t in timings] + [f"| total | {total:.0f} |", ""]
    report = out / "README.md"
    report.write_text("\n".join(lines))
    print("\n".join(lines))
    print(f"[demo] report written to {report} ({total:.0f} s)")
    return 0
