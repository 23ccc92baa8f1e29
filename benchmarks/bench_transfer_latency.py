"""Latency from a ~/condition request to the trajectory arriving at a subscriber in another process.

    python benchmarks/bench_transfer_latency.py [--calls 200] [--observations 50]

transfer_node runs as its own process (real DDS, Fast DDS on this host); this process
holds the service client and the subscriber. Goal: p99 under 20 ms.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "test"))

from ros_helpers import NodeProcess, RosClient, joint_state, pick_domain_id, train_synthetic_model  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--observations", type=int, default=50, help="source observations held")
    parser.add_argument("--points", type=int, default=100, help="points per published trajectory")
    args = parser.parse_args()
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.data import synthetic
    from corr_transfer.nodes.common import SENSOR

    pick_domain_id()
    folder = Path(tempfile.mkdtemp(prefix="bench_latency_"))
    model = train_synthetic_model(folder / "model.safetensors")
    node = NodeProcess.module("transfer_node", folder / "node.log",
                              params={"model": str(model), "source": "arm2", "points": args.points,
                                      "publish_std": False})
    client = RosClient("latency_bench")
    arrived = threading.Event()
    stamps: list[float] = []

    def on_trajectory(msg) -> None:
        stamps.append(time.perf_counter())
        arrived.set()

    try:
        assert node.wait_for_log("ready", 60), node.log()
        from corr_transfer.nodes.common import LATCHED

        client.node.create_subscription(JointTrajectory, "/arm3/joint_trajectory", on_trajectory, LATCHED)
        pub = client.publisher("/arm2/joint_states", JointState, SENSOR)
        client.wait_for_subscribers(pub)
        time.sleep(1.0)
        # Stamped as if just demonstrated: the node skips stamps far from its clock.
        traj = synthetic.demonstrate(synthetic.tasks(1, seed=7)[0], start_time=time.time() - 10.0).trajectories["arm2"]
        for i in np.linspace(0, len(traj.stamps) - 1, args.observations).astype(int):
            pub.publish(joint_state(["shoulder", "elbow"], traj.states[i], traj.stamps[i]))
            time.sleep(0.002)
        cli = client.node.create_client(Trigger, "/transfer_node/condition")
        assert cli.wait_for_service(timeout_sec=30)
        # Warm up (first inference, DDS matching of the subscriber).
        for _ in range(5):
            arrived.clear()
            cli.call_async(Trigger.Request())
            assert arrived.wait(30)
        latencies, node_ms = [], []
        for _ in range(args.calls):
            arrived.clear()
            count = len(stamps)
            start = time.perf_counter()
            future = cli.call_async(Trigger.Request())
            assert arrived.wait(30), "no trajectory arrived"
            latencies.append(stamps[count] - start)
            while not future.done():
                time.sleep(0.0005)
            text = future.result().message
            node_ms.append(float(text.split(" in ")[1].split(" ms")[0]))
            time.sleep(0.005)
        lat = np.array(latencies) * 1e3
        result = {"calls": args.calls, "observations": args.observations, "points": args.points,
                  "p50_ms": round(float(np.percentile(lat, 50)), 2), "p99_ms": round(float(np.percentile(lat, 99)), 2),
                  "max_ms": round(float(lat.max()), 2), "node_condition_p50_ms": round(float(np.median(node_ms)), 2),
                  "goal_p99_ms": 20.0}
        print(json.dumps(result))
        print(f"request -> trajectory at a subscriber in another process: p50 {result['p50_ms']} ms, "
              f"p99 {result['p99_ms']} ms (goal p99 < 20 ms); in-node conditioning p50 "
              f"{result['node_condition_p50_ms']} ms")
    finally:
        client.close()
        node.stop()


if __name__ == "__main__":
    main()
