"""transfer_node fed issue 28's flood of bad Odometry over real DDS: none of it becomes an observation.

Before the quaternion check, 166 of 1000 bad messages of a flood got in as observations: an
orientation with an infinite component read as yaw 2.356, a zero one as yaw 0, one scaled by 2
turned 90 deg into 126.9 deg. The node's check is the core's (data.states.state_from_message).
"""

from __future__ import annotations

import math
import time

import pytest

from corr_transfer.data import synthetic

from ros_helpers import (
    NodeProcess,
    RosClient,
    joint_state,
    odometry,
    pick_domain_id,
    train_synthetic_model,
    write_params,
)
from transfer_fixtures import loose_robot_set

NODE = "odom_transfer_node"
BAD = {
    "zero": (0.0, 0.0, 0.0, 0.0),
    "infinite": (0.0, 0.0, math.inf, math.inf),
    "scaled by 2": (0.0, 0.0, 2 * math.sin(math.pi / 4), 2 * math.cos(math.pi / 4)),
}


@pytest.fixture(scope="module")
def client():
    pick_domain_id()
    c = RosClient("odometry_flood_client")
    yield c
    c.close()


def test_a_flood_of_bad_quaternions_gives_no_observation(tmp_path, client):
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.nodes.common import RELIABLE, SENSOR

    model = train_synthetic_model(tmp_path / "model.safetensors")
    robots = loose_robot_set(tmp_path / "robots.yaml")  # the tiny model's starts are far from the arms'
    params = write_params(
        tmp_path / "params.yaml", NODE, {"model": str(model), "source": "base", "points": 20, "robots": str(robots)}
    )
    proc = NodeProcess.module("transfer_node", tmp_path / "node.log", params_file=params, name=NODE)
    try:
        assert proc.wait_for_log("ready", 60), proc.log()
        pub = client.publisher("/base/odom", Odometry, SENSOR)
        client.wait_for_subscribers(pub)
        time.sleep(0.5)
        r = client.trigger(f"/{NODE}/reset")
        assert r.success, r.message
        t0 = time.time() - 5.0
        kinds = list(BAD.values())
        for i in range(1000):
            msg = odometry(0.01 * i, 0.0, math.pi / 2, t0 + 0.001 * i)
            o = msg.pose.pose.orientation
            o.x, o.y, o.z, o.w = kinds[i % 3]
            pub.publish(msg)
            time.sleep(0.001)
        time.sleep(0.5)
        r = client.trigger(f"/{NODE}/condition")
        assert not r.success, r.message
        assert "no observations of 'base'" in r.message, r.message
        skipped = int(r.message.split(" message(s) skipped")[0].rsplit("(", 1)[1])
        assert 0 < skipped <= 1000, r.message
        assert "quaternion" in r.message, r.message
        log = proc.log()
        assert "orientation quaternion" in log and "Traceback" not in log, log
        # Each kind of fault is warned about under its own text, not hidden behind another's throttle.
        for kind in ("zero orientation quaternion", "non-finite orientation quaternion", "norm"):
            assert any("skipped a message on /base/odom" in line and kind in line for line in log.splitlines()), (
                kind,
                log,
            )
        # Good odometry after the flood is taken as before.
        for i in range(30):
            pub.publish(odometry(0.01 * i, 0.0, 0.01 * i, t0 + 2.0 + 0.05 * i))
            time.sleep(0.005)
        # The targets say where they are (require_current_state), fresh (max_state_age 1 s), and something
        # takes their trajectories (a topic nothing subscribes to is a failure).
        for name in ("arm2", "arm3"):
            client.subscribe(f"/{name}/joint_trajectory", JointTrajectory, RELIABLE)
            client.wait_for_publishers(f"/{name}/joint_trajectory")  # discovered, both ways
        start = synthetic.demonstrate(synthetic.tasks(1, seed=42)[0]).trajectories
        arms = {"arm2": ["shoulder", "elbow"], "arm3": ["j1", "j2", "j3"]}
        states = {name: client.publisher(f"/{name}/joint_states", JointState, SENSOR) for name in arms}
        for pub_state in states.values():
            client.wait_for_subscribers(pub_state)
        for _ in range(5):
            for name, joints in arms.items():
                states[name].publish(joint_state(joints, start[name].states[0], time.time()))
            time.sleep(0.1)
        r = client.trigger(f"/{NODE}/condition")
        assert r.success, r.message
        assert "conditioned on 30 of 30 observation(s) of 'base'" in r.message, r.message
    finally:
        assert proc.stop() == 0, proc.log()
