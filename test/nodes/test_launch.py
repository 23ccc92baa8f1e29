"""Launch files (launch/*.launch.py): each names the expected nodes, executables and parameter files.

The ROS 2 launch system is not installable on this machine (no ros-jazzy-launch wheels), so each
file is imported with stand-in `launch` and `launch_ros` modules that record what the file builds;
the test then checks the nodes, that their executables are console scripts of setup.py, that every
parameter file and robot-set file they name exists in config/, and that setup.py installs the files
where `ros2 launch corr_transfer <file>` looks (share/corr_transfer/launch).
"""

from __future__ import annotations

import ast
import importlib.util
import sys
import types
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
LAUNCH = REPO / "launch"
EXPECTED = {  # file -> the nodes it starts, in order
    "loop.launch.py": ["bridge_node", "recorder_node", "trainer_node", "transfer_node"],
    "robots.launch.py": ["recorder_node", "trainer_node", "transfer_node"],
}


class Recorded:
    """Stands in for a launch class: keeps its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def stub_modules() -> dict[str, types.ModuleType]:
    classes = {
        "launch": ["LaunchDescription"],
        "launch.actions": ["DeclareLaunchArgument", "IncludeLaunchDescription", "GroupAction", "TimerAction"],
        "launch.substitutions": ["LaunchConfiguration", "PathJoinSubstitution", "TextSubstitution"],
        "launch.conditions": ["IfCondition", "UnlessCondition"],
        "launch_ros": [],
        "launch_ros.actions": ["Node", "LifecycleNode"],
        "launch_ros.substitutions": ["FindPackageShare"],
    }
    modules = {}
    for name, names in classes.items():
        module = types.ModuleType(name)
        for cls in names:
            setattr(module, cls, type(cls, (Recorded,), {}))
        modules[name] = module
    return modules


def load_description(path: Path, monkeypatch):
    for name, module in stub_modules().items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location(f"launch_file_{path.stem.replace('.', '_')}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def flatten(value) -> list[str]:
    """The literal text parts of a (possibly nested) substitution, in order."""
    if isinstance(value, str):
        return [value]
    if isinstance(value, Recorded):
        cls = type(value).__name__
        if cls == "FindPackageShare":
            return [f"<share of {value.args[0]}>"]
        if cls == "LaunchConfiguration":
            return [f"<{value.args[0]}>"]
        return [
            part for arg in value.args for item in (arg if isinstance(arg, list) else [arg]) for part in flatten(item)
        ]
    return [str(value)]


def console_scripts() -> set[str]:
    tree = ast.parse((REPO / "setup.py").read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and " = corr_transfer." in node.value:
            names.add(node.value.split(" = ")[0].strip())
    return names


@pytest.mark.parametrize("file", sorted(EXPECTED))
def test_launch_file_lists_its_nodes_and_existing_parameter_files(file, monkeypatch):
    path = LAUNCH / file
    description = load_description(path, monkeypatch)
    assert type(description).__name__ == "LaunchDescription"
    (actions,) = description.args
    arguments = {a.args[0]: a.kwargs["default_value"] for a in actions if type(a).__name__ == "DeclareLaunchArgument"}
    nodes = [a for a in actions if type(a).__name__ in ("Node", "LifecycleNode")]
    assert [n.kwargs["executable"] for n in nodes] == EXPECTED[file]
    # transfer_node is a lifecycle node, launched as one (launch_ros.actions.LifecycleNode needs a namespace).
    kinds = {n.kwargs["executable"]: type(n).__name__ for n in nodes}
    assert kinds["transfer_node"] == "LifecycleNode" and set(kinds.values()) <= {"Node", "LifecycleNode"}
    lifecycle = next(n for n in nodes if n.kwargs["executable"] == "transfer_node")
    assert lifecycle.kwargs["namespace"] == "" and "autostart" in arguments
    scripts = console_scripts()
    for node in nodes:
        kw = node.kwargs
        assert kw["package"] == "corr_transfer" and kw["executable"] in scripts
        assert kw["name"] == kw["executable"]  # the node names docs/usage.md's service calls use
        files = [p for p in kw["parameters"] if not isinstance(p, dict)]
        assert len(files) == 1, kw["parameters"]
        parts = flatten(files[0])
        assert parts == ["<share of corr_transfer>", "config", f"{kw['executable']}.yaml"], parts
        config_file = REPO / "config" / parts[-1]
        assert config_file.is_file()
        # The parameter file is for this node, and every parameter the launch file sets exists in it.
        params = yaml.safe_load(config_file.read_text())[kw["executable"]]["ros__parameters"]
        overrides = next(p for p in kw["parameters"] if isinstance(p, dict))
        for key, value in overrides.items():
            assert key in params or key == "use_sim_time", (file, kw["executable"], key)
            if isinstance(value, Recorded):  # a launch argument: declared, with a default
                (name,) = value.args
                assert name in arguments, (file, name)
    # Robot-set files given as defaults are shipped in config/ (a bare name is looked up there).
    for name, default in arguments.items():
        if default.endswith(".yaml"):
            robots = yaml.safe_load((REPO / "config" / default).read_text())
            assert robots["robots"], (file, name)


def test_launch_files_are_installed_where_ros2_launch_looks(monkeypatch):
    import setuptools

    captured = {}
    monkeypatch.setattr(setuptools, "setup", lambda **kwargs: captured.update(kwargs))
    monkeypatch.chdir(REPO)
    spec = importlib.util.spec_from_file_location("corr_transfer_setup", REPO / "setup.py")
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    installed = dict(captured["data_files"])
    assert sorted(installed["share/corr_transfer/launch"]) == sorted(f"launch/{f}" for f in EXPECTED)
    assert sorted(p.name for p in LAUNCH.glob("*.launch.py")) == sorted(EXPECTED)


def test_launch_files_need_no_project_import():
    """A launch file runs in `ros2 launch`'s process: it imports only launch, launch_ros and the standard library."""
    for file in EXPECTED:
        tree = ast.parse((LAUNCH / file).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom | ast.Import):
                names = [node.module] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
                for name in names:
                    assert name.split(".")[0] in ("launch", "launch_ros", "os", "pathlib"), (file, name)
        assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
