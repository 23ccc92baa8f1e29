"""A real colcon build of this package and its interface package into a temporary workspace, and
`ros2 run`-style lookup."""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EXECUTABLES = ("corr-transfer", "recorder_node", "trainer_node", "transfer_node", "bridge_node")
PACKAGES = ("corr_transfer", "corr_transfer_interfaces")
# What run.sh built and put on the paths: kept out of the workspace's build and environment.
RUN_SH_WORKSPACE = REPO / ".colcon"
# Test-only packages (test/fixtures/<name>, e.g. control_msgs, which the package index lacks).
FIXTURES = REPO / "test" / "fixtures"


def _once_per_run(name: str, build: Callable[[Path], Path]) -> Path:
    """What `build(workspace)` returns, built once per test run and reused by later callers in every
    pytest-xdist worker: the rosidl builds take minutes on two shared cores, and every caller builds the
    same sources. The first caller builds under the run's shared folder (conftest) holding a lock; the
    others wait for it and read where it went."""
    run = os.environ.get("CORR_TRANSFER_TEST_RUN") or os.environ.setdefault(
        "CORR_TRANSFER_TEST_RUN", tempfile.mkdtemp(prefix="corr_transfer_test_")
    )
    root = Path(run) / name
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        done = root / "built"
        if done.is_file():
            return Path(done.read_text())
        result = build(root / "workspace")
        done.write_text(str(result))
        return result


def _without_run_sh_workspace(env: dict[str, str]) -> dict[str, str]:
    out = dict(env)
    for key in ("PYTHONPATH", "LD_LIBRARY_PATH", "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH"):
        if key in out:
            out[key] = os.pathsep.join(
                p for p in out[key].split(os.pathsep) if p and not Path(p).is_relative_to(RUN_SH_WORKSPACE)
            )
    return out


def colcon_build(workspace: Path) -> Path:
    """Build both packages with one `colcon build` into `workspace`; return the install folder.

    src/ holds a link to the repo and one to its corr_transfer_interfaces folder: colcon's crawl
    stops at the repo's own package.xml, so the nested package needs its own entry, as in a ROS
    user's workspace (`colcon build --base-paths src src/corr_transfer/corr_transfer_interfaces`
    does the same from a plain clone). The ament_cmake/rosidl packages come from the ros-jazzy-*
    wheels, an ament prefix at the venv's root that only AMENT_PREFIX_PATH makes colcon search.

    Once per test run (_once_per_run): the build goes into the run's shared folder, and every call
    returns its install folder (its workspace is that folder's parent), whatever `workspace` it is given.
    """
    del workspace  # kept in the signature: callers name where a build of their own would go

    def build(workspace: Path) -> Path:
        src = workspace / "src"
        src.mkdir(parents=True, exist_ok=True)
        for name, target in (("corr_transfer", REPO), ("corr_transfer_interfaces", REPO / "corr_transfer_interfaces")):
            link = src / name
            if not link.exists():
                link.symlink_to(target)
        return _colcon_build(workspace, PACKAGES)

    return _once_per_run("corr_transfer", build)


def _colcon_build(workspace: Path, packages: Sequence[str]) -> Path:
    """`colcon build` of what is under `workspace`/src, which must be exactly `packages`; the install folder."""
    colcon = shutil.which("colcon", path=os.path.dirname(sys.executable))
    assert colcon, "colcon is not installed in this environment"
    env = _without_run_sh_workspace(dict(os.environ))
    env["AMENT_PREFIX_PATH"] = sys.prefix
    env.setdefault("MAKEFLAGS", f"-j{os.cpu_count() or 1}")
    proc = subprocess.run(
        [
            colcon,
            "build",
            "--base-paths",
            "src",
            "--build-base",
            "build",
            "--install-base",
            "install",
            "--event-handlers",
            "console_direct-",
        ],
        cwd=workspace,
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"colcon build failed:\n{proc.stdout}\n{proc.stderr}")
    built = [line.split()[2] for line in proc.stdout.splitlines() if line.startswith("Finished <<<")]
    assert sorted(built) == sorted(packages), f"colcon built {built}:\n{proc.stdout}"
    return workspace / "install"


def sourced_environment(install: Path) -> dict[str, str]:
    """The environment after `. install/setup.sh`, as a ROS user's shell has it."""
    env = _without_run_sh_workspace({k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH",)})
    proc = subprocess.run(["bash", "-c", f". '{install}/setup.sh' && env -0"], capture_output=True, timeout=60, env=env)
    assert proc.returncode == 0, proc.stderr
    env = dict(item.split("=", 1) for item in proc.stdout.decode().split("\0") if "=" in item)
    # The repo must not shadow the installed package: ros2 run uses what colcon installed.
    env["PYTHONPATH"] = ":".join(p for p in env.get("PYTHONPATH", "").split(":") if p and Path(p) != REPO)
    return env


def ros2_run_command(env: dict[str, str], executable: str) -> list[str]:
    """What `ros2 run corr_transfer <executable>` executes: lib/corr_transfer/<exe> under the package prefix."""
    code = "from ament_index_python.packages import get_package_prefix; print(get_package_prefix('corr_transfer'))"
    prefix = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert prefix.returncode == 0, prefix.stderr
    path = Path(prefix.stdout.strip()) / "lib" / "corr_transfer" / executable
    assert path.is_file() and os.access(path, os.X_OK), f"{path} is not an executable"
    return [str(path)]


def colcon_build_fixture(name: str, workspace: Path) -> Path:
    """Build the test-only package test/fixtures/<name> into `workspace`; return its install prefix.

    Once per test run, like colcon_build: every call returns the first build's prefix.
    """
    del workspace

    def build(workspace: Path) -> Path:
        src = workspace / "src"
        src.mkdir(parents=True, exist_ok=True)
        if not (src / name).exists():
            (src / name).symlink_to(FIXTURES / name)
        return _colcon_build(workspace, [name]) / name

    return _once_per_run(f"fixture_{name}", build)


def with_prefix(env: dict[str, str], prefix: Path) -> dict[str, str]:
    """`env` with an installed package's prefix in front on PYTHONPATH, LD_LIBRARY_PATH and
    AMENT_PREFIX_PATH, as its local_setup.sh puts it (for a process started with `env`)."""
    out = dict(env)
    sites = [str(p) for p in sorted((prefix / "lib").glob("python3*/site-packages"))]
    for key, paths in (
        ("PYTHONPATH", sites),
        ("LD_LIBRARY_PATH", [str(prefix / "lib")]),
        ("AMENT_PREFIX_PATH", [str(prefix)]),
    ):
        out[key] = os.pathsep.join(paths + [p for p in out.get(key, "").split(os.pathsep) if p])
    return out


def load_prefix(prefix: Path) -> None:
    """Make an installed interface package importable in this running process.

    The loader reads LD_LIBRARY_PATH once, at process start, and the generated libraries carry no
    RPATH: each of the prefix's libraries is loaded by its path first (ctypes, RTLD_GLOBAL, retried
    until their order among themselves works out), so the Python extensions' references to them
    resolve; then its site-packages go on sys.path. This process's environment is left alone (the
    nodes other tests start from it must not see the package).
    """
    import ctypes

    pending = sorted((prefix / "lib").glob("*.so"))
    while pending:
        failed = []
        for library in pending:
            try:
                ctypes.CDLL(str(library), mode=ctypes.RTLD_GLOBAL)
            except OSError:
                failed.append(library)
        if len(failed) == len(pending):
            raise ImportError(f"cannot load {', '.join(map(str, failed))}")
        pending = failed
    for site in sorted((prefix / "lib").glob("python3*/site-packages")):
        if str(site) not in sys.path:
            sys.path.insert(0, str(site))
