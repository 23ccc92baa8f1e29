"""bridge_node simulating a robot set's `controllers` (controllers_from), over real DDS.

With config/robots_c_ros2_control.yaml the arm's six joints and its gripper each have a joint_trajectory_controller,
as on a ros2_control robot: each takes trajectories of its own joints on <controller>/joint_trajectory and
publishes <controller>/controller_state; a controller that has received nothing holds its joints where they
were when a sibling started (JTC holds at activation); the arm's whole-robot topic is not a controller's.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest

from corr_transfer.data.states import split_seconds, stamp_seconds
from corr_transfer.nodes.common import RELIABLE

from ros_helpers import NodeProcess, RosClient, pick_domain_id, published_type, write_params

ARM = "grasp_arm"
ARM_CONTROLLER, GRIPPER_CONTROLLER = f"/{ARM}/arm_controller", f"/{ARM}/gripper_controller"


@pytest.fixture(scope="module")
def client():
    pick_domain_id()
    c = RosClient("bridge_controllers_test_client")
    yield c
    c.close()


@pytest.fixture(scope="module")
def bridge(tmp_path_factory, client):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from corr_transfer.nodes.bridge_node import controller_state_class

    folder = tmp_path_factory.mktemp("bridge_controllers")
    params = {
        "experiment": "C",
        "robots": ARM,
        "real_time_factor": 1.0,
        "publish_clock": True,
        "outcome_rate": 0.0,
        "controllers_from": "robots_c_ros2_control.yaml",
    }
    proc = NodeProcess.module(
        "bridge_node", folder / "bridge.log", write_params(folder / "p.yaml", "bridge_node", params)
    )
    try:
        assert proc.wait_for_log("ready", 60), proc.log()
        state_class, _ = controller_state_class(published_type(proc.log()))
        client.subscribe("/clock", Clock, RELIABLE)
        client.subscribe(f"/{ARM}/joint_states", JointState, RELIABLE)
        for controller in (ARM_CONTROLLER, GRIPPER_CONTROLLER):
            client.subscribe(f"{controller}/controller_state", state_class, RELIABLE)
        yield proc
    finally:
        code = proc.stop(signal.SIGTERM)
    assert code == 0, proc.log()


def trajectory(names, times, positions):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    msg = JointTrajectory()
    msg.joint_names = list(names)
    for t, p in zip(times, positions):
        point = JointTrajectoryPoint(positions=[float(v) for v in p])
        point.time_from_start.sec, point.time_from_start.nanosec = split_seconds(float(t))
        msg.points.append(point)
    return msg


def reference(msg) -> np.ndarray:
    return np.array((msg.reference if hasattr(msg, "reference") else msg.points[0]).positions)


def test_each_controller_takes_its_own_joints(client, bridge):
    from trajectory_msgs.msg import JointTrajectory

    here = client.wait_for(f"/{ARM}/joint_states")[-1]
    names, start = list(here.name), np.array(here.position)
    arm_joints = names[:6]
    arm_pub = client.publisher(f"{ARM_CONTROLLER}/joint_trajectory", JointTrajectory, RELIABLE)
    whole_pub = client.publisher(f"/{ARM}/joint_trajectory", JointTrajectory, RELIABLE)
    client.wait_for_subscribers(arm_pub)
    assert whole_pub.get_subscription_count() == 0  # the whole arm is no controller's
    # The gripper is not the arm controller's: a trajectory naming it is rejected.
    arm_pub.publish(trajectory(names, [0.5], [start]))
    goal = start[:6] + np.array([0.2, -0.1, 0.0, 0.0, 0.0, 0.0])
    sent = stamp_seconds(client.wait_for("/clock")[-1].clock)
    arm_pub.publish(trajectory(arm_joints, [1.0], [goal]))
    client.wait_for("/clock", 1, 60, predicate=lambda m: stamp_seconds(m.clock) > sent + 2.0)
    assert bridge.wait_for_log("unknown ['gripper']", 5), bridge.log()
    arm = client.wait_for(f"{ARM_CONTROLLER}/controller_state")
    gripper = client.wait_for(f"{GRIPPER_CONTROLLER}/controller_state")
    assert list(arm[-1].joint_names) == arm_joints and list(gripper[-1].joint_names) == ["gripper"]
    assert np.allclose(reference(arm[-1]), goal) and np.allclose(reference(gripper[-1]), start[6:])
    steps = np.abs(np.diff([reference(m) for m in arm], axis=0)).max()
    assert steps < 2.0 / 120  # approached from where the arm stood: 0.2 rad over 1 s
    now = np.array(client.wait_for(f"/{ARM}/joint_states")[-1].position)
    assert np.abs(now[:6] - goal).max() < 0.02 and now[6] == start[6]
