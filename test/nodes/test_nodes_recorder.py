"""recorder_node over real DDS: one bag per demonstration, task labels, QoS, nothing lost at ~/stop."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
import yaml

from corr_transfer.data import synthetic
from corr_transfer.data.bag_reader import bag_task
from corr_transfer.data.dataset import read_dataset, read_robot
from corr_transfer.nodes.common import SENSOR

from ros_helpers import NodeProcess, RosClient, joint_state, odometry, pick_domain_id, write_params

NODE = "recorder_node"
ROBOTS = synthetic.robot_set()


@pytest.fixture(scope="module")
def client():
    pick_domain_id()
    c = RosClient("recorder_test_client")
    yield c
    c.close()


@pytest.fixture(scope="module")
def publishers(client):
    """Reliable arms (deep queues, so a burst is not lost on the sending side), a best-effort base."""
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    deep = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
    return {
        "arm2": client.publisher("/arm2/joint_states", JointState, deep),
        "arm3": client.publisher("/arm3/joint_states", JointState, deep),
        "base": client.publisher("/base/odom", Odometry, SENSOR),
    }


def start_recorder(tmp_path, name, robots_yaml, out, topics, **params):
    params = {"robots": str(robots_yaml), "output": str(out), **params}
    file = write_params(tmp_path / f"{name}.yaml", name, params)
    proc = NodeProcess.module(NODE, tmp_path / f"{name}.log", params_file=file, name=name)
    try:
        for topic in topics:  # it subscribes once it has seen the publishers
            assert proc.wait_for_log(f"subscribed to {topic}"), proc.log()
    except AssertionError:
        proc.stop()
        raise
    time.sleep(0.5)  # let our side match its readers too
    return proc


def play(pubs, demo, names):
    """Publish a demonstration's states in stamp order, as the robots would."""
    events = sorted(
        (
            (stamp, name, state)
            for name in names
            for stamp, state in zip(demo.trajectories[name].stamps, demo.trajectories[name].states)
        ),
        key=lambda e: e[0],
    )
    for stamp, name, state in events:
        if name == "base":
            pubs[name].publish(odometry(*state, stamp))
            time.sleep(0.002)  # best effort: do not outrun the reader
        else:
            pubs[name].publish(joint_state(ROBOTS[name].joints, state, stamp))


def demos(count, seed):
    return [synthetic.demonstrate(t, start_time=100.0 + 20 * i) for i, t in enumerate(synthetic.tasks(count, seed))]


def test_paired_recordings_make_a_dataset(tmp_path, client, publishers, robots_yaml):
    out = tmp_path / "data"
    proc = start_recorder(
        tmp_path, "rec_all", robots_yaml, out, ["/arm2/joint_states", "/arm3/joint_states", "/base/odom"]
    )
    tasks = demos(2, 5)
    try:
        for demo in tasks:
            assert all(r.successful for r in client.set_parameters("rec_all", task=demo.task))
            r = client.trigger("/rec_all/start")
            assert r.success, r.message
            play(publishers, demo, ROBOTS.names)
            r = client.trigger("/rec_all/stop")
            assert r.success, r.message
            assert "arm2 201 messages" in r.message and "arm3 151 messages" in r.message, r.message
        assert not client.trigger("/rec_all/stop").success  # not recording
        assert client.trigger("/rec_all/start").success
        r = client.trigger("/rec_all/stop")
        assert not r.success and "no messages" in r.message
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()
    bags = sorted(out.iterdir())
    assert [b.name for b in bags] == sorted(f"{d.task}_000" for d in tasks)
    assert {bag_task(b) for b in bags} == {d.task for d in tasks}
    # Each topic's offered QoS is recorded, so `ros2 bag play` offers it the same way.
    meta = yaml.safe_load((bags[0] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    qos = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
        for t in meta["topics_with_message_count"]
    }
    text = str(qos["/arm2/joint_states"]).lower()
    assert "reliability: 1" in text or "reliable" in text, qos
    text = str(qos["/base/odom"]).lower()
    assert "reliability: 2" in text or "best_effort" in text, qos
    read = {d.task: d for d in read_dataset(out, ROBOTS)}
    for demo in tasks:
        for name in ("arm2", "arm3"):
            assert np.allclose(read[demo.task].trajectories[name].states, demo.trajectories[name].states)
            assert np.allclose(read[demo.task].trajectories[name].stamps, demo.trajectories[name].stamps)


def test_start_right_after_launch_records_from_the_first_message(tmp_path, client, publishers, robots_yaml):
    """~/start called as soon as the recorder answers, before its periodic look for publishers: it
    subscribes then and there and waits for the match, so a demonstration played the moment ~/start
    returns is recorded whole (before, the start of it was lost: the subscription came 0.5 s later)."""
    out = tmp_path / "data"
    name = "rec_early"
    proc = NodeProcess.module(
        NODE,
        tmp_path / f"{name}.log",
        name=name,
        params_file=write_params(
            tmp_path / f"{name}.yaml", name, {"robots": str(robots_yaml), "output": str(out), "record": "arm2,arm3"}
        ),
    )
    demo = demos(1, 3)[0]
    try:
        r = client.trigger(f"/{name}/start")  # waits for the service, not for the recorder's subscriptions
        assert r.success and "no publisher yet" not in r.message and "not matched" not in r.message, r.message
        play(publishers, demo, ["arm2", "arm3"])
        r = client.trigger(f"/{name}/stop")
        assert r.success and "arm2 201 messages" in r.message and "arm3 151 messages" in r.message, r.message
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()


def test_with_sim_time_standing_still_it_still_finds_publishers_and_records(tmp_path, client, publishers, robots_yaml):
    """use_sim_time with a simulator that publishes /clock only while it runs (bridge_node's
    pause_when_idle): the recorder's own housekeeping runs on the machine's clock, so it still
    subscribes while /clock stands still (on /clock, it had waited for the simulation to move)."""
    out = tmp_path / "data"
    proc = start_recorder(
        tmp_path, "rec_sim", robots_yaml, out, ["/arm2/joint_states"], record="arm2", use_sim_time=True
    )  # no /clock at all: the node's clock stays at 0
    try:
        assert client.trigger("/rec_sim/start").success
        for i in range(40):
            publishers["arm2"].publish(joint_state(["shoulder", "elbow"], [0.01 * i, 0.0], 30.0 + 0.01 * i))
        r = client.trigger("/rec_sim/stop")
        assert r.success and "arm2 40 messages" in r.message, r.message
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()


def test_robots_recorded_apart_pair_by_task(tmp_path, client, publishers, robots_yaml):
    out = tmp_path / "data"
    demo = demos(3, 9)[2]
    arms = start_recorder(
        tmp_path,
        "rec_arms",
        robots_yaml,
        out,
        ["/arm2/joint_states", "/arm3/joint_states"],
        record="arm2,arm3",
        task=demo.task,
    )
    base = start_recorder(tmp_path, "rec_base", robots_yaml, out, ["/base/odom"], record="base", task=demo.task)
    try:
        # Demonstrated apart: the base first, then the arms.
        assert client.trigger("/rec_base/start").success
        play(publishers, demo, ["base"])
        assert client.trigger("/rec_base/stop").success
        assert client.trigger("/rec_arms/start").success
        play(publishers, demo, ["arm2", "arm3"])
        r = client.trigger("/rec_arms/stop")
        assert r.success and "arm2 201 messages" in r.message, r.message
    finally:
        arms.stop()
        base.stop()
    assert sorted(b.name for b in out.iterdir()) == sorted([f"{demo.task}_arm2+arm3_000", f"{demo.task}_base_000"])
    (paired,) = read_dataset(out, ROBOTS)
    assert paired.task == demo.task and sorted(paired.trajectories) == sorted(ROBOTS.names)


def test_nothing_received_before_stop_is_lost(tmp_path, client, publishers, robots_yaml):
    out = tmp_path / "data"
    proc = start_recorder(tmp_path, "rec_burst", robots_yaml, out, ["/arm2/joint_states"], record="arm2")
    try:
        assert client.trigger("/rec_burst/start").success
        count = 3000
        for i in range(count):  # a burst far faster than the node handles callbacks
            publishers["arm2"].publish(joint_state(["shoulder", "elbow"], [0.001 * i, 0.0], 10.0 + 0.001 * i))
        r = client.trigger("/rec_burst/stop")  # right away
        assert r.success and f"arm2 {count} messages" in r.message, r.message
        # Ctrl-C while recording still leaves a complete bag.
        assert client.trigger("/rec_burst/start").success
        for i in range(50):
            publishers["arm2"].publish(joint_state(["shoulder", "elbow"], [0.01 * i, 0.0], 20.0 + 0.01 * i))
        time.sleep(1.0)
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()
    assert "stopped while recording: wrote" in proc.log()
    bags = sorted(b.name for b in out.iterdir())
    assert bags == ["demo_arm2_000", "demo_arm2_001"]
    assert len(read_robot(out / bags[0], ROBOTS["arm2"]).trajectory.stamps) == count
    assert len(read_robot(out / bags[1], ROBOTS["arm2"]).trajectory.stamps) == 50


def test_diagnostics_say_what_is_recorded_and_a_bad_parameter_call_changes_nothing(
    tmp_path, client, publishers, robots_yaml
):
    """/diagnostics: idle (OK), recording with a robot still silent (WARN, counts per robot), and the last bag
    after ~/stop; a set-parameters call holding one bad value applies none of its values."""
    from diagnostic_msgs.msg import DiagnosticArray

    from corr_transfer.nodes.common import RELIABLE

    name = "rec_diag"
    out = tmp_path / "data"
    proc = start_recorder(
        tmp_path, name, robots_yaml, out, ["/arm2/joint_states"], task="first", diagnostics_period=0.2
    )
    client.subscribe("/diagnostics", DiagnosticArray, RELIABLE)

    def status(predicate=lambda s: True):
        client.clear("/diagnostics")
        mine = client.wait_for(
            "/diagnostics",
            1,
            20,
            predicate=lambda m: any(s.name == f"{name}: recording" and predicate(s) for s in m.status),
        )
        found = next(s for s in mine[-1].status if s.name == f"{name}: recording")
        return found, {kv.key: kv.value for kv in found.values}

    try:
        idle, values = status()
        assert idle.level == b"\x00" and idle.message == "idle" and values["last bag"] == "none", values
        result = client.set_parameters_atomically(name, task="second", flush_period=-1.0)
        assert not result.successful and "flush_period must be a number of seconds >= 0" in result.reason
        assert client.trigger(f"/{name}/start").success
        demo = demos(1, 9)[0]
        play(publishers, demo, ["arm2"])
        busy, values = status(lambda s: {kv.key: kv.value for kv in s.values}.get("messages from arm2") == "201")
        assert busy.level == b"\x01" and "nothing yet from base, arm3" in busy.message, busy.message
        assert values["bag"].endswith("first_000") and values["messages from arm3"] == "0", values
        r = client.trigger(f"/{name}/stop")
        assert r.success, r.message
        done, values = status(lambda s: s.message == "idle")
        assert values["last bag"] == str(out / "first_000"), values
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()
    assert bag_task(out / "first_000") == "first"  # the refused call changed no task
