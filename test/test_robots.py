import pytest
import yaml

from corr_transfer.robots import RobotSetError, load_robot_set, robot_set_from_dict

GOOD = {"robots": [
    {"name": "rover", "kind": "mobile", "state_topic": "/rover/odom", "command_topic": "/rover/plan"},
    {"name": "arm", "kind": "manipulator", "joints": ["shoulder", "elbow", "wrist"],
     "state_topic": "/arm/joint_states", "command_topic": "/arm/joint_trajectory"},
]}


def test_design_example_loads(tmp_path):
    path = tmp_path / "robots.yaml"
    path.write_text(yaml.safe_dump(GOOD))
    robots = load_robot_set(path)
    assert robots.names == ["rover", "arm"]
    assert robots["rover"].dimensions == ("x", "y", "yaw")
    assert robots["arm"].dimensions == ("shoulder", "elbow", "wrist")
    assert robots["arm"].command_type == "trajectory_msgs/msg/JointTrajectory"
    assert robot_set_from_dict(robots.to_dict()) == robots


@pytest.mark.parametrize("mutate, words", [
    (lambda d: d["robots"][1].pop("joints"), ["robot 'arm'", "'joints'"]),
    (lambda d: d["robots"][0].pop("state_topic"), ["robots[0]", "missing field 'state_topic'"]),
    (lambda d: d["robots"][0].__setitem__("kind", "mobil"), ["'kind'", "mobil"]),
    (lambda d: d["robots"][1].__setitem__("jionts", ["a"]), ["unknown field", "jionts"]),
    (lambda d: d["robots"][0].__setitem__("command_topic", "/arm/joint_states"), ["distinct"]),
    (lambda d: d.pop("robots"), ["'robots'"]),
])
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
