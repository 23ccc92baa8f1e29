"""The typed interfaces (corr_transfer_interfaces): the trainer's Train action over real DDS, with the
node started from its installed executable; the conversions of nodes/interfaces.py; and the node
starting without the package.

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

from corr_transfer.nodes import interfaces

from ros_helpers import REPO, NodeProcess, RosClient, node_env, pick_domain_id, train_synthetic_model, write_params

NODE = "trainer_node"
ACTION = f"/{NODE}/train_model"
TINY_YAML = "encoder_layers: [32, 64, 64]\ndecoder_layers: [64, 64]\nbatch_size: 8\n"
TINY = ["steps=40", "eval_every=10"]


@pytest.fixture(scope="module")
def iface():
    found = interfaces.typed()
    if found is None:
        pytest.fail(f"corr_transfer_interfaces is not usable ({interfaces.unavailable_reason()}): run the tests "
                    f"with `bash run.sh test`, which builds it into .colcon/ (log: .colcon/build.log) and sets "
                    f"LD_LIBRARY_PATH and PYTHONPATH", pytrace=False)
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
    proc = NodeProcess([installed(NODE), "--ros-args", "--params-file", str(params)], folder / "node.log",
                       cwd=folder)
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
        return self.iface.action.Train.Goal(dataset=str(dataset), robots=str(robots), output=str(output),
                                            recipe=recipe, config_yaml=config_yaml, settings=list(settings))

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
    handle = train_client.send(train_client.goal(*dataset, output, settings=["steps=200000", "eval_every=10"]),
                               feedback)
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


def test_node_starts_without_the_interfaces(tmp_path):
    """A bare pip install has no corr_transfer_interfaces: the node starts, says so once, and serves ~/train."""
    built = REPO / ".colcon"
    env = node_env()
    for key in ("PYTHONPATH", "LD_LIBRARY_PATH", "AMENT_PREFIX_PATH"):
        env[key] = os.pathsep.join(p for p in env.get(key, "").split(os.pathsep)
                                   if p and not Path(p).resolve().is_relative_to(built.resolve())
                                   and "corr_transfer_interfaces" not in p)
    proc = NodeProcess([installed(NODE), "--ros-args", "-r", "__node:=trainer_bare"], tmp_path / "node.log",
                       env=env, cwd=tmp_path)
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
def model(tmp_path_factory):
    from corr_transfer.model.checkpoint import load_model

    return load_model(train_synthetic_model(tmp_path_factory.mktemp("typed_model") / "m.safetensors"))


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
    two = [interfaces.observations_message(iface, arm2, [1.0, 2.0], np.zeros((2, arm2.state_size)),
                                           phases=[0.1, 0.5], weight=3.0),
           interfaces.observations_message(iface, base, [1.0, 2.0], np.zeros((2, 3)), weight=1.0)]
    condition = interfaces.condition_input(model, request(*two))
    assert condition.targets == ["arm3"] and condition.weights == {"arm2": 3.0, "base": 1.0}
    np.testing.assert_allclose(condition.observations["arm2"][0], [0.1, 0.5])
    generated = interfaces.generate(model, condition, 10)
    assert generated["arm3"].mean.shape == (10, model.robots["arm3"].state_size)


def test_transfer_status_from_the_json_record(iface):
    record = {"model": "/m.safetensors", "source": "arm2", "online": True, "held": 12, "received": 40,
              "skipped": 3, "source_publishers": 1, "decimations": 0, "conditionings": 5,
              "lag_s": {"p50": 0.001, "p99": 0.004, "max": 0.005, "n": 40}, "condition_ms": None, "error": "",
              "queue_depth": 50, "buffer_capacity": 20000, "last_condition_ms": 2.5}
    msg = interfaces.transfer_status(iface, record, 12.5, state="active")
    assert msg.model_loaded and msg.state == "active" and msg.held == 12 and msg.queue_depth == 50
    assert msg.lag_s.n == 40 and msg.lag_s.p99 == 0.004
    assert msg.condition_ms.n == 0 and math.isnan(msg.condition_ms.p50)
    assert msg.header.stamp.sec == 12 and msg.header.stamp.nanosec == 500_000_000
    assert not interfaces.transfer_status(iface, {"model": "", "error": "no model"}, 0.0).model_loaded
    samples = interfaces.percentiles(iface, [1.0, 2.0, 3.0])
    assert samples.n == 3 and samples.max == 3.0 and samples.p50 == 2.0
