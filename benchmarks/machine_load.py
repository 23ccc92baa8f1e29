"""Imported by every benchmark (after `pinned`): prints the machine's load average when the benchmark
starts and when it ends, and says whether the figures between were taken on a quiet machine.

A figure taken while other work ran measures the load, not the code: a run is labelled "loaded" when the
one-minute load average exceeded QUIET_LOAD at either end. Compare paths within one run (each benchmark
runs them side by side), never across runs taken at different loads.
"""

from __future__ import annotations

import atexit
import multiprocessing
import os
import sys

# Above this one-minute load average a 2-core machine has other work than the benchmark on it (a
# benchmark's own process adds about 1).
QUIET_LOAD = 1.5


def quiet(load: float) -> bool:
    return load <= QUIET_LOAD


def describe(start: tuple[float, float, float], end: tuple[float, float, float]) -> str:
    label = "quiet" if quiet(start[0]) and quiet(end[0]) else "LOADED: other work ran, the figures measure it too"
    return (
        f"load average (1, 5, 15 min) at start {start[0]:.2f} {start[1]:.2f} {start[2]:.2f}, "
        f"at end {end[0]:.2f} {end[1]:.2f} {end[2]:.2f}, on {os.cpu_count()} CPUs: {label}"
    )


START = os.getloadavg()
if multiprocessing.parent_process() is None:  # a benchmark's worker processes import it too: print once
    print(f"[{os.path.basename(sys.argv[0])}] load average at start {START[0]:.2f} {START[1]:.2f} {START[2]:.2f}")
    atexit.register(lambda: print(f"[{os.path.basename(sys.argv[0])}] {describe(START, os.getloadavg())}", flush=True))
