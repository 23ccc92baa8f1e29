"""Bags on disk: writing, reading back (rosbags and, independently, mcap), pairing, errors."""

import shutil

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages

from corr_transfer.data.bag_reader import bag_task
from corr_transfer.data.bag_writer import BagWriter
from corr_transfer.data.bags import BAG_TYPES, BagError
from corr_transfer.data.dataset import DatasetError, read_dataset, state_message, write_demonstration
from corr_transfer.data.demonstration import Demonstration, RobotTrajectory
from corr_transfer.data.trajectory import GeneratedTrajectory, build_command, command_to_arrays, write_commands_bag


def test_dataset_pairs_inside_and_across_bags(synthetic_bags, synthetic_robots, synthetic_demos):
    demos = read_dataset(synthetic_bags, synthetic_robots)
    assert len(demos) == len(synthetic_demos)
    by_task = {d.task: d for d in demos}
    for original in synthetic_demos:
        got = by_task[original.task]
        for name in synthetic_robots.names:
            a, b = original.trajectories[name], got.trajectories[name]
            np.testing.assert_allclose(b.stamps, a.stamps, atol=1e-9)
            np.testing.assert_allclose(b.states, a.states, atol=1e-12)
    # The last two tasks were recorded robot by robot and paired by their label.
    assert sum(len(d.sources) == 3 for d in demos) == 2


def test_bags_read_independently_with_mcap(synthetic_bags, synthetic_robots):
    bag = synthetic_bags / "demo_07_arm3"
    assert bag_task(bag) is not None
    msgs = list(read_ros2_messages(str(next(bag.glob("*.mcap")))))
    assert msgs and {m.channel.topic for m in msgs} == {"/arm3/joint_states"}
    # Joints were written in reverse order; the reader matches by name.
    assert list(msgs[0].ros_msg.name) == ["j3", "j2", "j1"]


def test_joint_state_matched_by_name_and_yaw_unwrapped(tmp_path, synthetic_robots):
    yaw = np.linspace(0, 4 * np.pi, 60)  # two full turns: wraps at +-pi in the message
    base = np.column_stack([np.cos(yaw), np.sin(yaw), yaw])
    arm = np.random.default_rng(0).normal(size=(40, 2))
    arm3 = np.random.default_rng(1).normal(size=(30, 3))
    demo = Demonstration(
        "turns",
        {
            "base": RobotTrajectory.uniform(base, 6.0, 50.0),
            "arm2": RobotTrajectory.uniform(arm, 3.0, 50.0),
            "arm3": RobotTrajectory.uniform(arm3, 2.0, 51.0),
        },
    )
    write_demonstration(tmp_path / "b", demo, synthetic_robots, joint_orders={"arm2": ["elbow", "shoulder"]})
    got = read_dataset(tmp_path, synthetic_robots)[0]
    np.testing.assert_allclose(got.trajectories["base"].states[:, 2], yaw, atol=1e-9)
    np.testing.assert_allclose(got.trajectories["arm2"].states, arm, atol=1e-12)
    assert got.trajectories["arm3"].duration == pytest.approx(2.0)


def test_a_base_facing_pi_reads_on_one_turn_in_every_bag(tmp_path, synthetic_robots):
    """A heading of pi is +pi or -pi by the quaternion's last bit (the demo's bags read +pi,
    bridge_node's odometry -pi, for the same start of experiment C): every demonstration's yaw
    is put on the first one's turn, so a dataset mixing them trains on one heading, not two."""
    yaw = np.pi - np.linspace(0.0, 1.5, 50)  # turning away from pi
    arm = np.zeros((20, 2))
    arm3 = np.zeros((20, 3))
    for i, start in enumerate((np.pi, -np.pi)):  # the same motion, written from +pi and from -pi
        turned = yaw + (start - np.pi)
        base = np.column_stack([np.linspace(0, 1, 50), np.zeros(50), turned])
        write_demonstration(
            tmp_path / f"b{i}",
            Demonstration(
                f"t{i}",
                {
                    "base": RobotTrajectory.uniform(base, 5.0, 10.0),
                    "arm2": RobotTrajectory.uniform(arm, 2.0, 10.0),
                    "arm3": RobotTrajectory.uniform(arm3, 2.0, 10.0),
                },
            ),
            synthetic_robots,
        )
    demos = read_dataset(tmp_path, synthetic_robots)
    assert [d.task for d in demos] == ["t0", "t1"]
    for demo in demos:
        np.testing.assert_allclose(demo.trajectories["base"].states[:, 2], yaw, atol=1e-9)


def test_messages_with_missing_joints_or_nan_are_skipped(tmp_path, synthetic_robots):
    robot = synthetic_robots["arm2"]
    with BagWriter(tmp_path / "d" / "b", task="t") as w:
        w.add_topic(robot.state_topic, robot.state_type)
        for i in range(10):
            msg = state_message(robot, 10 + i * 0.1, np.array([0.1 * i, 0.2]))
            if i == 3:
                msg.name = ["shoulder"]
                msg.position = np.array([0.3])
            if i == 5:
                msg.position = np.array([np.nan, 0.0])
            w.write(robot.state_topic, msg, int((10 + i * 0.1) * 1e9))
    from corr_transfer.data.dataset import read_robot

    rec = read_robot(tmp_path / "d" / "b", robot)
    assert len(rec.trajectory.stamps) == 8
    assert rec.skipped == {"missing joints": 1, "non-finite state": 1}  # counted by kind (StateError.kind)


def test_dataset_errors_name_the_bag(tmp_path, synthetic_robots, synthetic_demos):
    with pytest.raises(DatasetError, match="not found"):
        read_dataset(tmp_path / "missing", synthetic_robots)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no rosbag2 bags"):
        read_dataset(tmp_path / "empty", synthetic_robots)
    # Unpaired: one robot of a labelled task only.
    write_demonstration(tmp_path / "unpaired" / "only_base", synthetic_demos[0], synthetic_robots, names=["base"])
    with pytest.raises(DatasetError, match=r"unpaired: no bag has robot\(s\) \['arm2', 'arm3'\]"):
        read_dataset(tmp_path / "unpaired", synthetic_robots)
    # Unlabelled partial bag: cannot be paired.
    write_demonstration(tmp_path / "nolabel" / "b", synthetic_demos[0], synthetic_robots, names=["base"], label=False)
    with pytest.raises(DatasetError, match="no 'corr_transfer.task' label"):
        read_dataset(tmp_path / "nolabel", synthetic_robots)
    # No matching topics.
    other = synthetic_robots.to_dict()
    for r in other["robots"]:
        r["state_topic"] = "/other" + r["state_topic"]
        r["command_topic"] = "/other" + r["command_topic"]
    from corr_transfer.robots import robot_set_from_dict

    write_demonstration(tmp_path / "foreign" / "b", synthetic_demos[0], robot_set_from_dict(other))
    with pytest.raises(DatasetError, match="no state topic of the robot set"):
        read_dataset(tmp_path / "foreign", synthetic_robots)


def test_truncated_and_metadata_less_bags(tmp_path, synthetic_robots, synthetic_demos):
    bag = write_demonstration(tmp_path / "t" / "b", synthetic_demos[0], synthetic_robots)
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(DatasetError, match=str(bag)):
        read_dataset(tmp_path / "t", synthetic_robots)
    shutil.copytree(bag, tmp_path / "m" / "b")
    (tmp_path / "m" / "b" / "metadata.yaml").unlink()
    with pytest.raises(DatasetError, match="no metadata.yaml"):
        read_dataset(tmp_path / "m", synthetic_robots)


def test_writer_is_atomic_and_refuses_overwrite(tmp_path, synthetic_robots, synthetic_demos):
    path = tmp_path / "bag"
    with pytest.raises(RuntimeError):
        with BagWriter(path) as w:
            w.add_topic("/x", "sensor_msgs/msg/JointState")
            raise RuntimeError("crash while writing")
    assert not path.exists() and not (tmp_path / "bag.partial").exists()
    write_demonstration(path, synthetic_demos[0], synthetic_robots)
    with pytest.raises(BagError, match="already exists"):
        write_demonstration(path, synthetic_demos[0], synthetic_robots)


def test_generated_trajectories_carry_their_timing(tmp_path, synthetic_robots):
    trajs = {}
    for name in ("base", "arm2"):
        robot = synthetic_robots[name]
        phases = np.linspace(0, 1, 20)
        mean = np.random.default_rng(0).normal(size=(20, robot.state_size))
        trajs[name] = GeneratedTrajectory(name, phases, phases * 7.5, mean, np.ones_like(mean) * 0.1)
    out = write_commands_bag(tmp_path / "out", synthetic_robots, trajs, start_seconds=1234.5)
    msgs = {m.channel.topic: m.ros_msg for m in read_ros2_messages(str(next(out.glob("*.mcap"))))}
    path, jt = msgs["/base/plan"], msgs["/arm2/joint_trajectory"]
    stamps = [p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in path.poses]
    assert np.all(np.diff(stamps) > 0) and stamps[0] == pytest.approx(1234.5) and stamps[-1] == pytest.approx(1242.0)
    tfs = [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in jt.points]
    assert np.all(np.diff(tfs) > 0) and tfs[-1] == pytest.approx(7.5)
    assert list(jt.joint_names) == ["shoulder", "elbow"]
    times, states = command_to_arrays(
        synthetic_robots["arm2"], build_command(BAG_TYPES, synthetic_robots["arm2"], trajs["arm2"], 0.0)
    )
    np.testing.assert_allclose(states, trajs["arm2"].mean)


def _build_command_point_by_point(types, robot, trajectory, start_seconds):
    """build_command as it was written before its stamps were split all at once (the reference)."""
    import math

    from corr_transfer.data.states import split_seconds

    sec, nsec = split_seconds(start_seconds)
    header = types.Header(
        stamp=types.Time(sec=sec, nanosec=nsec), frame_id=robot.frame_id if robot.kind == "mobile" else ""
    )
    if robot.kind == "mobile":
        poses = []
        for t, (x, y, yaw) in zip(trajectory.times, trajectory.mean):
            psec, pnsec = split_seconds(start_seconds + float(t))
            qz, qw = math.sin(float(yaw) / 2.0), math.cos(float(yaw) / 2.0)
            poses.append(
                types.PoseStamped(
                    header=types.Header(stamp=types.Time(sec=psec, nanosec=pnsec), frame_id=robot.frame_id),
                    pose=types.Pose(
                        position=types.Point(x=float(x), y=float(y), z=0.0),
                        orientation=types.Quaternion(x=0.0, y=0.0, z=qz, w=qw),
                    ),
                )
            )
        return types.Path(header=header, poses=poses)
    empty = types.float_array([])
    points = []
    for t, row in zip(trajectory.times, trajectory.mean):
        dsec, dnsec = split_seconds(float(t))
        points.append(
            types.JointTrajectoryPoint(
                positions=types.float_array([float(v) for v in row]),
                velocities=empty,
                accelerations=empty,
                effort=empty,
                time_from_start=types.Duration(sec=dsec, nanosec=dnsec),
            )
        )
    return types.JointTrajectory(header=header, joint_names=list(robot.joints), points=points)


def test_command_messages_are_the_same_bytes_as_built_point_by_point(synthetic_robots):
    from corr_transfer.data.bags import TYPESTORE

    rng = np.random.default_rng(3)
    for start in (0.0, 1234.5, 1.7e9 + 0.123456789):
        for name in ("base", "arm3"):
            robot = synthetic_robots[name]
            phases = np.linspace(0, 1, 101)
            mean = rng.normal(size=(101, robot.state_size)) * 3.0
            traj = GeneratedTrajectory(name, phases, phases * 7.3, mean, np.ones_like(mean))
            got = build_command(BAG_TYPES, robot, traj, start)
            want = _build_command_point_by_point(BAG_TYPES, robot, traj, start)
            assert bytes(TYPESTORE.serialize_cdr(got, robot.command_type)) == bytes(
                TYPESTORE.serialize_cdr(want, robot.command_type)
            ), (start, name)
