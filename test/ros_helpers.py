"""Helpers for node tests over real DDS: node processes, and an rclpy client in the test process.

Every test run gets its own ROS_DOMAIN_ID (random), and each pytest-xdist worker its own in it, so
parallel runs and workers do not hear each other; every node runs as a separate OS process and is always stopped
(SIGINT, then SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
DISCOVERY_TIMEOUT = 30.0  # DDS discovery on a busy 2-core machine can take a while
FIRST_CALL_RESEND = 10.0  # s before a new client resends its unanswered first request (no first call takes that long)


# DDS ports on Linux: domain d uses the 250 UDP ports from 7400 + 250 d (RTPS's well-known ports), and
# only domains 0..101 keep them below the ephemeral range.
DOMAINS = range(1, 102)


def busy_domains(tables: Sequence[str] = ("/proc/net/udp", "/proc/net/udp6")) -> set[int]:
    """The ROS domains some live process on this host has bound a DDS port of (another test run, a
    helper's nodes): a run started beside them must not join their graph."""
    busy = set()
    for table in tables:
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            port = int(line.split()[1].rsplit(":", 1)[1], 16)
            if port >= 7400:
                busy.add((port - 7400) // 250)
    return busy


def free_domain_base(count: int) -> int:
    """A random first domain of `count` consecutive domains that no live process uses (any, if none is)."""
    busy = busy_domains()
    starts = [d for d in DOMAINS if d + count - 1 in DOMAINS and not busy & set(range(d, d + count))]
    return random.SystemRandom().choice(starts or list(DOMAINS))


def pick_domain_id() -> int:
    """One ROS domain per test process, set in this process's environment (before rclpy.init).

    CORR_TRANSFER_TEST_DOMAIN is the run's first domain (conftest draws it among the domains no live
    process uses, or the user sets it); pytest-xdist's worker gwN takes the N-th after it, so parallel
    workers never hear each other.
    """
    if "CORR_TRANSFER_TEST_DOMAIN" not in os.environ:
        os.environ["CORR_TRANSFER_TEST_DOMAIN"] = str(free_domain_base(1))
    base = int(os.environ["CORR_TRANSFER_TEST_DOMAIN"])
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw"))
    domain = DOMAINS[(base - DOMAINS[0] + worker) % len(DOMAINS)]
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return domain


def node_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    env.setdefault("OMP_NUM_THREADS", "1")  # two shared cores: torch must not grab both per process
    env.update(extra or {})
    return env


def write_params(path: Path, node_name: str, params: dict[str, Any]) -> Path:
    """A ROS parameter file in the usual `node_name: ros__parameters:` form."""
    path.write_text(yaml.safe_dump({node_name: {"ros__parameters": params}}, sort_keys=False))
    return path


class NodeProcess:
    """A node started as its own OS process; output goes to a log file for failure messages."""

    def __init__(
        self, command: Sequence[str], log_path: Path, env: dict[str, str] | None = None, cwd: Path | None = None
    ) -> None:
        self.command = list(command)
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            self.command,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env or node_env(),
            cwd=str(cwd or REPO),
            start_new_session=True,
        )

    @classmethod
    def module(
        cls,
        module: str,
        log_path: Path,
        params_file: Path | None = None,
        params: dict[str, Any] | None = None,
        env: dict[str, str] | None = None,
        name: str | None = None,
    ) -> NodeProcess:
        """`python -m corr_transfer.nodes.<module> --ros-args ...` (renamed to `name` if given)."""
        rename = ["-r", f"__node:={name}"] if name else []
        return cls(
            [PYTHON, "-m", f"corr_transfer.nodes.{module}", *ros_args(params_file, params), *rename], log_path, env
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_for_log(self, text: str, timeout: float = DISCOVERY_TIMEOUT) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.log():
                return True
            if not self.alive():
                return False
            time.sleep(0.1)
        return False

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> int:
        """Signal the node, then escalate; returns its exit status."""
        if self.alive():
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(5)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(5)
        self._log.close()
        return self.proc.returncode


def ros_args(params_file: Path | None = None, params: dict[str, Any] | None = None) -> list[str]:
    args = ["--ros-args"]
    if params_file is not None:
        args += ["--params-file", str(params_file)]
    for key, value in (params or {}).items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        args += ["-p", f"{key}:={value}"]
    return args


class RosClient:
    """An rclpy node in the test process, spun by a background thread."""

    def __init__(self, name: str = "test_client") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        pick_domain_id()
        self.context = Context()
        rclpy.init(context=self.context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._lock = threading.Lock()
        self.messages: dict[str, list] = {}
        self._clients: dict[tuple[type, str], Any] = {}
        self._answered: set[tuple[type, str]] = set()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, Exception):
            pass

    def close(self) -> None:
        import rclpy

        if self.context.ok():
            rclpy.shutdown(context=self.context)
        self._thread.join(5)
        self.executor.shutdown()
        self.node.destroy_node()

    # ------------------------------------------------------------------ topics

    def subscribe(self, topic: str, msg_type: type, qos=None, raw: bool = False) -> list:
        """Collect every message on `topic` (with its receive time) in self.messages[topic]."""
        from corr_transfer.nodes.common import LATCHED

        box = self.messages.setdefault(topic, [])

        def callback(msg):
            with self._lock:
                box.append((time.perf_counter(), msg))

        self.node.create_subscription(msg_type, topic, callback, qos or LATCHED, raw=raw)
        return box

    def wait_for(
        self,
        topic: str,
        count: int = 1,
        timeout: float = DISCOVERY_TIMEOUT,
        predicate: Callable[[Any], bool] | None = None,
    ) -> list:
        """Messages received on `topic` once at least `count` (matching `predicate`) are in."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                got = [m for _, m in self.messages.get(topic, []) if predicate is None or predicate(m)]
            if len(got) >= count:
                return got
            time.sleep(0.02)
        raise TimeoutError(f"{len(got)} of {count} message(s) on {topic} within {timeout} s")

    def clear(self, topic: str) -> None:
        with self._lock:
            self.messages.get(topic, []).clear()

    def publisher(self, topic: str, msg_type: type, qos=None):
        from corr_transfer.nodes.common import RELIABLE

        return self.node.create_publisher(msg_type, topic, qos or RELIABLE)

    def wait_for_subscribers(self, publisher, count: int = 1, timeout: float = DISCOVERY_TIMEOUT) -> None:
        deadline = time.monotonic() + timeout
        while publisher.get_subscription_count() < count:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no subscriber on {publisher.topic_name} within {timeout} s")
            time.sleep(0.05)

    def wait_for_publishers(self, topic: str, count: int = 1, timeout: float = DISCOVERY_TIMEOUT) -> None:
        deadline = time.monotonic() + timeout
        while self.node.count_publishers(topic) < count:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no publisher on {topic} within {timeout} s")
            time.sleep(0.05)

    # ---------------------------------------------------------------- services

    def call(self, srv_type: type, name: str, request=None, timeout: float = DISCOVERY_TIMEOUT):
        """Call a service and return its response (waits for the server first).

        A new client's first request is sent again every FIRST_CALL_RESEND s until one is
        answered: Fast DDS can drop the reply when the server's response writer has not yet
        matched this client's response reader (ros2/rmw_fastrtps#392; the server waits only
        100 ms for it), which a loaded CI machine hits now and then. Once a reply has arrived
        the route is matched, so later calls are sent exactly once.
        """
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        client = self._clients[key]
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {name} not available within {timeout} s")
        request = request if request is not None else srv_type.Request()
        first = key not in self._answered
        futures = [client.call_async(request)]
        deadline = time.monotonic() + timeout
        resend_at = time.monotonic() + FIRST_CALL_RESEND
        while not any(f.done() for f in futures):
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError(f"service {name} did not answer within {timeout} s ({len(futures)} request(s) sent)")
            if first and now > resend_at:
                futures.append(client.call_async(request))
                resend_at = now + FIRST_CALL_RESEND
            time.sleep(0.005)
        self._answered.add(key)
        return next(f for f in futures if f.done()).result()

    def trigger(self, name: str, timeout: float = DISCOVERY_TIMEOUT):
        from std_srvs.srv import Trigger

        return self.call(Trigger, name, timeout=timeout)

    def set_parameters(self, node_name: str, timeout: float = DISCOVERY_TIMEOUT, **values):
        """Set parameters of a remote node; returns the list of SetParametersResult."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request()
        request.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        return self.call(SetParameters, f"/{node_name}/set_parameters", request, timeout).results

    def set_parameters_atomically(self, node_name: str, timeout: float = DISCOVERY_TIMEOUT, **values):
        """Set parameters of a remote node in one call (all or none); returns the SetParametersResult."""
        from rcl_interfaces.srv import SetParametersAtomically
        from rclpy.parameter import Parameter

        request = SetParametersAtomically.Request()
        request.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        return self.call(SetParametersAtomically, f"/{node_name}/set_parameters_atomically", request, timeout).result


def joint_state(names: Sequence[str], positions: Sequence[float], stamp: float):
    from sensor_msgs.msg import JointState

    from corr_transfer.data.states import split_seconds

    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = split_seconds(stamp)
    msg.name = list(names)
    msg.position = [float(p) for p in positions]
    return msg


def odometry(x: float, y: float, yaw: float, stamp: float):
    from nav_msgs.msg import Odometry

    from corr_transfer.data.states import quaternion_from_yaw, split_seconds

    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = split_seconds(stamp)
    msg.header.frame_id = "odom"
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
    qx, qy, qz, qw = quaternion_from_yaw(float(yaw))
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = qx, qy, qz, qw
    return msg


def train_synthetic_model(path: Path, seed: int = 0, steps: int = 60) -> Path:
    """A tiny model on the analytic 3-robot set (base, arm2, arm3): seconds, not minutes."""
    from corr_transfer.data import synthetic
    from corr_transfer.model.checkpoint import save_model
    from corr_transfer.model.training import TrainConfig, train

    demos = [synthetic.demonstrate(t, start_time=10.0 * i) for i, t in enumerate(synthetic.tasks(6, seed=seed))]
    import torch

    torch.set_num_threads(1)
    # Small layers: the tests check plumbing, not accuracy, on two shared cores.
    config = TrainConfig(
        steps=steps,
        eval_every=20,
        batch_size=8,
        targets_per_sample=4,
        seed=seed,
        encoder_layers=(32, 64, 64),
        decoder_layers=(64, 64),
    )
    result = train(demos, synthetic.robot_set(), config, progress=False)
    return save_model(result.model, path)


def train_experiment_model(path: Path, experiment: str = "C", tasks: int = 3, steps: int = 60) -> Path:
    """A tiny model on a few real PyBullet demonstrations of a sim experiment (plumbing, not accuracy)."""
    import torch

    from corr_transfer.model.checkpoint import save_model
    from corr_transfer.model.training import TrainConfig, train
    from corr_transfer.sim.experiments import EXPERIMENTS

    exp = EXPERIMENTS[experiment]
    demos = [exp.demonstrate(task) for task in exp.train_tasks()[:tasks]]
    torch.set_num_threads(1)
    config = TrainConfig(
        steps=steps,
        eval_every=20,
        batch_size=4,
        targets_per_sample=4,
        validation_fraction=0.0,
        encoder_layers=(32, 64, 64),
        decoder_layers=(64, 64),
    )
    return save_model(train(demos, exp.robot_set(), config, progress=False).model, path)


def proc_sample(pid: int) -> tuple[float, float]:
    """(RSS MiB, CPU seconds) of a process, from /proc."""
    with open(f"/proc/{pid}/status") as f:
        rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024.0
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return rss, (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def feed_joint_states(
    publisher, names: Sequence[str], rate: float, seconds: float, pid: int | None = None, sample_every: float = 1.0
) -> tuple[int, float, list[tuple[float, float, float]]]:
    """Publish JointState at `rate` Hz for `seconds`, stamped with the wall clock when sent.

    Catches up in bursts when this process is descheduled, so the count sent matches the
    rate. Returns (messages sent, wall seconds, [(elapsed, RSS MiB, CPU s) of `pid` each
    `sample_every` seconds]).
    """
    import math

    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.name = list(names)
    period = 1.0 / rate
    samples: list[tuple[float, float, float]] = []
    sent = 0
    start = time.perf_counter()
    next_sample = start
    while True:
        now = time.perf_counter()
        elapsed = now - start
        if elapsed >= seconds:
            break
        due = int(elapsed / period) + 1
        while sent < due:
            t = time.time()
            msg.header.stamp.sec, msg.header.stamp.nanosec = int(t), int((t % 1) * 1e9)
            msg.position = [0.5 * math.sin(t + k) for k in range(len(names))]
            publisher.publish(msg)
            sent += 1
        if pid is not None and now >= next_sample:
            samples.append((elapsed, *proc_sample(pid)))
            next_sample += sample_every
        time.sleep(max(0.0, start + sent * period - time.perf_counter()))
    return sent, time.perf_counter() - start, samples


def bridge_events(client: RosClient) -> list[dict]:
    """Every bridge_node ~/events record received so far (the client must subscribe to /bridge_node/events)."""
    import json

    return [json.loads(m.data) for m in client.wait_for("/bridge_node/events", 0)]


def wait_bridge_event(client: RosClient, event: str, since: int, timeout: float = 120.0, **fields) -> dict:
    """The first bridge event of this kind (with these fields) after the first `since` events."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for record in bridge_events(client)[since:]:
            if record["event"] == event and all(record.get(k) == v for k, v in fields.items()):
                return record
        time.sleep(0.02)
    raise TimeoutError(f"no bridge event '{event}' {fields or ''} within {timeout} s")


def published_type(log: str) -> str:
    """The controller_state type a bridge_node's log says it publishes (its environment decides, not the test
    process's: whether control_msgs is importable there)."""
    import re

    return re.search(r"publishing (\w+/msg/\w+)", log).group(1)
