"""The loop on simulated time (issue 40, item 8): bridge_node publishing /clock with use_sim_time:=true
itself, and transfer_node with use_sim_time:=true, complete a transfer over real DDS.

The bridge's clock is the /clock it publishes, so its simulation steps on a timer of the machine's steady
clock: on the node's (sim) clock that timer would wait for a /clock that only it can publish. Here the
source (the base) demonstrates a test task, transfer_node conditions on what it saw and sends the arm its
trajectory, and the bridge runs it to its end: the arm's controller reference, stamped on /clock, ends
held at the trajectory's last point, and the arm stands there.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest
import yaml

from corr_transfer.data.states import stamp_seconds
from corr_transfer.nodes.common import RELIABLE

from ros_helpers import (
    REPO,
    NodeProcess,
    RosClient,
    bridge_events,
    pick_domain_id,
    published_type,
    train_experiment_model,
    wait_bridge_event,
    write_params,
)

SOURCE, TARGET = "base", "grasp_arm"
SIM = {"use_sim_time": True}


@pytest.fixture(scope="module")
def client():
    from std_msgs.msg import String

    pick_domain_id()
    c = RosClient("sim_time_test_client")
    c.subscribe("/bridge_node/events", String, RELIABLE)
    yield c
    c.close()


@pytest.fixture(scope="module")
def nodes(tmp_path_factory, client):
    folder = tmp_path_factory.mktemp("sim_time")
    model = train_experiment_model(folder / "model.safetensors")  # plumbing, not accuracy
    # The tiny model's arm start is off by more than the default max_start_jump: plumbing is under test here.
    loose = yaml.safe_load((REPO / "config" / "robots_c.yaml").read_text())
    arm = next(r for r in loose["robots"] if r["name"] == TARGET)
    arm["max_start_jump"] = 3.0
    arm["velocity_limits"] = {j: 10.0 for j in arm["joints"]}
    (folder / "loose.yaml").write_text(yaml.safe_dump(loose, sort_keys=False))
    params = {
        "bridge_node": {
            "experiment": "C",
            "real_time_factor": 0.0,
            "publish_clock": True,
            "outcome_rate": 0.0,
            "demo_robots": SOURCE,
            "task": "C-test-00",
            **SIM,
        },
        "transfer_node": {"model": str(model), "source": SOURCE, "robots": str(folder / "loose.yaml"), **SIM},
    }
    procs = {}
    try:
        for name, p in params.items():
            params_file = write_params(folder / f"{name}.yaml", name, p)
            procs[name] = NodeProcess.module(name, folder / f"{name}.log", params_file)
            assert procs[name].wait_for_log("ready", 60), procs[name].log()
        yield procs
    finally:
        codes = {name: proc.stop(signal.SIGTERM) for name, proc in procs.items()}
    assert all(code == 0 for code in codes.values()), {n: p.log()[-3000:] for n, p in procs.items()}


def test_bridge_and_transfer_on_sim_time_complete_a_transfer(client, nodes):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.data.jtc import from_joint_trajectory
    from corr_transfer.nodes.bridge_node import controller_state_class

    state_class, _ = controller_state_class(published_type(nodes["bridge_node"].log()))
    client.subscribe("/clock", Clock, RELIABLE)
    client.subscribe(f"/{TARGET}/joint_states", JointState, RELIABLE)
    client.subscribe(f"/{TARGET}/joint_trajectory", JointTrajectory, RELIABLE)
    client.subscribe(f"/bridge_node/{TARGET}/controller_state", state_class, RELIABLE)
    # The bridge's tick runs: simulated time advances though the bridge itself runs on it.
    first = stamp_seconds(client.wait_for("/clock")[-1].clock)
    client.wait_for("/clock", 1, 30, predicate=lambda m: stamp_seconds(m.clock) > first + 1.0)
    assert client.trigger("/bridge_node/reset_world").success
    assert client.trigger("/transfer_node/reset").success
    since = len(bridge_events(client))
    assert client.trigger("/bridge_node/play_demo").success
    wait_bridge_event(client, "demo_finished", since, robot=SOURCE)
    r = client.trigger("/transfer_node/condition")
    assert r.success and f"{TARGET} on /{TARGET}/joint_trajectory" in r.message, r.message
    command = wait_bridge_event(client, "command", since, robot=TARGET)
    before = np.array(client.wait_for(f"/{TARGET}/joint_states")[-1].position)
    sent = client.wait_for(f"/{TARGET}/joint_trajectory")[-1]
    # transfer_node stamped it on the bridge's clock (simulated seconds, not the wall's ~1.7e9).
    sim_now = stamp_seconds(client.wait_for("/clock")[-1].clock)
    stamp = stamp_seconds(sent.header.stamp)
    assert stamp == 0.0 or abs(stamp - sim_now) < 60.0, (stamp, sim_now)
    client.wait_for("/clock", 1, 120, predicate=lambda m: stamp_seconds(m.clock) > command["end"] + 1.0)
    joints = list(sent.joint_names)
    last = from_joint_trajectory(sent, joints).positions[-1]
    state = client.wait_for(f"/bridge_node/{TARGET}/controller_state")[-1]
    assert stamp_seconds(state.header.stamp) > command["end"]  # on /clock, past the trajectory's end
    reference = np.array((state.reference if hasattr(state, "reference") else state.points[0]).positions)
    assert np.allclose(reference, last, atol=1e-9), (reference, last)  # run to its end, the last point held
    position = np.array(client.wait_for(f"/{TARGET}/joint_states")[-1].position)
    arm = [i for i, j in enumerate(joints) if j != "gripper"]
    moved, missed = np.abs(last[arm] - before[arm]).max(), np.abs(position[arm] - last[arm]).max()
    print(f"sim time transfer: the arm moved {moved:.3f} rad to {missed:.5f} rad from the trajectory's last point")
    assert moved > 0.1 and missed < 0.05
