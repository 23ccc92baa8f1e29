"""A real colcon build of the package, then every node started the way `ros2 run` starts it.

`ros2 run corr_transfer <exe>` finds the package prefix through the ament index
(ament_index_python.get_package_prefix) and runs <prefix>/lib/corr_transfer/<exe>;
we do exactly that, in the environment `install/setup.sh` gives, and check each
node answers on its services.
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
    ws = tmp_path_factory.mktemp("ws")
    install = colcon_build(ws)
    return ws, sourced_environment(install)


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
    out = subprocess.run([str(REPO / ".venv" / "bin" / "python"), "-c",
                          "import corr_transfer.nodes.transfer_node as m; print(m.__file__)"],
                         env=env, capture_output=True, text=True, timeout=60, cwd="/")
    assert out.stdout.strip().startswith(str(ws / "install")), out.stdout + out.stderr


def start(workspace, exe, tmp_path, *args):
    ws, env = workspace
    path = ros2_run_executable(env, exe)
    installed = ws / "install" / "corr_transfer" / "share" / "corr_transfer" / "config" / f"{exe}.yaml"
    run_env = node_env({k: env[k] for k in ("AMENT_PREFIX_PATH", "PYTHONPATH") if k in env})
    run_env["PYTHONPATH"] = env.get("PYTHONPATH", "")  # the installed package, not the source tree
    # The installed parameter file first, then the test's overrides.
    proc = NodeProcess([str(path), "--ros-args", "--params-file", str(installed), *args], tmp_path / f"{exe}.log",
                       env=run_env, cwd=tmp_path)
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
    proc = start(workspace, "recorder_node", tmp_path, "-p", "robots:=robots_synthetic.yaml",
                 "-p", f"output:={tmp_path / 'bags'}")
    try:
        assert client.trigger("/recorder_node/start").success
        r = client.trigger("/recorder_node/stop")
        assert not r.success and "no messages" in r.message
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()


def test_trainer_node(workspace, client, tmp_path):
    proc = start(workspace, "trainer_node", tmp_path, "-p", "robots:=robots_synthetic.yaml",
                 "-p", f"dataset:={tmp_path / 'none'}")
    try:
        r = client.trigger("/trainer_node/cancel")
        assert not r.success and "no training" in r.message
        from std_msgs.msg import String

        from corr_transfer.nodes.common import RELIABLE

        client.subscribe("/trainer_node/progress", String, RELIABLE)
        assert client.trigger("/trainer_node/train").success
        failed = client.wait_for("/trainer_node/progress", 1, predicate=lambda m: "failed" in m.data)
        assert "not found" in json.loads(failed[-1].data)["message"]
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()


def test_bridge_node(workspace, client, tmp_path):
    proc = start(workspace, "bridge_node", tmp_path, "-p", "experiment:=C", "-p", "publish_rate:=10.0")
    try:
        r = client.trigger("/bridge_node/reset_world")
        assert r.success, r.message
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()
