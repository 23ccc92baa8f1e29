"""transfer_node fed issue 28's flood of bad Odometry over real DDS: none of it becomes an observation.

Before the quaternion check, 166 of 1000 bad messages of a flood got in as observations: an
orientation with an infinite component read as yaw 2.356, a zero one as yaw 0, one scaled by 2
turned 90 deg into 126.9 deg. The node's check is the core's (data.states.state_from_message).
"""

from __future__ import annotations

import math
import time

import pytest

from ros_helpers import NodeProcess, RosClient, odometry, pick_domain_id, train_synthetic_model, write_params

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

    from corr_transfer.nodes.common import SENSOR

    model = train_synthetic_model(tmp_path / "model.safetensors")
    params = write_params(tmp_path / "params.yaml", NODE, {"model": str(model), "source": "base", "points": 20})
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
        time.sleep(0.5)
        r = client.trigger(f"/{NODE}/condition")
        assert r.success, r.message
    finally:
        assert proc.stop() == 0, proc.log()
