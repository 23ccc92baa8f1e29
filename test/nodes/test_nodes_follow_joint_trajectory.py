"""transfer_node's `controller_interface: action` path over real DDS: FollowJointTrajectory goals to
stand-ins for ros2_control joint_trajectory_controllers.

control_msgs is not on this machine's package index, so its FollowJointTrajectory action and the two
messages it uses are built here, once per session, from test/fixtures/control_msgs (the Jazzy
definitions, field for field; checked against the published type hashes below). The node runs as its
own process with that package on its paths; this process serves one action per controller of arm3's
robot set (the arm's and the gripper's apart), checking each goal as a joint_trajectory_controller
does, publishing feedback and succeeding once the trajectory's time has passed.

Without control_msgs the node says so once and falls back to the controllers' topics: see
test_nodes_transfer.py::test_lifecycle_transitions_through_the_lifecycle_services.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time

import numpy as np
import pytest

from colcon_workspace import colcon_build_fixture, load_prefix, with_prefix
from ros_helpers import DISCOVERY_TIMEOUT, NodeProcess, joint_state, node_env, train_synthetic_model, write_params
from transfer_fixtures import demo_states, publish_demo

NAME = "fjt_transfer"
ARM = "/fjt_arm/arm_controller"
GRIPPER = "/fjt_arm/gripper_controller"
CONTROLLERS = {ARM: ("j1", "j2"), GRIPPER: ("j3",)}
CURRENT = (0.1, -1.2, 2.7)  # arm3's joint state (near its demonstrated start), as its joint_state_broadcaster gives it
POINTS = 20
# RIHS01 type hashes of control_msgs 5.x (Jazzy) as its released build generates them (the
# generated headers' TYPE_HASH): the same hash is the same fields, types and nesting.
PUBLISHED_HASHES = {
    f"control_msgs/{name}": digest
    for name, digest in (
        ("action/FollowJointTrajectory", "738ebcb7a2d7cfa42f9f1001cc99ce3a4383d1cfe508015d9be8485e4b1c66f6"),
        ("action/FollowJointTrajectory_Goal", "8a9060704b269608f5a340934cc26e66869dd14bdac29e2e7fd9ec8b9882d205"),
        ("action/FollowJointTrajectory_Result", "8002e99ed2c14c6faa522f2a93c26d744c5982f254f9e98ff9c6f19789bdb220"),
        ("action/FollowJointTrajectory_Feedback", "3fd0aaecf71725121ae1ff7f01098a5e0da581e672be18a6b2c286cb43d96b49"),
        ("msg/JointTolerance", "c254f9cece0f3b733017b6990fd46d1326e25242d6b8844398c97d9a88e7d648"),
        ("msg/JointComponentTolerance", "739ea7566931944d33830fa10f1bf5e7a7fbdc3172bce7a7eaac642bd6e3ffa4"),
    )
}
PREEMPTED = "Current goal cancelled due to new incoming action."  # what a JTC says of a goal a new one replaced
OK, WARN = 0, 1  # diagnostic_msgs/DiagnosticStatus levels


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(control_msgs' install prefix, importable in this process too; a tiny model), the model
    trained while colcon builds."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        build = pool.submit(colcon_build_fixture, "control_msgs", tmp_path_factory.mktemp("control_msgs_ws"))
        model = train_synthetic_model(tmp_path_factory.mktemp("fjt_model") / "model.safetensors")
        prefix = build.result()
    load_prefix(prefix)
    return prefix, model


@pytest.fixture(scope="module")
def control_msgs(built):
    return built[0]


def seconds(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


class FakeController:
    """A FollowJointTrajectory server standing in for a joint_trajectory_controller of `joints`.

    A goal is checked as the controller does (its joints and no other, a non-empty trajectory whose
    points have one position per joint and strictly increasing time_from_start, not ending in the
    past). A bad one is rejected when `reject_invalid` (ros2_controllers' JTC), else accepted and
    aborted with the action's error code (INVALID_JOINTS, INVALID_GOAL, ...). A good one publishes
    feedback and succeeds when its time is over (and `hold` is set); a new goal preempts the running
    one (aborted, INVALID_GOAL), a cancel request cancels it with an empty result, as the JTC does.
    """

    def __init__(self, node, fjt, name: str, joints) -> None:
        from rclpy.action import ActionServer, CancelResponse
        from rclpy.callback_groups import ReentrantCallbackGroup

        self.fjt, self.name = fjt, name
        self.joints = list(joints)
        self.reject_invalid = False
        self.hold = threading.Event()
        self.hold.set()
        self.goals: list = []  # every goal received, accepted or not
        self.outcomes: list[tuple[str, int]] = []  # (status, error code) of each goal executed
        self.feedback = 0
        self._lock = threading.Lock()
        self._running = None
        self._preempted: set[int] = set()
        self.server = ActionServer(
            node,
            fjt,
            f"{name}/follow_joint_trajectory",
            execute_callback=self._execute,
            goal_callback=self._on_goal,
            handle_accepted_callback=self._on_accepted,
            cancel_callback=lambda _: CancelResponse.ACCEPT,
            callback_group=ReentrantCallbackGroup(),
        )

    def reset(self) -> None:
        """Back to the controller's own joints, accepting and finishing goals; once no goal runs."""
        self.joints = list(CONTROLLERS[self.name])
        self.reject_invalid = False
        self.hold.set()
        deadline = time.monotonic() + 60.0
        while self._running is not None:
            assert time.monotonic() < deadline, f"{self.name}: a goal still runs"
            time.sleep(0.05)

    def invalid(self, trajectory) -> tuple[int, str] | None:
        result = self.fjt.Result
        names = list(trajectory.joint_names)
        if len(names) != len(set(names)) or sorted(names) != sorted(self.joints):
            return result.INVALID_JOINTS, f"joints {names} are not this controller's {self.joints}"
        if not trajectory.points:
            return result.INVALID_GOAL, "empty trajectory"
        previous = -math.inf
        for i, point in enumerate(trajectory.points):
            sizes = {len(point.positions), len(point.velocities) or len(names), len(point.accelerations) or len(names)}
            if sizes != {len(names)} or not all(math.isfinite(v) for v in point.positions):
                return result.INVALID_GOAL, f"point {i}: not one finite position per joint"
            t = seconds(point.time_from_start)
            if t <= previous:
                return result.INVALID_GOAL, f"point {i}: time_from_start not strictly increasing"
            previous = t
        start = seconds(trajectory.header.stamp)
        if start and start + previous < time.time():
            return result.OLD_HEADER_TIMESTAMP, "the trajectory ends in the past"
        return None

    def _on_goal(self, request):
        from rclpy.action import GoalResponse

        self.goals.append(request)
        if self.reject_invalid and self.invalid(request.trajectory):
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _on_accepted(self, handle) -> None:
        with self._lock:
            if self._running is not None:
                self._preempted.add(id(self._running))
            self._running = handle
        handle.execute()

    def _execute(self, handle):
        trajectory = handle.request.trajectory
        result = self.fjt.Result()
        bad = self.invalid(trajectory)
        if bad:
            result.error_code, result.error_string = bad
            return self._finish(handle, "aborted", result)
        start = seconds(trajectory.header.stamp) or time.time()
        times = [seconds(p.time_from_start) for p in trajectory.points]
        while True:
            if id(handle) in self._preempted:
                result.error_code, result.error_string = self.fjt.Result.INVALID_GOAL, PREEMPTED
                return self._finish(handle, "aborted", result)
            if handle.is_cancel_requested:
                return self._finish(handle, "canceled", result)
            now = time.time()
            if now >= start + times[-1] and self.hold.is_set():
                return self._finish(handle, "succeeded", result)
            point = trajectory.points[max(0, int(np.searchsorted(times, now - start, side="right")) - 1)]
            feedback = self.fjt.Feedback()
            feedback.header.stamp.sec, feedback.header.stamp.nanosec = int(now), int(now % 1 * 1e9)
            feedback.joint_names = list(trajectory.joint_names)
            feedback.desired = point
            feedback.actual = point
            feedback.error.positions = [0.0] * len(point.positions)
            handle.publish_feedback(feedback)
            self.feedback += 1
            time.sleep(0.05)

    def _finish(self, handle, status: str, result):
        getattr(handle, {"aborted": "abort", "canceled": "canceled", "succeeded": "succeed"}[status])()
        with self._lock:
            self._preempted.discard(id(handle))
            if self._running is handle:
                self._running = None
        self.outcomes.append((status, result.error_code))
        return result


@pytest.fixture(scope="module")
def controllers(control_msgs, client):
    """The stand-in controllers, on a node of their own in this process (a multi-threaded executor:
    each goal's execution waits out its trajectory)."""
    import rclpy
    from control_msgs.action import FollowJointTrajectory
    from rclpy.executors import MultiThreadedExecutor

    node = rclpy.create_node("fake_controllers", context=client.context)
    executor = MultiThreadedExecutor(num_threads=6, context=client.context)
    executor.add_node(node)
    servers = {name: FakeController(node, FollowJointTrajectory, name, joints) for name, joints in CONTROLLERS.items()}
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield servers
    for server in servers.values():
        server.hold.set()
    executor.shutdown(timeout_sec=5)
    node.destroy_node()


@pytest.fixture(scope="module")
def transfer(built, control_msgs, controllers, client, synthetic_robots, tmp_path_factory):
    """transfer_node with `controller_interface: action`, arm3 split over an arm and a gripper controller."""
    import yaml

    folder = tmp_path_factory.mktemp("fjt_transfer")
    spec = synthetic_robots.to_dict()
    for robot in spec["robots"]:
        if robot["name"] == "arm3":
            robot["controllers"] = {name: list(joints) for name, joints in CONTROLLERS.items()}
            robot["max_start_jump"] = 3.0  # the tiny test model's start may lie 0.5 rad or more from the arm
            robot["path_tolerance"] = {"j1": 0.2, "j2": 0.25}  # rad: the goals carry them
            robot["goal_tolerance"] = {"j3": 0.01}
            robot["goal_time_tolerance"] = 0.5
    robots = folder / "robots.yaml"
    robots.write_text(yaml.safe_dump(spec, sort_keys=False))
    params = write_params(
        folder / "params.yaml",
        NAME,
        {
            "model": str(built[1]),
            "source": "arm2",
            "robots": str(robots),
            "controller_interface": "action",
            "points": POINTS,
            "max_conditioning": 1000,
            "diagnostics_period": 0.25,
            "threads": 1,
        },
    )
    proc = NodeProcess.module(
        "transfer_node", folder / "node.log", params_file=params, env=with_prefix(node_env(), control_msgs), name=NAME
    )
    try:
        assert proc.wait_for_log("ready"), proc.log()
        yield proc
    finally:
        assert proc.stop(signal.SIGINT) == 0, proc.log()
    log = proc.log()
    assert "control_msgs is not installed" not in log and "Traceback" not in log, log


@pytest.fixture(scope="module")
def io(client, transfer):
    """Publishers of arm2's (the source's) and arm3's joint states; /diagnostics and arm3's command topic heard."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from corr_transfer.nodes.common import RELIABLE, SENSOR

    client.subscribe("/diagnostics", DiagnosticArray, RELIABLE)
    client.subscribe("/arm3/joint_trajectory", JointTrajectory)
    source = client.publisher("/arm2/joint_states", JointState, SENSOR)
    arm3 = client.publisher("/arm3/joint_states", JointState, SENSOR)
    client.wait_for_subscribers(source)
    client.wait_for_subscribers(arm3)
    # The node's action clients, seen from here (each subscribes to its action's feedback).
    deadline = time.monotonic() + DISCOVERY_TIMEOUT
    while any(client.node.count_subscribers(f"{c}/follow_joint_trajectory/_action/feedback") < 1 for c in CONTROLLERS):
        assert time.monotonic() < deadline, "the node's action clients were not discovered"
        time.sleep(0.1)
    time.sleep(0.5)  # matched on our side; give the node's readers a moment to match us (best effort)
    # Where arm3 is: published until the node has taken it (its diagnostics say so).
    deadline = time.monotonic() + DISCOVERY_TIMEOUT
    while target_values(client).get("current state") != " ".join(f"{v:.4g}" for v in CURRENT):
        assert time.monotonic() < deadline, f"the node did not take arm3's state: {target_values(client)}"
        arm3.publish(joint_state(["j1", "j2", "j3"], CURRENT, time.time()))
        time.sleep(0.2)
    # and on, at 20 Hz: the node takes a state older than max_state_age (1 s) as unknown.
    done = threading.Event()

    def stream():
        while not done.wait(0.05):
            arm3.publish(joint_state(["j1", "j2", "j3"], CURRENT, time.time()))

    thread = threading.Thread(target=stream, daemon=True)
    thread.start()
    yield source
    done.set()
    thread.join(2)


def target_status(client, timeout: float = DISCOVERY_TIMEOUT):
    """The node's latest 'target arm3' DiagnosticStatus."""
    name = f"{NAME}: target arm3"
    got = client.wait_for("/diagnostics", timeout=timeout, predicate=lambda m: any(s.name == name for s in m.status))
    return next(s for s in got[-1].status if s.name == name)


def target_values(client, timeout: float = DISCOVERY_TIMEOUT) -> dict[str, str]:
    """The key-values of the node's latest 'target arm3' diagnostics."""
    return {kv.key: kv.value for kv in target_status(client, timeout).values}


def wait_target_level(client, level: int, timeout: float = 30.0):
    """arm3's diagnostics once their level is `level` (diagnostic_msgs' OK 0, WARN 1, ...)."""
    deadline = time.monotonic() + timeout
    while True:
        status = target_status(client)
        if status.level == bytes([level]):
            return status
        assert time.monotonic() < deadline, (status.level, status.message, {kv.key: kv.value for kv in status.values})
        time.sleep(0.1)


def wait_controller_status(client, wanted, timeout: float = 60.0) -> dict[str, str]:
    """arm3's diagnostics once each action's value passes its check ({action: predicate})."""
    deadline = time.monotonic() + timeout
    while True:
        values = target_values(client)
        if all(
            f"{c}/follow_joint_trajectory" in values and ok(values[f"{c}/follow_joint_trajectory"])
            for c, ok in wanted.items()
        ):
            return values
        assert time.monotonic() < deadline, f"arm3's controllers: {values}"
        time.sleep(0.1)


def condition(client, source, task: int = 0) -> str:
    """Reset, feed arm2's observations of a task, ~/condition (again while a server is not yet matched)."""
    r = client.trigger(f"/{NAME}/reset")
    assert r.success, r.message
    stamps, states = demo_states(task)
    publish_demo(client, source, stamps, states)
    deadline = time.monotonic() + DISCOVERY_TIMEOUT
    while True:
        r = client.trigger(f"/{NAME}/condition")
        if "no action server" not in r.message:  # a server not matched yet: arm3 not sent, said so
            assert r.success, r.message
            return r.message
        assert time.monotonic() < deadline, r.message
        time.sleep(0.5)


def is_(text: str):
    return lambda value: value == text


def test_the_fixture_has_the_published_definitions(control_msgs):
    """The built package's type hashes are control_msgs 5.x's: the same fields, types and nesting."""
    hashes = {}
    for path in (control_msgs / "share" / "control_msgs").glob("*/*.json"):
        for entry in json.loads(path.read_text())["type_hashes"]:
            hashes[entry["type_name"]] = entry["hash_string"]
    assert {k: hashes.get(k, "missing").removeprefix("RIHS01_") for k in PUBLISHED_HASHES} == PUBLISHED_HASHES
    from control_msgs.action import FollowJointTrajectory

    assert FollowJointTrajectory.Result.INVALID_JOINTS == -2 and FollowJointTrajectory.Result.SUCCESSFUL == 0


def test_each_controller_gets_its_joints_from_where_the_arm_is_and_succeeds(client, io, transfer, controllers):
    arm, gripper = controllers[ARM], controllers[GRIPPER]
    before = {c: len(s.goals) for c, s in controllers.items()}
    message = condition(client, io)
    for c in CONTROLLERS:
        assert f"{c}/follow_joint_trajectory (goal)" in message, message
    values = wait_controller_status(client, {ARM: is_("succeeded"), GRIPPER: is_("succeeded")})
    assert "/arm3/joint_trajectory" in values["last output"]
    full = client.wait_for("/arm3/joint_trajectory")[-1]
    arm_goal, gripper_goal = arm.goals[-1].trajectory, gripper.goals[-1].trajectory
    for server, goal in ((arm, arm_goal), (gripper, gripper_goal)):
        assert len(server.goals) > before[server.name]
        assert all(list(g.trajectory.joint_names) == list(CONTROLLERS[server.name]) for g in server.goals)
        assert goal.header.stamp == full.header.stamp and len(goal.points) == len(full.points) == POINTS
        assert server.outcomes[-1] == ("succeeded", 0) and server.feedback > 0
    # The gripper apart from the arm: together, the whole trajectory, point for point and on its timing.
    for a, g, f in zip(arm_goal.points, gripper_goal.points, full.points):
        assert list(a.positions) + list(g.positions) == list(f.positions)
        assert a.time_from_start == g.time_from_start == f.time_from_start
    # The robot set's tolerances, per controller's joints (none given: the controller's own).
    assert [(t.name, t.position) for t in arm.goals[-1].path_tolerance] == [("j1", 0.2), ("j2", 0.25)]
    assert not arm.goals[-1].goal_tolerance and not gripper.goals[-1].path_tolerance
    assert [(t.name, t.position) for t in gripper.goals[-1].goal_tolerance] == [("j3", 0.01)]
    late = arm.goals[-1].goal_time_tolerance
    assert (late.sec, late.nanosec) == (0, 500_000_000)
    # Started from where the robot is.
    np.testing.assert_allclose(list(arm_goal.points[0].positions) + list(gripper_goal.points[0].positions), CURRENT)
    assert f"{ARM}/follow_joint_trajectory: succeeded" in transfer.log()
    assert wait_target_level(client, OK).level == bytes([OK])  # every controller's latest goal succeeded


def test_invalid_joints_and_a_rejected_goal_are_reported(client, io, transfer, controllers):
    """The gripper controller runs other joints and answers INVALID_JOINTS; the arm's, set up for a
    third joint, rejects the goal as ros2_controllers' JTC does. The node says which, and goes on."""
    arm, gripper = controllers[ARM], controllers[GRIPPER]
    try:
        arm.joints, arm.reject_invalid = ["j1", "j2", "j9"], True
        gripper.joints = ["finger"]
        condition(client, io, task=1)
        values = wait_controller_status(
            client, {ARM: is_("goal rejected"), GRIPPER: lambda v: "error -2" in v and "finger" in v}
        )
        assert gripper.outcomes[-1] == ("aborted", -2)
        assert "aborted" in values[f"{GRIPPER}/follow_joint_trajectory"]
        assert f"{ARM}/follow_joint_trajectory: goal rejected" in transfer.log()
    finally:
        arm.reset()
        gripper.reset()
    assert transfer.alive()


def test_an_invalid_joints_answer_raises_the_target_to_warn(client, io, transfer, controllers):
    """The gripper controller alone answers INVALID_JOINTS (the arm's goal is fine): arm3's /diagnostics
    entry is WARN and says which controller failed; the next goals that succeed bring it back to OK."""
    gripper = controllers[GRIPPER]
    try:
        gripper.joints = ["finger"]
        condition(client, io, task=1)
        # This goal's answers (the last test left the arm's at "goal rejected"), then the level they give.
        wait_controller_status(
            client, {ARM: lambda v: v in ("executing", "succeeded"), GRIPPER: lambda v: "error -2" in v}
        )
        status = wait_target_level(client, WARN)
        assert f"{GRIPPER}/follow_joint_trajectory: aborted, error -2" in status.message, status.message
        values = {kv.key: kv.value for kv in status.values}
        assert values[f"{ARM}/follow_joint_trajectory"] in ("executing", "succeeded"), values
    finally:
        gripper.reset()
        controllers[ARM].reset()
    condition(client, io, task=0)
    wait_controller_status(client, {ARM: is_("succeeded"), GRIPPER: is_("succeeded")})
    wait_target_level(client, OK)


def test_a_preempted_goal_does_not_hide_the_running_one_and_a_cancel_is_no_success(client, io, transfer, controllers):
    """A new ~/condition preempts the goal still running (the controller aborts it, INVALID_GOAL): the
    status is the new goal's. A goal cancelled (by another client) ends CANCELED with an empty result
    (error code 0, as the JTC answers): reported as cancelled, not as a success."""
    from action_msgs.srv import CancelGoal

    arm = controllers[ARM]
    try:
        arm.hold.clear()  # the arm's goals run until released
        condition(client, io, task=2)
        wait_controller_status(client, {ARM: is_("executing")})
        condition(client, io, task=3)
        deadline = time.monotonic() + 60.0
        preempted = ("aborted", -1)
        while preempted not in arm.outcomes or not any(  # until the first goal's result has reached the node
            ARM in line and PREEMPTED in line for line in transfer.log().splitlines()
        ):
            assert time.monotonic() < deadline, (arm.outcomes, transfer.log())
            time.sleep(0.1)
        client.clear("/diagnostics")
        client.wait_for(
            "/diagnostics", count=2, predicate=lambda m: any(s.name == f"{NAME}: target arm3" for s in m.status)
        )
        assert target_values(client)[f"{ARM}/follow_joint_trajectory"] == "executing"
        # Another client cancels every goal of the arm's controller (an empty goal id: all of them).
        response = client.call(CancelGoal, f"{ARM}/follow_joint_trajectory/_action/cancel_goal", CancelGoal.Request())
        assert len(response.goals_canceling) == 1, response
        values = wait_controller_status(client, {ARM: lambda v: v != "executing"})
        assert values[f"{ARM}/follow_joint_trajectory"] == "canceled"
        assert arm.outcomes[-1] == ("canceled", 0)
        wait_target_level(client, WARN)  # cancelled by someone else: the arm did not do what was sent
    finally:
        for server in controllers.values():
            server.reset()
    assert transfer.alive()


def test_deactivate_cancels_the_goal_still_executing_and_configure_makes_one_client_per_controller(
    client, io, transfer, controllers
):
    """Deactivate cancels the goal a controller still executes (the arm stops when the node stops driving
    it), reported as the node's own cancel, not a failure. A lifecycle cleanup then destroys the action
    clients; configure makes them again, one per controller."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    def change_state(transition: int) -> None:
        request = ChangeState.Request()
        request.transition.id = transition
        assert client.call(ChangeState, f"/{NAME}/change_state", request, timeout=60.0).success, transfer.log()

    arm = controllers[ARM]
    try:
        arm.hold.clear()  # the arm's goal runs until cancelled
        condition(client, io, task=5)
        wait_controller_status(client, {ARM: is_("executing")})
        change_state(Transition.TRANSITION_DEACTIVATE)
        deadline = time.monotonic() + 30.0
        while not arm.outcomes or arm.outcomes[-1] != ("canceled", 0):
            assert time.monotonic() < deadline, (arm.outcomes, transfer.log())
            time.sleep(0.1)
        values = wait_controller_status(client, {ARM: is_("canceled (deactivated)")})
        assert f"{ARM}/follow_joint_trajectory: cancelling the goal still executing (deactivated)" in transfer.log()
        assert wait_target_level(client, OK).level == bytes([OK]), values  # the node's own cancel: no failure
    finally:
        for server in controllers.values():
            server.reset()
    matched = transfer.log().count("/arm2/joint_states: 1 publisher(s) matched")
    for transition in (
        Transition.TRANSITION_CLEANUP,
        Transition.TRANSITION_CONFIGURE,
        Transition.TRANSITION_ACTIVATE,
    ):
        change_state(transition)
    deadline = time.monotonic() + DISCOVERY_TIMEOUT
    while True:
        counts = [client.node.count_subscribers(f"{c}/follow_joint_trajectory/_action/feedback") for c in CONTROLLERS]
        if counts == [1, 1]:
            break
        assert time.monotonic() < deadline, f"feedback subscriptions per controller: {counts}"
        time.sleep(0.1)
    # Subscribed again to the source: its observations are heard once matched.
    while transfer.log().count("/arm2/joint_states: 1 publisher(s) matched") <= matched:
        assert time.monotonic() < deadline, transfer.log()
        time.sleep(0.1)
    time.sleep(0.5)
    done = {c: len(s.outcomes) for c, s in controllers.items()}
    message = condition(client, io, task=4)
    assert all(f"{c}/follow_joint_trajectory (goal)" in message for c in CONTROLLERS), message
    deadline = time.monotonic() + 60.0
    while any(len(s.outcomes) == done[c] for c, s in controllers.items()):
        assert time.monotonic() < deadline, "the goals did not end"
        time.sleep(0.1)
    wait_controller_status(client, {ARM: is_("succeeded"), GRIPPER: is_("succeeded")})
    assert [len(s.outcomes) - done[c] for c, s in controllers.items()] == [1, 1]


GRIP = "/fjt_arm/gripper"  # a gripper_action_controller: control_msgs/action/GripperCommand on <name>/gripper_cmd


class FakeGripper:
    """A gripper_action_controller's action server: takes every goal, reaches it at once."""

    def __init__(self, node, action_type, name: str) -> None:
        from rclpy.action import ActionServer

        self.goals: list = []
        self._type = action_type
        self._server = ActionServer(node, action_type, f"{name}/gripper_cmd", self._execute)

    def _execute(self, handle):
        self.goals.append(handle.request.command)
        handle.succeed()
        result = self._type.Result()
        result.position, result.reached_goal = handle.request.command.position, True
        return result


@pytest.fixture(scope="module")
def gripper(control_msgs, client):
    import rclpy
    from control_msgs.action import GripperCommand
    from rclpy.executors import SingleThreadedExecutor

    node = rclpy.create_node("fake_gripper", context=client.context)
    executor = SingleThreadedExecutor(context=client.context)
    executor.add_node(node)
    server = FakeGripper(node, GripperCommand, GRIP)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield server
    executor.shutdown(timeout_sec=5)
    node.destroy_node()


def test_a_gripper_command_controller_gets_the_learned_value_as_positions(
    client, io, transfer, controllers, gripper, synthetic_robots, tmp_path
):
    """arm3's j3 on a gripper_command controller: GripperCommand goals as its trajectory runs, the learned
    value mapped from its joint_limits [2, 3.5] onto the gripper's position [0, 0.08] m, max_effort as
    given; a new goal only when the position moves by more than 2 % of that range."""
    import yaml
    from rcl_interfaces.srv import GetParameters

    request = GetParameters.Request(names=["robots"])
    before = client.call(GetParameters, f"/{NAME}/get_parameters", request).values[0].string_value
    spec = yaml.safe_load(open(before).read())
    arm3 = next(r for r in spec["robots"] if r["name"] == "arm3")
    arm3["controllers"] = {
        ARM: ["j1", "j2"],
        GRIP: {"joints": ["j3"], "type": "gripper_command", "position": [0.0, 0.08], "max_effort": 5.0},
    }
    arm3["joint_limits"] = {"j3": [2.0, 3.5]}
    robots = tmp_path / "gripper.yaml"
    robots.write_text(yaml.safe_dump(spec, sort_keys=False))
    assert client.set_parameters(NAME, robots=str(robots))[0].successful
    try:
        message = condition(client, io, task=7)
        assert f"{GRIP}/gripper_cmd (gripper goals as it runs)" in message, message
        full = client.wait_for("/arm3/joint_trajectory")[-1]
        j3 = np.array([p.positions[2] for p in full.points])
        mapped = np.clip((j3 - 2.0) / 1.5, 0.0, 1.0) * 0.08
        duration = seconds(full.points[-1].time_from_start)
        time.sleep(duration + 0.5)  # the trajectory has run
        goals = list(gripper.goals)
        assert goals and all(g.max_effort == 5.0 for g in goals), goals
        positions = np.array([g.position for g in goals])
        assert positions[0] == pytest.approx(mapped[0], abs=0.02 * 0.08 + 1e-9)  # where the arm's j3 is
        assert np.all(positions >= mapped.min() - 2e-3) and np.all(positions <= mapped.max() + 2e-3)
        assert np.all(np.abs(np.diff(positions)) > 0.02 * 0.08)  # no goal for a change within the deadband
        values = target_values(client)
        assert values.get(f"{GRIP}/gripper_cmd", "").startswith("reached (position"), values
    finally:
        assert client.set_parameters(NAME, robots=before)[0].successful


def test_shutdown_cancels_the_goal_still_executing(client, io, transfer, controllers):
    """Stopped (SIGINT) while a controller executes its goal, the node cancels it before it exits. Last
    in this file: the node is gone afterwards."""
    arm = controllers[ARM]
    try:
        arm.hold.clear()
        condition(client, io, task=6)
        wait_controller_status(client, {ARM: is_("executing")})
        done = len(arm.outcomes)
        assert transfer.stop(signal.SIGINT) == 0, transfer.log()
        deadline = time.monotonic() + 30.0
        while len(arm.outcomes) == done:
            assert time.monotonic() < deadline, "the arm's goal did not end"
            time.sleep(0.1)
        assert arm.outcomes[-1] == ("canceled", 0), arm.outcomes
        assert f"{ARM}/follow_joint_trajectory: cancelling the goal still executing (shutting down)" in transfer.log()
    finally:
        for server in controllers.values():
            server.reset()
