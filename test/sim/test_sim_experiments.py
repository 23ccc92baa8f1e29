"""PyBullet (DIRECT) checks of the simulated experiments: demonstrators do their tasks,
replaying a recorded demonstration reproduces its outcome, robot sets match the URDFs,
and demonstrations survive a bag round trip."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pybullet_data
import pytest

from corr_transfer.data.dataset import read_dataset, write_demonstration
from corr_transfer.sim.core import TimedReference
from corr_transfer.sim.experiments import EXPERIMENTS, SimWorld

B = EXPERIMENTS["B"]
C = EXPERIMENTS["C"]
A = EXPERIMENTS["A"]


@pytest.mark.parametrize("robot", ["hook_arm", "grasp_arm", "kuka", "base"])
def test_b_demonstrator_retrieves_cup_and_replay_reproduces(robot: str) -> None:
    task = B.train_tasks()[0 if robot == "base" else 3]  # the base's hardest approach turn
    traj, outcome = B.demonstrate_robot(task, robot)
    assert outcome.goal_error_m < 0.03
    replay = B.execute(task, robot, traj.stamps, traj.states)
    assert replay.goal_error_m < 0.03
    assert abs(replay.goal_error_m - outcome.goal_error_m) < 0.02


def test_b_hook_arm_other_cup_positions() -> None:
    for task in (B.train_tasks()[0], B.train_tasks()[6]):
        _, outcome = B.demonstrate_robot(task, "hook_arm")
        assert outcome.goal_error_m < 0.03, task.label


def test_c_directions() -> None:
    for task in (C.train_tasks()[2], C.train_tasks()[3]):  # -45 and 0 degrees
        for robot in C.robot_names:
            traj, outcome = C.demonstrate_robot(task, robot)
            assert outcome.direction_error_deg < 5.0, (task.label, robot)
            assert outcome.goal_error_m < 0.03, (task.label, robot)
    task = C.test_tasks()[1]  # a drawn test direction, not in training
    traj, outcome = C.demonstrate_robot(task, "grasp_arm")
    replay = C.execute(task, "grasp_arm", traj.stamps, traj.states)
    assert abs(replay.outcome_angle_deg - task.desired_angle_deg) < 2.0


def test_a_same_path_without_collision() -> None:
    task = A.test_tasks()[0]
    arm_traj, arm = A.demonstrate_robot(task, "arm")
    base_traj, base = A.demonstrate_robot(task, "base")
    assert arm.path_error_m < 0.002 and not arm.collided
    assert base.path_error_m < 0.06 and not base.collided
    # Both follow the same task-space path (the arm's at scale): comparable normalised errors.
    assert arm.path_error_task < 0.06
    replay = A.execute(task, "arm", arm_traj.stamps, arm_traj.states)
    assert replay.path_error_m < 0.002 and not replay.collided


def test_robot_sets_match_urdfs() -> None:
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        body = pb.loadURDF("xarm/xarm6_robot.urdf", useFixedBase=True, physicsClientId=cid)
        info = [pb.getJointInfo(body, j, physicsClientId=cid) for j in range(1, 7)]
    finally:
        pb.disconnect(cid)
    robots = B.robot_set()
    hook = robots["hook_arm"]
    assert hook.joints == tuple(i[1].decode() for i in info)
    for i in info:
        assert hook.joint_limits[i[1].decode()] == pytest.approx((i[8], i[9]))
    assert robots["grasp_arm"].joints[-1] == "gripper"
    assert robots["grasp_arm"].joint_limits["gripper"] == (0.0, 1.0)
    assert len(robots["kuka"].joints) == 8 and robots["kuka"].joints[0] == "lbr_iiwa_joint_1"
    assert robots["base"].kind == "mobile" and robots["base"].state_topic == "/base/odom"
    assert robots["hook_arm"].command_topic == "/hook_arm/joint_trajectory"
    assert [r.name for r in A.robot_set()] == ["base", "arm"]
    assert len(B.train_tasks()) == 7 and len(A.train_tasks()) == 6 and len(A.test_tasks()) == 2


def test_test_tasks_are_fresh_draws_inside_the_training_span() -> None:
    """The test tasks come from TEST_TASK_SEED's stream (one sub-stream per experiment), uniformly inside
    the span of the training tasks, none within the stated margin of a training task or of another test
    task; the counts and labels are the demo's."""
    from corr_transfer.sim import experiments as sim

    assert [len(e.test_tasks()) for e in (A, B, C)] == [2, 10, 4]
    for exp in (A, B, C):
        assert [t.label for t in exp.test_tasks()] == [f"{exp.name}-test-{i:02d}" for i in range(len(exp.test_tasks()))]
    # C: directions in [-90, 90], at least C_TEST_MARGIN_DEG from every other direction.
    angles = [t.desired_angle_deg for t in C.test_tasks()]
    assert all(-90 <= a <= 90 for a in angles)
    for i, a in enumerate(angles):
        others = sim.C_TRAIN + angles[:i] + angles[i + 1 :]
        assert min(abs(a - o) for o in others) >= sim.C_TEST_MARGIN_DEG, a
    # B: bearing in [-45, 45] deg and distance in [0.22, 0.28] m from the goal, cups B_TEST_MARGIN_M apart.
    cups = np.array([t.cup for t in B.train_tasks() + B.test_tasks()])
    for bearing, dist in sim.b_test_places():
        assert -45 <= bearing <= 45 and 0.22 <= dist <= 0.28
    gaps = np.linalg.norm(cups[:, None] - cups[None], axis=2) + np.eye(len(cups))
    assert gaps[len(B.train_tasks()) :].min() >= sim.B_TEST_MARGIN_M - 1e-4  # cups are rounded to 0.1 mm
    # A: obstacle at a fraction in [0.35, 0.65] of the route and an offset in [-0.1, 0.1] m.
    for t in A.test_tasks():
        assert 0.35 <= t.fraction <= 0.65 and -0.1 <= t.offset <= 0.1
        others = [o for o in A.train_tasks() + A.test_tasks() if o.label != t.label]
        assert (
            min(np.hypot(sim.A_LENGTH * (t.fraction - o.fraction), t.offset - o.offset) for o in others)
            >= sim.A_TEST_MARGIN_M
        )
    # The same seed draws the same tasks; each experiment has its own stream.
    assert sim.draw_test_tasks("C", 4, [-90.0], [90.0], [1], lambda p, d: 1.0, 0.0) != sim.draw_test_tasks(
        "B", 4, [-90.0], [90.0], [1], lambda p, d: 1.0, 0.0
    )
    assert (
        sim.draw_test_tasks("A", 2, [0.35, -0.1], [0.65, 0.1], [3, 3], sim._a_nearest, sim.A_TEST_MARGIN_M)
        == sim.a_test_obstacles()
    )
    assert sim.TEST_TASK_SEED == 20261220


def test_demonstration_bag_round_trip(tmp_path) -> None:
    task = C.train_tasks()[3]
    demo = C.demonstrate(task)
    assert set(demo.trajectories) == {"base", "grasp_arm"}
    # Different robots, different rates.
    assert len(demo.trajectories["base"].stamps) != len(demo.trajectories["grasp_arm"].stamps)
    robots = C.robot_set()
    write_demonstration(tmp_path / "c03", demo, robots)
    (back,) = read_dataset(tmp_path, robots)
    assert back.task == task.label
    for name, traj in demo.trajectories.items():
        got = back.trajectories[name]
        np.testing.assert_allclose(got.stamps - got.stamps[0], traj.stamps - traj.stamps[0], atol=1e-6)
        np.testing.assert_allclose(got.states, traj.states, atol=1e-6)


def test_sim_world_persistent_interface() -> None:
    task = B.train_tasks()[3]
    world = SimWorld(B, task, ["grasp_arm", "base"])
    names, positions = world.joint_state("grasp_arm")
    assert list(names) == list(B.robot_set()["grasp_arm"].joints) and len(positions) == len(names)
    x, y, yaw = world.odometry("base")
    times, states = B.reference(task, "grasp_arm")
    world.set_command("grasp_arm", times, states)
    world.step(int(2.0 * 240))
    assert world.sim_time == pytest.approx(2.0, abs=0.01)
    _, now = world.joint_state("grasp_arm")
    np.testing.assert_allclose(now[:6], states[60, :6], atol=0.02)
    assert world.cup_pose("grasp_arm")[:2] == pytest.approx(task.cup, abs=0.005)
    world.reset(task)
    assert world.sim_time == 0.0
    world.close()


def test_closing_point_is_the_handle_bar_for_grasping_arms() -> None:
    from corr_transfer.sim.demonstrators import HANDLE_BAR_Y, _direction

    task = B.test_tasks()[0]
    d, _ = _direction(np.array(task.cup), np.array(task.goal))
    bar = np.array(task.cup) + HANDLE_BAR_Y * d  # where the scripted grasp closes (grasp_waypoints)
    for robot in ("grasp_arm", "kuka"):
        traj, _ = B.demonstrate_robot(task, robot)
        point = B.closing_point(task, robot, traj.states)
        assert point is not None and np.linalg.norm(point[:2] - bar) < 0.01, (robot, point, bar)
        # A trajectory that never closes has no closing point; neither has a robot without a gripper.
        open_only = traj.states.copy()
        open_only[:, -1] = 0.0
        assert B.closing_point(task, robot, open_only) is None
    base, _ = B.demonstrate_robot(task, "base")
    assert B.closing_point(task, "base", base.states) is None


@pytest.mark.parametrize("robot", ["grasp_arm", "kuka"])
def test_neighbouring_b_demonstrations_interpolate(robot: str) -> None:
    """Correspondence learning interpolates between demonstrations, so neighbouring cup places must
    give neighbouring joint paths: a 50/50 mix of two of them closes the gripper halfway between
    theirs. The pair is the one where the KUKA's wrist once hit its limit and IK changed branch
    (joint paths 0.38 rad apart, the mix 2.4 cm off)."""
    first, second = B.train_tasks()[4], B.train_tasks()[5]
    grid = np.linspace(0.0, 1.0, 100)
    a = B.demonstrate_robot(first, robot)[0].at_phases(grid)
    b = B.demonstrate_robot(second, robot)[0].at_phases(grid)
    assert np.sqrt(((a - b) ** 2).mean()) < 0.2
    halfway = 0.5 * (B.closing_point(first, robot, a) + B.closing_point(second, robot, b))
    mixed = B.closing_point(first, robot, 0.5 * (a + b))
    assert np.linalg.norm(mixed[:2] - halfway[:2]) < 0.005, (mixed, halfway)


def test_timed_reference_interpolates_like_np_interp_to_the_bit() -> None:
    """The controllers' reference: all dimensions at once, exactly what np.interp gives per dimension
    (so executions, and every demo figure, are unchanged by computing it faster), held at both ends."""
    rng = np.random.default_rng(0)
    times = np.cumsum(rng.uniform(0.001, 0.3, 40)) + 0.7
    states = rng.normal(size=(40, 5)) * np.array([1e-6, 1.0, 100.0, 1.0, 0.0])  # last dimension constant
    ref = TimedReference(times, states)
    probes = np.concatenate([rng.uniform(-1.0, ref.duration + 1.0, 500), ref.times, [0.0, ref.duration]])
    for t in probes:
        expected = [np.interp(t, ref.times, ref.states[:, d]) for d in range(5)]
        np.testing.assert_array_equal(ref.at(float(t)), expected)
    np.testing.assert_array_equal(TimedReference(times[:1], states[:1]).at(3.0), states[0])
    assert np.isnan(ref.at(float("nan"))).all()
    with pytest.raises(ValueError, match="strictly increase"):
        TimedReference(times[::-1], states)
