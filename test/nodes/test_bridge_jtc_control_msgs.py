"""bridge_node's ~/<robot>/controller_state as control_msgs/msg/JointTrajectoryControllerState, over real DDS.

Where control_msgs is installed (a ROS user's machine with ros2_controllers), the bridge publishes each arm's
reference in JTC's own message. control_msgs is not on this machine's package index, so this test builds
test/fixtures/control_msgs (copied, not changed) plus JointTrajectoryControllerState as control_msgs 5.x
(Jazzy) defines it, field for field, with colcon; the bridge runs with that package on its paths and this
process subscribes with the same type.
"""

from __future__ import annotations

import shutil
import signal
import sys

import numpy as np
import pytest

from corr_transfer.data.states import split_seconds, stamp_seconds
from corr_transfer.nodes.common import RELIABLE

from colcon_workspace import FIXTURES, _colcon_build, load_prefix, with_prefix
from ros_helpers import NodeProcess, RosClient, node_env, pick_domain_id, write_params

ARM = "grasp_arm"
# control_msgs 5.x (Jazzy) msg/JointTrajectoryControllerState.msg, field for field.
CONTROLLER_STATE = """\
std_msgs/Header header
string[] joint_names
trajectory_msgs/JointTrajectoryPoint reference
trajectory_msgs/JointTrajectoryPoint feedback
trajectory_msgs/JointTrajectoryPoint error
trajectory_msgs/JointTrajectoryPoint output
string[] multi_dof_joint_names
trajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_reference
trajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_feedback
trajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_error
trajectory_msgs/MultiDOFJointTrajectoryPoint multi_dof_output
float64 speed_scaling_factor
"""


@pytest.fixture(scope="module")
def control_msgs(tmp_path_factory):
    """The install prefix of a control_msgs with JointTrajectoryControllerState, importable here too."""
    if "control_msgs" in sys.modules:  # one process imports one control_msgs: the fixture's, without the message
        pytest.skip("control_msgs is already imported from the FollowJointTrajectory build: run this file first")
    workspace = tmp_path_factory.mktemp("control_msgs_state_ws")
    package = workspace / "src" / "control_msgs"
    shutil.copytree(FIXTURES / "control_msgs", package)
    (package / "msg" / "JointTrajectoryControllerState.msg").write_text(CONTROLLER_STATE)
    cmake = (package / "CMakeLists.txt").read_text()
    assert '"msg/JointTolerance.msg"' in cmake
    cmake = cmake.replace(
        '"msg/JointTolerance.msg"', '"msg/JointTolerance.msg"\n  "msg/JointTrajectoryControllerState.msg"'
    )
    (package / "CMakeLists.txt").write_text(cmake)
    prefix = _colcon_build(workspace, ["control_msgs"]) / "control_msgs"
    load_prefix(prefix)
    return prefix


@pytest.fixture(scope="module")
def client():
    pick_domain_id()
    c = RosClient("bridge_control_msgs_test_client")
    yield c
    c.close()


def test_controller_state_in_control_msgs_type(control_msgs, client, tmp_path):
    from control_msgs.msg import JointTrajectoryControllerState
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    params = write_params(
        tmp_path / "p.yaml",
        "bridge_node",
        {"experiment": "C", "robots": ARM, "real_time_factor": 1.0, "publish_clock": True, "outcome_rate": 0.0},
    )
    proc = NodeProcess.module(
        "bridge_node", tmp_path / "bridge.log", params_file=params, env=with_prefix(node_env(), control_msgs)
    )
    try:
        assert proc.wait_for_log("ready", 60), proc.log()
        assert "publishing control_msgs/msg/JointTrajectoryControllerState" in proc.log()
        client.subscribe("/clock", Clock, RELIABLE)
        client.subscribe(f"/{ARM}/joint_states", JointState, RELIABLE)
        client.subscribe(f"/bridge_node/{ARM}/controller_state", JointTrajectoryControllerState, RELIABLE)
        here = client.wait_for(f"/{ARM}/joint_states")[-1]
        names, start = list(here.name), np.array(here.position)
        goal = start.copy()
        goal[0] += 0.2
        msg = JointTrajectory()
        msg.joint_names = names
        point = JointTrajectoryPoint(positions=[float(v) for v in goal])
        point.time_from_start.sec, point.time_from_start.nanosec = split_seconds(0.5)
        msg.points = [point]
        pub = client.publisher(f"/{ARM}/joint_trajectory", JointTrajectory, RELIABLE)
        client.wait_for_subscribers(pub)
        sent = stamp_seconds(client.wait_for("/clock")[-1].clock)
        pub.publish(msg)
        client.wait_for("/clock", 1, 60, predicate=lambda m: stamp_seconds(m.clock) > sent + 1.5)
        states = client.wait_for(f"/bridge_node/{ARM}/controller_state", 10)
        last = states[-1]
        assert list(last.joint_names) == names and stamp_seconds(last.header.stamp) > sent + 1.0
        assert np.allclose(last.reference.positions, goal) and np.allclose(last.reference.velocities, 0.0)
        assert np.allclose(last.output.positions, goal)  # the command for the next tick: still the goal
        feedback = np.array(last.feedback.positions)
        assert np.abs(feedback[:6] - goal[:6]).max() < 0.02  # the arm got there
        assert np.allclose(last.error.positions, np.array(last.reference.positions) - feedback)
        # On the way the reference moved linearly (positions only): 0.2 rad over 0.5 s, 0.4 rad/s.
        first = stamp_seconds(states[0].header.stamp)
        moving = [m for m in states if first + 0.05 < stamp_seconds(m.header.stamp) < first + 0.4]
        assert moving and all(abs(m.reference.velocities[0] - 0.4) < 1e-6 for m in moving)
    finally:
        code = proc.stop(signal.SIGTERM)
    assert code == 0, proc.log()
