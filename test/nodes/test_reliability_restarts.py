"""Faults between nodes, over real DDS with real PyBullet (RELIABILITY.md, "restarts" and "signals" rows).

- bridge_node killed (SIGKILL) and restarted while transfer_node runs, and the other way
  round: the survivor keeps working and the loop resumes without manual steps (no
  ~/reset: the restarted simulator's clock starts again at zero, and transfer_node
  forgets its observations by itself when its clock jumps back);
- SIGINT and SIGTERM: clean exit (status 0), no traceback, files closed.
"""

from __future__ import annotations

import signal
import time

import pytest

from ros_helpers import (
    NodeProcess,
    RosClient,
    bridge_events,
    pick_domain_id,
    train_experiment_model,
    wait_bridge_event,
    write_params,
)

SOURCE, TARGET = "base", "grasp_arm"
TASK = "C-test-00"
BRIDGE = {
    "experiment": "C",
    "real_time_factor": 0.0,
    "publish_clock": True,
    "publish_rate": 30.0,
    "outcome_rate": 0.0,
    "pause_when_idle": True,
    "settle_time": 0.5,
    "demo_robots": SOURCE,
    "task": TASK,
}


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return train_experiment_model(tmp_path_factory.mktemp("c_model") / "model.safetensors")


@pytest.fixture(scope="module")
def client():
    from std_msgs.msg import String

    from corr_transfer.nodes.common import RELIABLE

    pick_domain_id()
    c = RosClient("restart_test_client")
    c.subscribe("/bridge_node/events", String, RELIABLE)
    yield c
    c.close()


def start(name: str, folder, params: dict, tag: str) -> NodeProcess:
    proc = NodeProcess.module(
        name, folder / f"{name}_{tag}.log", params_file=write_params(folder / f"{name}_{tag}.yaml", name, params)
    )
    assert proc.wait_for_log("ready", 60), proc.log()
    return proc


def endpoints(client, topic: str, kind: str) -> set[bytes]:
    infos = (
        client.node.get_publishers_info_by_topic(topic)
        if kind == "publisher"
        else client.node.get_subscriptions_info_by_topic(topic)
    )
    return {bytes(i.endpoint_gid) for i in infos}


def wait_for_new_endpoint(client, kind: str, old: set[bytes], timeout: float = 60.0) -> None:
    """Wait until a restarted node's publisher/subscriber on the source topic is discovered.

    The dead node's endpoint can linger in the graph, so only a GID not seen before
    counts; then a moment more for the other node to match it (best-effort data sent
    before matching is lost, as with any DDS subscriber that starts late).
    """
    topic = f"/{SOURCE}/odom"
    deadline = time.monotonic() + timeout
    while not endpoints(client, topic, kind) - old:
        if time.monotonic() > deadline:
            raise TimeoutError(f"no new {kind} on {topic} within {timeout} s")
        time.sleep(0.1)
    time.sleep(1.5)


def one_transfer(client) -> str:
    """The source demonstrates the task in the bridge, transfer_node conditions, the bridge runs the target.

    No ~/reset of transfer_node anywhere: the loop must resume by itself after restarts.
    """
    deadline = time.monotonic() + 30
    while True:  # a freshly started bridge may not have its services matched yet
        try:
            r = client.trigger("/bridge_node/reset_world", timeout=10)
            break
        except TimeoutError:
            if time.monotonic() > deadline:
                raise
    assert r.success, r.message
    since = len(bridge_events(client))
    r = client.trigger("/bridge_node/play_demo")
    assert r.success, r.message
    wait_bridge_event(client, "demo_finished", since, robot=SOURCE)
    time.sleep(0.3)  # the last state messages are in flight
    r = client.trigger("/transfer_node/condition")
    assert r.success, r.message
    assert f"{TARGET} on /{TARGET}/joint_trajectory" in r.message
    command = wait_bridge_event(client, "command", since, robot=TARGET)
    assert command["late"] < 1.0, command  # the trajectory is on the new clock, not an old one
    return r.message


def loose_robots(path):
    """Experiment C's robot set with a max_start_jump the tiny test model's start (0.6 rad from the arm's
    demonstrated start after 60 steps) stays within; the default 0.5 rad would refuse it."""
    import yaml

    from corr_transfer.sim.experiments import EXPERIMENTS

    spec = EXPERIMENTS["C"].robot_set().to_dict()
    for robot in spec["robots"]:
        robot["max_start_jump"] = 3.0
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def test_bridge_and_transfer_restarts_resume_the_loop(client, model, tmp_path):
    # With pause_when_idle the target arm, idle while the source demonstrates, publishes no state: its last
    # one (after the reset) is seconds old when transfer_node conditions, past the 1 s max_state_age default.
    transfer_params = {
        "model": str(model),
        "source": SOURCE,
        "use_sim_time": True,
        "max_state_age": 60.0,
        "robots": str(loose_robots(tmp_path / "loose.yaml")),
    }
    bridge = start("bridge_node", tmp_path, BRIDGE, "first")
    transfer = start("transfer_node", tmp_path, transfer_params, "first")
    procs = [bridge, transfer]
    try:
        wait_for_new_endpoint(client, "publisher", set())
        wait_for_new_endpoint(client, "subscriber", set())
        first = one_transfer(client)
        held = first.split(" of ")[1].split()[0]

        # 1. The bridge dies; transfer_node keeps answering (it still holds the observations).
        old_publishers = endpoints(client, f"/{SOURCE}/odom", "publisher")
        bridge.proc.kill()
        bridge.proc.wait(10)
        r = client.trigger("/transfer_node/condition")
        assert r.success and f" of {held} observation(s)" in r.message, r.message
        assert transfer.alive()
        # A new bridge: it must not run the latched trajectory of the old world, and the loop resumes.
        bridge = start("bridge_node", tmp_path, BRIDGE, "second")
        procs.append(bridge)
        wait_for_new_endpoint(client, "publisher", old_publishers)
        since = len(bridge_events(client))
        time.sleep(1.0)
        assert not [e for e in bridge_events(client)[since:] if e["event"] == "command"], "an old trajectory ran"
        second = one_transfer(client)
        assert transfer.wait_for_log("the clock jumped back", 10), transfer.log()
        # Only the new demonstration's observations were used (the old ones were forgotten).
        assert second.split(" of ")[1].split()[0] == held, (first, second)

        # 2. transfer_node dies; the bridge keeps simulating and answering; a new transfer_node picks up.
        old_subscribers = endpoints(client, f"/{SOURCE}/odom", "subscriber")
        transfer.proc.kill()
        transfer.proc.wait(10)
        r = client.trigger("/bridge_node/reset_world")
        assert r.success and bridge.alive(), r.message
        transfer = start("transfer_node", tmp_path, transfer_params, "second")
        procs.append(transfer)
        wait_for_new_endpoint(client, "subscriber", old_subscribers)
        # Discovered is not matched: on a loaded machine the new subscription met the bridge's publisher
        # 2.6 s after start, and missed the first 0.7 s of the demonstration. The node logs the match.
        assert transfer.wait_for_log(f"/{SOURCE}/odom: 1 publisher(s) matched", 60), transfer.log()
        third = one_transfer(client)
        assert third.split(" of ")[1].split()[0] == held, (first, third)
        for proc in (bridge, transfer):
            assert "Traceback" not in proc.log(), proc.log()
    finally:
        for proc in procs:
            proc.stop()


# -------------------------------------------------------------------------- signals


def _trainer_params(tmp_path) -> dict:
    import yaml

    from corr_transfer.data import synthetic
    from corr_transfer.data.dataset import write_demonstration

    robots = synthetic.robot_set()
    for i, task in enumerate(synthetic.tasks(4, seed=5)):
        write_demonstration(tmp_path / "data" / f"demo_{i}", synthetic.demonstrate(task, 10.0 * i), robots)
    (tmp_path / "robots.yaml").write_text(yaml.safe_dump(robots.to_dict(), sort_keys=False))
    return {
        "dataset": str(tmp_path / "data"),
        "robots": str(tmp_path / "robots.yaml"),
        "recipe": "defaults",
        "output": str(tmp_path / "model.safetensors"),
        "steps": 100000,
        "eval_every": 10,
        "batch_size": 4,
        "encoder_layers": [16, 16],
        "decoder_layers": [16, 16],
    }


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("name", ["transfer_node", "bridge_node", "trainer_node"])
def test_signals_stop_cleanly(name, sig, client, model, tmp_path):
    """Each node, busy (the trainer mid-training, the bridge simulating), exits 0 without a traceback."""
    params = {
        "transfer_node": {"model": str(model), "source": SOURCE},
        "bridge_node": {**BRIDGE, "pause_when_idle": False, "real_time_factor": 1.0},
    }.get(name)
    proc = start(name, tmp_path, params if params is not None else _trainer_params(tmp_path), "signal")
    try:
        if name == "trainer_node":
            r = client.trigger("/trainer_node/train")
            assert r.success, r.message
            assert proc.wait_for_log("step ", 60), proc.log()
        else:
            time.sleep(1.0)
    finally:
        code = proc.stop(sig)
    log = proc.log()
    assert code == 0, log
    assert "Traceback" not in log and f"shutting down ({sig.name})" in log, log
    if name == "trainer_node":
        assert "cancelling the running training" in log
        assert not list(tmp_path.glob("*.tmp*")), list(tmp_path.iterdir())  # no half-written model left
