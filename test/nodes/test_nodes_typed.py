"""The typed interfaces (corr_transfer_interfaces) over real DDS, with the nodes started from their
installed executables: the trainer's Train action, transfer_node's ~/condition_observations service
(Condition.srv) and ~/status_typed (TransferStatus); the conversions of nodes/interfaces.py; and both
nodes starting without the package.

corr_transfer_interfaces is built by `bash run.sh` (colcon, into .colcon/), which also sets
LD_LIBRARY_PATH and PYTHONPATH for it: run the suite through run.sh.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from corr_transfer.nodes import interfaces

from ros_helpers import (
    REPO,
    NodeProcess,
    RosClient,
    joint_state,
    node_env,
    pick_domain_id,
    train_synthetic_model,
    write_params,
)

NODE = "trainer_node"
ACTION = f"/{NODE}/train_model"
TINY_YAML = "encoder_layers: [32, 64, 64]\ndecoder_layers: [64, 64]\nbatch_size: 8\n"
TINY = ["steps=40", "eval_every=10"]


@pytest.fixture(scope="module")
def iface():
    found = interfaces.typed()
    if found is None:
        pytest.fail(
            f"corr_transfer_interfaces is not usable ({interfaces.unavailable_reason()}): run the tests "
            f"with `bash run.sh test`, which builds it into .colcon/ (log: .colcon/build.log) and sets "
            f"LD_LIBRARY_PATH and PYTHONPATH",
            pytrace=False,
        )
    return found


def installed(executable: str) -> str:
    """The console script `pip install` put beside this Python (what a user runs)."""
    path = shutil.which(executable, path=os.path.dirname(sys.executable))
    assert path, f"{executable} is not installed beside {sys.executable}"
    return path


@pytest.fixture(scope="module")
def client(iface):
    pick_domain_id()
    c = RosClient("typed_test_client")
    yield c
    c.close()


@pytest.fixture(scope="module")
def trainer(iface, client, tmp_path_factory):
    folder = tmp_path_factory.mktemp("typed_trainer")
    params = write_params(folder / "params.yaml", NODE, {"threads": 1})
    proc = NodeProcess([installed(NODE), "--ros-args", "--params-file", str(params)], folder / "node.log", cwd=folder)
    assert proc.wait_for_log("ready"), proc.log()
    assert "action ~/train_model" in proc.log(), proc.log()
    yield proc
    assert proc.stop(signal.SIGTERM) == 0, proc.log()


class TrainClient:
    """A Train action client on the test's RosClient node (spun by its thread)."""

    def __init__(self, iface, client: RosClient) -> None:
        from rclpy.action import ActionClient

        self.iface = iface
        self.action = ActionClient(client.node, iface.action.Train, ACTION)
        assert self.action.wait_for_server(timeout_sec=30.0), f"no action server {ACTION}"
        # Fast DDS may drop the first reply while the server's reply writer has not yet matched this
        # client (ros2/rmw_fastrtps#392); a goal cannot be resent safely, so give matching a moment.
        time.sleep(1.0)

    @staticmethod
    def wait(future, timeout: float = 120.0):
        deadline = time.monotonic() + timeout
        while not future.done():
            assert time.monotonic() < deadline, "no answer from the action server in time"
            time.sleep(0.02)
        return future.result()

    def goal(self, dataset, robots, output, recipe="defaults", config_yaml=TINY_YAML, settings=TINY):
        return self.iface.action.Train.Goal(
            dataset=str(dataset),
            robots=str(robots),
            output=str(output),
            recipe=recipe,
            config_yaml=config_yaml,
            settings=list(settings),
        )

    def send(self, goal, feedback: list):
        lock = threading.Lock()

        def on_feedback(message):
            with lock:
                feedback.append(message.feedback)

        return self.wait(self.action.send_goal_async(goal, feedback_callback=on_feedback))


@pytest.fixture(scope="module")
def train_client(iface, client, trainer):
    return TrainClient(iface, client)


def test_goal_gives_feedback_and_the_model(train_client, client, trainer, dataset, tmp_path):
    from action_msgs.msg import GoalStatus

    from corr_transfer.model.checkpoint import load_model

    output = tmp_path / "out" / "model.safetensors"
    # ~/train without robots or dataset parameters refuses at once; calling it first also matches this
    # client's route to it, so that the call during the goal below cannot be slowed past the goal's end.
    r = client.trigger(f"/{NODE}/train")
    assert not r.success and "no robot set" in r.message, r.message
    feedback: list = []
    handle = train_client.send(train_client.goal(*dataset, output), feedback)
    assert handle.accepted
    # While it runs: a second goal is rejected, and so is ~/train.
    second = train_client.send(train_client.goal(*dataset, tmp_path / "other.safetensors"), [])
    assert not second.accepted
    r = client.trigger(f"/{NODE}/train")
    assert not r.success and "already" in r.message, r.message
    answer = train_client.wait(handle.get_result_async())
    result = answer.result
    assert answer.status == GoalStatus.STATUS_SUCCEEDED, result.message
    assert result.success and result.model_path == str(output) and output.is_file()
    assert result.steps_run == 40 and math.isfinite(result.final_loss)
    assert math.isfinite(result.held_out_error) and result.held_out_error >= 0.0  # 1 of 5 demos held out
    assert result.resumed_from_step == -1
    training = [f for f in feedback if f.state == "training"]
    assert {f.state for f in feedback} >= {"reading", "training", "saving"}
    for stage in ("select", "refit"):
        steps = [f.step for f in training if f.stage == stage and math.isfinite(f.loss)]
        assert len(steps) >= 2 and steps == sorted(steps) and steps[-1] == 40, (stage, steps)
    assert all(f.steps == 40 for f in training)
    assert [f.elapsed for f in feedback] == sorted(f.elapsed for f in feedback)
    # The goal's settings reached the model: its config_yaml over the recipe, its KEY=VALUE items over that.
    model = load_model(output)
    assert model.hyperparameters["eval_every"] == 10 and model.hyperparameters["batch_size"] == 8
    assert list(model.hyperparameters["decoder_layers"]) == [64, 64]
    assert [p.name for p in output.parent.iterdir()] == ["model.safetensors"]  # no temporary, no checkpoint


def test_cancel_mid_training_writes_no_model(train_client, client, trainer, dataset, tmp_path):
    from action_msgs.msg import GoalStatus

    output = tmp_path / "cancelled.safetensors"
    feedback: list = []
    handle = train_client.send(
        train_client.goal(*dataset, output, settings=["steps=200000", "eval_every=10"]), feedback
    )
    assert handle.accepted
    deadline = time.monotonic() + 120.0
    while not any(f.state == "training" and math.isfinite(f.loss) for f in list(feedback)):
        assert time.monotonic() < deadline, "no training feedback"
        time.sleep(0.05)
    cancel = train_client.wait(handle.cancel_goal_async())
    assert len(cancel.goals_canceling) == 1
    answer = train_client.wait(handle.get_result_async())
    assert answer.status == GoalStatus.STATUS_CANCELED, answer.result.message
    result = answer.result
    assert not result.success and result.model_path == "" and "no model written" in result.message
    assert 0 < result.steps_run < 200000
    assert not output.exists() and not list(tmp_path.iterdir())  # no model, no temporary, no checkpoint
    r = client.trigger(f"/{NODE}/cancel")
    assert not r.success and "no training" in r.message
    assert trainer.alive()


def test_goal_with_bad_settings_is_aborted_with_the_reason(train_client, trainer, dataset, tmp_path):
    from action_msgs.msg import GoalStatus

    handle = train_client.send(train_client.goal(*dataset, tmp_path / "m.safetensors", settings=["nonsense=1"]), [])
    assert handle.accepted  # a rejection could not say why
    answer = train_client.wait(handle.get_result_async())
    assert answer.status == GoalStatus.STATUS_ABORTED
    assert not answer.result.success and "unknown setting 'nonsense'" in answer.result.message
    missing = train_client.send(train_client.goal(tmp_path / "none", dataset[1], tmp_path / "m.safetensors"), [])
    answer = train_client.wait(missing.get_result_async())
    assert answer.status == GoalStatus.STATUS_ABORTED and "not found" in answer.result.message
    assert not (tmp_path / "m.safetensors").exists()


@pytest.fixture(scope="module")
def extension(tmp_path_factory):
    """(a base + arm2 model file, bags pairing arm2 with arm3, their robot-set file)."""
    import yaml

    from corr_transfer.data import synthetic
    from corr_transfer.data.dataset import write_demonstration
    from corr_transfer.model.checkpoint import save_model
    from corr_transfer.model.config import TrainConfig
    from corr_transfer.model.training import train
    from corr_transfer.robots import robot_set_from_dict

    def subset(names):
        data = synthetic.robot_set().to_dict()
        data["robots"] = [r for r in data["robots"] if r["name"] in names]
        return robot_set_from_dict(data)

    folder = tmp_path_factory.mktemp("extend")
    demos = [synthetic.demonstrate(t, 10.0 * i) for i, t in enumerate(synthetic.tasks(5, seed=11))]
    old = subset(["base", "arm2"])
    config = TrainConfig(steps=30, eval_every=10, encoder_layers=(32, 16), decoder_layers=(32, 32), batch_size=8)
    save_model(train(demos, old, config, progress=False).model, folder / "old.safetensors")
    paired = subset(["arm2", "arm3"])
    for i, demo in enumerate(demos):
        write_demonstration(folder / "bags" / f"demo_{i}", demo, paired)
    (folder / "paired.yaml").write_text(yaml.safe_dump(paired.to_dict(), sort_keys=False))
    return folder / "old.safetensors", folder / "bags", folder / "paired.yaml"


def test_goal_extends_a_model_with_a_robot_keeping_its_weights(train_client, trainer, extension, tmp_path):
    from action_msgs.msg import GoalStatus

    from corr_transfer.model.checkpoint import load_model

    old_file, bags, paired = extension
    output = tmp_path / "extended.safetensors"
    goal = train_client.goal(bags, paired, output, config_yaml="", settings=["steps=30", "eval_every=10"])
    goal.extend, goal.new_robot = str(old_file), "arm3"
    feedback: list = []
    answer = train_client.wait(train_client.send(goal, feedback).get_result_async())
    assert answer.status == GoalStatus.STATUS_SUCCEEDED, answer.result.message
    assert answer.result.steps_run == 30 and "arm3" in answer.result.message
    assert any(f.state == "training" and f.steps == 30 for f in feedback)
    old, extended = load_model(old_file), load_model(output)
    assert extended.robots.names == ["base", "arm2", "arm3"]
    new_state = extended.network.state_dict()
    for name, value in old.network.state_dict().items():
        assert torch.equal(new_state[name], value), name  # every existing weight kept bit for bit
    assert extended.info["lineage"][-1]["added"] == "arm3"
    # A goal naming a model to extend but no robot to add is aborted with the reason, and writes nothing.
    bad = train_client.goal(bags, paired, tmp_path / "bad.safetensors")
    bad.extend = str(old_file)
    answer = train_client.wait(train_client.send(bad, []).get_result_async())
    assert answer.status == GoalStatus.STATUS_ABORTED and "new_robot" in answer.result.message
    assert not (tmp_path / "bad.safetensors").exists()


def bare_env() -> dict[str, str]:
    """The nodes' environment without corr_transfer_interfaces, as after a bare pip install."""
    built = REPO / ".colcon"
    env = node_env()
    for key in ("PYTHONPATH", "LD_LIBRARY_PATH", "AMENT_PREFIX_PATH"):
        env[key] = os.pathsep.join(
            p
            for p in env.get(key, "").split(os.pathsep)
            if p and not Path(p).resolve().is_relative_to(built.resolve()) and "corr_transfer_interfaces" not in p
        )
    return env


def test_node_starts_without_the_interfaces(tmp_path):
    """A bare pip install has no corr_transfer_interfaces: the node starts, says so once, and serves ~/train."""
    env = bare_env()
    proc = NodeProcess(
        [installed(NODE), "--ros-args", "-r", "__node:=trainer_bare"], tmp_path / "node.log", env=env, cwd=tmp_path
    )
    try:
        assert proc.wait_for_log("ready"), proc.log()
        log = proc.log()
        assert log.count("typed interfaces unavailable") == 1, log
        assert "action ~/train_model" not in log
        pick_domain_id()
        c = RosClient("bare_test_client")
        try:
            r = c.trigger("/trainer_bare/cancel")
            assert not r.success and "no training" in r.message
        finally:
            c.close()
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()


# ----------------------------------------------------------------------- conversions, no DDS


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    return train_synthetic_model(tmp_path_factory.mktemp("typed_model") / "m.safetensors")


@pytest.fixture(scope="module")
def model(model_file):
    from corr_transfer.model.checkpoint import load_model

    return load_model(model_file)


def test_condition_request_round_trip(iface, model):
    """Observations as messages -> the model's arrays -> trajectories as messages give what
    CorrespondenceModel.transfer gives for the same observations."""
    from corr_transfer.data import synthetic
    from corr_transfer.data.trajectory import command_to_arrays
    from corr_transfer.nodes.common import ros_types

    demo = synthetic.demonstrate(synthetic.tasks(1, seed=7)[0], start_time=50.0)
    robots = model.robots
    source = robots["arm2"]
    times, states = demo.trajectories["arm2"].stamps, demo.trajectories["arm2"].states
    pick = np.linspace(0, len(times) - 1, 9).round().astype(int)
    request = iface.srv.Condition.Request()
    request.observations = [interfaces.observations_message(iface, source, times[pick], states[pick])]
    request.start = interfaces.time_msg(float(times[0]))
    request.points = 25
    condition = interfaces.condition_input(model, request)
    assert condition.targets == ["base", "arm3"] and condition.weights is None and condition.count == 9
    phases, observed = condition.observations["arm2"]
    expected_phases = model.phase_of("arm2", times[pick] - times[0])
    np.testing.assert_allclose(phases, expected_phases, atol=1e-8)
    np.testing.assert_allclose(observed, states[pick], atol=1e-12)
    generated = interfaces.generate(model, condition, request.points)
    reference = model.transfer("arm2", expected_phases, states[pick], points=25)
    types = ros_types()
    for name in condition.targets:
        np.testing.assert_allclose(generated[name].mean, reference[name].mean, atol=1e-5)
        message = interfaces.target_trajectory(iface, types, robots[name], generated[name], 100.0)
        assert message.kind == robots[name].kind and not message.refused
        command = message.path if robots[name].kind == "mobile" else message.joint_trajectory
        t, values = command_to_arrays(robots[name], command)
        np.testing.assert_allclose(values, generated[name].mean, atol=1e-5)
        std_times, names, std = interfaces.std_arrays(message.std)
        assert names == list(robots[name].dimensions) and std.shape == generated[name].std.shape
        np.testing.assert_allclose(std, generated[name].std, atol=1e-12)
        np.testing.assert_allclose(std_times, generated[name].times, atol=1e-8)


def test_condition_request_errors_say_what_is_wrong(iface, model):
    from corr_transfer.model.correspondence import ConditioningError

    base, arm2 = model.robots["base"], model.robots["arm2"]

    def request(*entries, **fields):
        r = iface.srv.Condition.Request(**fields)
        r.observations = list(entries)
        return r

    with pytest.raises(ConditioningError, match="no observations"):
        interfaces.condition_input(model, request())
    wrong = iface.msg.RobotObservations(robot="nobody")
    with pytest.raises(ConditioningError, match="unknown robot 'nobody'"):
        interfaces.condition_input(model, request(wrong))
    odometry_for_arm = interfaces.observations_message(iface, base, [1.0], np.zeros((1, 3)))
    odometry_for_arm.robot = "arm2"
    with pytest.raises(ConditioningError, match="fill joint_states, not odometry"):
        interfaces.condition_input(model, request(odometry_for_arm))
    arm = interfaces.observations_message(iface, arm2, [1.0, 2.0], np.zeros((2, arm2.state_size)))
    arm.joint_states[1].name = arm.joint_states[1].name[:-1]
    arm.joint_states[1].position = arm.joint_states[1].position[:-1]
    with pytest.raises(ValueError, match=r"joint_states\[1\].*lacks joint"):
        interfaces.condition_input(model, request(arm))
    early = interfaces.observations_message(iface, arm2, [1.0, 2.0], np.zeros((2, arm2.state_size)))
    with pytest.raises(ConditioningError, match="before phase 0"):
        interfaces.condition_input(model, request(early, start=interfaces.time_msg(1.5)))
    with pytest.raises(ConditioningError, match="unknown target"):
        interfaces.condition_input(model, request(early, targets=["arm9"]))
    # Explicit phases and two weighted sources: a blend.
    two = [
        interfaces.observations_message(
            iface, arm2, [1.0, 2.0], np.zeros((2, arm2.state_size)), phases=[0.1, 0.5], weight=3.0
        ),
        interfaces.observations_message(iface, base, [1.0, 2.0], np.zeros((2, 3)), weight=1.0),
    ]
    condition = interfaces.condition_input(model, request(*two))
    assert condition.targets == ["arm3"] and condition.weights == {"arm2": 3.0, "base": 1.0}
    np.testing.assert_allclose(condition.observations["arm2"][0], [0.1, 0.5])
    generated = interfaces.generate(model, condition, 10)
    assert generated["arm3"].mean.shape == (10, model.robots["arm3"].state_size)


def test_transfer_status_from_the_json_record(iface):
    record = {
        "model": "/m.safetensors",
        "source": "arm2",
        "online": True,
        "held": 12,
        "received": 40,
        "skipped": 3,
        "source_publishers": 1,
        "decimations": 0,
        "conditionings": 5,
        "lag_s": {"p50": 0.001, "p99": 0.004, "max": 0.005, "n": 40},
        "condition_ms": None,
        "error": "",
        "queue_depth": 50,
        "buffer_capacity": 20000,
        "last_condition_ms": 2.5,
    }
    msg = interfaces.transfer_status(iface, record, 12.5, state="active")
    assert msg.model_loaded and msg.state == "active" and msg.held == 12 and msg.queue_depth == 50
    assert msg.lag_s.n == 40 and msg.lag_s.p99 == 0.004
    assert msg.condition_ms.n == 0 and math.isnan(msg.condition_ms.p50)
    assert msg.header.stamp.sec == 12 and msg.header.stamp.nanosec == 500_000_000
    assert not interfaces.transfer_status(iface, {"model": "", "error": "no model"}, 0.0).model_loaded
    samples = interfaces.percentiles(iface, [1.0, 2.0, 3.0])
    assert samples.n == 3 and samples.max == 3.0 and samples.p50 == 2.0


# ----------------------------------------------------------------------- transfer_node, typed


TRANSFER = "typed_transfer"  # transfer_node under another name (the usual remapping)
SERVICE = f"/{TRANSFER}/condition_observations"


@pytest.fixture(scope="module")
def transfer(iface, client, model_file, tmp_path_factory):
    """transfer_node from its installed executable, on the module's model, source arm2."""
    folder = tmp_path_factory.mktemp("typed_transfer")
    params = write_params(
        folder / "params.yaml",
        TRANSFER,
        {
            "model": str(model_file),
            "source": "arm2",
            "points": 50,
            "max_conditioning": 1000,
            "status_rate": 5.0,
            "threads": 1,
            # This module checks the typed interface against the model: a target whose state is unknown
            # starts at the prediction (said in its note) instead of being refused, as the default does
            # (test_publish_true_sends_what_condition_sends_from_the_current_state sets it back).
            "require_current_state": False,
        },
    )
    proc = NodeProcess(
        [installed("transfer_node"), "--ros-args", "--params-file", str(params), "-r", f"__node:={TRANSFER}"],
        folder / "node.log",
        cwd=folder,
    )
    try:
        assert proc.wait_for_log("ready"), proc.log()
        assert "~/condition_observations" in proc.log(), proc.log()
        yield proc
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()


@pytest.fixture(scope="module")
def outputs(iface, client, transfer):
    """The test client's subscriptions to the node's outputs and statuses."""
    from nav_msgs.msg import Path as PathMsg
    from std_msgs.msg import Float64MultiArray, String
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.nodes.common import RELIABLE

    for topic, kind in (
        ("/arm3/joint_trajectory", JointTrajectory),
        ("/base/plan", PathMsg),
        (f"/{TRANSFER}/arm3/std", Float64MultiArray),
    ):
        client.subscribe(topic, kind)
    # The statuses are reliable and volatile: a transient-local subscription would not match them.
    client.subscribe(f"/{TRANSFER}/status", String, RELIABLE)
    client.subscribe(f"/{TRANSFER}/status_typed", iface.msg.TransferStatus, RELIABLE)
    client.wait_for(f"/{TRANSFER}/status_typed")
    return client


def task_demo(index: int = 5):
    from corr_transfer.data import synthetic

    return synthetic.demonstrate(synthetic.tasks(10, seed=42)[index], start_time=200.0 + 20 * index)


def source_request(iface, model, demo, robot: str = "arm2", count: int = 15, **fields):
    """A Condition request with `count` of the demonstration's observations of `robot`, spread over it;
    also (phases, states) as CorrespondenceModel.transfer takes them."""
    traj = demo.trajectories[robot]
    pick = np.linspace(0, len(traj.stamps) - 1, count).round().astype(int)
    stamps, states = traj.stamps[pick], traj.states[pick]
    request = iface.srv.Condition.Request(**fields)
    request.observations = [interfaces.observations_message(iface, model.robots[robot], stamps, states)]
    request.start = interfaces.time_msg(float(traj.stamps[0]))
    return request, model.phase_of(robot, stamps - traj.stamps[0]), states


def condition(client, iface, request):
    return client.call(iface.srv.Condition, SERVICE, request, timeout=60.0)


def command_of(message, robot):
    return message.path if robot.kind == "mobile" else message.joint_trajectory


def assert_matches(model, message, expected, start: float, atol: float = 1e-5) -> None:
    """A TargetTrajectory holds the model's trajectory (mean, times, std) started at `start`."""
    from corr_transfer.data.states import stamp_seconds
    from corr_transfer.data.trajectory import command_to_arrays

    robot = model.robots[message.robot]
    assert not message.refused and message.kind == robot.kind, message.note
    command = command_of(message, robot)
    times, values = command_to_arrays(robot, command)
    # The trajectory as sent: its first point lead_time (0.1 s) after the start, the prediction's points
    # after it (one within half a spacing of the first given way to it), all on the prediction.
    first = 0.1 if robot.kind != "mobile" else 0.0  # a Path's times count from its first pose
    assert times[0] == pytest.approx(first, abs=1e-6) and times[-1] + 0.1 - first == pytest.approx(expected.times[-1])
    later = expected.times[expected.times > 0.1 + 0.5 * np.diff(expected.times).mean() + 1e-9]
    np.testing.assert_allclose(times[1:] + 0.1 - first, later, atol=1e-6)
    want = at(expected, times + 0.1 - first)
    if robot.kind == "mobile":
        np.testing.assert_allclose(values[:, :2], want[:, :2], atol=atol)
        yaw_error = (values[:, 2] - want[:, 2] + math.pi) % (2 * math.pi) - math.pi
        np.testing.assert_allclose(yaw_error, 0.0, atol=atol)
        assert stamp_seconds(command.poses[0].header.stamp) == pytest.approx(start + 0.1, abs=1e-6)
    else:
        assert list(command.joint_names) == list(robot.joints)
        np.testing.assert_allclose(values, want, atol=atol)
        assert stamp_seconds(command.header.stamp) == pytest.approx(start, abs=1e-6)
    std_times, names, std = interfaces.std_arrays(message.std)
    assert message.std.robot == robot.name and names == list(robot.dimensions)
    np.testing.assert_allclose(std, at(expected, times + 0.1 - first, "std"), rtol=1e-4, atol=1e-7)
    assert np.all(std > 0)


def at(trajectory, times, field="mean"):
    """A generated trajectory's mean (or std) at `times` (s from its start), interpolated as the node does."""
    values = getattr(trajectory, field)
    return np.column_stack([np.interp(times, trajectory.times, values[:, d]) for d in range(values.shape[1])])


def test_condition_observations_give_what_the_model_gives(iface, outputs, transfer, model):
    """One source's observations in the call: every other robot's trajectory and std, as
    CorrespondenceModel.transfer gives them for the same observations; nothing published."""
    client = outputs
    request, phases, states = source_request(
        iface, model, task_demo(), points=40, trajectory_start=interfaces.time_msg(1000.5)
    )
    response = condition(client, iface, request)
    assert response.success, response.message + transfer.log()
    expected = model.transfer("arm2", phases, states, points=40)
    assert [t.robot for t in response.trajectories] == ["base", "arm3"]  # the model's order, source left out
    for message in response.trajectories:
        assert_matches(model, message, expected[message.robot], 1000.5)
        # The same checks as ~/condition: no current state of the target here, so it starts as generated.
        assert "no current state" in message.note, message.note
    assert "15 of 15 observation(s) of 'arm2'" in response.message and "not published" in response.message
    # points 0: the node's `points` (50); the node's own held observations are neither used nor needed.
    request.points = 0
    response = condition(client, iface, request)
    assert response.success and len(response.trajectories[1].joint_trajectory.points) == 49  # 50, one given way
    # decode_knots: the decoders at that many phases, a spline to the rest, as the model does it offline.
    assert client.set_parameters(TRANSFER, decode_knots=8)[0].successful
    try:
        request.points = 40
        response = condition(client, iface, request)
        assert response.success, response.message
        splined = model.transfer("arm2", phases, states, points=40, knots=8)
        for message in response.trajectories:
            assert_matches(model, message, splined[message.robot], 1000.5)
        assert not np.allclose(splined["arm3"].mean, expected["arm3"].mean, rtol=0, atol=1e-9)
    finally:
        assert client.set_parameters(TRANSFER, decode_knots=0)[0].successful
    time.sleep(0.5)
    for topic in ("/arm3/joint_trajectory", "/base/plan"):  # publish false: nothing sent
        assert not [m for m in client.wait_for(topic, 0) if stamp_of(m) == pytest.approx(1000.5)], topic


def stamp_of(message) -> float:
    """A trajectory's start: its header stamp (a Path's first pose is lead_time, 0.1 s, after it)."""
    from corr_transfer.data.states import stamp_seconds

    return stamp_seconds(message.header.stamp)


def test_several_observed_robots_blend_by_their_weights(iface, outputs, model):
    """Two robots observed in one request: only the third robot is generated, from their latents blended
    by the request's weights or, all 0, by their observation counts (12 and 4 here: 0.75 and 0.25);
    a weight of 0 beside positive ones, or a negative one, is a bad request."""
    client = outputs
    demo = task_demo(6)
    arm2, base = demo.trajectories["arm2"], demo.trajectories["base"]
    start = min(float(arm2.stamps[0]), float(base.stamps[0]))
    counts = {"arm2": 12, "base": 4}
    pick = {n: np.linspace(0, len(demo.trajectories[n].stamps) - 1, k).round().astype(int) for n, k in counts.items()}
    observed = {
        n: (model.phase_of(n, demo.trajectories[n].stamps[pick[n]] - start), demo.trajectories[n].states[pick[n]])
        for n in ("arm2", "base")
    }
    grid = np.linspace(0.0, 1.0, 30)
    results = {}

    def request_with(weights):
        request = iface.srv.Condition.Request(points=30, start=interfaces.time_msg(start))
        request.observations = [
            interfaces.observations_message(
                iface,
                model.robots[n],
                demo.trajectories[n].stamps[pick[n]],
                demo.trajectories[n].states[pick[n]],
                weight=weights[n],
            )
            for n in ("arm2", "base")
        ]
        return request

    for weights in ({"arm2": 1.0, "base": 3.0}, {"arm2": 0.0, "base": 0.0}):
        response = condition(client, iface, request_with(weights))
        assert response.success, response.message
        assert [t.robot for t in response.trajectories] == ["arm3"]
        given = any(weights.values())
        blend = weights if given else {n: float(k) for n, k in counts.items()}  # all zero: by observation counts
        mean, std = model.predict(observed, grid, weights=blend, robots=["arm3"])["arm3"]
        from corr_transfer.data.trajectory import command_to_arrays

        times, values = command_to_arrays(model.robots["arm3"], response.trajectories[0].joint_trajectory)
        on_grid = grid * model.durations["arm3"]  # the prediction at the points sent (from 0.1 s: lead_time)
        mean = np.column_stack([np.interp(times, on_grid, mean[:, d]) for d in range(3)])
        std = np.column_stack([np.interp(times, on_grid, std[:, d]) for d in range(3)])
        np.testing.assert_allclose(values, mean, atol=1e-5)
        np.testing.assert_allclose(interfaces.std_arrays(response.trajectories[0].std)[2], std, rtol=1e-4, atol=1e-7)
        says = "by weights: arm2 0.25, base 0.75" if given else "by observation counts: arm2 0.75, base 0.25"
        assert f"(latents blended {says})" in response.message, response.message
        results[given] = values
    assert not np.allclose(results[True], results[False], atol=1e-4)  # the weights matter
    for weights, reason in (
        ({"arm2": 1.0, "base": 0.0}, "robot 'base': weight 0 beside positive ones"),
        ({"arm2": 1.0, "base": -1.0}, "robot 'base': weight -1.0 is not a non-negative number"),
    ):
        response = condition(client, iface, request_with(weights))
        assert not response.success and not response.trajectories, response.message
        assert response.message.startswith("bad request: ") and reason in response.message, response.message


def test_bad_requests_say_why_and_change_nothing(iface, outputs, transfer, model):
    from nav_msgs.msg import Odometry

    client = outputs
    demo = task_demo(7)
    good, _, _ = source_request(iface, model, demo, publish=True)
    arm2 = good.observations[0]
    marker = interfaces.time_msg(4242.0)  # every bad request's trajectory start: none may be published

    def bad(**changes):
        request, _, _ = source_request(iface, model, demo, publish=True, trajectory_start=marker)
        for key, value in changes.items():
            setattr(request, key, value)
        return request

    def with_sample(edit):
        entry = interfaces.observations_message(
            iface,
            model.robots["arm2"],
            [s.header.stamp.sec + s.header.stamp.nanosec * 1e-9 for s in arm2.joint_states],
            np.array([list(s.position) for s in arm2.joint_states]),
        )
        edit(entry.joint_states[3])
        return [entry]

    def base_with(orientation):
        entry = interfaces.observations_message(
            iface, model.robots["base"], demo.trajectories["base"].stamps[:5], demo.trajectories["base"].states[:5]
        )
        o = entry.odometry[2].pose.pose.orientation
        o.x, o.y, o.z, o.w = orientation
        return [entry]

    def rename(msg):
        msg.name = ["shoulder", "wrist"]

    def nan(msg):
        msg.position = [float("nan"), 0.1]

    cases = [
        (bad(observations=[]), "no observations in the request"),
        (
            bad(observations=[iface.msg.RobotObservations(robot="drone", joint_states=list(arm2.joint_states))]),
            "unknown robot 'drone'",
        ),
        (bad(observations=with_sample(rename)), "joint_states[3]: JointState lacks joint(s) ['elbow']"),
        (bad(observations=with_sample(nan)), "joint_states[3]: non-finite state"),
        (bad(observations=base_with((0.0, 0.0, 0.0, 0.0))), "zero orientation quaternion"),
        (bad(observations=base_with((0.0, 0.0, float("inf"), 1.0))), "non-finite orientation quaternion"),
        (bad(observations=base_with((0.0, 0.0, 0.8, 1.2))), "has norm"),
        (
            bad(
                observations=[
                    iface.msg.RobotObservations(
                        robot="base", odometry=[Odometry()], joint_states=list(arm2.joint_states)
                    )
                ]
            ),
            "fill odometry, not joint_states",
        ),
        (bad(points=1), "points must be 0"),
        (bad(targets=["arm9"]), "unknown target robot(s) arm9"),
        (bad(targets=["arm2", "arm3"]), "no outputs for arm2 (it is the node's source 'arm2')"),
    ]
    before = latest_status(client, time.perf_counter())
    for request, reason in cases:
        response = condition(client, iface, request)
        assert not response.success and reason in response.message, (reason, response.message)
        assert response.message.startswith("bad request: ") and not response.trajectories
        assert transfer.alive()
    after = latest_status(client, time.perf_counter())
    assert after.conditionings == before.conditionings and after.error == ""
    time.sleep(0.5)
    for topic in ("/arm3/joint_trajectory", "/base/plan"):
        assert not [m for m in client.wait_for(topic, 0) if stamp_of(m) == pytest.approx(4242.0)], topic
    # Still serving, and a good request is answered.
    good.publish = False
    response = condition(client, iface, good)
    assert response.success and len(response.trajectories) == 2, response.message
    r = client.trigger(f"/{TRANSFER}/condition")  # the Trigger contract is untouched
    assert not r.success and "no observations" in r.message


def latest_status(client, since: float, timeout: float = 10.0):
    """The first TransferStatus received after perf_counter() `since`."""
    topic = f"/{TRANSFER}/status_typed"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with client._lock:
            later = [m for t, m in client.messages.get(topic, []) if t > since]
        if later:
            return later[0]
        time.sleep(0.02)
    raise TimeoutError(f"no {topic} within {timeout} s")


def test_typed_status_beside_the_json_one(iface, outputs, transfer, model, model_file):
    import json

    client = outputs
    request, _, _ = source_request(iface, model, task_demo(8))
    called = time.perf_counter()
    assert condition(client, iface, request).success
    first = latest_status(client, time.perf_counter())
    time.sleep(0.5)  # idle: the figures below stay put between ticks
    typed = client.wait_for(f"/{TRANSFER}/status_typed")[-1]
    record = json.loads(client.wait_for(f"/{TRANSFER}/status")[-1].data)
    assert typed.state == "active" == record["lifecycle"] and typed.model_loaded
    assert typed.model == str(model_file) == record["model"] and typed.source == "arm2" == record["source"]
    assert not typed.online and typed.error == "" == record["error"]
    for key in ("held", "received", "skipped", "decimations", "conditionings", "source_publishers"):
        assert getattr(typed, key) == record[key], key
    assert typed.conditionings >= 1 and typed.buffer_capacity == 20000 and typed.queue_depth == 50
    assert math.isfinite(typed.last_condition_ms) and typed.last_condition_ms > 0
    assert abs(typed.last_condition_stamp.sec - time.time()) < 60.0
    assert abs(typed.header.stamp.sec + typed.header.stamp.nanosec * 1e-9 - time.time()) < 5.0
    assert typed.lag_s.n == 0 and math.isnan(typed.lag_s.p50)  # no observations on the topic
    with client._lock:
        since = [m for t, m in client.messages[f"/{TRANSFER}/status_typed"] if t > called]
    assert sum(m.condition_ms.n for m in since) >= 1 and first is not None


def test_publish_true_sends_what_condition_sends_from_the_current_state(iface, outputs, transfer, model):
    """publish: true takes ~/condition's path: started from the target's current state (approach_time),
    then on the command and std topics; require_current_state refuses a target whose state is unknown."""
    from sensor_msgs.msg import JointState

    from corr_transfer.data.trajectory import command_to_arrays
    from corr_transfer.nodes.common import SENSOR

    client = outputs
    request, phases, states = source_request(iface, model, task_demo(9), points=60, publish=False)
    expected = model.transfer("arm2", phases, states, points=60)["arm3"]
    current = expected.mean[0] + np.array([0.2, -0.1, 0.05])  # away from the generated start
    pub = client.publisher("/arm3/joint_states", JointState, SENSOR)
    client.wait_for_subscribers(pub)
    deadline = time.monotonic() + 20.0
    while True:  # best effort: until the node has taken a current state of arm3
        pub.publish(joint_state(["j1", "j2", "j3"], current, time.time()))
        time.sleep(0.2)
        response = condition(client, iface, request)
        arm3 = response.trajectories[1]
        if "starts where it is" in arm3.note:
            break
        assert time.monotonic() < deadline, arm3.note
    try:
        request.publish = True
        request.trajectory_start = interfaces.time_msg(5000.25)
        response = condition(client, iface, request)
        assert response.success, response.message
        assert "/arm3/joint_trajectory" in response.message and "/base/plan" in response.message
        arm3 = response.trajectories[1]
        times, values = command_to_arrays(model.robots["arm3"], arm3.joint_trajectory)
        np.testing.assert_allclose(values[0], current, atol=1e-9)  # begins where the arm is (0.1 s out)
        joined = times >= 1.1  # lead 0.1 s and approach_time 1 s: from then on, the generated trajectory
        np.testing.assert_allclose(values[joined], at(expected, times[joined]), atol=1e-5)
        published = client.wait_for(
            "/arm3/joint_trajectory", predicate=lambda m: stamp_of(m) == pytest.approx(5000.25)
        )[-1]
        assert [list(p.positions) for p in published.points] == [
            list(p.positions) for p in arm3.joint_trajectory.points
        ]
        plan = client.wait_for("/base/plan", predicate=lambda m: stamp_of(m) == pytest.approx(5000.25))[-1]
        assert len(plan.poses) == len(response.trajectories[0].path.poses) == 59  # 60, one given way
        std = client.wait_for(f"/{TRANSFER}/arm3/std", predicate=lambda m: m.layout.dim[0].size == len(times))[-1]
        np.testing.assert_allclose(np.array(std.data).reshape(len(times), 3), interfaces.std_arrays(arm3.std)[2])
        # require_current_state: the base (no odometry here) is refused with the reason, the arm is not.
        assert all(r.successful for r in client.set_parameters(TRANSFER, require_current_state=True))
        request.publish = False
        response = condition(client, iface, request)
        base, arm3 = response.trajectories
        assert response.success and not arm3.refused
        assert base.refused and "require_current_state" in base.note and not base.path.poses
        assert len(interfaces.std_arrays(base.std)[2]) == 60  # the refused prediction's std, still reported
    finally:
        # The arm's state no longer counts (later tests see no current state), and the default back.
        assert all(
            r.successful for r in client.set_parameters(TRANSFER, require_current_state=False, max_state_age=0.001)
        )
    assert transfer.alive()


def test_sources_blend_what_several_robots_publish(iface, outputs, transfer, model):
    """`sources: arm2,base`: one subscription each, every source on its own time line (its first
    observation is its phase 0); ~/condition blends both (by observation counts, or by `source_weights`)
    and publishes the remaining robot only. Bad sources or weights are refused, changing nothing."""
    import json

    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import JointState

    from corr_transfer.data import synthetic
    from corr_transfer.data.trajectory import command_to_arrays
    from corr_transfer.nodes.common import SENSOR

    from ros_helpers import odometry

    client = outputs
    for values, reason in (
        ({"sources": "arm2,drone"}, "unknown source robot 'drone'"),
        ({"sources": "arm2,arm2"}, "sources: robot 'arm2' given twice"),
        ({"sources": "arm2,base,arm3"}, "none is left to drive"),
        ({"sources": "base,arm3"}, "source 'arm2' is not among sources"),
        ({"sources": "arm2,base", "source_weights": "arm2=0,base=1"}, "the weight of 'arm2' must be a positive"),
        ({"sources": "arm2,base", "source_weights": "arm2=1"}, "source_weights: no weight for 'base'"),
    ):
        result = client.set_parameters_atomically(TRANSFER, **values)
        assert not result.successful and reason in result.reason, (values, result.reason)
    assert latest_status(client, time.perf_counter()).source == "arm2"  # nothing changed
    demo = synthetic.demonstrate(synthetic.tasks(10, seed=42)[3], start_time=time.time() - 10.0)
    counts = {"arm2": 10, "base": 5}
    pick = {n: np.linspace(0, len(demo.trajectories[n].stamps) - 1, k).round().astype(int) for n, k in counts.items()}
    stamps = {n: demo.trajectories[n].stamps[pick[n]] for n in counts}
    states = {n: demo.trajectories[n].states[pick[n]] for n in counts}
    stamps["base"] = stamps["base"] + 0.5  # another time line than the arm's: phase 0 at its own first
    arm2_pub = client.publisher("/arm2/joint_states", JointState, SENSOR)
    base_pub = client.publisher("/base/odom", Odometry, SENSOR)
    try:
        assert client.set_parameters_atomically(TRANSFER, sources="arm2,base").successful
        client.wait_for_subscribers(arm2_pub)
        client.wait_for_subscribers(base_pub)
        time.sleep(0.5)  # best effort: give the node's readers a moment to match
        for _ in range(3):  # best effort may drop one: send all again until every one is held
            assert client.trigger(f"/{TRANSFER}/reset").success
            for i in range(max(counts.values())):
                if i < counts["arm2"]:
                    arm2_pub.publish(joint_state(["shoulder", "elbow"], states["arm2"][i], stamps["arm2"][i]))
                if i < counts["base"]:
                    base_pub.publish(odometry(*states["base"][i], stamps["base"][i]))
                time.sleep(0.02)
            time.sleep(0.5)
            status = latest_status(client, time.perf_counter())
            if status.held == sum(counts.values()):
                break
        assert status.held == sum(counts.values()) and status.source == "arm2,base", status
        assert json.loads(client.wait_for(f"/{TRANSFER}/status")[-1].data)["source"] == "arm2,base"
        observed = {n: (model.phase_of(n, stamps[n] - stamps[n][0]), states[n]) for n in counts}
        grid = np.linspace(0.0, 1.0, 50)
        for weights, says in ((None, "observation counts: arm2 0.667"), ("arm2=1,base=3", "source_weights: arm2 0.25")):
            if weights:
                assert client.set_parameters_atomically(TRANSFER, source_weights=weights).successful
            for topic in ("/arm3/joint_trajectory", "/base/plan"):
                client.clear(topic)
            r = client.trigger(f"/{TRANSFER}/condition")
            assert r.success, r.message
            assert "10 of 10 observation(s) of 'arm2'" in r.message and "5 of 5 observation(s) of 'base'" in r.message
            assert f"latents blended by {says}" in r.message and "/base/plan" not in r.message, r.message
            blend = {"arm2": 1.0, "base": 3.0} if weights else None
            expected = model.predict(observed, grid, weights=blend, robots=["arm3"])["arm3"][0]
            times, values = command_to_arrays(model.robots["arm3"], client.wait_for("/arm3/joint_trajectory")[-1])
            joined = times >= 1.1  # past lead_time and approach_time: exactly the generated trajectory
            on_grid = grid * model.durations["arm3"]
            want = np.column_stack([np.interp(times[joined], on_grid, expected[:, d]) for d in range(3)])
            np.testing.assert_allclose(values[joined], want, atol=1e-5)
        time.sleep(0.3)
        assert not client.wait_for("/base/plan", 0)  # a source is not driven
    finally:
        assert client.set_parameters_atomically(TRANSFER, sources="", source_weights="").successful
        assert client.trigger(f"/{TRANSFER}/reset").success
    assert latest_status(client, time.perf_counter()).source == "arm2"


def test_transfer_node_starts_without_the_interfaces(client, model_file, tmp_path):
    """Without corr_transfer_interfaces, transfer_node says so once and has no typed service or status."""
    name = "transfer_bare"
    proc = NodeProcess(
        [
            installed("transfer_node"),
            "--ros-args",
            "-p",
            f"model:={model_file}",
            "-p",
            "source:=arm2",
            "-r",
            f"__node:={name}",
        ],
        tmp_path / "node.log",
        env=bare_env(),
        cwd=tmp_path,
    )
    try:
        assert proc.wait_for_log("ready"), proc.log()
        log = proc.log()
        assert log.count("typed interfaces unavailable") == 1, log
        assert "~/condition_observations" not in log
        r = client.trigger(f"/{name}/condition")  # the Trigger services work as before
        assert not r.success and "no observations" in r.message
        services = dict(client.node.get_service_names_and_types())
        assert f"/{name}/condition" in services and f"/{name}/condition_observations" not in services
        assert not client.node.get_publishers_info_by_topic(f"/{name}/status_typed")
        assert client.node.get_publishers_info_by_topic(f"/{name}/status")
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()
