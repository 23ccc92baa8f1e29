"""A real colcon build of this package into a temporary workspace, and `ros2 run`-style lookup."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EXECUTABLES = ("corr-transfer", "recorder_node", "trainer_node", "transfer_node", "bridge_node")


def colcon_build(workspace: Path) -> Path:
    """Build into `workspace` (src/ holds a link to the repo); return the install folder."""
    src = workspace / "src"
    src.mkdir(parents=True, exist_ok=True)
    link = src / "corr_transfer"
    if not link.exists():
        link.symlink_to(REPO)
    colcon = shutil.which("colcon", path=os.path.dirname(sys.executable))
    assert colcon, "colcon is not installed in this environment"
    proc = subprocess.run([colcon, "build", "--base-paths", "src", "--build-base", "build",
                           "--install-base", "install", "--event-handlers", "console_direct-"],
                          cwd=workspace, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"colcon build failed:\n{proc.stdout}\n{proc.stderr}")
    return workspace / "install"


def sourced_environment(install: Path) -> dict[str, str]:
    """The environment after `. install/setup.sh`, as a ROS user's shell has it."""
    proc = subprocess.run(["bash", "-c", f". '{install}/setup.sh' && env -0"], capture_output=True, timeout=60,
                          env={k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH",)})
    assert proc.returncode == 0, proc.stderr
    env = dict(item.split("=", 1) for item in proc.stdout.decode().split("\0") if "=" in item)
    # The repo must not shadow the installed package: ros2 run uses what colcon installed.
    env["PYTHONPATH"] = ":".join(p for p in env.get("PYTHONPATH", "").split(":") if p and Path(p) != REPO)
    return env


def ros2_run_command(env: dict[str, str], executable: str) -> list[str]:
    """What `ros2 run corr_transfer <executable>` executes: lib/corr_transfer/<exe> under the package prefix."""
    code = ("from ament_index_python.packages import get_package_prefix; "
            "print(get_package_prefix('corr_transfer'))")
    prefix = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert prefix.returncode == 0, prefix.stderr
    path = Path(prefix.stdout.strip()) / "lib" / "corr_transfer" / executable
    assert path.is_file() and os.access(path, os.X_OK), f"{path} is not an executable"
    return [str(path)]
