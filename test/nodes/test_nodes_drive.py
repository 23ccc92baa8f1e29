"""transfer_node driving robots as real ones are driven, over real DDS against bridge_node:

- the base by velocity commands: bridge_node with `base_input: cmd_vel` drives its simulated
  Husky by geometry_msgs/TwistStamped as a differential-drive base driver does, and
  transfer_node's path tracker turns the generated Path plus the base's odometry into them;
  the base must end within END_TOLERANCE of the generated path's end;
- the arm from where it is: the bridge leaves the arm where it stands after a reset (no
  demonstration pose, no teleport to a trajectory's start), away from the generated start;
  the trajectory must start at the arm's joint state and join the generated one, or be
  refused when the jump is past the robot set's max_start_jump.

Experiment C (a base and a grasping arm), a tiny model trained on three demonstrations, on
/clock at real time; robot sets config/robots_c_ros2_control.yaml and a looser copy.
"""

from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest
import yaml

from corr_transfer.data.states import stamp_seconds
from corr_transfer.nodes.common import RELIABLE

from ros_helpers import (
    REPO,
    NodeProcess,
    RosClient,
    bridge_events,
    pick_domain_id,
    train_experiment_model,
    wait_bridge_event,
    write_params,
)

END_TOLERANCE = 0.15  # m: where the tracked base must end, from the generated path's end
STRICT = REPO / "config" / "robots_c_ros2_control.yaml"  # max_start_jump: 0.5 rad for the arm


@pytest.fixture(scope="module")
def client():
    from geometry_msgs.msg import TwistStamped
    from nav_msgs.msg import Odometry, Path
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    pick_domain_id()
    c = RosClient("drive_test_client")
    c.subscribe("/bridge_node/events", String, RELIABLE)
    c.subscribe("/base/odom", Odometry, RELIABLE)
    c.subscribe("/grasp_arm/joint_states", JointState, RELIABLE)
    c.subscribe("/base/cmd_vel", TwistStamped, RELIABLE)
    c.subscribe("/base/plan", Path)
    for topic in (
        "/grasp_arm/joint_trajectory",
        "/grasp_arm/arm_controller/joint_trajectory",
        "/grasp_arm/gripper_controller/joint_trajectory",
    ):
        c.subscribe(topic, JointTrajectory, RELIABLE)
    yield c
    c.close()


@pytest.fixture(scope="module")
def nodes(tmp_path_factory, client):
    folder = tmp_path_factory.mktemp("drive")
    # 600 steps: with fewer, the tiny model's base path barely moves (60 steps: 0.1 m instead of 2.5).
    model = train_experiment_model(folder / "model.safetensors", steps=600)
    loose = yaml.safe_load(STRICT.read_text())
    loose["robots"][0]["max_start_jump"] = 1.0
    loose["robots"][1]["max_start_jump"] = 3.0
    (folder / "loose.yaml").write_text(yaml.safe_dump(loose, sort_keys=False))
    bridge = NodeProcess.module(
        "bridge_node",
        folder / "bridge.log",
        params_file=write_params(
            folder / "bridge.yaml",
            "bridge_node",
            {
                "experiment": "C",
                "publish_clock": True,
                "real_time_factor": 1.0,
                "outcome_rate": 0.0,
                "base_input": "cmd_vel",
                "start_at_demo_pose": False,
                "teleport_to_start": False,
            },
        ),
    )
    transfer = None
    try:
        assert bridge.wait_for_log("ready", 60), bridge.log()
        assert "bases driven by velocity commands on /base/cmd_vel" in bridge.log()
        transfer = NodeProcess.module(
            "transfer_node",
            folder / "transfer.log",
            params_file=write_params(
                folder / "transfer.yaml",
                "transfer_node",
                {
                    "model": str(model),
                    "source": "grasp_arm",
                    "robots": str(folder / "loose.yaml"),
                    "use_sim_time": True,
                    "approach_time": 3.0,
                },
            ),
        )
        assert transfer.wait_for_log("ready: active", 60), transfer.log()
        yield bridge, transfer, folder
    finally:
        codes = [p.stop(signal.SIGTERM) for p in (transfer, bridge) if p is not None]
    assert codes == [0] * len(codes), (bridge.log()[-3000:], transfer.log()[-3000:] if transfer else "")


def sim_now(client) -> float:
    return stamp_seconds(client.wait_for("/base/odom")[-1].header.stamp)


def demonstrate(client, robot: str) -> None:
    """The source robot plays the scripted demonstration of the bridge's task; wait for its end."""
    assert client.set_parameters("bridge_node", demo_robots=robot)[0].successful
    r = client.trigger("/transfer_node/reset")
    assert r.success, r.message
    since = len(bridge_events(client))
    r = client.trigger("/bridge_node/play_demo")
    assert r.success, r.message
    wait_bridge_event(client, "demo_finished", since, robot=robot)
    time.sleep(0.3)  # the last state messages are in flight


def test_the_tracker_drives_the_simulated_base_to_the_end_of_the_generated_path(client, nodes):
    from corr_transfer.data.trajectory import command_to_arrays
    from corr_transfer.sim.experiments import EXPERIMENTS

    bridge, transfer, _ = nodes
    r = client.trigger("/bridge_node/reset_world")
    assert r.success, r.message
    demonstrate(client, "grasp_arm")
    client.clear("/base/plan")
    client.clear("/base/cmd_vel")
    r = client.trigger("/transfer_node/condition")
    assert r.success, r.message + transfer.log()[-2000:]
    assert "base on /base/plan, /base/cmd_vel (tracking)" in r.message, r.message
    plan = client.wait_for("/base/plan")[-1]
    times, states = command_to_arrays(EXPERIMENTS["C"].robot_set()["base"], plan)
    end = stamp_seconds(plan.poses[-1].header.stamp)
    # The timed Path still goes to command_topic; the base moves only by cmd_vel (the bridge ignores the plan).
    assert transfer.wait_for_log("'base' done", times[-1] + 40), transfer.log()[-3000:]
    # Done, the commands still ramp down within the acceleration limits: wait for the last to be zero.
    deadline = time.monotonic() + 15.0
    while True:
        commands = client.wait_for("/base/cmd_vel")
        if commands[-1].twist.linear.x == 0.0 and commands[-1].twist.angular.z == 0.0:
            break
        assert time.monotonic() < deadline, "the base's commands did not ramp down to zero"
        time.sleep(0.1)
    speeds = np.array([[m.twist.linear.x, m.twist.angular.z] for m in commands])
    assert len(commands) > 10 * times[-1]  # at control_rate (20 Hz), as a base driver wants them
    assert np.all(np.abs(speeds[:, 0]) <= 0.5 + 1e-9) and np.all(np.abs(speeds[:, 1]) <= 1.2 + 1e-9)
    assert np.all(speeds[-1] == 0.0)  # stopped at the end
    time.sleep(1.0)  # at rest
    odom = client.wait_for("/base/odom")[-1]
    miss = math.hypot(odom.pose.pose.position.x - states[-1, 0], odom.pose.pose.position.y - states[-1, 1])
    moved = math.hypot(states[-1, 0] - states[0, 0], states[-1, 1] - states[0, 1])
    print(
        f"base tracked {moved:.2f} m over {times[-1]:.1f} s; ended {miss:.3f} m from the path's end "
        f"(done at {sim_now(client) - end:+.1f} s after the plan's end)"
    )
    assert moved > 0.3 and miss < END_TOLERANCE, (miss, transfer.log()[-3000:])


def test_an_arm_away_from_the_start_starts_where_it_is_or_is_refused(client, nodes):
    bridge, transfer, folder = nodes
    assert client.set_parameters("transfer_node", source="base")[0].successful
    try:
        r = client.trigger("/bridge_node/reset_world")
        assert r.success, r.message
        # Put the arm well away from where any trajectory of the task starts: its first joint turned 0.8 rad.
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        pub = client.publisher("/grasp_arm/joint_trajectory", JointTrajectory, RELIABLE)
        client.wait_for_subscribers(pub)
        home = np.array(client.wait_for("/grasp_arm/joint_states")[-1].position)
        away = JointTrajectory(joint_names=[f"joint{i}" for i in range(1, 7)] + ["gripper"])
        for k, s in enumerate(np.linspace(0.0, 1.0, 11)):
            point = JointTrajectoryPoint(positions=[float(v) for v in home + s * 0.8 * np.eye(7)[0]])
            point.time_from_start.nanosec = int(k * 1.5e8)
            away.points.append(point)
        pub.publish(away)
        demonstrate(client, "base")
        arm = np.array(client.wait_for("/grasp_arm/joint_states")[-1].position)
        assert arm[0] == pytest.approx(home[0] + 0.8, abs=0.05)
        # Refused by the strict robot set: the arm stands more than 0.5 rad from the generated start.
        assert client.set_parameters("transfer_node", robots=str(STRICT))[0].successful
        client.clear("/grasp_arm/joint_trajectory")
        r = client.trigger("/transfer_node/condition")
        assert not r.success and "grasp_arm refused: starts" in r.message, r.message
        assert "max_start_jump 0.5 rad" in r.message, r.message
        time.sleep(0.3)
        assert not client.messages["/grasp_arm/joint_trajectory"]
        # The loose one (3 rad) takes it: the trajectory starts at the arm's joint state.
        assert client.set_parameters("transfer_node", robots=str(folder / "loose.yaml"))[0].successful
        r = client.trigger("/transfer_node/condition")
        assert r.success, r.message
        assert "grasp_arm starts where it is" in r.message and "joining it within 3.00 s" in r.message, r.message
        command = client.wait_for("/grasp_arm/joint_trajectory")[-1]
        first = np.array(command.points[0].positions)
        assert np.allclose(first, arm, atol=1e-3), (first, arm)
        # Each joint group on its own controller's topic: the gripper apart.
        arm_part = client.wait_for("/grasp_arm/arm_controller/joint_trajectory")[-1]
        gripper = client.wait_for("/grasp_arm/gripper_controller/joint_trajectory")[-1]
        assert list(arm_part.joint_names) == [f"joint{i}" for i in range(1, 7)]
        assert list(gripper.joint_names) == ["gripper"]
        assert [p.positions[0] for p in gripper.points] == [p.positions[6] for p in command.points]
        # The bridge executes it from where the arm is, with no jump, to its end.
        last = np.array(command.points[-1].positions)
        duration = stamp_seconds(command.points[-1].time_from_start)
        start = stamp_seconds(command.header.stamp)
        client.wait_for(
            "/grasp_arm/joint_states",
            1,
            duration + 60,
            predicate=lambda m: stamp_seconds(m.header.stamp) > start + duration + 1.0,
        )
        states = client.wait_for("/grasp_arm/joint_states")
        during = [np.array(m.position) for m in states if start <= stamp_seconds(m.header.stamp) <= start + 0.3]
        assert during and np.max(np.abs(during[0] - arm)) < 0.1  # no jump at the start
        reached = np.array(states[-1].position)
        print(
            f"arm started {np.max(np.abs(arm - last)):.2f} rad from its trajectory's end; ended "
            f"{np.max(np.abs(reached[:6] - last[:6])):.3f} rad from it"
        )
        assert np.max(np.abs(reached[:6] - last[:6])) < 0.1
    finally:
        assert client.set_parameters("transfer_node", source="grasp_arm", robots=str(folder / "loose.yaml"))[
            0
        ].successful
