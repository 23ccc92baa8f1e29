"""transfer_node as a joint_trajectory_controller (JTC) receives it, over real DDS.

This process plays arm3's JTC: every JointTrajectory it receives replaces the active one, sampled
from the reference it had then, exactly as Jazzy's `Trajectory::sample` does (corr_transfer/data/jtc.py),
and that reference is arm3's joint state (published at 50 Hz). Replayed at 100 Hz control ticks, the
reference must never move by more than the arm's velocity limit allows in one tick, nor change its
velocity abruptly, through: a first publication with the arm away from the generated start, the hold
~/reset sends, 20 Hz online republication while the source streams, the final offline ~/condition,
and deactivate's hold. Also here: a joint-state topic
nothing publishes is refused with the reason, a shared /joint_states is read by joint name, and a
controller topic nothing subscribes to is a failure with the reason, WARN in /diagnostics.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import yaml

from corr_transfer.data import synthetic
from corr_transfer.data.jtc import ActiveTrajectory, from_joint_trajectory, hold

from ros_helpers import joint_state
from transfer_fixtures import NODE, demo_states, lifecycle, publish_demo, reset

JOINTS = ["j1", "j2", "j3"]
VELOCITY_LIMIT = 2.0  # rad/s, every arm3 joint (the robot set below)
TICK = 0.01  # s: the emulated controller's update period (100 Hz)
STEP_BOUND = VELOCITY_LIMIT * TICK  # rad per tick: what the velocity limit allows
# rad per tick squared: a reference whose velocity changes by more than 10 rad/s in one tick has stepped
# (a 0.0024 rad step gives 0.0024; smooth motion within 2 rad/s and 50 rad/s^2 gives 0.005 at most).
KINK_BOUND = 0.1 * STEP_BOUND


def robots_file(path, **arm3):
    """The synthetic robot set, arm3 with velocity limits and a max_start_jump the tiny test model's
    predicted start (up to about 0.5 rad from the demonstrated one) stays within."""
    spec = synthetic.robot_set().to_dict()
    for robot in spec["robots"]:
        if robot["name"] == "arm3":
            robot.update({"velocity_limits": dict.fromkeys(JOINTS, VELOCITY_LIMIT), "max_start_jump": 3.0, **arm3})
        if robot["name"] == "base":
            robot["max_start_jump"] = 5.0
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


class Controller:
    """arm3's joint_trajectory_controller, played here: every JointTrajectory received replaces the active
    one on arrival, sampled from the reference then (data/jtc.py), and the reference is published as
    arm3's joint state at 50 Hz (a robot that tracks it perfectly: the joint_state_broadcaster's view)."""

    def __init__(self, client, initial, topic: str = "/arm3/joint_trajectory") -> None:
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        from corr_transfer.nodes.common import RELIABLE, SENSOR

        self.received: list[tuple[float, object]] = []
        self._lock = threading.Lock()
        self.move_to(initial)
        client.node.create_subscription(JointTrajectory, topic, self._on_trajectory, RELIABLE)
        self._states = client.publisher("/arm3/joint_states", JointState, SENSOR)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._publish, daemon=True)
        self._thread.start()

    def move_to(self, position) -> None:
        """Hold `position` from now (as if someone else had moved the arm there), forgetting what was received."""
        position = np.asarray(position, dtype=float)
        zero = np.zeros(len(JOINTS))
        with self._lock:
            self.initial, self.since = position, time.time()
            self.active = ActiveTrajectory(hold(position), self.since, (position, zero, zero))
            self.received.clear()

    def clear(self) -> None:
        with self._lock:
            self.received.clear()

    def position(self) -> np.ndarray:
        with self._lock:
            return self.active.sample(time.time())[0]

    def _on_trajectory(self, msg) -> None:
        now = time.time()
        taken = from_joint_trajectory(msg, JOINTS)
        with self._lock:
            self.active = ActiveTrajectory(taken, now, self.active.sample(now))
            self.received.append((now, msg))

    def _publish(self) -> None:
        while not self._done.wait(0.02):
            now = time.time()
            self._states.publish(joint_state(JOINTS, self.position(), now))

    def close(self) -> None:
        self._done.set()
        self._thread.join(2)

    def wait(self, count: int, timeout: float = 30.0) -> list:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.received) >= count:
                    return list(self.received)
            time.sleep(0.02)
        raise TimeoutError(f"{len(self.received)} of {count} trajectories within {timeout} s")

    def reference(self, end: float) -> tuple[np.ndarray, np.ndarray]:
        """(tick times, reference positions) at 100 Hz from `move_to` to `end`, replayed from what was
        received as JTC runs it: each trajectory taken at the first control tick after its arrival."""
        with self._lock:
            received, initial, since = sorted(self.received, key=lambda r: r[0]), self.initial, self.since
        zero = np.zeros(len(JOINTS))
        active = ActiveTrajectory(hold(initial), since, (initial, zero, zero))
        ticks = np.arange(since, end, TICK)
        rows, i = [], 0
        for t in ticks:
            while i < len(received) and received[i][0] <= t:
                active = ActiveTrajectory(from_joint_trajectory(received[i][1], JOINTS), t, active.sample(t))
                i += 1
            rows.append(active.sample(t)[0])
        return ticks, np.array(rows)


def steps(reference: np.ndarray) -> tuple[float, float]:
    """(largest move in one tick, largest change of that move from one tick to the next), rad."""
    moves = np.diff(reference, axis=0)
    return float(np.abs(moves).max()), float(np.abs(np.diff(moves, axis=0)).max())


@pytest.fixture(scope="module")
def arm3(client, node, tmp_path_factory):
    """The node on the robot set above; arm3's JTC played here (its joint state its reference); the
    base's current state streaming."""
    from transfer_fixtures import TargetStates

    robots = robots_file(tmp_path_factory.mktemp("robots") / "robots.yaml")
    assert client.set_parameters(NODE, robots=str(robots))[0].successful
    states = TargetStates(client)
    start = states.states["arm3"]
    states.stop("arm3")
    controller = Controller(client, start)
    yield controller, states, robots
    controller.close()
    states.close()


def test_the_reference_never_steps(client, io, node, arm3):
    """The JTC's reference moves within the velocity limit per tick and never kinks through: a first
    ~/condition with the arm 0.3 rad from the demonstrated start on every joint; ~/reset's hold; online
    republication at up to 20 Hz as the source streams in real time (its first publication from where
    the hold left the arm); the final ~/condition; deactivate's hold, after which the arm is still (also
    through the activation that follows it)."""
    from lifecycle_msgs.msg import Transition

    controller, _, _ = arm3
    start = synthetic.demonstrate(synthetic.tasks(1, seed=42)[0]).trajectories["arm3"].states[0]
    reset(client)
    controller.move_to(start + 0.3)
    time.sleep(0.3)  # the node hears where the arm is
    marks = {}

    def stream(task):
        stamps, observed = demo_states(task)
        stamps = stamps - stamps[0] + time.time()  # the source moves now, in real time
        for stamp, state in zip(stamps, observed):
            time.sleep(max(0.0, stamp - time.time()))
            io.publish(joint_state(["shoulder", "elbow"], state, stamp))

    # 1. A first publication, offline, with the arm away from the start; cut short by the reset's hold.
    stamps, observed = demo_states(7)
    publish_demo(client, io, stamps, observed)
    r = client.trigger(f"/{NODE}/condition")
    assert r.success and "arm3 starts where it is" in r.message, r.message
    marks["first publication"] = controller.wait(1)[-1][0]
    time.sleep(1.5)  # through the approach (1 s)
    r = client.trigger(f"/{NODE}/reset")
    assert r.success and "arm3 held on /arm3/joint_trajectory" in r.message, r.message
    marks["reset's hold"] = controller.wait(2)[-1][0]
    time.sleep(0.5)
    # 2. Online: the first publication from where the hold left the arm, then a republication at up to 20 Hz.
    assert all(r.successful for r in client.set_parameters(NODE, online=True))
    try:
        before = len(controller.received)
        stream(8)
        online = len(controller.wait(before + 10))
        marks["online (first publication, then republications)"] = controller.received[before][0]
    finally:
        assert all(r.successful for r in client.set_parameters(NODE, online=False))
    # 3. The final offline condition, on the online time line; 4. the reset's hold.
    r = client.trigger(f"/{NODE}/condition")
    assert r.success and "spliced onto its last trajectory" in r.message, r.message
    marks["final condition"] = controller.wait(online + 1)[-1][0]
    time.sleep(0.5)
    assert lifecycle(client, NODE, Transition.TRANSITION_DEACTIVATE) == "inactive"
    try:
        received = controller.wait(online + 2)
    finally:
        assert lifecycle(client, NODE, Transition.TRANSITION_ACTIVATE) == "active"
    marks["deactivate's hold"] = received[-1][0]
    stop = received[-1][1]
    assert len(stop.points) == 1 and list(stop.points[0].velocities) == [0.0] * 3
    end = marks["deactivate's hold"] + 1.0  # the hold is reached 0.2 s after it arrives: then nothing moves

    ticks, reference = controller.reference(end)
    assert np.allclose(reference[0], start + 0.3)  # the arm starts where it is, away from the start
    bounds, order = {}, sorted(marks.items(), key=lambda m: m[1])
    for k, (what, since) in enumerate(order):
        until = order[k + 1][1] if k + 1 < len(order) else end
        bounds[what] = steps(reference[(ticks >= since - 2 * TICK) & (ticks <= until + TICK)])
    print("largest reference step and change of step per tick (rad):", json.dumps(bounds))
    for what, (step, kink) in bounds.items():
        assert step <= STEP_BOUND and kink <= KINK_BOUND, (what, step, kink)
    assert online - before >= 20, online - before  # republished while the source streamed (4 s, up to 20 Hz)
    still = reference[ticks > marks["deactivate's hold"] + 0.25]
    assert np.abs(still - still[0]).max() < 1e-12  # held still after deactivate (and the activation after it)


def test_a_joint_state_topic_nothing_publishes_is_refused_with_the_reason(client, io, node, arm3, tmp_path):
    """A robot set naming ros2_control's /joint_states for arm3: refused while nothing publishes it, with
    the reason; then read from a message carrying other joints too, in another order."""
    from sensor_msgs.msg import JointState

    from corr_transfer.nodes.common import SENSOR

    controller, states, robots = arm3
    shared = robots_file(tmp_path / "shared.yaml", joint_state_topic="/joint_states")
    assert client.set_parameters(NODE, robots=str(shared))[0].successful
    try:
        reset(client)
        stamps, observed = demo_states(9)
        publish_demo(client, io, stamps, observed)
        r = client.trigger(f"/{NODE}/condition")
        assert "arm3 refused: no current state of 'arm3' on /joint_states yet (nothing publishes on it)" in r.message
        assert "(require_current_state)" in r.message, r.message
        pub = client.publisher("/joint_states", JointState, SENSOR)
        client.wait_for_subscribers(pub)
        time.sleep(0.3)
        here = controller.position() + 0.05
        for _ in range(3):  # best effort: one may be lost; a message without arm3's joints is skipped
            pub.publish(
                joint_state(["elbow", "j3", "other", "j1", "j2"], [9.0, here[2], 9.0, here[0], here[1]], time.time())
            )
            pub.publish(joint_state(["other"], [1.0], time.time()))
            time.sleep(0.05)
        controller.clear()
        r = client.trigger(f"/{NODE}/condition")
        assert r.success and "arm3 starts where it is" in r.message, r.message
        assert np.allclose(controller.wait(1)[-1][1].points[0].positions, here)
    finally:
        assert client.set_parameters(NODE, robots=str(robots))[0].successful


def test_a_controller_topic_without_a_subscriber_is_a_failure(client, io, node, arm3, tmp_path):
    """arm3's joints to controllers nothing subscribes to (not loaded, or not active): its result is a
    failure naming the topic, in the response, the status and /diagnostics (WARN); nothing is sent."""
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import String

    from corr_transfer.nodes.common import DIAG_WARN, RELIABLE

    controller, states, robots = arm3
    driven = robots_file(
        tmp_path / "controllers.yaml", controllers={"/nobody/arm_controller": ["j1", "j2"], "/nobody/grip": ["j3"]}
    )
    client.subscribe("/diagnostics", DiagnosticArray, RELIABLE)
    client.subscribe(f"/{NODE}/status", String, RELIABLE)
    assert client.set_parameters(NODE, robots=str(driven))[0].successful
    try:
        reset(client)
        stamps, observed = demo_states(2)
        publish_demo(client, io, stamps, observed)
        controller.clear()
        r = client.trigger(f"/{NODE}/condition")
        why = "arm3 not sent: nothing subscribes to /nobody/arm_controller/joint_trajectory; nothing subscribes to "
        assert why + "/nobody/grip/joint_trajectory (is its controller loaded and active?)" in r.message, r.message
        assert "base on /base/plan" in r.message, r.message
        client.clear(f"/{NODE}/status")
        status = json.loads(client.wait_for(f"/{NODE}/status", 1, 10)[-1].data)
        assert "arm3 not sent: nothing subscribes to /nobody/arm_controller" in status["last_result"], status

        def warned(msg):
            return any(s.name == f"{NODE}: target arm3" and s.level == bytes([DIAG_WARN]) for s in msg.status)

        entry = next(
            s for s in client.wait_for("/diagnostics", 1, 10, predicate=warned)[-1].status if s.name.endswith("arm3")
        )
        assert "nothing subscribes to /nobody/arm_controller/joint_trajectory" in entry.message, entry.message
        time.sleep(0.3)
        assert not controller.received  # not even on the command topic
    finally:
        assert client.set_parameters(NODE, robots=str(robots))[0].successful
