"""transfer_node's latency from a ~/condition request to its published trajectories, under a 100 Hz
stream of source observations, for several inference and publication paths in one run.

    python benchmarks/bench_transfer_latency.py [--calls 100] [--rate 100] [--points 100]
        [--model paper|small] [--paths exact] [--subscriber raw|python] [--one-at-a-time]
        [--before REV]

One transfer_node process (real DDS, Fast DDS on this host) per path, the same model in each, its
outputs remapped under /<path>:

    exact    transfer_node as installed (decode_knots 0): the batched pass at every point
    knots    transfer_node with decode_knots:=32: the decoders at 32 phases, a spline to the rest
    old      exact, with CorrespondenceModel.decode replaced by decode_reference (each target robot
             decoded on its own through the training path: the code before the batched pass)
    built    exact, its messages built afresh for every publication and converted by rclpy on publish
             (MessageTemplates off: the publication before issue 41)
    events   exact, spun by rclpy's EventsExecutor (rclpy.experimental, in C++) instead of the
             SingleThreadedExecutor nodes/common.run uses: what the Python executor's wake-ups cost
    frozen   exact, with gc.freeze() once the node is active (the model loaded): the collector then no
             longer walks the objects torch and the model made at start, whose full collections pause
             the process at random calls
    before   transfer_node as of the git revision `--before` (default BEFORE_LEAN_PATH, the last commit
             before the lean hot path of issue 41), with this tree's corr_transfer/model, so that both
             sides run the same inference

`--paths exact` alone is one node; a list runs those nodes side by side (all hear the same stream and
calls go to each in turn, so each added path loads the others: compare within a run), or one after
the other with `--one-at-a-time` (one node alive at a time; the machine's load may change between
them: the load average is printed beside each path's figures).

This process publishes the source robot's JointState at `--rate` Hz and calls the nodes' ~/condition
in turn; the nodes run with require_current_state:=false (nothing here publishes the targets' states:
a trajectory starts where the last one sent is, the first at its prediction). The latency of a call is
from sending the request to the arrival, at a subscriber here, of the last of its trajectories (every
target robot's). `--subscriber raw` (the default) takes the messages serialised (raw=True), as a C++
controller's subscription would see them, with no Python deserialisation counted; `python`
deserialises them into rclpy messages.

Goal (issue 41): p99 under 3 ms at a raw subscriber, one node, 100 points, 100 Hz stream. Prints p50,
p99 and max per path beside the goal, the nodes' own conditioning time (from their responses), the
load average (1, 5, 15 min) when each path's calls ended, "loaded" when the 1-min one is above
machine_load's 1.5 (other work on the machine, or these nodes themselves), and one JSON line.
"""

from __future__ import annotations

import machine_load  # prints the load average at start and end; its threshold labels the figures
import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

# The last commit before the lean hot path (issue 41): each splice sampled the last trajectory point by point.
BEFORE_LEAN_PATH = "e3a4c81"
REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "test"))

from corr_transfer.model.knots import RECOMMENDED_KNOTS  # noqa: E402

from ros_helpers import (  # noqa: E402
    PYTHON,
    NodeProcess,
    RosClient,
    joint_state,
    node_env,
    pick_domain_id,
    ros_args,
    train_synthetic_model,
)

GOAL_P99_MS = 3.0
MAIN = "from corr_transfer.nodes.transfer_node import main; sys.exit(main())"
# Each path's transfer_node: code run before the node's main (None: the module as installed), parameters.
PATHS = {
    "exact": (None, {}),
    "knots": (None, {"decode_knots": RECOMMENDED_KNOTS}),
    "old": (
        "from corr_transfer.model import correspondence as c; "
        "c.CorrespondenceModel.decode = c.CorrespondenceModel.decode_reference",
        {},
    ),
    "built": (
        "from corr_transfer.nodes import message_templates as t; t.MessageTemplates.template = lambda *a: None",
        {},
    ),
    "events": (
        "from corr_transfer.nodes import common; from rclpy.experimental import EventsExecutor; "
        "common.SingleThreadedExecutor = EventsExecutor",
        {},
    ),
    "frozen": (
        "import gc; from corr_transfer.nodes import transfer_node as n; activate = n.TransferNode.on_activate; "
        "n.TransferNode.on_activate = lambda self, state: (activate(self, state), gc.freeze())[0]",
        {},
    ),
    "before": (None, {}),  # run from before_tree()
}
TARGETS = {"/arm3/joint_trajectory": "trajectory_msgs/msg/JointTrajectory", "/base/plan": "nav_msgs/msg/Path"}


def paper_size_model(path: Path) -> Path:
    """The paper's network sizes on the synthetic robot set, trained a few steps (timing only)."""
    import torch

    from corr_transfer.data import synthetic
    from corr_transfer.model.checkpoint import save_model
    from corr_transfer.model.training import TrainConfig, train

    torch.set_num_threads(1)
    demos = [synthetic.demonstrate(t, start_time=10.0 * i) for i, t in enumerate(synthetic.tasks(6, seed=0))]
    result = train(demos, synthetic.robot_set(), TrainConfig(steps=20, eval_every=10), progress=False)
    return save_model(result.model, path)


def stats(values_ms: list[float]) -> dict:
    a = np.asarray(values_ms)
    return {
        "p50_ms": round(float(np.percentile(a, 50)), 2),
        "p99_ms": round(float(np.percentile(a, 99)), 2),
        "max_ms": round(float(a.max()), 2),
    }


def load_text(load: tuple[float, float, float]) -> str:
    return f"load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}" + ("" if machine_load.quiet(load[0]) else " loaded")


def before_tree(revision: str, folder: Path) -> Path:
    """A folder holding corr_transfer as of `revision`, its model/ this tree's (the same inference)."""
    out = folder / "before"
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", revision, "corr_transfer"], check=True, capture_output=True
    ).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(out, filter="data")
    shutil.rmtree(out / "corr_transfer" / "model")
    shutil.copytree(
        REPO / "corr_transfer" / "model", out / "corr_transfer" / "model", ignore=shutil.ignore_patterns("__pycache__")
    )
    return out


def start_node(path: str, params: dict, folder: Path, before: Path | None) -> tuple[str, NodeProcess]:
    node = f"transfer_node_{path}"
    remaps = ["-r", f"__node:={node}", *(a for topic in TARGETS for a in ("-r", f"{topic}:=/{path}{topic}"))]
    prelude, extra = PATHS[path]
    code = "import sys; " + (f"{prelude}; " if prelude else "") + MAIN
    argv = ros_args(None, {**params, **extra})
    env, cwd = None, None
    if path == "before":  # its corr_transfer first: python -c looks in the working folder, then PYTHONPATH
        env = node_env({"PYTHONPATH": f"{before}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"})
        cwd = before
    command = [PYTHON, "-c", code, *argv, *remaps]
    return node, NodeProcess(command, folder / f"{path}.log", env=env, cwd=cwd)


def measure(
    paths: list[str], args, client: RosClient, params: dict, folder: Path, before: Path | None
) -> dict[str, dict]:
    """Start one node per path, time args.calls ~/condition calls of each (in turn), stop them."""
    from nav_msgs.msg import Path as PathMsg
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.nodes.common import LATCHED, SERVICE_QOS

    nodes = {path: start_node(path, params, folder, before) for path in paths}
    arrivals: dict[str, list[float]] = {f"/{path}{topic}": [] for path in paths for topic in TARGETS}
    lock = threading.Condition()
    made = []

    def on_message(topic: str):
        def callback(msg) -> None:
            with lock:
                arrivals[topic].append(time.perf_counter())
                lock.notify_all()

        return callback

    try:
        for name, (_, proc) in nodes.items():
            assert proc.wait_for_log("ready", 120), f"{name}: {proc.log()}"
        for topic in arrivals:
            kind = JointTrajectory if "joint_trajectory" in topic else PathMsg
            made.append(
                client.node.create_subscription(kind, topic, on_message(topic), LATCHED, raw=args.subscriber == "raw")
            )
        cli = {
            name: client.node.create_client(Trigger, f"/{node}/condition", qos_profile=SERVICE_QOS)
            for name, (node, _) in nodes.items()
        }
        made += cli.values()
        for c in cli.values():
            assert c.wait_for_service(timeout_sec=60)
        time.sleep(2.0)  # a couple of seconds of observations held before the first call

        def call(name: str) -> tuple[float, float | None]:
            topics = [f"/{name}{t}" for t in TARGETS]
            with lock:
                counts = {t: len(arrivals[t]) for t in topics}
            start = time.perf_counter()
            future = cli[name].call_async(Trigger.Request())
            deadline = start + 30.0
            with lock:
                while not all(len(arrivals[t]) > counts[t] for t in topics):
                    if not lock.wait(timeout=max(0.0, deadline - time.perf_counter())):
                        raise AssertionError(f"{name}: no trajectory: {nodes[name][1].log()[-3000:]}")
                last = max(arrivals[t][counts[t]] for t in topics)
            while not future.done() and time.perf_counter() < deadline:
                time.sleep(0.0005)
            text = future.result().message
            assert future.result().success, text
            took = None
            if " in " in text and " ms" in text:
                try:
                    took = float(text.split(" in ")[1].split(" ms")[0])
                except ValueError:
                    pass
            return (last - start) * 1e3, took

        for _ in range(5):  # warm up: first inference, DDS matching, caches
            for name in nodes:
                call(name)
        latency = {name: [] for name in nodes}
        inside = {name: [] for name in nodes}
        for _ in range(args.calls):
            for name in nodes:  # in turn, so that all see the same load
                ms, took = call(name)
                latency[name].append(ms)
                if took is not None:
                    inside[name].append(took)
                time.sleep(0.02)
        load = os.getloadavg()
        results = {}
        for name in nodes:
            s = stats(latency[name])
            s["node_condition_p50_ms"] = round(float(np.median(inside[name])), 2) if inside[name] else None
            s["load_average"] = [round(x, 2) for x in load]
            results[name] = s
        return results
    finally:
        for entity in made:
            destroy = client.node.destroy_client if hasattr(entity, "call_async") else client.node.destroy_subscription
            destroy(entity)
        for _, proc in nodes.values():
            proc.stop()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--calls", type=int, default=100, help="~/condition calls per node")
    parser.add_argument("--rate", type=float, default=100.0, help="source observations per second")
    parser.add_argument("--points", type=int, default=100, help="points per published trajectory")
    parser.add_argument(
        "--model", choices=("paper", "small"), default="paper", help="paper-size network, or the tests' small one"
    )
    parser.add_argument("--paths", default="exact", help=f"transfer_node paths, comma-separated, of {', '.join(PATHS)}")
    parser.add_argument(
        "--subscriber",
        choices=("raw", "python"),
        default="raw",
        help="raw: serialised messages (what a C++ controller sees); python: deserialised by rclpy",
    )
    parser.add_argument("--one-at-a-time", action="store_true", help="one node alive at a time, path after path")
    parser.add_argument(
        "--before", default=BEFORE_LEAN_PATH, help="git revision of the `before` path's node (default: %(default)s)"
    )
    args = parser.parse_args()
    paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    if not paths or any(p not in PATHS for p in paths) or len(set(paths)) != len(paths):
        parser.error(f"--paths: choose from {', '.join(PATHS)}, each once, got {args.paths!r}")
    from sensor_msgs.msg import JointState

    from corr_transfer.data import synthetic
    from corr_transfer.nodes.common import SENSOR

    pick_domain_id()
    load_start = os.getloadavg()
    folder = Path(tempfile.mkdtemp(prefix="bench_latency_"))
    model = (paper_size_model if args.model == "paper" else train_synthetic_model)(folder / "model.safetensors")
    tree = before_tree(args.before, folder) if "before" in paths else None
    params = {
        "model": str(model),
        "source": "arm2",
        "points": args.points,
        "publish_std": False,
        "max_phase": 1e6,
        "max_stamp_age": 0.0,
        "require_current_state": False,
    }
    client = RosClient("latency_bench")
    stop = threading.Event()
    states = synthetic.demonstrate(synthetic.tasks(1, seed=7)[0]).trajectories["arm2"].states
    try:
        pub = client.publisher("/arm2/joint_states", JointState, SENSOR)

        def stream() -> None:  # the source robot, at --rate Hz, stamped now, looping over its demonstration
            k, begin = 0, time.monotonic()
            while not stop.is_set():
                pub.publish(joint_state(["shoulder", "elbow"], states[k % len(states)], time.time()))
                k += 1
                time.sleep(max(0.0, begin + k / args.rate - time.monotonic()))

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        results: dict[str, dict] = {}
        for group in [[p] for p in paths] if args.one_at_a_time else [paths]:
            results.update(measure(group, args, client, params, folder, tree))
        stop.set()
        streamer.join(2)
        side = "one at a time" if args.one_at_a_time or len(paths) == 1 else f"{len(paths)} nodes side by side"
        print(
            f"{args.calls} ~/condition calls per node ({side}) under a {args.rate:g} Hz source stream, "
            f"{args.points} points per trajectory, {args.model}-size model, 2 targets, {args.subscriber} "
            f"subscriber; {os.cpu_count()} CPUs, {load_text(load_start)} at the start"
        )
        print(
            f"{'path':8} {'p50':>9} {'p99':>9} {'max':>9}  {'in-node p50':>11}  goal p99 < {GOAL_P99_MS:g} ms"
            "  load average at the end"
        )
        summary = {
            "calls": args.calls,
            "rate_hz": args.rate,
            "points": args.points,
            "model": args.model,
            "subscriber": args.subscriber,
            "one_at_a_time": bool(args.one_at_a_time),
            "before": args.before if "before" in paths else None,
            "goal_p99_ms": GOAL_P99_MS,
            "load_average_start": [round(x, 2) for x in load_start],
            "paths": paths,
        }
        for name in paths:
            s = results[name]
            summary[name] = s
            node_ms = s["node_condition_p50_ms"]
            verdict = "met" if s["p99_ms"] < GOAL_P99_MS else "missed"
            print(
                f"{name:8} {s['p50_ms']:6.2f} ms {s['p99_ms']:6.2f} ms {s['max_ms']:6.2f} ms  "
                f"{node_ms if node_ms is not None else '-':>8} ms  {verdict:6}  {load_text(s['load_average'])}"
            )
        print(json.dumps(summary))
    finally:
        stop.set()
        client.close()


if __name__ == "__main__":
    main()
