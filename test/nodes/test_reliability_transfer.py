"""transfer_node under bad input and load, over real DDS (RELIABILITY.md, "transfer_node" rows).

Each bad input: a clear message naming what is wrong, the node keeps running, and no
trajectory is published from it. Generated trajectories are checked against the robot
set's limits before publishing. Load: many concurrent ~/condition calls, 1 kHz input.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import torch

from corr_transfer.data import synthetic
from corr_transfer.data.trajectory import command_to_arrays
from corr_transfer.model.checkpoint import load_model, save_model
from corr_transfer.model.training import TrainConfig, train
from corr_transfer.robots import robot_set_from_dict

from ros_helpers import RosClient, feed_joint_states, joint_state, proc_sample
from transfer_fixtures import NODE, SOURCE, demo_states, loose_robot_set, publish_demo, reset, wait_until_held

TARGET = "/arm3/joint_trajectory"
JOINTS = ("shoulder", "elbow")


@pytest.fixture(scope="module", autouse=True)
def _target_states(targets, client, tmp_path_factory):
    """Every target's current state streams (the node requires one by default), on a robot set that lets
    the tiny test models' predicted starts be approached instead of refused by the default max_start_jump."""
    robots = loose_robot_set(tmp_path_factory.mktemp("robots") / "loose.yaml")
    assert client.set_parameters(NODE, robots=str(robots))[0].successful
    yield robots


def condition(client):
    return client.trigger(f"/{NODE}/condition")


def publish_repeatedly(pub, msg, count: int = 5) -> None:
    """Best-effort delivery may drop one: send a bad message a few times (with distinct stamps if given)."""
    for _ in range(count):
        pub.publish(msg)
        time.sleep(0.01)


def assert_nothing_published(client, seconds: float = 0.5) -> None:
    time.sleep(seconds)
    assert not client.messages.get(TARGET), "a trajectory was published from bad input"


def now_stamp(offset: float = 0.0) -> float:
    return time.time() + offset


BAD_MESSAGES = {
    # case: (names, positions, stamp offset from now, text the response must carry)
    "nan": (JOINTS, [float("nan"), 0.1], -1.0, "non-finite state"),
    "infinite": (JOINTS, [float("inf"), 0.1], -1.0, "non-finite state"),
    "missing joint": (("shoulder",), [0.2], -1.0, "lacks joint(s) ['elbow']"),
    "empty": ((), [], -1.0, "lacks joint(s) ['shoulder', 'elbow']"),
    "names without positions": (("shoulder", "elbow", "extra"), [0.1, 0.2], -1.0, "3 names but 2 positions"),
    "another robot's joints": (("j1", "j2", "j3"), [0.1, 0.2, 0.3], -1.0, "lacks joint(s) ['shoulder', 'elbow']"),
    "far in the past": (JOINTS, [0.1, 0.2], -3600.0, "before the node's clock (max_stamp_age"),
    "far in the future": (JOINTS, [0.1, 0.2], 3600.0, "after the node's clock (max_stamp_lead"),
}


@pytest.mark.parametrize("case", list(BAD_MESSAGES))
def test_bad_message_alone_is_named_and_publishes_nothing(client, io, node, case):
    names, positions, offset, reason = BAD_MESSAGES[case]
    reset(client)
    for k in range(5):
        io.publish(joint_state(names, positions, now_stamp(offset) + 0.01 * k))
        time.sleep(0.01)
    time.sleep(0.2)
    r = condition(client)
    assert not r.success
    assert "no observations" in r.message and reason in r.message, r.message
    assert node.alive()
    assert_nothing_published(client)


def test_extra_joints_and_another_order_work(client, io, node):
    reset(client)
    stamps, states = demo_states(0)
    for stamp, (shoulder, elbow) in zip(stamps, states):
        io.publish(joint_state(("gripper", "elbow", "wrist", "shoulder"), [0.0, elbow, 1.0, shoulder], stamp))
        time.sleep(0.002)
    r = condition(client)
    assert r.success, r.message
    assert client.wait_for(TARGET)


def test_repeated_and_out_of_order_stamps_are_skipped(client, io, node):
    reset(client)
    t = now_stamp(-5.0)
    io.publish(joint_state(JOINTS, [0.1, 0.2], t))
    time.sleep(0.1)
    publish_repeatedly(io, joint_state(JOINTS, [0.5, 0.6], t))  # repeated stamp
    publish_repeatedly(io, joint_state(JOINTS, [0.5, 0.6], t - 1.0))  # earlier than the last
    time.sleep(0.2)
    r = condition(client)
    assert r.success, r.message
    assert "on 1 of 1 observation(s)" in r.message, r.message
    assert "not after the last one" in node.log()


def test_one_observation_at_the_very_end_of_the_phase(client, io, node, models):
    """condition_phases '1.0' picks the single observation nearest the end; the transfer still works."""
    reset(client)
    assert client.set_parameters(NODE, condition_phases="1.0")[0].successful
    try:
        stamps, states = demo_states(1)
        publish_demo(client, io, stamps, states)
        wait_until_held(client, len(stamps))  # the last one, at phase 1, is the one this test needs
        r = condition(client)
        assert r.success, r.message
        assert "conditioned on 1 of" in r.message and "phase 0.00..1.0" in r.message, r.message
        model = load_model(models[0])
        _, values = command_to_arrays(model.robots["arm3"], client.wait_for(TARGET)[-1])
        assert np.all(np.isfinite(values))
    finally:
        assert client.set_parameters(NODE, condition_phases="")[0].successful
    assert not client.set_parameters(NODE, condition_phases="0.5,2")[0].successful  # phases outside [0, 1]


def test_unknown_source_robot_is_refused(client, node):
    results = client.set_parameters(NODE, source="gantry")
    assert not results[0].successful and "unknown source robot 'gantry'" in results[0].reason
    assert node.alive()


def test_bad_model_files_are_refused_and_the_old_model_kept(client, io, node, models, tmp_path):
    """Missing, truncated, another robot set (no 'arm2': not the deployed robot set), a pickle with code:
    refused, nothing run."""
    import pickle

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(models[0].read_bytes()[:2000])
    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(pickle.dumps(Payload()))
    spec = synthetic.robot_set().to_dict()
    spec["robots"][1]["name"] = "scara"
    other_set = robot_set_from_dict(spec, "other")
    demos = [synthetic.demonstrate(t) for t in synthetic.tasks(3, seed=2)]
    for d in demos:
        d.trajectories["scara"] = d.trajectories.pop("arm2")
    config = TrainConfig(steps=20, eval_every=10, batch_size=4, encoder_layers=(16,), decoder_layers=(16,))
    other = save_model(train(demos, other_set, config, progress=False).model, tmp_path / "other.safetensors")
    cases = {
        tmp_path / "missing.safetensors": "not found",
        truncated: "not a readable model file",
        evil: "",
        other: "does not match the model's: robots ['base', 'scara', 'arm3']",  # the deployed set has arm2
    }
    for path, reason in cases.items():
        result = client.set_parameters(NODE, model=str(path))[0]
        assert not result.successful and reason in result.reason, (path.name, result.reason)
    assert not marker.exists()  # the pickle's code never ran
    assert node.alive()
    reset(client)
    stamps, states = demo_states(5)
    publish_demo(client, io, stamps, states)
    r = condition(client)
    assert r.success, r.message  # still transferring with the model it had
    assert "model " + str(models[0]) in node.log()


# ------------------------------------------------------------------- output limits


@pytest.fixture(scope="module")
def nan_model(limited_model, tmp_path_factory):
    """The limited model with NaN weights in the source's encoder: every output is NaN."""
    model = load_model(limited_model)
    with torch.no_grad():
        next(iter(model.network.encoders[model.robots.index(SOURCE)].parameters())).fill_(float("nan"))
    return save_model(model, tmp_path_factory.mktemp("nan") / "nan.safetensors")


def test_outputs_past_joint_limits_are_clipped_or_refused(
    client, io, node, models, limited_model, targets, _target_states, tmp_path
):
    limited = limited_model
    robots = loose_robot_set(tmp_path / "limited.yaml", arm3={"joint_limits": {"j1": [-0.05, 0.05]}})
    assert client.set_parameters_atomically(NODE, model=str(limited), robots=str(robots)).successful
    start = targets.states["arm3"]
    targets.set("arm3", np.array([0.0, *start[1:]]))  # within j1's limits: the trajectory starts there
    try:
        reset(client)
        stamps, states = demo_states(2)
        publish_demo(client, io, stamps, states)
        r = condition(client)
        assert r.success, r.message
        assert "arm3 clipped to limits: j1 by up to" in r.message and "outside [-0.05, 0.05]" in r.message, r.message
        print(f"clip: {r.message}")
        robot = load_model(limited).robots["arm3"]
        _, values = command_to_arrays(robot, client.wait_for(TARGET)[-1])
        assert values[:, 0].min() >= -0.05 and values[:, 0].max() <= 0.05

        assert client.set_parameters(NODE, limit_policy="refuse")[0].successful
        client.clear(TARGET)
        client.clear("/base/plan")
        r = condition(client)
        assert r.success, r.message  # the base's trajectory is fine and published
        assert "arm3 refused: j1 by up to" in r.message and "base on /base/plan" in r.message, r.message
        print(f"refuse: {r.message}")
        assert client.wait_for("/base/plan")
        assert_nothing_published(client)
        assert not client.set_parameters(NODE, limit_policy="ignore")[0].successful
    finally:
        targets.set("arm3", start)
        assert client.set_parameters_atomically(
            NODE, limit_policy="clip", model=str(models[0]), robots=str(_target_states)
        ).successful


def test_non_finite_outputs_are_never_published(client, io, node, models, nan_model):
    assert client.set_parameters(NODE, model=str(nan_model))[0].successful
    try:
        reset(client)
        stamps, states = demo_states(3)
        publish_demo(client, io, stamps, states)
        client.clear("/base/plan")
        r = condition(client)
        assert not r.success
        assert "published nothing" in r.message and "refused: non-finite values in the mean" in r.message, r.message
        assert_nothing_published(client)
        assert not client.messages.get("/base/plan")
    finally:
        assert client.set_parameters(NODE, model=str(models[0]))[0].successful


# ---------------------------------------------------------------------------- load


def test_fifty_concurrent_condition_calls_are_all_answered(client, io, node):
    """5 clients (own DDS participants) x 10 calls in flight at once: every call gets its answer."""
    from std_srvs.srv import Trigger

    reset(client)
    stamps, states = demo_states(4)
    publish_demo(client, io, stamps, states)
    clients = [RosClient(f"concurrent_{k}") for k in range(5)]
    try:
        from corr_transfer.nodes.common import SERVICE_QOS

        # The clients keep as many replies as the node queues requests: with rclpy's default depth
        # of 10, a client's reply history can overflow before its executor takes them.
        services = [c.node.create_client(Trigger, f"/{NODE}/condition", qos_profile=SERVICE_QOS) for c in clients]
        assert all(s.wait_for_service(timeout_sec=30) for s in services)
        # One answered call per client first: wait_for_service only sees the request path, and a
        # response sent before the server has matched a new client's reply reader is dropped
        # (rmw_fastrtps waits for that match only briefly; under load 5 of 50 first replies were lost).
        for service in services:
            answered_once, deadline = False, time.monotonic() + 30
            while not answered_once and time.monotonic() < deadline:
                warm = service.call_async(Trigger.Request())  # again if that reply was the lost one
                retry = time.monotonic() + 2
                while not warm.done() and time.monotonic() < retry:
                    time.sleep(0.05)
                answered_once = warm.done()
            assert answered_once, "a client's calls were never answered"
        go = threading.Event()
        futures: list = []
        lock = threading.Lock()
        per_client: dict[int, list] = {}

        def fire(service) -> None:
            go.wait()
            mine = [service.call_async(Trigger.Request()) for _ in range(10)]
            with lock:
                futures.extend(mine)
                per_client[id(service)] = mine

        threads = [threading.Thread(target=fire, args=(s,)) for s in services]
        for t in threads:
            t.start()
        go.set()
        for t in threads:
            t.join()
        deadline = time.monotonic() + 60
        while not all(f.done() for f in futures) and time.monotonic() < deadline:
            time.sleep(0.05)
        answered = [f.result() for f in futures if f.done()]
        assert len(futures) == 50 and len(answered) == 50, (
            f"{len(answered)} of {len(futures)} calls answered; per client: "
            f"{[sum(f.done() for f in mine) for mine in per_client.values()]}"
        )
        assert all(a.success for a in answered), [a.message for a in answered if not a.success][:3]
        assert node.alive()
    finally:
        for c in clients:
            c.close()


def test_1khz_for_60_seconds_bounded_memory_no_growing_lag(client, node):
    """Online mode at 1 kHz: held observations stay within buffer_size, RSS levels off, lag does not grow.

    The bounds are loose on purpose (shared 2-core machine): a leak or a backlog grows
    without limit over 60 s, far past them; benchmarks/bench_online_load.py gives the figures.
    """
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from corr_transfer.nodes.common import RELIABLE, SENSOR

    assert all(r.successful for r in client.set_parameters(NODE, online=True, max_phase=1e9))
    try:
        reset(client)
        status = client.subscribe(f"/{NODE}/status", String, RELIABLE)
        pub = client.publisher(f"/{SOURCE}/joint_states", JointState, SENSOR)
        client.wait_for_subscribers(pub)
        time.sleep(0.5)
        client.clear(f"/{NODE}/status")
        sent, wall, samples = feed_joint_states(pub, JOINTS, 1000.0, 60.0, node.proc.pid, sample_every=5.0)
        time.sleep(1.5)
        with client._lock:
            reports = [json.loads(m.data) for _, m in status]
        rss_end = proc_sample(node.proc.pid)[0]
    finally:
        assert all(r.successful for r in client.set_parameters(NODE, online=False, max_phase=1.5))
        reset(client)
    assert sent >= 55_000, f"only {sent} messages sent in {wall:.1f} s"
    last = reports[-1]
    received = last["received"]
    print(
        f"1 kHz: {received} of {sent} taken; RSS {[round(s[1]) for s in samples]} -> {rss_end:.0f} MiB; "
        f"lag p99 by report {[round(r['lag_s']['p99'] * 1e3, 1) for r in reports if r['lag_s']][::10]} ms"
    )
    # Best-effort sensor data: under load some is dropped by design (the figure goes to RELIABILITY.md).
    assert received >= 0.2 * sent, f"{received} of {sent} messages taken"
    assert last["held"] <= 20000 and last["decimations"] >= 1  # the buffer decimated instead of growing
    assert last["source_publishers"] >= 1  # the feeding publisher is matched (the module's earlier ones may be too)
    assert last["conditionings"] > 10  # it kept re-conditioning while loaded
    # Memory: after the first 10 s (buffer full, caches warm) RSS stays within a few MiB.
    steady = [rss for elapsed, rss, _ in samples if elapsed >= 10.0]
    assert max(steady + [rss_end]) - steady[0] < 30.0, f"RSS grew: {steady} -> {rss_end}"
    lags = [r["lag_s"]["p50"] for r in reports if r["lag_s"]]
    assert len(lags) >= 30
    assert np.mean(lags[-10:]) < 1.0, f"lag p50 of the last 10 s: {np.mean(lags[-10:]):.3f} s"
