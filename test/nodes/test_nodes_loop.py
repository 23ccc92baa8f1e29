"""The whole loop over real DDS, every node its own process, driven through ROS alone.

bridge_node (PyBullet, experiment C, faster than real time on the /clock it publishes, every node with
use_sim_time:=true, as loop.launch.py use_sim_time:=true starts them) plays the scripted
demonstrations; recorder_node records them as bags; trainer_node trains on those bags and
announces the model; transfer_node (following the announcement) watches the base do a new
task instance and sends the arm its trajectory; the bridge executes it and reports the
cup's outcome, which must be within the simulation's tolerance (Outcome.success: the cup
within 5 cm of its goal).

1. ~/condition after the source's demonstration;  2. `online: true`, no service call.
"""

from __future__ import annotations

import json
import signal
import time

import pytest

from ros_helpers import NodeProcess, RosClient, bridge_events, pick_domain_id, wait_bridge_event, write_params

EXPERIMENT = "C"
SOURCE, TARGET = "base", "grasp_arm"
TEST_TASK = "C-test-01"  # a direction drawn from the demo's test-task stream (sim/tasks.py)
SIM = {"use_sim_time": True}


def sim_tasks():
    from corr_transfer.sim.experiments import EXPERIMENTS

    return [t.label for t in EXPERIMENTS[EXPERIMENT].train_tasks()]


@pytest.fixture(scope="module")
def client():
    from std_msgs.msg import String

    from corr_transfer.nodes.common import RELIABLE

    pick_domain_id()
    c = RosClient("loop_test_client")
    for topic in ("/bridge_node/events", "/bridge_node/outcome", "/trainer_node/progress"):
        c.subscribe(topic, String, RELIABLE)
    yield c
    c.close()


@pytest.fixture(scope="module")
def nodes(tmp_path_factory, client):
    folder = tmp_path_factory.mktemp("loop")
    data, model = folder / "data", folder / "model.safetensors"
    params = {
        # As fast as the machine goes, on /clock; simulating only while something runs, so that a
        # recording holds exactly one demonstration (no idle lead-in or tail to skew its phase).
        # use_sim_time as loop.launch.py gives it: the bridge runs on the /clock it publishes itself.
        "bridge_node": {
            "experiment": EXPERIMENT,
            "real_time_factor": 0.0,
            "publish_clock": True,
            "publish_rate": 30.0,
            "outcome_rate": 4.0,
            "pause_when_idle": True,
            "settle_time": 2.0,
            **SIM,
        },
        # One recorder per robot, each recording its robot's demonstration alone: a robot's phase
        # runs from its first to its last message, so the arm must not be recorded standing idle
        # while the slower base finishes. The task label pairs the two bags.
        "rec_base": {"robots": "robots_c.yaml", "output": str(data), "record": SOURCE, **SIM},
        "rec_arm": {"robots": "robots_c.yaml", "output": str(data), "record": TARGET, **SIM},
        # C's preset as `demo --quick` trains it (config/train/experiment_c.yaml at 300/2000 of its
        # steps and squared-error warm-up): the loop is under test here, not the preset's accuracy.
        "trainer_node": {
            "robots": "robots_c.yaml",
            "dataset": str(data),
            "output": str(model),
            "recipe": "experiment_c",
            "steps": 600,
            "mse_warmup": 450,
            "eval_every": 100,
            "validation_fraction": 0.0,
            **SIM,
        },
        # With pause_when_idle the arm, idle while the base demonstrates, publishes no state for that
        # long (its last one stays true): a state age limit shorter than the demonstration would refuse it.
        "transfer_node": {"source": SOURCE, "model_topic": "/trainer_node/model", "max_state_age": 60.0, **SIM},
    }
    procs = {}
    try:
        for name, p in params.items():
            module = "recorder_node" if name.startswith("rec_") else name
            procs[name] = NodeProcess.module(
                module, folder / f"{name}.log", name=name, params_file=write_params(folder / f"{name}.yaml", name, p)
            )
        for proc in procs.values():
            assert proc.wait_for_log("ready", 60), proc.log()
        yield procs, data, model
    finally:
        for proc in procs.values():
            proc.stop(signal.SIGINT)
    for name, proc in procs.items():
        assert proc.proc.returncode == 0, f"{name} did not stop cleanly:\n{proc.log()[-3000:]}"


def wait_event(client, event, since, timeout=120.0, **fields):
    return wait_bridge_event(client, event, since, timeout, **fields)


def events_so_far(client) -> int:
    return len(bridge_events(client))


def outcome_after(client, sim_time, timeout=120.0):
    """The bridge's first task outcome stamped at or after `sim_time` (simulated seconds).

    With pause_when_idle the world stops once nothing runs, so its clock may never get
    there: an outcome repeated at one time for a second (the world at rest) counts too.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        records = [json.loads(m.data) for m in client.wait_for("/bridge_node/outcome", 0)]
        late = [r for r in records if r["time"] >= sim_time]
        if late:
            return late[0]
        if len(records) > 4 and len({r["time"] for r in records[-5:]}) == 1:  # 4 Hz: paused for a second
            return records[-1]
        time.sleep(0.05)
    raise TimeoutError(f"no bridge outcome at or after {sim_time} s within {timeout} s")


def ok(response):
    assert response.success, response.message
    return response


def new_world(client, task):
    assert all(r.successful for r in client.set_parameters("bridge_node", task=task))
    ok(client.trigger("/bridge_node/reset_world"))


@pytest.fixture(scope="module")
def trained(client, nodes):
    """Record every training task through the bridge, then train on the bags through trainer_node."""
    procs, data, model = nodes
    from corr_transfer.data.dataset import read_dataset
    from corr_transfer.robots import load_robot_set

    from ros_helpers import REPO

    robots = load_robot_set(REPO / "config" / "robots_c.yaml")
    recorders = {SOURCE: "rec_base", TARGET: "rec_arm"}
    for robot, rec in recorders.items():  # the bridge started with them: wait until they have seen it
        assert procs[rec].wait_for_log(f"subscribed to {robots[robot].state_topic}", 30), procs[rec].log()
    assert all(r.successful for r in client.set_parameters("bridge_node", demo_robots=""))
    for task in sim_tasks():
        new_world(client, task)
        for rec in recorders.values():
            assert all(r.successful for r in client.set_parameters(rec, task=task))
        since = events_so_far(client)
        for rec in recorders.values():  # recording from the demonstration's first message
            r = ok(client.trigger(f"/{rec}/start"))
            assert "no publisher yet" not in r.message and "not matched" not in r.message, r.message
        ok(client.trigger("/bridge_node/play_demo"))  # both at once; each robot falls silent when it is done
        for robot in (TARGET, SOURCE):  # the arm's demonstration is the shorter one
            wait_event(client, "demo_finished", since, robot=robot)
            stop = ok(client.trigger(f"/{recorders[robot]}/stop"))
            assert robot in stop.message
    assert len([p for p in data.iterdir() if not p.name.endswith(".partial")]) == 2 * len(sim_tasks())
    # Every demonstration whole: the scripted ones all take the same time (C: base 16 s, arm 9.1 s).
    counts = {(d.task, name): len(t.stamps) for d in read_dataset(data, robots) for name, t in d.trajectories.items()}
    assert len({n for (_, name), n in counts.items() if name == SOURCE}) == 1, counts
    assert len({n for (_, name), n in counts.items() if name == TARGET}) == 1, counts
    ok(client.trigger("/trainer_node/train"))
    client.wait_for("/trainer_node/progress", 1, 900, predicate=lambda m: '"done"' in m.data)
    assert model.is_file()
    assert procs["transfer_node"].wait_for_log(f"model {model}", 30), procs["transfer_node"].log()
    return model


def test_condition_after_demonstration_transfers_the_task(client, nodes, trained):
    assert all(r.successful for r in client.set_parameters("bridge_node", demo_robots=SOURCE))
    new_world(client, TEST_TASK)
    ok(client.trigger("/transfer_node/reset"))
    since = events_so_far(client)
    ok(client.trigger("/bridge_node/play_demo"))
    wait_event(client, "demo_finished", since, robot=SOURCE)
    r = ok(client.trigger("/transfer_node/condition"))
    assert f"{TARGET} on /{TARGET}/joint_trajectory" in r.message
    command = wait_event(client, "command", since)
    assert command["robot"] == TARGET
    result = outcome_after(client, command["end"] + 1.5)["robots"][TARGET]
    print(f"~/condition transfer {SOURCE} -> {TARGET} on {TEST_TASK}: {result}")
    assert result["success"], result


def test_online_transfer_without_a_service_call(client, nodes, trained):
    from corr_transfer.model.checkpoint import load_model

    durations = load_model(trained).durations
    assert all(r.successful for r in client.set_parameters("bridge_node", demo_robots=SOURCE))
    new_world(client, TEST_TASK)
    # In real time, as a robot runs: online, the arm executes what was conditioned on the base's
    # observations so far, so the outcome depends on the node's latency in simulated seconds, and as
    # fast as the machine goes a stall of the loaded machine would be seconds of simulated motion.
    assert all(r.successful for r in client.set_parameters("bridge_node", real_time_factor=1.0))
    assert all(r.successful for r in client.set_parameters("transfer_node", online=True, online_min_phase=0.3))
    try:
        ok(client.trigger("/transfer_node/reset"))
        since = events_so_far(client)
        ok(client.trigger("/bridge_node/play_demo"))
        finished = wait_event(client, "demo_finished", since, robot=SOURCE)
        first = wait_event(client, "command", since)
        assert first["robot"] == TARGET and first["time"] < finished["time"]  # it moved while the base did
        end = max(finished["time"], first["time"] + durations[TARGET]) + 1.5
        result = outcome_after(client, end)["robots"][TARGET]
        print(f"online transfer {SOURCE} -> {TARGET} on {TEST_TASK}: {result}")
        assert result["success"], result
    finally:
        assert all(r.successful for r in client.set_parameters("transfer_node", online=False))
        assert all(r.successful for r in client.set_parameters("bridge_node", real_time_factor=0.0))
