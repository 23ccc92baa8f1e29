"""A real colcon build of both packages (corr_transfer and corr_transfer_interfaces, one command),
then every node started the way `ros2 run` starts it.

`ros2 run corr_transfer <exe>` finds the package prefix through the ament index
(ament_index_python.get_package_prefix) and runs <prefix>/lib/corr_transfer/<exe>;
we do exactly that, in the environment `install/setup.sh` gives, and check each
node answers on its services, and the trainer on its typed Train action (whose
interfaces come from the same workspace).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest

from colcon_workspace import colcon_build, ros2_run_command, sourced_environment
from ros_helpers import REPO, NodeProcess, RosClient, node_env, pick_domain_id, ros_args, train_synthetic_model


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """colcon build into a fresh workspace, and the environment `. install/setup.sh` gives."""
    install = colcon_build(tmp_path_factory.mktemp("ws"))  # the session's build, if test_package made it
    return install.parent, sourced_environment(install)


def ros2_run_executable(env: dict[str, str], exe: str) -> Path:
    """What `ros2 run corr_transfer <exe>` runs: the ament index's prefix + lib/corr_transfer/<exe>."""
    (path,) = ros2_run_command(env, exe)
    return Path(path)


@pytest.fixture(scope="module")
def client(workspace):
    pick_domain_id()
    c = RosClient("colcon_test_client")
    yield c
    c.close()


def test_install_layout(workspace):
    ws, env = workspace
    prefix = ws / "install" / "corr_transfer"
    assert ros2_run_executable(env, "transfer_node").parent == prefix / "lib" / "corr_transfer"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "corr_transfer").is_file()
    for name in ("transfer_node", "recorder_node", "trainer_node", "bridge_node"):
        assert (prefix / "share" / "corr_transfer" / "config" / f"{name}.yaml").is_file()
    assert str(prefix) in env["AMENT_PREFIX_PATH"].split(os.pathsep)
    # With that environment, the nodes import the installed package, not this source tree.
    out = subprocess.run(
        [
            str(REPO / ".venv" / "bin" / "python"),
            "-c",
            "import corr_transfer.nodes.transfer_node as m; print(m.__file__)",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
    )
    assert out.stdout.strip().startswith(str(ws / "install")), out.stdout + out.stderr


def test_interfaces_package(workspace):
    """corr_transfer_interfaces is installed beside corr_transfer, indexed, and usable in the sourced
    environment: its Python from the workspace, its type support libraries found (no RPATH: through
    the LD_LIBRARY_PATH that setup.sh sets)."""
    ws, env = workspace
    prefix = ws / "install" / "corr_transfer_interfaces"
    index = prefix / "share" / "ament_index" / "resource_index"
    assert (index / "packages" / "corr_transfer_interfaces").is_file()
    listed = set((index / "rosidl_interfaces" / "corr_transfer_interfaces").read_text().split())
    assert {
        "msg/TransferStatus.msg",
        "msg/TrajectoryStd.msg",
        "msg/RobotObservations.msg",
        "srv/Condition.srv",
        "action/Train.action",
    } <= listed, listed
    assert str(prefix) in env["AMENT_PREFIX_PATH"].split(os.pathsep)
    code = (
        "import corr_transfer_interfaces as p; "
        "from corr_transfer_interfaces.action import Train; from corr_transfer_interfaces.srv import Condition; "
        "from corr_transfer_interfaces.msg import TransferStatus; "
        "from rclpy.type_support import check_for_type_support; "
        "[check_for_type_support(t) for t in (Train, Condition, TransferStatus)]; print(p.__file__)"
    )
    out = subprocess.run(
        [str(REPO / ".venv" / "bin" / "python"), "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
    )
    assert out.returncode == 0 and out.stdout.strip().startswith(str(prefix)), out.stdout + out.stderr


def start(workspace, exe, tmp_path, *args):
    ws, env = workspace
    path = ros2_run_executable(env, exe)
    installed = ws / "install" / "corr_transfer" / "share" / "corr_transfer" / "config" / f"{exe}.yaml"
    run_env = node_env({k: env[k] for k in ("AMENT_PREFIX_PATH", "PYTHONPATH", "LD_LIBRARY_PATH") if k in env})
    run_env["PYTHONPATH"] = env.get("PYTHONPATH", "")  # the installed packages, not the source tree
    # The installed parameter file first, then the test's overrides.
    proc = NodeProcess(
        [str(path), "--ros-args", "--params-file", str(installed), *args],
        tmp_path / f"{exe}.log",
        env=run_env,
        cwd=tmp_path,
    )
    assert proc.wait_for_log("ready"), proc.log()
    return proc


def test_transfer_node(workspace, client, tmp_path):
    model = train_synthetic_model(tmp_path / "m.safetensors")
    proc = start(workspace, "transfer_node", tmp_path, *ros_args(None, {"model": str(model), "source": "arm2"})[1:])
    try:
        r = client.trigger("/transfer_node/condition")
        assert not r.success and "no observations" in r.message
        assert client.trigger("/transfer_node/reset").success
        assert client.trigger("/transfer_node/reload").success
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()


def test_recorder_node(workspace, client, tmp_path):
    proc = start(
        workspace,
        "recorder_node",
        tmp_path,
        "-p",
        "robots:=robots_synthetic.yaml",
        "-p",
        f"output:={tmp_path / 'bags'}",
    )
    try:
        assert client.trigger("/recorder_node/start").success
        r = client.trigger("/recorder_node/stop")
        assert not r.success and "no messages" in r.message
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()


def test_trainer_node(workspace, client, tmp_path):
    proc = start(
        workspace,
        "trainer_node",
        tmp_path,
        "-p",
        "robots:=robots_synthetic.yaml",
        "-p",
        f"dataset:={tmp_path / 'none'}",
    )
    try:
        r = client.trigger("/trainer_node/cancel")
        assert not r.success and "no training" in r.message
        from std_msgs.msg import String

        from corr_transfer.nodes.common import RELIABLE

        client.subscribe("/trainer_node/progress", String, RELIABLE)
        assert client.trigger("/trainer_node/train").success
        failed = client.wait_for("/trainer_node/progress", 1, predicate=lambda m: "failed" in m.data)
        assert "not found" in json.loads(failed[-1].data)["message"]
        # The typed Train action, on the interfaces installed in this workspace.
        assert "action ~/train_model" in proc.log() and "typed interfaces unavailable" not in proc.log(), proc.log()
        train_action_fails_on_a_missing_dataset(client, tmp_path / "none")
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()


def train_action_fails_on_a_missing_dataset(client, dataset: Path) -> None:
    import time

    from action_msgs.msg import GoalStatus
    from rclpy.action import ActionClient

    from corr_transfer.nodes.interfaces import typed

    iface = typed()
    assert iface is not None, "corr_transfer_interfaces is not importable in the test process (run via run.sh)"
    action = ActionClient(client.node, iface.action.Train, "/trainer_node/train_model")
    assert action.wait_for_server(timeout_sec=30.0)
    time.sleep(1.0)  # let the server's reply writers match this client (ros2/rmw_fastrtps#392)

    def wait(future):
        deadline = time.monotonic() + 60.0
        while not future.done():
            assert time.monotonic() < deadline, "no answer from /trainer_node/train_model"
            time.sleep(0.02)
        return future.result()

    handle = wait(action.send_goal_async(iface.action.Train.Goal(dataset=str(dataset))))
    assert handle.accepted
    answer = wait(handle.get_result_async())
    assert answer.status == GoalStatus.STATUS_ABORTED and "not found" in answer.result.message, answer.result


def test_bridge_node(workspace, client, tmp_path):
    proc = start(workspace, "bridge_node", tmp_path, "-p", "experiment:=C", "-p", "publish_rate:=10.0")
    try:
        r = client.trigger("/bridge_node/reset_world")
        assert r.success, r.message
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()
