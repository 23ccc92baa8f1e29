import pytest
import yaml

from corr_transfer.robots import RobotSetError, load_robot_set, robot_set_from_dict

GOOD = {
    "robots": [
        {"name": "rover", "kind": "mobile", "state_topic": "/rover/odom", "command_topic": "/rover/plan"},
        {
            "name": "arm",
            "kind": "manipulator",
            "joints": ["shoulder", "elbow", "wrist"],
            "state_topic": "/arm/joint_states",
            "command_topic": "/arm/joint_trajectory",
        },
    ]
}


def test_design_example_loads(tmp_path):
    path = tmp_path / "robots.yaml"
    path.write_text(yaml.safe_dump(GOOD))
    robots = load_robot_set(path)
    assert robots.names == ["rover", "arm"]
    assert robots["rover"].dimensions == ("x", "y", "yaw")
    assert robots["arm"].dimensions == ("shoulder", "elbow", "wrist")
    assert robots["arm"].command_type == "trajectory_msgs/msg/JointTrajectory"
    assert robot_set_from_dict(robots.to_dict()) == robots


@pytest.mark.parametrize(
    "mutate, words",
    [
        (lambda d: d["robots"][1].pop("joints"), ["robot 'arm'", "'joints'"]),
        (lambda d: d["robots"][0].pop("state_topic"), ["robots[0]", "missing field 'state_topic'"]),
        (lambda d: d["robots"][0].__setitem__("kind", "mobil"), ["'kind'", "mobil"]),
        (lambda d: d["robots"][1].__setitem__("jionts", ["a"]), ["unknown field", "jionts"]),
        (lambda d: d["robots"][0].__setitem__("command_topic", "/arm/joint_states"), ["distinct"]),
        (lambda d: d.pop("robots"), ["'robots'"]),
    ],
)
def test_bad_robot_sets_name_the_field_and_file(tmp_path, mutate, words):
    data = yaml.safe_load(yaml.safe_dump(GOOD))
    mutate(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(RobotSetError) as err:
        load_robot_set(path)
    for word in words + [str(path)]:
        assert word in str(err.value)


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(RobotSetError, match="not found"):
        load_robot_set(tmp_path / "nope.yaml")
    (tmp_path / "x.yaml").write_text("robots: [ {name: a")
    with pytest.raises(RobotSetError, match="not valid YAML"):
        load_robot_set(tmp_path / "x.yaml")


def test_differences_say_what_differs():
    a = robot_set_from_dict(GOOD)
    other = yaml.safe_load(yaml.safe_dump(GOOD))
    other["robots"][1]["joints"] = ["shoulder", "elbow"]
    diffs = a.differences(robot_set_from_dict(other))
    assert diffs == ["arm.joints: ('shoulder', 'elbow', 'wrist') != ('shoulder', 'elbow')"]


# ------------------------------------------------------------ optional keys for real robots

REAL = {
    "robots": [
        {
            "name": "rover",
            "kind": "mobile",
            "state_topic": "/rover/odom",
            "command_topic": "/rover/plan",
            "cmd_vel_topic": "/rover/cmd_vel",
            "velocity_limits": {"linear": 0.5, "angular": 1.0},
            "acceleration_limits": {"linear": 1.0, "angular": 2.0},
            "max_start_jump": 0.3,
        },
        {
            "name": "arm",
            "kind": "manipulator",
            "joints": ["shoulder", "elbow", "finger"],
            "state_topic": "/arm/joint_states",
            "command_topic": "/arm/joint_trajectory",
            "controllers": {"arm_controller": ["shoulder", "elbow"], "gripper_controller": ["finger"]},
            "velocity_limits": {"shoulder": 1.5, "elbow": 2},
            "max_start_jump": 0.2,
        },
    ]
}


def test_optional_real_robot_keys_load_and_round_trip(tmp_path):
    path = tmp_path / "real.yaml"
    path.write_text(yaml.safe_dump(REAL))
    robots = load_robot_set(path)
    rover, arm = robots["rover"], robots["arm"]
    assert rover.cmd_vel_topic == "/rover/cmd_vel" and rover.velocity_limits == {"linear": 0.5, "angular": 1.0}
    assert rover.acceleration_limits["angular"] == 2.0 and rover.max_start_jump == 0.3
    assert [(c.name, c.joints, c.trajectory_topic, c.action_name) for c in arm.controllers] == [
        (
            "/arm_controller",
            ("shoulder", "elbow"),
            "/arm_controller/joint_trajectory",
            "/arm_controller/follow_joint_trajectory",
        ),
        (
            "/gripper_controller",
            ("finger",),
            "/gripper_controller/joint_trajectory",
            "/gripper_controller/follow_joint_trajectory",
        ),
    ]
    assert arm.joint_velocity_limits() == [1.5, 2.0, float("inf")]
    assert robot_set_from_dict(robots.to_dict()) == robots
    # Deployment keys are not identity: a model trained without them matches this set.
    assert (
        robots.differences(
            robot_set_from_dict(
                GOOD | {"robots": [GOOD["robots"][0], {**GOOD["robots"][1], "joints": ["shoulder", "elbow", "finger"]}]}
            )
        )
        == []
    )
    # The old layout has none of them and writes none back.
    plain = robot_set_from_dict(GOOD)
    assert plain["arm"].controllers == () and plain["rover"].cmd_vel_topic == ""
    assert plain.to_dict() == GOOD


def test_controller_with_its_own_topic_and_action():
    data = yaml.safe_load(yaml.safe_dump(REAL))
    data["robots"][1]["controllers"]["gripper_controller"] = {
        "joints": ["finger"],
        "topic": "/gripper/commands",
        "action": "/gripper/follow",
    }
    arm = robot_set_from_dict(data)["arm"]
    assert arm.controllers[1].trajectory_topic == "/gripper/commands"
    assert arm.controllers[1].action_name == "/gripper/follow"
    assert robot_set_from_dict(robot_set_from_dict(data).to_dict())["arm"] == arm


@pytest.mark.parametrize(
    "mutate, words",
    [
        (lambda d: d["robots"][1]["controllers"].pop("gripper_controller"), ["['finger'] are in no controller"]),
        (lambda d: d["robots"][1]["controllers"]["gripper_controller"].append("elbow"), ["'elbow' is in two"]),
        (lambda d: d["robots"][1]["controllers"].__setitem__("x", ["wrist"]), ["names joint 'wrist'"]),
        (lambda d: d["robots"][1].__setitem__("controllers", ["arm_controller"]), ["'controllers' must map"]),
        (lambda d: d["robots"][1]["controllers"].__setitem__("bad name!", []), ["not a valid ROS name"]),
        (lambda d: d["robots"][0].__setitem__("controllers", {"c": ["x"]}), ["'controllers' is only for kind"]),
        (lambda d: d["robots"][1].__setitem__("cmd_vel_topic", "/arm/cmd_vel"), ["'cmd_vel_topic' is only for"]),
        (lambda d: d["robots"][0].__setitem__("cmd_vel_topic", "cmd_vel"), ["'cmd_vel_topic' must be an absolute"]),
        (lambda d: d["robots"][0].__setitem__("cmd_vel_topic", "/rover/odom"), ["used twice", "/rover/odom"]),
        (lambda d: d["robots"][0]["velocity_limits"].__setitem__("linear", -1), ["velocity_limits['linear']"]),
        (lambda d: d["robots"][0]["velocity_limits"].__setitem__("sideways", 1), ["names 'sideways'"]),
        (lambda d: d["robots"][1]["velocity_limits"].__setitem__("wrist", 1), ["names 'wrist'"]),
        (lambda d: d["robots"][0]["acceleration_limits"].__setitem__("angular", "fast"), ["acceleration_limits"]),
        (lambda d: d["robots"][1].__setitem__("max_start_jump", 0), ["'max_start_jump' must be a positive"]),
    ],
)
def test_bad_optional_keys_name_the_field_and_file(tmp_path, mutate, words):
    data = yaml.safe_load(yaml.safe_dump(REAL))
    mutate(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(RobotSetError) as err:
        load_robot_set(path)
    for word in words + [str(path)]:
        assert word in str(err.value), str(err.value)


def test_example_real_robot_file_matches_experiment_c():
    """config/robots_c_ros2_control.yaml: experiment C's robots with controllers, cmd_vel and limits."""
    from pathlib import Path

    from corr_transfer.sim.experiments import EXPERIMENTS

    robots = load_robot_set(Path(__file__).resolve().parent.parent / "config" / "robots_c_ros2_control.yaml")
    assert robots.differences(EXPERIMENTS["C"].robot_set()) == []
    assert robots["base"].cmd_vel_topic and len(robots["grasp_arm"].controllers) == 2
