"""bridge_node over real DDS: states, /clock, executing JointTrajectory and Path, bad commands, reset, outcome."""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from corr_transfer.data.states import split_seconds, stamp_seconds
from corr_transfer.nodes.common import RELIABLE

from ros_helpers import NodeProcess, RosClient, pick_domain_id, write_params

ARM, BASE = "grasp_arm", "base"


@pytest.fixture(scope="module")
def client():
    pick_domain_id()
    c = RosClient("bridge_test_client")
    yield c
    c.close()


@pytest.fixture(scope="module")
def bridge(tmp_path_factory, client):
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    folder = tmp_path_factory.mktemp("bridge")
    params = write_params(
        folder / "p.yaml",
        "bridge_node",
        {"experiment": "C", "real_time_factor": 0.0, "publish_clock": True, "outcome_rate": 5.0},
    )
    proc = NodeProcess.module("bridge_node", folder / "bridge.log", params_file=params)
    try:
        assert proc.wait_for_log("ready", 60), proc.log()
        client.subscribe("/clock", Clock, RELIABLE)
        client.subscribe(f"/{ARM}/joint_states", JointState, RELIABLE)
        client.subscribe(f"/{BASE}/odom", Odometry, RELIABLE)
        client.subscribe("/bridge_node/events", String, RELIABLE)
        client.subscribe("/bridge_node/outcome", String, RELIABLE)
        yield proc
    finally:
        code = proc.stop(signal.SIGTERM)
    assert code == 0, proc.log()


def robot_set():
    from corr_transfer.sim.experiments import EXPERIMENTS

    return EXPERIMENTS["C"].robot_set()


def latest(client, topic):
    return client.wait_for(topic)[-1]


def wait_sim(client, seconds):
    """Wait until /clock has advanced by `seconds`."""
    start = stamp_seconds(latest(client, "/clock").clock)
    client.wait_for("/clock", 1, 60, predicate=lambda m: stamp_seconds(m.clock) >= start + seconds)


def test_publishes_states_and_clock(client, bridge):
    robots = robot_set()
    js = latest(client, f"/{ARM}/joint_states")
    assert list(js.name) == list(robots[ARM].joints)
    odom = latest(client, f"/{BASE}/odom")
    assert odom.pose.pose.position.x == pytest.approx(3.0, abs=0.05)  # the base's start in experiment C
    wait_sim(client, 0.5)
    clocks = [stamp_seconds(m.clock) for m in client.wait_for("/clock", 2)]
    assert np.all(np.diff(clocks) >= 0)


def trajectory_to(names, start, goal, seconds, stamp=0.0):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    msg = JointTrajectory()
    msg.header.stamp.sec, msg.header.stamp.nanosec = split_seconds(stamp)
    msg.joint_names = list(names)
    for s in np.linspace(0.0, 1.0, 20):
        point = JointTrajectoryPoint()
        point.positions = [float(v) for v in (1 - s) * np.asarray(start) + s * np.asarray(goal)]
        point.time_from_start.sec, point.time_from_start.nanosec = split_seconds(float(s * seconds))
        msg.points.append(point)
    return msg


def test_executes_joint_trajectories_by_name_and_ignores_bad_ones(client, bridge):
    from trajectory_msgs.msg import JointTrajectory

    robots = robot_set()
    joints = list(robots[ARM].joints)
    pub = client.publisher(f"/{ARM}/joint_trajectory", JointTrajectory, RELIABLE)
    client.wait_for_subscribers(pub)
    now = np.array(latest(client, f"/{ARM}/joint_states").position)
    goal = now.copy()
    goal[0] += 0.3  # turn the base joint a little; the gripper (last) stays open
    # Listed in reverse order: the bridge matches joints by name.
    order = list(reversed(range(len(joints))))
    bad_time = trajectory_to(joints, now, goal, 1.0)
    bad_time.points[5].time_from_start = bad_time.points[4].time_from_start
    nan = trajectory_to(joints, now, goal, 1.0)
    nan.points[3].positions[0] = float("nan")
    for bad in (trajectory_to(joints[:-1], now[:-1], goal[:-1], 1.0), bad_time, nan, JointTrajectory()):
        pub.publish(bad)
    # One that ended before the bridge's clock is rejected (no jump to its last point), as a JTC does.
    wait_sim(client, 2.0)
    pub.publish(trajectory_to(joints, now, goal, 0.5, stamp=stamp_seconds(latest(client, "/clock").clock) - 1.5))
    time.sleep(0.5)
    log = bridge.log()
    assert bridge.alive() and "rejected a trajectory for 'grasp_arm'" in log
    for reason in ("missing ['gripper']", "does not strictly increase", "non-finite", "empty joint names"):
        assert reason in log, reason
    assert "ends in the past" in log
    client.clear("/bridge_node/events")
    pub.publish(trajectory_to([joints[i] for i in order], now[order], goal[order], 1.0))
    client.wait_for("/bridge_node/events", 1, predicate=lambda m: '"command"' in m.data)
    wait_sim(client, 2.0)
    reached = np.array(latest(client, f"/{ARM}/joint_states").position)
    assert reached[0] == pytest.approx(goal[0], abs=0.05)


def test_executes_paths_and_resets_the_world(client, bridge):
    from nav_msgs.msg import Path
    from rcl_interfaces.msg import ParameterType  # noqa: F401  (parameter services are standard)

    from corr_transfer.data.trajectory import GeneratedTrajectory, build_command
    from corr_transfer.nodes.common import ros_types

    robot = robot_set()[BASE]
    pub = client.publisher(robot.command_topic, Path, RELIABLE)
    client.wait_for_subscribers(pub)
    odom = latest(client, f"/{BASE}/odom").pose.pose.position
    times = np.linspace(0.0, 3.0, 31)
    # Drive 0.5 m straight ahead (the base starts facing -x).
    states = np.column_stack([odom.x - 0.5 * times / 3.0, np.full_like(times, odom.y), np.full_like(times, np.pi)])
    plan = GeneratedTrajectory(BASE, times / 3.0, times, states, np.zeros_like(states))
    pub.publish(build_command(ros_types(), robot, plan, 0.0))
    wait_sim(client, 4.5)
    moved = latest(client, f"/{BASE}/odom").pose.pose.position
    assert moved.x == pytest.approx(odom.x - 0.5, abs=0.1)
    outcome = json.loads(latest(client, "/bridge_node/outcome").data)
    assert set(outcome["robots"]) == {BASE, ARM} and "success" in outcome["robots"][ARM]
    assert "cup_xy" in outcome["robots"][BASE]
    # A bad task label is refused; a good one takes effect at the next reset.
    assert not client.set_parameters("bridge_node", task="no-such-task")[0].successful
    assert client.set_parameters("bridge_node", task="C-test-02")[0].successful
    before = stamp_seconds(latest(client, "/clock").clock)
    r = client.trigger("/bridge_node/reset_world")
    assert r.success and "C-test-02" in r.message
    wait_sim(client, 0.2)
    assert stamp_seconds(latest(client, "/clock").clock) > before  # simulated time never goes back
    back = latest(client, f"/{BASE}/odom").pose.pose.position
    assert back.x == pytest.approx(3.0, abs=0.05)


def test_plays_a_scripted_demonstration(client, bridge):
    client.clear("/bridge_node/events")
    r = client.trigger("/bridge_node/play_demo")
    assert r.success and ARM in r.message and BASE in r.message, r.message

    def finished(m):
        return '"demo_finished"' in m.data and '"all_finished": true' in m.data

    client.wait_for("/bridge_node/events", 1, 120, predicate=finished)
    wait_sim(client, 1.0)
    outcome = json.loads(latest(client, "/bridge_node/outcome").data)
    assert outcome["task"] == "C-test-02"
    for robot in (ARM, BASE):  # the scripted demonstrators do the task
        assert outcome["robots"][robot]["success"], outcome


def test_real_time_factor_changes_while_running(client, bridge):
    """real_time_factor may be changed at run time, as in Gazebo: the world then keeps that pace
    (never faster; a loaded machine may make it slower); a negative one is refused and changes nothing."""
    refused = client.set_parameters("bridge_node", real_time_factor=-1.0)
    assert not refused[0].successful and "real_time_factor must be 0" in refused[0].reason
    assert all(r.successful for r in client.set_parameters("bridge_node", real_time_factor=0.5))
    try:
        assert bridge.wait_for_log("real_time_factor = 0.5", 10), bridge.log()
        wall, sim = time.monotonic(), stamp_seconds(latest(client, "/clock").clock)
        time.sleep(2.0)
        advanced = stamp_seconds(latest(client, "/clock").clock) - sim
        elapsed = time.monotonic() - wall
        assert 0 < advanced <= 0.5 * elapsed + 0.15, (advanced, elapsed)  # 0.1 s: one tick's most
    finally:
        assert all(r.successful for r in client.set_parameters("bridge_node", real_time_factor=0.0))


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_config_robot_sets_match_the_simulation(name):
    """config/robots_<x>.yaml (what the recorder and trainer read) is the bridge's robot set."""
    from corr_transfer.robots import load_robot_set
    from corr_transfer.sim.experiments import EXPERIMENTS

    from ros_helpers import REPO

    assert (
        load_robot_set(REPO / "config" / f"robots_{name.lower()}.yaml").to_dict()
        == EXPERIMENTS[name].robot_set().to_dict()
    )


def test_diagnostics_and_states_after_a_reset(client, bridge):
    """/diagnostics says what the simulation does; ~/reset_world announces every robot's state at once."""
    from diagnostic_msgs.msg import DiagnosticArray

    client.subscribe("/diagnostics", DiagnosticArray, RELIABLE)
    msg = client.wait_for(
        "/diagnostics", 1, 20, predicate=lambda m: any(s.name == "bridge_node: simulation" for s in m.status)
    )[-1]
    status = next(s for s in msg.status if s.name == "bridge_node: simulation")
    values = {kv.key: kv.value for kv in status.values}
    assert values["experiment"] == "C" and values["base input"] == "path"
    assert float(values["simulated time (s)"]) > 0 and "commands ignored" in values
    assert int(values["commands ignored"]) >= 4  # the malformed and stale ones of the test above
    client.clear(f"/{BASE}/odom")
    assert client.trigger("/bridge_node/reset_world").success
    assert client.wait_for(f"/{BASE}/odom", 1, 10)
