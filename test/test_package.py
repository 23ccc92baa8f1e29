"""The package builds with colcon and every console script resolves as `ros2 run` finds it."""

import subprocess
from pathlib import Path

import pytest

from colcon_workspace import EXECUTABLES, REPO, colcon_build, ros2_run_command, sourced_environment


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    install = colcon_build(tmp_path_factory.mktemp("ws"))
    return install, sourced_environment(install)


def test_ament_index_and_share_layout(installed):
    install, env = installed
    prefix = install / "corr_transfer"
    assert (prefix / "share/ament_index/resource_index/packages/corr_transfer").is_file()
    assert (prefix / "share/corr_transfer/package.xml").read_text() == (REPO / "package.xml").read_text()
    shipped = {p.name for p in (REPO / "config").glob("*.yaml")}
    assert shipped and shipped == {p.name for p in (prefix / "share/corr_transfer/config").glob("*.yaml")}
    assert str(prefix) in env["AMENT_PREFIX_PATH"].split(":")


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_every_executable_resolves_through_the_ament_index(installed, exe):
    install, env = installed
    cmd = ros2_run_command(env, exe)
    assert Path(cmd[0]).is_relative_to(install)


def test_installed_cli_runs_from_the_install_space(installed, tmp_path):
    _, env = installed
    proc = subprocess.run(
        ros2_run_command(env, "corr-transfer") + ["--help"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "demo" in proc.stdout and "train" in proc.stdout and "transfer" in proc.stdout
    where = subprocess.run(
        ["python3", "-c", "import corr_transfer; print(corr_transfer.__file__)"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(installed[0]), "the installed package must be the one imported"
