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
from transfer_fixtures import NODE, SOURCE, demo_states, publish_demo, reset


def test_condition_without_observations_says_why(client, io):
    reset(client)
    r = client.trigger(f"/{NODE}/condition")
    assert not r.success
    assert "no observations" in r.message and "/arm2/joint_states" in r.message


def test_condition_publishes_every_target_with_std(client, io, models, node):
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
    assert len(times) == 50 and np.all(np.diff(times) > 0)
    assert times[-1] == pytest.approx(model.durations["arm3"], rel=1e-3)
    assert np.allclose(values, expected["arm3"].mean, atol=0.05)
    base = client.wait_for("/base/plan")[-1]
    _, base_values = command_to_arrays(model.robots["base"], base)
    assert np.allclose(base_values[:, :2], expected["base"].mean[:, :2], atol=0.1)
    # The uncertainty on its own topic, of a type no controller executes: rows are the command's points.
    std = client.wait_for(f"/{NODE}/arm3/std")[-1]
    assert [(d.label, d.size) for d in std.layout.dim] == [("points", 50), ("j1,j2,j3", 3)]
    std_values = np.array(std.data).reshape(50, 3)
    assert np.all(std_values > 0) and np.allclose(std_values, expected["arm3"].std, rtol=0.2, atol=0.01)
    base_std = client.wait_for(f"/{NODE}/base/std")[-1]
    assert base_std.layout.dim[1].label == "x,y,yaw" and len(base_std.data) == 150
    # Nothing is published on the old <command_topic>/std, which carried the command's own type.
    assert not client.node.get_publishers_info_by_topic("/arm3/joint_trajectory/std")
    # ~/reset forgets: conditioning again has nothing to work with.
    reset(client)
    r = client.trigger(f"/{NODE}/condition")
    assert not r.success and "no observations" in r.message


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
        publish_demo(client, io, stamps[:5], states[:5])
        first = client.wait_for("/arm3/joint_trajectory")
        publish_demo(client, io, stamps[5:], states[5:])
        time.sleep(1.0)
        msgs = client.wait_for("/arm3/joint_trajectory")
        assert len(msgs) >= 2 and first
        # Republications after a reset share one start, so the targets follow one time line.
        starts = {m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs}
        assert len(starts) == 1
        if mode == "first_observation":
            assert abs(starts.pop() - stamps[0]) < 1e-6
        else:  # the node's clock when it first published (wall time here)
            assert abs(starts.pop() - time.time()) < 60.0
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
    _, values = command_to_arrays(ensemble.robots["arm3"], averaged)
    assert np.allclose(values, expected["arm3"].mean, atol=1e-6) and not np.allclose(values, b, atol=1e-3)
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
    proc = NodeProcess([PYTHON, "-m", "corr_transfer.nodes.transfer_node", *ros_args(params),
                        "-r", "__node:=follower"], tmp_path / "follower.log")
    try:
        assert proc.wait_for_log("ready"), proc.log()
        r = client.trigger("/follower/condition")
        assert not r.success and "no model" in r.message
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
        r = client.trigger(f"/{NODE}/condition")
        assert r.success, r.message
        assert "arm2 on /arm2/joint_trajectory" in r.message and "arm3 on /arm3/joint_trajectory" in r.message
        assert client.wait_for("/arm2/joint_trajectory")
        assert node.alive()
    finally:
        assert client.set_parameters(NODE, source=SOURCE)[0].successful
