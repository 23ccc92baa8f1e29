"""transfer_node over real DDS: condition, reset, online, model swaps, bad messages.

One node process serves the whole module (starting one costs seconds); tests change
its parameters through the standard parameter services and always ~/reset first.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from corr_transfer.data import synthetic
from corr_transfer.data.trajectory import command_to_arrays
from corr_transfer.model.checkpoint import load_model
from corr_transfer.model.ensemble import ModelEnsemble

from ros_helpers import (
    PYTHON,
    NodeProcess,
    RosClient,
    joint_state,
    ros_args,
    write_params,
)
from transfer_fixtures import (
    NODE,
    SOURCE,
    demo_states,
    lifecycle,
    loose_robot_set,
    publish_demo,
    reset,
    wait_until_held,
)


@pytest.fixture(scope="module", autouse=True)
def _target_states(targets, client, tmp_path_factory):
    """Every target's current state streams (the node requires one by default), and the robot set lets
    the tiny test models' predicted starts (up to about 0.5 rad and 0.8 m from the demonstrated start
    after 60 training steps) be approached instead of refused by the default max_start_jump."""
    robots = loose_robots(tmp_path_factory.mktemp("robots") / "loose.yaml")
    assert client.set_parameters(NODE, robots=str(robots))[0].successful
    yield robots


def loose_robots(path, **extra):
    """The synthetic robot set with a max_start_jump the tiny test models' starts stay within."""
    return loose_robot_set(path, **extra)


def test_condition_without_observations_says_why(client, io):
    reset(client)
    r = client.trigger(f"/{NODE}/condition")
    assert not r.success
    assert "no observations" in r.message and "/arm2/joint_states" in r.message


def test_condition_publishes_every_target_with_std(client, io, models, node, targets):
    reset(client)
    stamps, states = demo_states()
    publish_demo(client, io, stamps, states)
    r = client.trigger(f"/{NODE}/condition")
    assert r.success, r.message + node.log()
    assert "base on /base/plan" in r.message and "arm3 on /arm3/joint_trajectory" in r.message
    model = load_model(models[0])
    # What the model gives on the same observations (a best-effort message may be lost: loose tolerance).
    expected = model.transfer(SOURCE, model.phase_of(SOURCE, stamps - stamps[0]), states, points=50)
    arm3 = client.wait_for("/arm3/joint_trajectory")[-1]
    times, values = command_to_arrays(model.robots["arm3"], arm3)
    # From where the arm is (its first point, 0.1 s out: lead_time), joining the prediction within
    # approach_time (1 s), and the prediction's own points from then on, ending at rest.
    # The prediction's point at 0 s gives way to the first point: 49 of the 50.
    assert len(times) == 49 and times[0] == pytest.approx(0.1) and np.all(np.diff(times) > 0)
    assert times[-1] == pytest.approx(model.durations["arm3"], rel=1e-3)
    assert np.allclose(values[0], targets.states["arm3"], atol=1e-9)
    joined = times > 1.1
    assert np.allclose(values[joined], at_times(expected["arm3"], times[joined]), atol=0.05)
    assert all(len(p.velocities) == 3 and len(p.accelerations) == 3 for p in arm3.points)
    assert list(arm3.points[-1].velocities) == [0.0] * 3
    base = client.wait_for("/base/plan")[-1]
    base_times, base_values = command_to_arrays(model.robots["base"], base)
    late = base_times > 1.1
    assert np.allclose(base_values[late, :2], at_times(expected["base"], base_times[late])[:, :2], atol=0.1)
    # The uncertainty on its own topic, of a type no controller executes: rows are the command's points.
    std = client.wait_for(f"/{NODE}/arm3/std")[-1]
    assert [(d.label, d.size) for d in std.layout.dim] == [("points", 49), ("j1,j2,j3", 3)]
    std_values = np.array(std.data).reshape(49, 3)
    expected_std = at_times(expected["arm3"], times, "std")
    assert np.all(std_values > 0) and np.allclose(std_values, expected_std, rtol=0.2, atol=0.01)
    base_std = client.wait_for(f"/{NODE}/base/std")[-1]
    assert base_std.layout.dim[1].label == "x,y,yaw" and len(base_std.data) == 3 * len(base_times)
    # Nothing is published on the old <command_topic>/std, which carried the command's own type.
    assert not client.node.get_publishers_info_by_topic("/arm3/joint_trajectory/std")
    # ~/reset forgets: conditioning again has nothing to work with.
    reset(client)
    r = client.trigger(f"/{NODE}/condition")
    assert not r.success and "no observations" in r.message


def test_successive_conditions_publish_their_own_trajectories(client, io, node):
    """The node publishes serialised messages refilled from one template per robot (message_templates).
    Three conditionings in a row, on more observations each time and with 30 points for the second
    (fewer than the template holds, then as many again): each message arrives whole, with the points the
    response says, and each starts where the one before it puts the controller's reference then, as a
    joint_trajectory_controller samples it. That start comes from the trajectory the node kept of the
    previous publication: a refill that wrote into what was kept would move it."""
    import re

    from corr_transfer.data.jtc import ActiveTrajectory, check_received, from_joint_trajectory

    def counts(message: str) -> tuple[int, int]:
        found = {r: int(re.search(rf"{r} on /{r}/\w+ \((\d+) points", message).group(1)) for r in ("arm3", "base")}
        return found["arm3"], found["base"]

    reset(client)
    stamps, states = demo_states(3)
    parts = np.array_split(np.arange(len(stamps)), 3)
    said = []
    try:
        for k, part in enumerate(parts):
            publish_demo(client, io, stamps[part], states[part])
            wait_until_held(client, int(part[-1]) + 1)
            assert client.set_parameters(NODE, points=30 if k == 1 else 50)[0].successful
            r = client.trigger(f"/{NODE}/condition")
            assert r.success, r.message + node.log()
            said.append(counts(r.message))
    finally:
        assert client.set_parameters(NODE, points=50)[0].successful  # the module's node, as the others expect it
    assert [n for n, _ in said] == [49, 29, 49]
    arms = client.wait_for("/arm3/joint_trajectory", 3, predicate=lambda m: len(m.points) > 1)[-3:]
    bases = client.wait_for("/base/plan", 3, predicate=lambda m: len(m.poses) > 1)[-3:]
    joints = ["j1", "j2", "j3"]
    rest = (np.zeros(3), np.zeros(3), np.zeros(3))
    for k, (arm, base) in enumerate(zip(arms, bases)):
        assert (len(arm.points), len(base.poses)) == said[k]
        received = from_joint_trajectory(arm, joints)
        assert check_received(received, 3) == ""
        stamp = base.header.stamp.sec + base.header.stamp.nanosec * 1e-9
        pose_stamps = np.array([p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in base.poses])
        assert pose_stamps[0] - stamp == pytest.approx(0.1, abs=1e-6) and np.all(np.diff(pose_stamps) > 0)
        quaternions = np.array([[p.pose.orientation.z, p.pose.orientation.w] for p in base.poses])
        assert np.allclose(np.linalg.norm(quaternions, axis=1), 1.0)
        if k == 0:
            continue
        before = ActiveTrajectory(from_joint_trajectory(arms[k - 1], joints), 0.0, rest)
        first = received.stamp + received.times[0]
        assert first > before.start + before.times[0]  # sampled within it, where its arrival does not matter
        pos, vel, acc = before.sample(first)
        assert np.allclose(received.positions[0], pos, atol=1e-6), (k, received.positions[0], pos)
        assert np.allclose(received.velocities[0], vel, atol=1e-6)
        # The message's times are whole nanoseconds: the quintic's acceleration (coefficients ~ 1/span^5,
        # cancelling) moves by ~1e-5 for that; a start spliced onto anything else is off by far more.
        assert np.allclose(received.accelerations[0], acc, atol=1e-3)
        assert received.stamp > before.start  # a new trajectory, not the previous one again


def at_times(trajectory, times, field="mean"):
    """A generated trajectory's mean (or std) at `times` (s from its start), interpolated."""
    values = getattr(trajectory, field)
    return np.column_stack([np.interp(times, trajectory.times, values[:, d]) for d in range(values.shape[1])])


def test_late_subscriber_gets_the_latched_trajectory(client, io):
    from trajectory_msgs.msg import JointTrajectory

    reset(client)
    stamps, states = demo_states(1)
    publish_demo(client, io, stamps, states)
    assert client.trigger(f"/{NODE}/condition").success
    late = RosClient("late_subscriber")
    try:
        late.subscribe("/arm3/joint_trajectory", JointTrajectory)
        assert late.wait_for("/arm3/joint_trajectory")
    finally:
        late.close()


def test_bad_messages_are_skipped_not_fatal(client, io, node):
    reset(client)
    stamps, states = demo_states(2)
    good = 0
    # Wrong order is fine (joints go by name); NaN, missing joints, empty and old stamps are skipped.
    publish_demo(client, io, stamps[:10], states[:10], names=("elbow", "shoulder"))
    good += 10
    io.publish(joint_state(["shoulder", "elbow"], [float("nan"), 0.1], stamps[10]))
    io.publish(joint_state(["shoulder"], [0.2], stamps[10]))
    io.publish(joint_state([], [], stamps[10]))
    io.publish(joint_state(["shoulder", "elbow"], [0.1, 0.2], stamps[3]))  # out of order
    io.publish(joint_state(["shoulder", "elbow", "extra"], [0.1, 0.2], stamps[11]))  # names != positions
    publish_demo(client, io, stamps[10:], states[10:])
    good += len(stamps) - 10
    wait_until_held(client, good - 3)  # a loaded machine may still be working through the burst
    r = client.trigger(f"/{NODE}/condition")
    assert r.success, r.message
    assert node.alive()
    held = int(r.message.split(" of ")[1].split()[0])
    assert good - 3 <= held <= good, r.message  # at most a few lost by best-effort delivery, none bad taken
    assert "skipped" in node.log()


@pytest.mark.parametrize("mode", ["first_publication", "first_observation"])
def test_online_mode_publishes_without_a_service_call(client, io, node, mode):
    import time

    reset(client)
    assert all(r.successful for r in client.set_parameters(NODE, online=True, online_start=mode))
    try:
        stamps, states = demo_states(3)
        stamps = stamps - stamps[0] + time.time() - 0.5  # the source started just now: arm3's 5 s lie ahead
        publish_demo(client, io, stamps[:5], states[:5])
        first = client.wait_for("/arm3/joint_trajectory")
        publish_demo(client, io, stamps[5:], states[5:])
        time.sleep(1.0)
        msgs = client.wait_for("/arm3/joint_trajectory")
        assert len(msgs) >= 2 and first

        # Each republication is stamped when it is sent and spliced onto the last one, on one time line
        # since the reset: every one ends (stamp + last time_from_start) at the same time.
        def seconds(t):
            return t.sec + t.nanosec * 1e-9

        starts = [seconds(m.header.stamp) for m in msgs]
        ends = [seconds(m.header.stamp) + seconds(m.points[-1].time_from_start) for m in msgs]
        assert np.all(np.diff(starts) > 0) and max(ends) - min(ends) < 1e-6, ends
        assert all(seconds(m.points[0].time_from_start) > 0 for m in msgs)
        if mode == "first_observation":  # the source's first observation, plus arm3's 5 s
            assert abs(ends[0] - (stamps[0] + 5.0)) < 1e-6
        else:  # the node's clock when it first published (wall time here)
            assert abs(ends[0] - 5.0 - time.time()) < 60.0
    finally:
        assert all(r.successful for r in client.set_parameters(NODE, online=False))
    assert not client.set_parameters(NODE, online_start="whenever")[0].successful


def test_model_swap_by_parameter_and_reload(client, io, models, node):
    from std_msgs.msg import String

    from corr_transfer.nodes.common import LATCHED

    reset(client)
    stamps, states = demo_states(4)
    publish_demo(client, io, stamps, states)
    assert client.trigger(f"/{NODE}/condition").success
    before = client.wait_for("/arm3/joint_trajectory")[-1]
    # A broken model path is refused; the node keeps the model it has.
    bad = client.set_parameters(NODE, model="/nonexistent/model.safetensors")
    assert not bad[0].successful and "not found" in bad[0].reason
    # An unknown source is refused too.
    assert not client.set_parameters(NODE, source="nobody")[0].successful
    # A good one is taken; observations survive a model swap with the same source.
    assert client.set_parameters(NODE, model=str(models[1]))[0].successful
    client.clear("/arm3/joint_trajectory")
    r = client.trigger(f"/{NODE}/condition")
    assert r.success, r.message
    after = client.wait_for("/arm3/joint_trajectory")[-1]
    a = np.array([p.positions for p in before.points])
    b = np.array([p.positions for p in after.points])
    assert not np.allclose(a, b)
    r = client.trigger(f"/{NODE}/reload")
    assert r.success and str(models[1]) in r.message
    # Two files, comma-separated: the node transfers with their average (model/ensemble.py).
    both = f"{models[0]},{models[1]}"
    assert client.set_parameters(NODE, model=both)[0].successful
    client.clear("/arm3/joint_trajectory")
    r = client.trigger(f"/{NODE}/condition")
    assert r.success, r.message
    averaged = client.wait_for("/arm3/joint_trajectory")[-1]
    ensemble = ModelEnsemble([load_model(m) for m in models])
    expected = ensemble.transfer(SOURCE, ensemble.phase_of(SOURCE, stamps - stamps[0]), states, points=50)
    times, values = command_to_arrays(ensemble.robots["arm3"], averaged)
    joined = times > 1.1  # spliced onto the last trajectory, then the prediction's own points
    assert np.allclose(values[joined], at_times(expected["arm3"], times[joined]), atol=1e-6)
    assert not np.allclose(values, b, atol=1e-3)
    # A model announced on the trainer's topic is followed only when model_topic is set (it is not here).
    pub = client.publisher("/trainer_node/model", String, LATCHED)
    pub.publish(String(data=str(models[0])))
    assert node.alive()
    assert client.set_parameters(NODE, model=str(models[0]))[0].successful


def test_follows_announced_models_and_stops_cleanly(models, tmp_path, client):
    from std_msgs.msg import String

    from corr_transfer.nodes.common import LATCHED

    params = write_params(tmp_path / "p.yaml", "follower", {"source": SOURCE, "model_topic": "/test/model"})
    # A second node under another name (the usual remapping), reading its own section of the file.
    proc = NodeProcess(
        [PYTHON, "-m", "corr_transfer.nodes.transfer_node", *ros_args(params), "-r", "__node:=follower"],
        tmp_path / "follower.log",
    )
    try:
        assert proc.wait_for_log("ready"), proc.log()
        r = client.trigger("/follower/condition")  # as nav2 does: configure fails without a usable model
        assert not r.success and "unconfigured (configure failed: no model" in r.message, r.message
        pub = client.publisher("/test/model", String, LATCHED)
        pub.publish(String(data=str(models[1])))
        assert proc.wait_for_log("model " + str(models[1])), proc.log()
        r = client.trigger("/follower/condition")
        assert not r.success and "no observations" in r.message
        # A retraining into the same file is announced with the same path: reloaded every time.
        same = tmp_path / "retrained.safetensors"
        same.write_bytes(models[0].read_bytes())
        pub.publish(String(data=str(same)))
        assert proc.wait_for_log("model " + str(same)), proc.log()
        same.write_bytes(models[1].read_bytes())
        pub.publish(String(data=str(same)))
        assert proc.wait_for_log("model announced again"), proc.log()
        deadline = time.monotonic() + 10
        while proc.log().count("model " + str(same) + ":") < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert proc.log().count("model " + str(same) + ":") == 2, proc.log()
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()
    assert "shutting down (SIGTERM)" in proc.log()


def test_mobile_source_by_odometry(client, io, node, models):
    """A base as the source: Odometry (x, y, yaw), yaw kept continuous across +-pi, bad poses skipped."""
    from nav_msgs.msg import Odometry
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.nodes.common import SENSOR

    from ros_helpers import odometry

    assert client.set_parameters(NODE, source="base")[0].successful
    try:
        client.subscribe("/arm2/joint_trajectory", JointTrajectory)
        pub = client.publisher("/base/odom", Odometry, SENSOR)
        client.wait_for_subscribers(pub)
        import time

        time.sleep(0.5)
        reset(client)
        task = synthetic.tasks(10, seed=42)[5]
        traj = synthetic.demonstrate(task, start_time=time.time() - 10.0).trajectories["base"]
        for k, (stamp, state) in enumerate(zip(traj.stamps[::2], traj.states[::2])):
            pub.publish(odometry(*state, stamp))
            if k == 10:
                pub.publish(odometry(float("nan"), 0.0, 0.0, stamp + 0.001))
            time.sleep(0.002)
        start = synthetic.demonstrate(task).trajectories["arm2"].states[0]
        for _ in range(3):  # arm2, a target now, is where it starts (io publishes its joint states)
            io.publish(joint_state(["shoulder", "elbow"], start, time.time()))
            time.sleep(0.05)
        r = client.trigger(f"/{NODE}/condition")
        assert r.success, r.message
        assert "arm2 on /arm2/joint_trajectory" in r.message and "arm3 on /arm3/joint_trajectory" in r.message
        assert client.wait_for("/arm2/joint_trajectory")
        assert node.alive()
    finally:
        assert client.set_parameters(NODE, source=SOURCE)[0].successful


# ------------------------------------------------------------------ lifecycle, parameters, outputs


def synthetic_robots_file(path, **extra):
    """The synthetic robot set (the models' own) plus deployment keys per robot: {robot: {key: value}}."""
    import yaml

    spec = synthetic.robot_set().to_dict()
    for robot in spec["robots"]:
        robot.update(extra.get(robot["name"], {}))
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def test_lifecycle_transitions_through_the_lifecycle_services(client, io, models, tmp_path):
    """autostart false: the node waits unconfigured; configure, activate, deactivate, cleanup driven from
    this process through lifecycle_msgs/srv/ChangeState and GetState. Here also: controller_interface
    'action' without control_msgs falls back to the topics and says so once; arm3's joint groups go to
    their own controllers."""
    from lifecycle_msgs.msg import Transition
    from trajectory_msgs.msg import JointTrajectory

    name = "managed"
    robots = loose_robots(
        tmp_path / "robots.yaml",
        arm3={"controllers": {"/managed_arm/arm_controller": ["j1", "j2"], "/managed_arm/gripper_controller": ["j3"]}},
    )
    params = write_params(
        tmp_path / "p.yaml",
        name,
        {
            "model": "/nonexistent/model.safetensors",
            "source": SOURCE,
            "robots": str(robots),
            "autostart": False,
            "controller_interface": "action",
            "points": 50,
        },
    )
    proc = NodeProcess(
        [PYTHON, "-m", "corr_transfer.nodes.transfer_node", *ros_args(params), "-r", f"__node:={name}"],
        tmp_path / "managed.log",
    )
    from corr_transfer.nodes.common import RELIABLE

    for topic in ("/managed_arm/arm_controller/joint_trajectory", "/managed_arm/gripper_controller/joint_trajectory"):
        client.subscribe(topic, JointTrajectory, RELIABLE)  # volatile, as a controller's subscription
    try:
        assert proc.wait_for_log("ready: unconfigured"), proc.log()
        assert lifecycle(client, name) == "unconfigured"
        r = client.trigger(f"/{name}/condition")
        assert not r.success and "unconfigured" in r.message, r.message
        # configure loads the model: a missing file fails the transition, and the node stays unconfigured.
        assert lifecycle(client, name, Transition.TRANSITION_CONFIGURE) == "failed"
        assert lifecycle(client, name) == "unconfigured"
        r = client.trigger(f"/{name}/condition")
        assert "configure failed" in r.message and "not found" in r.message, r.message
        # Parameters may be set while unconfigured; configure then loads what they say.
        assert client.set_parameters(name, model=str(models[0]))[0].successful
        assert lifecycle(client, name, Transition.TRANSITION_CONFIGURE) == "inactive"
        assert proc.wait_for_log(f"model {models[0]}"), proc.log()
        r = client.trigger(f"/{name}/condition")
        assert not r.success and "inactive" in r.message, r.message
        # activate: it subscribes and publishes.
        assert lifecycle(client, name, Transition.TRANSITION_ACTIVATE) == "active"
        assert proc.wait_for_log("/arm2/joint_states: 1 publisher(s) matched"), proc.log()
        time.sleep(0.5)
        reset(client)
        stamps, states = demo_states(5)
        publish_demo(client, io, stamps, states)
        r = client.trigger(f"/{name}/condition")
        assert r.success, r.message + proc.log()
        assert (
            "arm3 on /arm3/joint_trajectory, /managed_arm/arm_controller/joint_trajectory, "
            "/managed_arm/gripper_controller/joint_trajectory"
        ) in r.message, r.message
        full = client.wait_for("/arm3/joint_trajectory")[-1]
        arm = client.wait_for("/managed_arm/arm_controller/joint_trajectory")[-1]
        gripper = client.wait_for("/managed_arm/gripper_controller/joint_trajectory")[-1]
        assert list(arm.joint_names) == ["j1", "j2"] and list(gripper.joint_names) == ["j3"]
        assert arm.header.stamp == full.header.stamp and len(arm.points) == len(full.points) == 49
        for a, g, f in zip(arm.points, gripper.points, full.points):
            assert list(a.positions) + list(g.positions) == list(f.positions)
            assert list(a.velocities) + list(g.velocities) == list(f.velocities)
            assert a.time_from_start == f.time_from_start
        # deactivate: a hold on every controller topic it drove (Jazzy's JTC rejects an empty trajectory:
        # one point, at rest, 0.2 s after receipt), then no output; ~/condition says why.
        topics = ("/managed_arm/arm_controller/joint_trajectory", "/managed_arm/gripper_controller/joint_trajectory")
        for topic in topics:
            client.clear(topic)
        assert lifecycle(client, name, Transition.TRANSITION_DEACTIVATE) == "inactive"
        for topic, joints in zip(topics, (["j1", "j2"], ["j3"])):
            stop = client.wait_for(topic, 1, 10)[-1]
            assert list(stop.joint_names) == joints and len(stop.points) == 1, stop
            assert stop.header.stamp.sec == stop.header.stamp.nanosec == 0  # started on receipt
            point = stop.points[0]
            assert point.time_from_start.sec == 0 and point.time_from_start.nanosec == 200_000_000
            assert list(point.velocities) == [0.0] * len(joints) and list(point.accelerations) == [0.0] * len(joints)
            # Where the arm's reference was going: on the path it was sent, not back at its start.
            assert np.all(np.abs(np.array(point.positions) - np.array(full.points[0].positions)[: len(joints)]) < 3)
        assert "deactivated: arm3 held on /arm3/joint_trajectory" in proc.log(), proc.log()
        r = client.trigger(f"/{name}/condition")
        assert not r.success and "inactive" in r.message, r.message
        client.clear(topics[0])
        time.sleep(0.5)
        assert not client.messages[topics[0]]
        # cleanup unloads; configure and activate again work.
        assert lifecycle(client, name, Transition.TRANSITION_CLEANUP) == "unconfigured"
        assert "model unloaded" in proc.log()
        assert lifecycle(client, name, Transition.TRANSITION_CONFIGURE) == "inactive"
        assert lifecycle(client, name, Transition.TRANSITION_ACTIVATE) == "active"
        r = client.trigger(f"/{name}/condition")
        assert not r.success and "no observations" in r.message, r.message
        assert proc.alive()
        reset(client)
        publish_demo(client, io, stamps, states)
        assert client.trigger(f"/{name}/condition").success
        client.clear(topics[0])
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()
    # Shutting down holds the arm too, before the node goes.
    stop = client.wait_for(topics[0], 1, 10)[-1]
    assert len(stop.points) == 1 and list(stop.points[0].velocities) == [0.0, 0.0], stop
    log = proc.log()
    assert "shutting down: arm3 held on /arm3/joint_trajectory" in log, log
    assert log.count("control_msgs is not installed") == 1, log
    assert "Traceback" not in log


def test_set_parameters_is_validated_as_a_whole(client, node):
    """online:=true with points:=1 in one call changes nothing (before, online was applied, then points
    refused); likewise with a bad limit_policy, which only the node's own check catches, and with a
    `device` this machine cannot run inference on (unknown, or cuda where torch sees no GPU)."""
    import json

    import torch
    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import DescribeParameters, GetParameters
    from std_msgs.msg import String

    from corr_transfer.nodes.common import RELIABLE

    client.subscribe(f"/{NODE}/status", String, RELIABLE)

    def atomically(**values):
        return client.set_parameters_atomically(NODE, **values)

    def online_now():
        request = GetParameters.Request(names=["online"])
        declared = client.call(GetParameters, f"/{NODE}/get_parameters", request).values[0].bool_value
        client.clear(f"/{NODE}/status")
        status = json.loads(client.wait_for(f"/{NODE}/status", 1, 10)[-1].data)
        return declared, status["online"]

    assert online_now() == (False, False)
    for bad in (
        {"online": True, "points": 1},
        {"online": True, "decode_knots": 3},
        {"online": True, "limit_policy": "wrap"},
        {"online": True, "condition_phases": "0.5,2"},
        {"online": True, "model": "/no/such/file"},
        {"online": True, "device": "gpu"},
        *([] if torch.cuda.is_available() else [{"online": True, "device": "cuda"}]),
    ):
        result = atomically(**bad)
        assert not result.successful, bad
        if "device" in bad:
            assert f"device '{bad['device']}'" in result.reason, result.reason  # which, and why
        assert online_now() == (False, False), (bad, result.reason)  # nothing applied, in the node either
    # A good call applies every value.
    assert atomically(online=True, points=60, device="cpu").successful
    try:
        assert online_now() == (True, True)
        assert node.wait_for_log("device = cpu") and node.wait_for_log("inference on cpu"), node.log()
    finally:
        assert atomically(online=False, points=50, device="auto").successful
    # Ranges and read-only flags are in the descriptors, for `ros2 param describe`.
    request = DescribeParameters.Request(
        names=["points", "approach_time", "queue_depth", "online_start", "autostart", "device"]
    )
    points, approach, queue, start, autostart, device = client.call(
        DescribeParameters, f"/{NODE}/describe_parameters", request
    ).descriptors
    assert device.additional_constraints == "one of auto, cpu, cuda" and not device.read_only
    assert points.type == ParameterType.PARAMETER_INTEGER and points.integer_range[0].from_value == 2
    assert approach.floating_point_range[0].from_value == 0.0 and not approach.read_only
    assert queue.read_only and autostart.read_only
    assert "first_publication" in start.additional_constraints
    assert not client.set_parameters(NODE, queue_depth=5)[0].successful  # read-only at run time


def test_trajectories_start_from_the_target_state_or_are_refused(client, io, node, tmp_path, targets, _target_states):
    """arm3's current state (its joint_states) is where its trajectory starts; a target whose state is
    older than max_state_age (1 s by default) is refused with the reason (require_current_state, true by
    default); past max_start_jump it is refused; a base with cmd_vel_topic is driven, and stopped when its
    odometry stops."""
    from geometry_msgs.msg import TwistStamped

    from corr_transfer.nodes.common import RELIABLE

    client.subscribe("/base/cmd_vel", TwistStamped, RELIABLE)
    start = dict(targets.states)
    here = start["arm3"] + np.array([0.1, -0.1, 0.1])
    targets.set("arm3", here)
    targets.stop("base")
    time.sleep(1.3)  # the base's last odometry is now older than max_state_age
    try:
        reset(client)
        stamps, states = demo_states(6)
        publish_demo(client, io, stamps, states)
        r = client.trigger(f"/{NODE}/condition")
        assert r.success and "arm3 starts where it is" in r.message, r.message
        assert "base refused: the current state of 'base' on /base/odom is" in r.message, r.message
        assert "(max_state_age 1 s) (require_current_state)" in r.message, r.message
        first = client.wait_for("/arm3/joint_trajectory")[-1].points[0]
        assert np.allclose(first.positions, here, atol=1e-9)
        # Odometry in another frame than the Path's (the robot set's frame_id, odom): refused, said why.
        from nav_msgs.msg import Odometry

        from corr_transfer.nodes.common import SENSOR

        from ros_helpers import odometry

        elsewhere = client.publisher("/base/odom", Odometry, SENSOR)
        client.wait_for_subscribers(elsewhere)
        time.sleep(0.3)
        for _ in range(3):  # best effort: one may be lost
            msg = odometry(*start["base"], time.time())
            msg.header.frame_id = "map"
            elsewhere.publish(msg)
            time.sleep(0.05)
        r = client.trigger(f"/{NODE}/condition")
        assert "base refused: the odometry of 'base' on /base/odom is in frame 'map', its Path in 'odom'" in r.message
        # A robot set with a small max_start_jump for arm3 and a cmd_vel_topic for the base.
        robots = loose_robots(
            tmp_path / "robots.yaml",
            arm3={"max_start_jump": 0.01},
            base={"cmd_vel_topic": "/base/cmd_vel", "velocity_limits": {"linear": 0.3}, "base_frame": "base_footprint"},
        )
        assert client.set_parameters(NODE, robots=str(robots))[0].successful
        targets.set("base", start["base"] + np.array([0.05, 0.0, 0.0]))
        reset(client)  # held, and forgotten: arm3 starts from its state again, away from the predicted start
        publish_demo(client, io, stamps, states)
        time.sleep(0.3)
        client.clear("/base/cmd_vel")
        r = client.trigger(f"/{NODE}/condition")
        assert "arm3 refused: starts" in r.message and "max_start_jump 0.01 rad" in r.message, r.message
        assert "base on /base/plan, /base/cmd_vel (tracking)" in r.message, r.message
        targets.stop("base")
        # The tracker drives at 20 Hz within the base's limits, and stops it once the odometry is 1 s old.
        commands = client.wait_for("/base/cmd_vel", 5, 10)
        assert all(abs(m.twist.linear.x) <= 0.3 + 1e-9 for m in commands)
        assert {m.header.frame_id for m in commands} == {"base_footprint"}  # the robot set's base_frame
        assert node.wait_for_log("'base' stopped: no odometry on /base/odom for 1 s", 10), node.log()
        time.sleep(0.3)
        last = client.wait_for("/base/cmd_vel")[-1]
        assert last.twist.linear.x == 0.0 and last.twist.angular.z == 0.0
        # A robot set that does not match the model is refused and the old one kept.
        wrong = synthetic_robots_file(tmp_path / "wrong.yaml", arm3={"joints": ["j1", "j2"]})
        refused = client.set_parameters(NODE, robots=str(wrong))[0]
        assert not refused.successful and "does not match the model's" in refused.reason, refused.reason
    finally:
        for robot, state in start.items():
            targets.set(robot, state)
        assert client.set_parameters(NODE, robots=str(_target_states))[0].successful


def test_diagnostics(client, io, node):
    from diagnostic_msgs.msg import DiagnosticArray

    from corr_transfer.nodes.common import RELIABLE

    client.subscribe("/diagnostics", DiagnosticArray, RELIABLE)
    reset(client)
    stamps, states = demo_states(7)
    publish_demo(client, io, stamps, states)
    assert client.trigger(f"/{NODE}/condition").success
    client.clear("/diagnostics")  # what was published before this condition (an earlier test's refusal) is gone

    def ours(msg):
        return any(s.name.startswith(f"{NODE}: ") for s in msg.status)

    msg = client.wait_for(
        "/diagnostics",
        1,
        10,
        predicate=lambda m: (
            ours(m)
            and any(kv.key == "last condition latency (ms)" and kv.value != "none" for s in m.status for kv in s.values)
        ),
    )[-1]
    status = {s.name: s for s in msg.status}
    assert set(status) >= {f"{NODE}: model", f"{NODE}: conditioning", f"{NODE}: target arm3", f"{NODE}: target base"}
    model = status[f"{NODE}: model"]
    assert model.level == b"\x00" and model.message.startswith("active: model loaded")
    values = {kv.key: kv.value for kv in status[f"{NODE}: conditioning"].values}
    assert float(values["last condition latency (ms)"]) > 0
    assert int(values["observations held"]) > 0 and values["buffer size"] == "20000"
    assert values["source queue depth"] == "50"
    target = {kv.key: kv.value for kv in status[f"{NODE}: target arm3"].values}
    assert target["last output"].startswith("published on /arm3/joint_trajectory")


def test_a_change_that_fails_to_apply_leaves_the_old_parameters_and_model(client, io, node, models, tmp_path):
    """The set-parameters call is validated whole, then applied after rclpy commits it (post-set callback).
    A model whose robot set names a state topic no subscription can be made on (a space in it: the robot
    set's loader takes any absolute name) passes validation but fails to apply: the node goes back to
    the old model, robot set and outputs, and sets the old values again."""
    from rcl_interfaces.srv import GetParameters

    from corr_transfer.model.checkpoint import save_model
    from corr_transfer.robots import robot_set_from_dict

    model = load_model(models[0])
    spec = model.robots.to_dict()
    spec["robots"][2]["state_topic"] = "/arm3/joint states"
    model.robots = robot_set_from_dict(spec, "bad topic")
    bad = save_model(model, tmp_path / "bad_topic.safetensors")

    def parameters():
        request = GetParameters.Request(names=["model", "robots"])
        return [v.string_value for v in client.call(GetParameters, f"/{NODE}/get_parameters", request).values]

    before = parameters()
    assert before[0] == str(models[0])
    reset(client)
    stamps, states = demo_states(4)
    publish_demo(client, io, stamps, states)
    result = client.set_parameters_atomically(NODE, model=str(bad), robots="")
    assert result.successful  # rclpy reports the committed call; applying it is what failed
    assert node.wait_for_log("could not apply model, robots ("), node.log()
    assert "kept the old values and model" in node.log()
    assert parameters() == before
    client.clear("/arm3/joint_trajectory")
    deadline = time.monotonic() + 10.0
    while True:  # the old model, robot set, outputs and observations; arm3's state heard again (20 Hz)
        r = client.trigger(f"/{NODE}/condition")
        if "no current state of 'arm3'" not in r.message or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert r.success and "arm3 on /arm3/joint_trajectory" in r.message, r.message
    assert client.wait_for("/arm3/joint_trajectory")
    assert node.alive()
