"""Shared fixtures: robot sets, small datasets written as real MCAP bags."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

from corr_transfer.kernels import pin_cpu_kernels

# Before numpy and torch load, as the console scripts do (corr_transfer.entry_points); the nodes and
# commands the tests start as subprocesses inherit the variables.
pin_cpu_kernels()
if "PYTEST_XDIST_WORKER" in os.environ:
    # One worker per core: a worker's torch (and the nodes it starts) then take one thread each, rather
    # than every process a thread per core, which oversubscribes the cores and slows them all.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

from corr_transfer.data import synthetic  # noqa: E402  (after the pinning, on purpose)
from corr_transfer.data.dataset import write_demonstration  # noqa: E402

from ros_helpers import free_domain_base  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
# The team's shared folder sits beside the repository (and beside CI's clone).
SHARED_EXTERNAL = REPO.parent / "shared" / "external" / "acnmp_experiment4"

os.environ.setdefault("MPLBACKEND", "Agg")
# A folder the whole run shares (every pytest-xdist worker): what is built once per run lives there.
RUN_FOLDER = "CORR_TRANSFER_TEST_RUN"


def pytest_configure(config: pytest.Config) -> None:
    """In the controlling process, before any worker starts (workers inherit its environment): the run's
    first ROS domain (ros_helpers.pick_domain_id) and its shared folder."""
    if hasattr(config, "workerinput"):
        return
    if "CORR_TRANSFER_TEST_DOMAIN" not in os.environ:
        workers = config.getvalue("numprocesses") if config.pluginmanager.hasplugin("xdist") else None
        os.environ["CORR_TRANSFER_TEST_DOMAIN"] = str(free_domain_base(int(workers or 1)))
    if RUN_FOLDER not in os.environ:
        config._corr_transfer_run_folder = os.environ[RUN_FOLDER] = tempfile.mkdtemp(prefix="corr_transfer_test_")


# Test files that must share one process, run in this order: the first builds and imports a control_msgs
# with JointTrajectoryControllerState; the second's FollowJointTrajectory build must come after (a process
# imports one control_msgs).
ONE_PROCESS = ("test/nodes/test_bridge_jtc_control_msgs.py", "test/nodes/test_nodes_follow_joint_trajectory.py")


# Files that take minutes, started first (run.sh keeps this order: --no-loadscope-reorder), so that no
# worker begins one of them when the others have run out of work. The rest keep their order.
SLOW_FIRST = (
    "test/demo/test_demo.py",
    "test/nodes/test_nodes_loop.py",
    "test/model/test_search.py",
    "test/cli/test_cli.py",
    "test/nodes/test_reliability_transfer.py",
    "test/nodes/test_nodes_typed.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {path: i for i, path in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(SLOW_FIRST)))  # stable


def pytest_xdist_make_scheduler(config: pytest.Config, log):  # noqa: ANN201 (xdist's scheduler type)
    """`--dist loadfile` with ONE_PROCESS's files one unit of work: each worker takes whole files (their
    module fixtures, node processes and trained models, are made once), the two above together."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class FilesTogether(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            scope = super()._split_scope(nodeid)
            return ONE_PROCESS[0] if scope in ONE_PROCESS else scope

    return FilesTogether(config, log)


def pytest_unconfigure(config: pytest.Config) -> None:
    folder = getattr(config, "_corr_transfer_run_folder", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)
        del os.environ[RUN_FOLDER]


# transfer_node fixtures (client, node, io, models), shared by the transfer test modules.
pytest_plugins = ["transfer_fixtures"]


@pytest.fixture(scope="session")
def synthetic_robots():
    return synthetic.robot_set()


@pytest.fixture(scope="session")
def synthetic_demos():
    return [synthetic.demonstrate(t, start_time=100.0 + 20 * i) for i, t in enumerate(synthetic.tasks(8, seed=1))]


@pytest.fixture(scope="session")
def synthetic_bags(tmp_path_factory, synthetic_demos, synthetic_robots) -> Path:
    """A dataset folder: paired bags, plus two tasks recorded robot by robot with shuffled joints."""
    folder = tmp_path_factory.mktemp("dataset")
    for i, demo in enumerate(synthetic_demos):
        if i < 6:
            write_demonstration(folder / f"demo_{i:02d}", demo, synthetic_robots)
        else:
            for name in synthetic_robots.names:
                order = list(reversed(synthetic_robots[name].joints)) or None
                write_demonstration(
                    folder / f"demo_{i:02d}_{name}",
                    demo,
                    synthetic_robots,
                    names=[name],
                    joint_orders={name: order} if order else None,
                )
    return folder


@pytest.fixture(scope="session")
def robots_yaml(tmp_path_factory, synthetic_robots) -> Path:
    import yaml

    path = tmp_path_factory.mktemp("robots") / "robots.yaml"
    path.write_text(yaml.safe_dump(synthetic_robots.to_dict(), sort_keys=False))
    return path


@pytest.fixture(scope="session")
def external_folder() -> Path:
    if not SHARED_EXTERNAL.is_dir():
        pytest.fail(f"the shared external dataset is missing: {SHARED_EXTERNAL}")
    return SHARED_EXTERNAL


@pytest.fixture(scope="session")
def limited_model(tmp_path_factory) -> Path:
    """A tiny synthetic model whose robot set bounds arm3's j1 to +-0.05 rad (the network ignores limits)."""
    from corr_transfer.model.checkpoint import save_model
    from corr_transfer.model.training import TrainConfig, train
    from corr_transfer.robots import robot_set_from_dict

    spec = synthetic.robot_set().to_dict()
    for robot in spec["robots"]:
        if robot["name"] == "arm3":
            robot["joint_limits"] = {"j1": [-0.05, 0.05]}
    robots = robot_set_from_dict(spec, "limited")
    demos = [synthetic.demonstrate(t, start_time=10.0 * i) for i, t in enumerate(synthetic.tasks(6, seed=0))]
    config = TrainConfig(
        steps=60,
        eval_every=20,
        batch_size=8,
        targets_per_sample=4,
        encoder_layers=(32, 64, 64),
        decoder_layers=(64, 64),
    )
    model = train(demos, robots, config, progress=False).model
    return save_model(model, tmp_path_factory.mktemp("limited") / "limited.safetensors")


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    """Five paired synthetic bags and their robot-set YAML: (folder, robots file), for trainer_node tests."""
    import yaml

    folder = tmp_path_factory.mktemp("data")
    robots = synthetic.robot_set()
    for i, task in enumerate(synthetic.tasks(5, seed=3)):
        write_demonstration(folder / f"demo_{i}", synthetic.demonstrate(task, 10.0 * i), robots)
    robots_file = folder.parent / "robots.yaml"
    robots_file.write_text(yaml.safe_dump(robots.to_dict(), sort_keys=False))
    return folder, robots_file
