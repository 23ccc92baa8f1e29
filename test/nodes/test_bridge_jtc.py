"""bridge_node's arms behind simulated joint_trajectory_controllers, over real DDS.

The bridge samples every JointTrajectory as Jazzy's JTC does (corr_transfer.data.jtc) and publishes each
arm's reference on ~/<robot>/controller_state at every control tick. These tests send it the cases that
make a careless controller jump and read the reference it publishes.

The bound: a reference that follows a trajectory no faster than the arm's velocity limit moves at most
VELOCITY_LIMIT x (time between two published references) per tick. VELOCITY_LIMIT is 2.0 rad/s, the
per-joint limit config/robots_c_ros2_control.yaml gives this arm; at the bridge's controller_rate of 120 Hz
that is 2.0 / 120 = 0.0167 rad per tick. Every trajectory sent here moves slower than that (at most
~1.2 rad/s), so only a jump of the reference can break the bound; the stale trajectory of
test_a_stale_start_far_away_steps_the_reference_as_on_a_real_jtc shows such a jump is caught.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest

from corr_transfer.data.states import split_seconds, stamp_seconds
from corr_transfer.nodes.common import RELIABLE

from ros_helpers import REPO, NodeProcess, RosClient, pick_domain_id, published_type, write_params

ARM = "grasp_arm"
STATE_TOPIC = f"/bridge_node/{ARM}/controller_state"
CONTROLLER_RATE = 120.0


def velocity_limit() -> float:
    from corr_transfer.robots import load_robot_set

    limits = load_robot_set(REPO / "config" / "robots_c_ros2_control.yaml")[ARM].velocity_limits
    return min(limits.values())


VELOCITY_LIMIT = velocity_limit()  # rad/s
TICK = 1.0 / CONTROLLER_RATE
BOUND = VELOCITY_LIMIT * TICK  # rad per control tick


@pytest.fixture(scope="module")
def client():
    pick_domain_id()
    c = RosClient("bridge_jtc_test_client")
    yield c
    c.close()


@pytest.fixture(scope="module")
def bridge(tmp_path_factory, client):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from corr_transfer.nodes.bridge_node import controller_state_class

    folder = tmp_path_factory.mktemp("bridge_jtc")
    params = write_params(
        folder / "p.yaml",
        "bridge_node",
        {
            "experiment": "C",
            "robots": ARM,
            "real_time_factor": 1.0,  # every tick's reference reaches this process (a few seconds a test)
            "publish_clock": True,
            "controller_rate": CONTROLLER_RATE,
            "outcome_rate": 1.0,
        },
    )
    proc = NodeProcess.module("bridge_node", folder / "bridge.log", params_file=params)
    try:
        assert proc.wait_for_log("ready", 60), proc.log()
        state_class, _ = controller_state_class(published_type(proc.log()))
        client.subscribe("/clock", Clock, RELIABLE)
        client.subscribe(f"/{ARM}/joint_states", JointState, RELIABLE)
        deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
        client.subscribe(STATE_TOPIC, state_class, deep)  # as the bridge publishes it: every tick's reference
        yield proc
    finally:
        code = proc.stop(signal.SIGTERM)
    assert code == 0, proc.log()


def clock(client) -> float:
    return stamp_seconds(client.wait_for("/clock")[-1].clock)


def wait_until(client, sim_time: float) -> None:
    client.wait_for("/clock", 1, 60, predicate=lambda m: stamp_seconds(m.clock) >= sim_time)


def joints():
    from corr_transfer.sim.experiments import EXPERIMENTS

    return list(EXPERIMENTS["C"].robot_set()[ARM].joints)


def position(client) -> np.ndarray:
    return np.array(client.wait_for(f"/{ARM}/joint_states")[-1].position)


def references(client, since: float) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, reference positions) published at or after `since`."""
    rows = []
    for m in client.wait_for(STATE_TOPIC, 0):
        stamp = stamp_seconds(m.header.stamp)
        if stamp >= since:
            point = m.reference if hasattr(m, "reference") else m.points[0]
            assert list(m.joint_names) == joints()
            rows.append((stamp, list(point.positions)))
    rows.sort(key=lambda r: r[0])
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])


def largest_step(stamps: np.ndarray, positions: np.ndarray, start: np.ndarray | None = None) -> tuple[float, float]:
    """(largest step between consecutive references, in rad; the largest step less what the velocity
    limit allows over the time between them: > 0 breaks the bound). `start`: the arm's position before
    the first reference (an idle controller's reference is where the arm stands), which the first
    reference, at most a tick after the trajectory arrived, may be at most BOUND from."""
    assert len(stamps) > 10, "too few references to judge"
    dt = np.diff(stamps)
    assert np.all(dt > 0) and dt.max() < 0.2, f"references missing: a gap of {dt.max():.3f} s"
    steps = np.abs(np.diff(positions, axis=0)).max(axis=1)
    excess = steps - VELOCITY_LIMIT * dt
    if start is not None:
        first = float(np.abs(positions[0] - start).max())
        steps, excess = np.append(steps, first), np.append(excess, first - BOUND)
    return float(steps.max()), float(excess.max())


def trajectory(times, positions, velocities=None, stamp: float = 0.0):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    msg = JointTrajectory()
    msg.header.stamp.sec, msg.header.stamp.nanosec = split_seconds(stamp) if stamp else (0, 0)
    msg.joint_names = joints()
    for k, t in enumerate(times):
        point = JointTrajectoryPoint()
        point.positions = [float(v) for v in positions[k]]
        if velocities is not None:
            point.velocities = [float(v) for v in velocities[k]]
        point.time_from_start.sec, point.time_from_start.nanosec = split_seconds(float(t))
        msg.points.append(point)
    return msg


@pytest.fixture
def arm(client, bridge):
    """A fresh world (the arm at the task's demonstration start, its controller idle) and a publisher."""
    from trajectory_msgs.msg import JointTrajectory

    pub = client.publisher(f"/{ARM}/joint_trajectory", JointTrajectory, RELIABLE)
    client.wait_for_subscribers(pub)
    assert client.trigger("/bridge_node/reset_world").success
    wait_until(client, clock(client) + 0.3)
    return pub


def offset(start: np.ndarray, **moves: float) -> np.ndarray:
    out = start.copy()
    for name, value in moves.items():
        out[joints().index(name)] += value
    return out


def test_first_point_away_from_the_arm_is_approached_without_a_jump(client, arm):
    """(a) The first point 0.3 rad from where the arm stands, at time_from_start 1 s: the reference
    starts where the arm is and moves there over that second (0.3 rad/s), as on a JTC."""
    here = position(client)
    first, last = offset(here, joint1=0.3, joint2=-0.2), offset(here, joint1=0.5, joint2=-0.2)
    sent = clock(client)
    arm.publish(trajectory([1.0, 2.0], [first, last]))
    wait_until(client, sent + 3.0)
    stamps, ref = references(client, sent)
    step, excess = largest_step(stamps, ref, here)  # from the arm's position on
    print(f"(a) first point away from the arm: largest reference step {step:.5f} rad (bound {BOUND:.4f})")
    assert excess <= 1e-9, (step, BOUND)
    assert np.allclose(ref[-1], last, atol=1e-9)  # past its end the last point is held
    assert np.abs(position(client)[:6] - last[:6]).max() < 0.05  # and the arm got there


def test_a_replacement_mid_execution_starts_from_the_reference(client, arm):
    """(b) A second trajectory (with velocities: cubic segments) sent while the first runs: the reference
    goes on from where it was, with its velocity, to the new first point 0.5 s later."""
    here = position(client)
    sent = clock(client)
    arm.publish(trajectory([0.0, 3.0], [here, offset(here, joint1=0.6)]))  # 0.2 rad/s
    wait_until(client, sent + 1.2)
    back = offset(here, joint1=-0.1, joint3=0.2)
    velocities = np.zeros((2, len(here)))
    velocities[0, joints().index("joint1")] = -0.3
    replaced = clock(client)
    arm.publish(trajectory([0.5, 1.5], [offset(back, joint1=0.1), back], velocities))
    wait_until(client, replaced + 2.5)
    stamps, ref = references(client, sent)
    step, excess = largest_step(stamps, ref, here)
    print(f"(b) replacement mid-execution: largest reference step {step:.5f} rad (bound {BOUND:.4f})")
    assert excess <= 1e-9, (step, BOUND)
    before = ref[stamps < replaced]
    assert before[-1][0] - here[0] > 0.2  # it had moved along the first one
    assert np.allclose(ref[-1], back, atol=1e-9)


def test_a_trajectory_stamped_in_the_past_is_sampled_at_now(client, arm):
    """(c) Stamped 0.3 s before the bridge's clock, first point at time_from_start 0.8 s (so still
    ahead): sampled at now, the reference approaches that point from where it is, without a jump."""
    here = position(client)
    target = offset(here, joint1=-0.25, joint4=0.2)
    sent = clock(client)
    arm.publish(trajectory([0.8, 1.6], [target, offset(target, joint1=-0.1)], stamp=sent - 0.3))
    wait_until(client, sent + 2.0)
    stamps, ref = references(client, sent)
    step, excess = largest_step(stamps, ref, here)
    print(f"(c) stamped in the past: largest reference step {step:.5f} rad (bound {BOUND:.4f})")
    assert excess <= 1e-9, (step, BOUND)
    assert np.allclose(ref[-1], offset(target, joint1=-0.1), atol=1e-9)


def test_a_start_in_the_future_is_approached_at_once(client, arm):
    """Stamped 1 s ahead with its first point at time_from_start 0, 0.3 rad away: a JTC does not wait
    for the start and jump, it moves from its reference to that point over the second to its start."""
    here = position(client)
    first = offset(here, joint1=0.3)
    sent = clock(client)
    arm.publish(trajectory([0.0, 1.0], [first, offset(first, joint2=0.2)], stamp=sent + 1.0))
    wait_until(client, sent + 2.5)
    stamps, ref = references(client, sent)
    step, excess = largest_step(stamps, ref, here)
    print(f"start in the future: largest reference step {step:.5f} rad (bound {BOUND:.4f})")
    assert excess <= 1e-9, (step, BOUND)
    halfway = ref[np.argmin(np.abs(stamps - (sent + 0.5)))]
    assert 0.05 < halfway[0] - here[0] < 0.25  # on its way before the start, not waiting
    assert np.allclose(ref[-1], offset(first, joint2=0.2), atol=1e-9)


def test_a_stale_start_far_away_steps_the_reference_as_on_a_real_jtc(client, arm):
    """The contrast (the check can fail): stamped 1 s in the past with its first point at
    time_from_start 0, 0.3 rad away, a JTC samples it at now, part-way through: the reference jumps.
    This is the step transfer_node must avoid by splicing."""
    here = position(client)
    sent = clock(client)
    arm.publish(trajectory([0.0, 3.0], [offset(here, joint1=0.3), offset(here, joint1=0.6)], stamp=sent - 1.0))
    wait_until(client, sent + 1.0)
    stamps, ref = references(client, sent)
    step, excess = largest_step(stamps, ref, here)
    print(f"stale start far away: largest reference step {step:.5f} rad (bound {BOUND:.4f})")
    assert excess > 0.2 and step > 0.3  # from here to ~0.4 rad away at once


def test_an_empty_trajectory_is_rejected_and_the_arm_holds(client, arm, bridge):
    from trajectory_msgs.msg import JointTrajectory

    here = position(client)
    goal = offset(here, joint2=0.15)
    sent = clock(client)
    arm.publish(trajectory([0.5], [goal]))
    wait_until(client, sent + 1.0)
    held = clock(client)
    empty = JointTrajectory()
    empty.joint_names = joints()
    arm.publish(empty)
    arm.publish(JointTrajectory())  # no joint names either
    wait_until(client, held + 1.0)
    log = bridge.log()
    assert "empty trajectory (no points)" in log and "empty joint names" in log
    assert bridge.alive()
    stamps, ref = references(client, held)
    assert np.abs(ref - goal).max() <= 1e-9  # the reference held still at the last point
    assert largest_step(stamps, ref)[0] == 0.0
    assert np.abs(position(client)[:6] - goal[:6]).max() < 0.02  # and so did the arm
