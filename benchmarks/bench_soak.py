"""Soak of the whole loop: memory and latency over a long run (default 30 minutes; not in CI).

    python benchmarks/bench_soak.py [--minutes 30] [--window 5] [--retrain-every 10] [--real-time-factor 1]

Every node is its own process, as in test_nodes_loop: bridge_node (PyBullet, experiment C,
on /clock), recorder_node, trainer_node and transfer_node (following the trainer's
announced models). One cycle: reset the world, record the base demonstrating the task,
~/condition transfer_node on it, and let the bridge execute the arm's trajectory to its
end. Every `--retrain-every` minutes the trainer retrains on the first bags and the
transfer node switches to the new model mid-run.

Printed per window: cycles, failures, ~/condition latency p50/p99 (service round trip),
and each node's resident memory; at the end, last window against first as ratios.
"No growth" means ratios near 1.
"""

from __future__ import annotations

import machine_load  # noqa: F401  (prints the load average at start and end)
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "test"))

from ros_helpers import (  # noqa: E402
    NodeProcess,
    RosClient,
    bridge_events,
    pick_domain_id,
    proc_sample,
    wait_bridge_event,
    write_params,
)

SOURCE, TARGET = "base", "grasp_arm"
TASKS = ("C-test-00", "C-test-01", "C-test-02", "C-test-03")


def write_training_bags(folder: Path, count: int) -> None:
    from corr_transfer.data.dataset import write_demonstration
    from corr_transfer.sim.experiments import EXPERIMENTS

    exp = EXPERIMENTS["C"]
    for task in exp.train_tasks()[:count]:
        write_demonstration(folder / task.label, exp.demonstrate(task), exp.robot_set())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--window", type=float, default=5.0, help="minutes per reported window")
    parser.add_argument("--retrain-every", type=float, default=10.0, help="minutes between retrainings")
    parser.add_argument(
        "--real-time-factor",
        type=float,
        default=1.0,
        help="bridge speed (simulated seconds per wall second; 0: as fast as possible)",
    )
    args = parser.parse_args()
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    from corr_transfer.data.states import stamp_seconds
    from corr_transfer.model.checkpoint import load_model
    from corr_transfer.nodes.common import RELIABLE

    pick_domain_id()
    folder = Path(tempfile.mkdtemp(prefix="bench_soak_"))
    data, model = folder / "train", folder / "model.safetensors"
    print(f"writing training bags into {data} ...", flush=True)
    write_training_bags(data, 4)
    sim = {"use_sim_time": True}
    params = {
        "bridge_node": {
            "experiment": "C",
            "real_time_factor": args.real_time_factor,
            "publish_clock": True,
            "publish_rate": 30.0,
            "outcome_rate": 0.0,
            "pause_when_idle": True,
            "settle_time": 1.0,
            "demo_robots": SOURCE,
        },
        "recorder_node": {"robots": "robots_c.yaml", "output": str(folder / "recorded"), "record": SOURCE, **sim},
        "trainer_node": {
            "robots": "robots_c.yaml",
            "dataset": str(data),
            "output": str(model),
            "recipe": "defaults",
            "steps": 300,
            "eval_every": 100,
            "batch_size": 4,
            "encoder_layers": [32, 64, 64],
            "decoder_layers": [64, 64],
            "validation_fraction": 0.0,
            **sim,
        },
        "transfer_node": {"source": SOURCE, "model_topic": "/trainer_node/model", **sim},
    }
    procs = {
        name: NodeProcess.module(
            name, folder / f"{name}.log", params_file=write_params(folder / f"{name}.yaml", name, p)
        )
        for name, p in params.items()
    }
    client = RosClient("soak_bench")
    windows: list[dict] = []
    try:
        for proc in procs.values():
            assert proc.wait_for_log("ready", 60), proc.log()
        client.subscribe("/bridge_node/events", String, RELIABLE)
        client.subscribe("/trainer_node/progress", String, RELIABLE)
        client.subscribe("/clock", Clock, RELIABLE)
        client.clear("/clock")

        def retrain() -> None:
            client.clear("/trainer_node/progress")
            r = client.trigger("/trainer_node/train")
            assert r.success, r.message
            client.wait_for("/trainer_node/progress", 1, 600, predicate=lambda m: '"done"' in m.data)

        retrain()
        assert procs["transfer_node"].wait_for_log(f"model {model}", 60)
        duration = load_model(model).durations[TARGET]
        start = time.monotonic()
        last_retrain = start
        window: dict = {"latency": [], "cycles": 0, "failures": 0, "start": 0.0}
        cycle = 0
        while time.monotonic() - start < args.minutes * 60:
            if time.monotonic() - last_retrain > args.retrain_every * 60:
                retrain()
                last_retrain = time.monotonic()
            task = TASKS[cycle % len(TASKS)]
            cycle += 1
            try:
                assert client.set_parameters("bridge_node", task=task)[0].successful
                assert client.trigger("/bridge_node/reset_world").success
                since = len(bridge_events(client))
                assert client.trigger("/recorder_node/start").success
                assert client.trigger("/bridge_node/play_demo").success
                wait_bridge_event(client, "demo_finished", since, robot=SOURCE)
                assert client.trigger("/recorder_node/stop").success
                t0 = time.perf_counter()
                r = client.trigger("/transfer_node/condition")
                window["latency"].append(time.perf_counter() - t0)
                assert r.success, r.message
                command = wait_bridge_event(client, "command", since, robot=TARGET)
                end = command["time"] + duration  # the arm's trajectory runs to its end on the bridge's clock
                client.wait_for("/clock", 1, 120, predicate=lambda m, end=end: stamp_seconds(m.clock) >= end)
                window["cycles"] += 1
            except (AssertionError, TimeoutError) as exc:
                window["failures"] += 1
                print(f"cycle {cycle} failed: {exc}", flush=True)
            elapsed = time.monotonic() - start
            if elapsed - window["start"] >= args.window * 60:
                window["rss"] = {n: round(proc_sample(p.proc.pid)[0], 1) for n, p in procs.items()}
                lat = np.array(window["latency"]) * 1e3
                window["p50_ms"] = round(float(np.percentile(lat, 50)), 1) if len(lat) else None
                window["p99_ms"] = round(float(np.percentile(lat, 99)), 1) if len(lat) else None
                windows.append({k: v for k, v in window.items() if k != "latency"})
                print(json.dumps(windows[-1]), flush=True)
                window = {"latency": [], "cycles": 0, "failures": 0, "start": elapsed}
        alive = {n: p.alive() for n, p in procs.items()}
    finally:
        client.close()
        codes = {n: p.stop() for n, p in procs.items()}
    first, last = windows[0], windows[-1]
    summary = {
        "minutes": args.minutes,
        "windows": len(windows),
        "cycles": sum(w["cycles"] for w in windows),
        "failures": sum(w["failures"] for w in windows),
        "alive_at_end": alive,
        "exit_codes": codes,
        "rss_mib_first_vs_last": {n: [first["rss"][n], last["rss"][n]] for n in first["rss"]},
        "rss_ratio_last_over_first": {n: round(last["rss"][n] / first["rss"][n], 3) for n in first["rss"]},
        "condition_p50_ms_first_vs_last": [first["p50_ms"], last["p50_ms"]],
        "condition_p99_ms_first_vs_last": [first["p99_ms"], last["p99_ms"]],
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
