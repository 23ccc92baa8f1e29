"""transfer_node in online mode fed JointState at 1 kHz: lag, memory and CPU over time.

    python benchmarks/bench_online_load.py [--rate 1000] [--seconds 60]

The source messages are stamped with the wall clock when sent; the node reports on
~/status, once a second, the receive lag (its clock minus the stamp) of what it took,
how many observations it holds, and how long each re-conditioning took. This process
samples the node's resident memory and CPU time from /proc. "No growing lag" means the
last seconds' lag is like the first seconds'; "bounded memory" means RSS levels off
(the observation buffer decimates itself at `buffer_size`).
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
    feed_joint_states,
    pick_domain_id,
    proc_sample,
    train_synthetic_model,
)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rate", type=float, default=1000.0, help="JointState messages per second")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--buffer-size", type=int, default=20000)
    args = parser.parse_args()
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.nodes.common import LATCHED, RELIABLE, SENSOR

    pick_domain_id()
    folder = Path(tempfile.mkdtemp(prefix="bench_online_"))
    model = train_synthetic_model(folder / "model.safetensors")
    # max_phase is lifted: the source keeps going far past its demonstrated 4 s, which is the point here.
    node = NodeProcess.module(
        "transfer_node",
        folder / "node.log",
        params={
            "model": str(model),
            "source": "arm2",
            "online": True,
            "max_phase": 1e9,
            "buffer_size": args.buffer_size,
        },
    )
    client = RosClient("online_bench")
    try:
        assert node.wait_for_log("ready", 60), node.log()
        status = client.subscribe("/transfer_node/status", String, RELIABLE)
        published = client.subscribe("/arm3/joint_trajectory", JointTrajectory, LATCHED)
        pub = client.publisher("/arm2/joint_states", JointState, SENSOR)
        client.wait_for_subscribers(pub)
        time.sleep(1.0)
        client.clear("/transfer_node/status")
        cpu0 = proc_sample(node.proc.pid)[1]
        sent, wall, samples = feed_joint_states(pub, ["shoulder", "elbow"], args.rate, args.seconds, node.proc.pid)
        time.sleep(1.5)
        rss_end, cpu_end = proc_sample(node.proc.pid)
        with client._lock:
            reports = [json.loads(m.data) for _, m in status]
            republished = len(published)
        lags = [r["lag_s"] for r in reports if r["lag_s"]]
        received = reports[-1]["received"] if reports else 0
        rss = [s[1] for s in samples]
        p50 = [lag["p50"] * 1e3 for lag in lags]
        p99 = [lag["p99"] * 1e3 for lag in lags]
        head, tail = slice(0, max(1, len(p50) // 6)), slice(-max(1, len(p50) // 6), None)
        result = {
            "rate_hz": args.rate,
            "seconds": round(wall, 1),
            "sent": sent,
            "sent_rate_hz": round(sent / wall, 1),
            "received": received,
            "received_fraction": round(received / max(1, sent), 4),
            "held_at_end": reports[-1]["held"] if reports else None,
            "decimations": reports[-1]["decimations"] if reports else None,
            "republished": republished,
            "lag_p50_ms_first_vs_last": [round(float(np.mean(p50[head])), 2), round(float(np.mean(p50[tail])), 2)],
            "lag_p99_ms_first_vs_last": [round(float(np.mean(p99[head])), 2), round(float(np.mean(p99[tail])), 2)],
            # One value per ~10 s window: flat means no growing lag.
            "lag_p50_ms_by_window": [round(float(np.mean(w)), 2) for w in np.array_split(p50, max(1, len(p50) // 10))],
            "lag_max_ms": round(max(lag["max"] for lag in lags) * 1e3, 2) if lags else None,
            "condition_ms_p50": round(
                float(np.median([r["condition_ms"]["p50"] for r in reports if r["condition_ms"]])), 2
            ),
            "rss_mib_first_mid_last": [round(rss[0], 1), round(rss[len(rss) // 2], 1), round(rss_end, 1)],
            "cpu_percent_of_one_core": round(100.0 * (cpu_end - cpu0) / wall, 1),
        }
        print(json.dumps(result))
        print(
            f"{result['received']} of {sent} messages taken ({result['received_fraction']:.1%}); lag p50 "
            f"{result['lag_p50_ms_first_vs_last'][0]} -> {result['lag_p50_ms_first_vs_last'][1]} ms, p99 "
            f"{result['lag_p99_ms_first_vs_last'][0]} -> {result['lag_p99_ms_first_vs_last'][1]} ms (first vs last "
            f"sixth); RSS {result['rss_mib_first_mid_last']} MiB; "
            f"CPU {result['cpu_percent_of_one_core']} % of a core; {republished} republications"
        )
    finally:
        client.close()
        node.stop()


if __name__ == "__main__":
    main()
