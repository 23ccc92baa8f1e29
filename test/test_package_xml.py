"""package.xml names only dependency keys that rosdep resolves for Jazzy, and requirements.txt the rest.

rosdep cannot be run here (no rosdistro index offline), so the keys were checked by hand against
the rosdistro files rosdep reads, and are kept below with where each was found. A key added to
package.xml must be checked the same way and added here; a key that is not in these lists (such
as the old python3-safetensors-pip, which no rosdep file defines) fails the test.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# ros/rosdistro jazzy/distribution.yaml (commit 0006cdad667d515a8328dae16964acbaf8fe1ad7): the package,
# and the repository whose release lists it.
JAZZY_PACKAGES = {
    "rclpy": "rclpy 7.1.6-1",
    "rcl_interfaces": "rcl_interfaces 2.0.3-1",
    "lifecycle_msgs": "rcl_interfaces 2.0.3-1",
    "builtin_interfaces": "rcl_interfaces 2.0.3-1",
    "rosgraph_msgs": "rcl_interfaces 2.0.3-1",
    "std_msgs": "common_interfaces 5.3.6-1",
    "std_srvs": "common_interfaces 5.3.6-1",
    "sensor_msgs": "common_interfaces 5.3.6-1",
    "nav_msgs": "common_interfaces 5.3.6-1",
    "geometry_msgs": "common_interfaces 5.3.6-1",
    "trajectory_msgs": "common_interfaces 5.3.6-1",
    "diagnostic_msgs": "common_interfaces 5.3.6-1",
    "ament_index_python": "ament_index 1.8.1-1",
    "launch": "launch 3.4.9-1",
    "launch_ros": "launch_ros 0.26.10-1",
    "ros2launch": "launch_ros 0.26.10-1",
    # ros-controls/control_msgs, jazzy branch, released as control_msgs 5.x (ros2-gbp/control_msgs-release).
    "control_msgs": "control_msgs 5.x",
}
# ros/rosdistro rosdep/python.yaml (commit 000730dc5f916eb05b15d3f183bd1c17bf1b4722): keys with a
# Debian and Ubuntu rule.
PYTHON_KEYS = {
    "python3-numpy": "apt python3-numpy",
    "python3-yaml": "apt python3-yaml",
    "python3-matplotlib": "apt python3-matplotlib",
    "python3-tqdm": "apt python3-tqdm",
    "python3-pydantic": "apt python3-pydantic",
    "python3-pybullet-pip": "pip pybullet",
    "python3-pytest": "apt python3-pytest",
}
# Packages of this repository (rosdep skips them with --from-paths ... --ignore-src).
WORKSPACE = {"corr_transfer_interfaces": "corr_transfer_interfaces/package.xml"}
# Not in rosdep/python.yaml at the commit above (python3-pytorch-pip is there only as an alias to an
# end-of-life migration entry): installed from requirements.txt, by its pip name.
PIP_ONLY = {
    "torch": "torch",
    "safetensors": "safetensors",
    "rosbags": "rosbags",
    "mcap": "mcap",
    "movement_primitives": "movement_primitives",
    "optuna": "optuna",
    "mcap-ros2-support": "mcap-ros2-support",
}
# What the old package.xml named: keys rosdep does not resolve.
UNRESOLVED = (
    "ament_python",
    "python3-pytorch-pip",
    "python3-safetensors-pip",
    "python3-rosbags-pip",
    "python3-movement-primitives-pip",
    "python3-mcap-pip",
    "python3-mcap-ros2-support-pip",
)
DEPENDS = (
    "depend",
    "build_depend",
    "build_export_depend",
    "buildtool_depend",
    "buildtool_export_depend",
    "exec_depend",
    "test_depend",
    "doc_depend",
)


def keys(path: Path) -> dict[str, list[str]]:
    root = ET.parse(path).getroot()
    out: dict[str, list[str]] = {}
    for tag in DEPENDS:
        for element in root.findall(tag):
            out.setdefault(element.text.strip(), []).append(tag)
    return out


def requirement_lines(name: str = "requirements.txt") -> dict[str, str]:
    """A requirements file's packages: name -> its whole line (comments and pip options left out)."""
    out = {}
    for line in (REPO / name).read_text().splitlines():
        line = line.split("#")[0].strip()
        if line and not line.startswith("-"):
            out[re.split(r"[=<>!~\[ ]", line)[0]] = line
    return out


def requirements() -> set[str]:
    return set(requirement_lines())


def test_every_key_was_checked_against_rosdistro():
    found = keys(REPO / "package.xml")
    verified = {**JAZZY_PACKAGES, **PYTHON_KEYS, **WORKSPACE}
    unchecked = sorted(set(found) - set(verified))
    assert not unchecked, f"keys not checked against rosdistro (add them to this test with their source): {unchecked}"
    assert not set(found) & set(UNRESOLVED)


def test_the_run_dependencies_the_issue_names_are_there():
    found = keys(REPO / "package.xml")
    assert found["corr_transfer_interfaces"] == ["exec_depend"]
    assert (REPO / WORKSPACE["corr_transfer_interfaces"]).is_file()
    for name in ("rclpy", "std_srvs", "nav_msgs", "sensor_msgs", "trajectory_msgs", "launch_ros"):
        assert "exec_depend" in found[name], name
    assert found["python3-pytest"] == ["test_depend"]


def test_what_rosdep_cannot_install_is_in_requirements_txt():
    listed = requirements()
    missing = sorted(name for name in PIP_ONLY.values() if name not in listed)
    assert not missing, f"no rosdep key and not in requirements.txt: {missing}"
    # mcap writes every bag (recorder_node, BagWriter): a run dependency, not only a test one.
    comment = (REPO / "package.xml").read_text().split("Run dependencies without a rosdep key")[1].split("-->")[0]
    assert "mcap (the recorder writes its bags with it)" in comment
    for name in PIP_ONLY.values():
        assert name in comment, name


def test_a_ros_install_gets_what_apt_lacks_and_keeps_apt_s_ros_and_numpy():
    """requirements-ros.txt (docs/usage.md#ros-2-set-up): every run dependency without a rosdep key; no ROS
    wheel, no colcon; numpy below 2 (apt's message packages are built against 1.x), pydantic 2 (apt's is 1.x),
    torch from PyTorch's CPU index."""
    path = REPO / "requirements-ros.txt"
    lines = requirement_lines(path.name)
    run_only = [name for name in PIP_ONLY.values() if name != "mcap-ros2-support"]
    assert not [name for name in run_only if name not in lines]
    assert not [name for name in lines if name.startswith(("ros-", "colcon"))]
    assert lines["numpy"].replace(" ", "").endswith(",<2") and lines["pydantic"].replace(" ", "").endswith(",<3")
    assert lines["torch"] == "torch==2.13.0" == requirement_lines()["torch"]
    assert "--extra-index-url https://download.pytorch.org/whl/cpu" in path.read_text().splitlines()
