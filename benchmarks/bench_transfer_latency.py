"""transfer_node's latency from a ~/condition request to its published trajectories, under a 100 Hz
stream of source observations, for several inference paths in one run.

    python benchmarks/bench_transfer_latency.py [--calls 100] [--rate 100] [--points 100]
        [--model paper|small] [--paths knots,exact,old]

One transfer_node process (real DDS, Fast DDS on this host) per path runs the same model side by
side, its outputs remapped under /<path>:

    knots    transfer_node with decode_knots:=32: the decoders at 32 phases, a spline to the rest
    exact    transfer_node as installed (decode_knots 0): the batched pass at every point
    old      exact, with CorrespondenceModel.decode replaced by decode_reference (each target robot
             decoded on its own through the training path: the code before the batched pass)

This process publishes the source robot's JointState at `--rate` Hz to all, and calls their
~/condition in turn; the latency of a call is from sending the request to the arrival, at a
subscriber here, of the last of its trajectories (every target robot's). All nodes hear the same
stream and the same load, so each added path loads the others: compare within a run.

Goal: p99 under 20 ms. Prints p50, p99 and max per path beside the goal, the nodes' own
conditioning time (from their responses), and one JSON line.
"""

from __future__ import annotations

import pinned  # noqa: F401  (first: the CPU kernels are pinned before numpy and torch load)

# isort: split
import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "test"))

from corr_transfer.model.knots import RECOMMENDED_KNOTS  # noqa: E402

from ros_helpers import (  # noqa: E402
    PYTHON,
    NodeProcess,
    RosClient,
    joint_state,
    pick_domain_id,
    ros_args,
    train_synthetic_model,
)

GOAL_P99_MS = 20.0
OLD_PATH = (
    "import sys; from corr_transfer.model import correspondence as c; "
    "c.CorrespondenceModel.decode = c.CorrespondenceModel.decode_reference; "
    "from corr_transfer.nodes.transfer_node import main; sys.exit(main())"
)
PATHS = ("knots", "exact", "old")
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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--calls", type=int, default=100, help="~/condition calls per node")
    parser.add_argument("--rate", type=float, default=100.0, help="source observations per second")
    parser.add_argument("--points", type=int, default=100, help="points per published trajectory")
    parser.add_argument(
        "--model", choices=("paper", "small"), default="paper", help="paper-size network, or the tests' small one"
    )
    parser.add_argument("--paths", default="knots,exact", help=f"inference paths to run side by side, of {PATHS}")
    args = parser.parse_args()
    paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    if not paths or any(p not in PATHS for p in paths):
        parser.error(f"--paths: choose from {', '.join(PATHS)}, got {args.paths!r}")
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.data import synthetic
    from corr_transfer.nodes.common import LATCHED, SENSOR, SERVICE_QOS

    pick_domain_id()
    folder = Path(tempfile.mkdtemp(prefix="bench_latency_"))
    model = (paper_size_model if args.model == "paper" else train_synthetic_model)(folder / "model.safetensors")
    params = {
        "model": str(model),
        "source": "arm2",
        "points": args.points,
        "publish_std": False,
        "max_phase": 1e6,
        "max_stamp_age": 0.0,
    }
    nodes = {}
    for path in paths:
        node = f"transfer_node_{path}"
        remaps = ["-r", f"__node:={node}", *(a for topic in TARGETS for a in ("-r", f"{topic}:=/{path}{topic}"))]
        knots = {"decode_knots": RECOMMENDED_KNOTS} if path == "knots" else {}
        argv = ros_args(None, {**params, **knots})
        command = [PYTHON, "-c", OLD_PATH] if path == "old" else [PYTHON, "-m", "corr_transfer.nodes.transfer_node"]
        nodes[path] = (node, f"/{path}", NodeProcess([*command, *argv, *remaps], folder / f"{path}.log"))
    client = RosClient("latency_bench")
    arrivals: dict[str, list[float]] = {f"{prefix}{topic}": [] for _, prefix, _ in nodes.values() for topic in TARGETS}
    lock = threading.Condition()
    stop = threading.Event()

    def on_message(topic: str):
        def callback(msg) -> None:
            with lock:
                arrivals[topic].append(time.perf_counter())
                lock.notify_all()

        return callback

    try:
        for name, (_, _, proc) in nodes.items():
            assert proc.wait_for_log("ready", 120), f"{name}: {proc.log()}"
        for topic in arrivals:
            kind = JointTrajectory if "joint_trajectory" in topic else PathMsg
            client.node.create_subscription(kind, topic, on_message(topic), LATCHED)
        pub = client.publisher("/arm2/joint_states", JointState, SENSOR)
        client.wait_for_subscribers(pub, count=len(nodes))
        time.sleep(1.0)
        traj = synthetic.demonstrate(synthetic.tasks(1, seed=7)[0]).trajectories["arm2"]

        def stream() -> None:  # the source robot, at --rate Hz, stamped now, looping over its demonstration
            k, begin = 0, time.monotonic()
            while not stop.is_set():
                state = traj.states[k % len(traj.states)]
                pub.publish(joint_state(["shoulder", "elbow"], state, time.time()))
                k += 1
                time.sleep(max(0.0, begin + k / args.rate - time.monotonic()))

        cli = {
            name: client.node.create_client(Trigger, f"/{node}/condition", qos_profile=SERVICE_QOS)
            for name, (node, _, _) in nodes.items()
        }
        for c in cli.values():
            assert c.wait_for_service(timeout_sec=60)
        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        time.sleep(2.0)  # a couple of seconds of observations held before the first call

        def call(name: str) -> tuple[float, float | None]:
            _, prefix, _ = nodes[name]
            topics = [f"{prefix}{t}" for t in TARGETS]
            with lock:
                counts = {t: len(arrivals[t]) for t in topics}
            start = time.perf_counter()
            future = cli[name].call_async(Trigger.Request())
            deadline = start + 30.0
            with lock:
                while not all(len(arrivals[t]) > counts[t] for t in topics):
                    assert lock.wait(timeout=max(0.0, deadline - time.perf_counter())), f"{name}: no trajectory"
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
        stop.set()
        streamer.join(2)
        load = os.getloadavg()[0]
        print(
            f"{args.calls} ~/condition calls per node under a {args.rate:g} Hz source stream, {args.points} "
            f"points per trajectory, {args.model}-size model, 2 targets; load average {load:.1f} on "
            f"{os.cpu_count()} CPUs"
        )
        print(f"{'path':8} {'p50':>9} {'p99':>9} {'max':>9}  {'in-node p50':>11}  goal p99 < {GOAL_P99_MS:g} ms")
        result = {
            "calls": args.calls,
            "rate_hz": args.rate,
            "points": args.points,
            "model": args.model,
            "goal_p99_ms": GOAL_P99_MS,
            "load_average": round(load, 2),
            "paths": paths,
        }
        for name in nodes:
            s = stats(latency[name])
            node_ms = round(float(np.median(inside[name])), 2) if inside[name] else None
            s["node_condition_p50_ms"] = node_ms
            result[name] = s
            verdict = "met" if s["p99_ms"] < GOAL_P99_MS else "missed"
            print(
                f"{name:8} {s['p50_ms']:6.2f} ms {s['p99_ms']:6.2f} ms {s['max_ms']:6.2f} ms  "
                f"{node_ms if node_ms is not None else '-':>8} ms  {verdict}"
            )
        print(json.dumps(result))
    finally:
        stop.set()
        client.close()
        for _, _, proc in nodes.values():
            proc.stop()


if __name__ == "__main__":
    main()
