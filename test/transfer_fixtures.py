"""transfer_node fixtures shared by its test modules: a tiny model, a node process, source I/O.

Module-scoped: each test module gets its own node process (starting one costs seconds);
tests change its parameters through the standard parameter services and ~/reset first.
"""

from __future__ import annotations

import time

import pytest

from corr_transfer.data import synthetic

from ros_helpers import NodeProcess, RosClient, joint_state, pick_domain_id, train_synthetic_model, write_params

NODE = "transfer_node"
SOURCE = "arm2"


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    return train_synthetic_model(folder / "a.safetensors", seed=0), train_synthetic_model(
        folder / "b.safetensors", seed=1
    )


@pytest.fixture(scope="module")
def client():
    pick_domain_id()
    c = RosClient("transfer_test_client")
    yield c
    c.close()


@pytest.fixture(scope="module")
def node(models, tmp_path_factory, client):
    folder = tmp_path_factory.mktemp("transfer_node")
    params = write_params(
        folder / "params.yaml",
        NODE,
        {"model": str(models[0]), "source": SOURCE, "online": False, "points": 50, "max_conditioning": 1000},
    )
    proc = NodeProcess.module(NODE, folder / "node.log", params_file=params)
    try:
        assert proc.wait_for_log("ready"), proc.log()
        yield proc
    finally:
        proc.stop()


@pytest.fixture(scope="module")
def io(client, node):
    """Subscriptions to every target topic and a publisher on the source's state topic."""
    from nav_msgs.msg import Path
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.nodes.common import SENSOR

    for topic, kind in (
        ("/base/plan", Path),
        (f"/{NODE}/base/std", Float64MultiArray),
        ("/arm3/joint_trajectory", JointTrajectory),
        (f"/{NODE}/arm3/std", Float64MultiArray),
    ):
        client.subscribe(topic, kind)
    pub = client.publisher("/arm2/joint_states", JointState, SENSOR)
    client.wait_for_subscribers(pub)
    time.sleep(0.5)  # matched on our side; give the reader a moment to match us (best effort drops until then)
    return pub


class TargetStates:
    """The targets' current states, published at `rate` Hz stamped now (as a robot's joint_state_broadcaster
    and odometry do), from a thread: transfer_node requires a fresh current state by default. Each starts
    where the synthetic demonstrations start; `set` moves one, `stop` silences one."""

    def __init__(self, client, rate: float = 20.0) -> None:
        import threading

        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import JointState

        from corr_transfer.nodes.common import SENSOR

        start = synthetic.demonstrate(synthetic.tasks(1, seed=42)[0]).trajectories
        self.states = {"arm3": start["arm3"].states[0], "base": start["base"].states[0]}
        self._pubs = {
            "arm3": client.publisher("/arm3/joint_states", JointState, SENSOR),
            "base": client.publisher("/base/odom", Odometry, SENSOR),
        }
        self._period = 1.0 / rate
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def set(self, robot: str, state) -> None:
        self.states[robot] = state

    def stop(self, robot: str) -> None:
        self.states.pop(robot, None)

    def _run(self) -> None:
        from ros_helpers import odometry

        while not self._done.wait(self._period):
            for robot, state in list(self.states.items()):
                if robot == "arm3":
                    self._pubs[robot].publish(joint_state(["j1", "j2", "j3"], state, time.time()))
                else:
                    self._pubs[robot].publish(odometry(*state, time.time()))

    def close(self) -> None:
        self._done.set()
        self._thread.join(2)


@pytest.fixture(scope="module")
def targets(client, node):
    """TargetStates for the module's node."""
    states = TargetStates(client)
    yield states
    states.close()


def loose_robot_set(path, **extra):
    """The synthetic robot set (the test models' own) with a max_start_jump the tiny test models'
    predicted starts stay within (up to about 0.5 rad and 0.8 m from the demonstrated start after 60
    training steps), plus deployment keys per robot: {robot: {key: value}}."""
    import yaml

    keys = {"arm2": {"max_start_jump": 3.0}, "arm3": {"max_start_jump": 3.0}, "base": {"max_start_jump": 5.0}}
    spec = synthetic.robot_set().to_dict()
    for robot in spec["robots"]:
        robot.update({**keys.get(robot["name"], {}), **extra.get(robot["name"], {})})
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def demo_states(task_index: int = 0, every: int = 4):
    """A new task instance for arm2: (stamps, states), thinned to keep the test quick.

    Stamped as if it just happened (the node skips stamps far from its clock).
    """
    task = synthetic.tasks(10, seed=42)[task_index]
    traj = synthetic.demonstrate(task, start_time=time.time() - 10.0).trajectories[SOURCE]
    return traj.stamps[::every], traj.states[::every]


def publish_demo(client, pub, stamps, states, names=("shoulder", "elbow")) -> None:
    for stamp, state in zip(stamps, states):
        values = dict(zip(("shoulder", "elbow"), state))
        pub.publish(joint_state(names, [values[n] for n in names], stamp))
        time.sleep(0.002)  # best-effort sensor QoS: do not outrun the reader's queue


def wait_until_held(client, count: int, timeout: float = 30.0) -> None:
    """Wait until the node's ~/status says it holds `count` observations: on a loaded machine its
    subscription can still be working through a burst when the test goes on to ~/condition."""
    import json

    from std_msgs.msg import String

    from corr_transfer.nodes.common import RELIABLE

    topic = f"/{NODE}/status"
    if topic not in client.messages:
        client.subscribe(topic, String, RELIABLE)
    client.clear(topic)
    client.wait_for(topic, 1, timeout, predicate=lambda m: json.loads(m.data)["held"] >= count)


def reset(client) -> None:
    r = client.trigger(f"/{NODE}/reset")
    assert r.success, r.message
    for topic in list(client.messages):
        client.clear(topic)


def lifecycle(client, node_name, transition=None):
    """The node's lifecycle state label after `transition` (a lifecycle_msgs Transition id), via its services."""
    from lifecycle_msgs.srv import ChangeState, GetState

    if transition is not None:
        request = ChangeState.Request()
        request.transition.id = transition
        result = client.call(ChangeState, f"/{node_name}/change_state", request)
        if not result.success:
            return "failed"
    return client.call(GetState, f"/{node_name}/get_state").current_state.label
