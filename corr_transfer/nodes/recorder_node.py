"""recorder_node: record demonstrations as rosbag2 MCAP bags, one bag per demonstration.

Subscribes
    every state_topic of the robot set in `robots` (or of the robots named in `record`),
    as the publishers offer them: reliable when every publisher is reliable, best effort
    otherwise (like `ros2 bag record`). Messages are kept serialised (raw CDR) as received.
    With `skip_bad` (the default) a message that gives no state is not written: the check is
    the dataset reader's and transfer_node's (corr_transfer.data.states.state_from_message: a
    JointState lacking a joint or holding NaN, an Odometry whose orientation is no rotation, ...);
    a throttled warning names each kind of fault under its own text, and ~/stop counts them.

Services (std_srvs/Trigger)
    ~/start   open a new bag in `output`, labelled with the `task` parameter under
              `corr_transfer.task` (so robots demonstrated apart pair up in the dataset).
              It first subscribes to topics whose publishers have just appeared and waits
              (at most `match_timeout`) until they are matched, so that a demonstration
              started right after ~/start is recorded from its first message; the response
              names the topics with no publisher yet or still unmatched.
    ~/stop    close it. Messages already received (queued but not yet handled) and those
              published before the request are drained into the bag first: nothing
              received before ~/stop is lost. A bag is written to `<name>.partial` and
              renamed when complete (corr_transfer.data.bag_writer.BagWriter), so a dataset
              reader never sees half a bag.

Crashes
    Every message the recorder has taken in is in the bag file within `flush_period`
    seconds (plus at most 0.1 s of timer delay), so a recorder killed outright (SIGKILL,
    the OOM killer, a crash in native code) loses only the last moment. (The file is
    fsynced only when the bag is closed: a power cut can also lose what the OS had not
    yet written back.) The `.partial` bag it leaves is recovered into a
    complete bag the next time a recorder starts on that folder (and on every ~/start):
    named as it would have been (or `<name>_recovered`), with its task label, QoS and
    message counts; nothing already recorded is overwritten or deleted. A `.partial`
    that another live recorder is writing is left alone (it holds a lock on the file).

Each topic is recorded with the QoS its publisher offered, so `ros2 bag play` offers it
the same way again. The bag's record time is the receive time; the dataset reader uses
the messages' header stamps.

Publishes
    /diagnostics  diagnostic_msgs/DiagnosticArray every `diagnostics_period` s: the bag writer's
                  state (idle, or recording to which bag, messages per topic, messages not yet
                  flushed to the file and for how long), messages left out by kind, topics with
                  no publisher, the last bag written and the last error. WARN while a topic
                  gives nothing or messages are being left out, ERROR when the node cannot
                  record (no robot set, a bad flush_period); WARN also after a ~/stop that wrote
                  no bag (until the next bag is written).

Parameters set at run time are checked together first: a call that holds one bad value changes
nothing.
"""

from __future__ import annotations

import math
import re
import sys
import time
from pathlib import Path

from rclpy.node import Node
from std_srvs.srv import Trigger

from corr_transfer.data.bag_writer import BagWriter
from corr_transfer.data.bags import PARTIAL_SUFFIX, RECOVERING_SUFFIX, BagError
from corr_transfer.data.repair import repair_folder
from corr_transfer.nodes.common import (
    DIAG_ERROR,
    DIAG_OK,
    DIAG_WARN,
    SERVICE_QOS,
    Diagnostics,
    Throttle,
    declare_parameters,
    log_response,
    refusal,
    resolve_config,
    run,
    wall_timer,
)
from corr_transfer.nodes.node_parameters import RecorderParameters
from corr_transfer.nodes.recorder_subscriptions import StateSubscriptions, TopicRecorder
from corr_transfer.robots import RobotSetError, load_robot_set

NAME = "recorder_node"


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", text).strip("_") or "demo"


class RecorderNode(StateSubscriptions, Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NAME, **kwargs)
        self.parameters = p = declare_parameters(self, RecorderParameters)
        self.robots_file = p.robots
        self.output = Path(p.output).expanduser()
        self.task = p.task
        record = p.record
        self.prefix = p.prefix
        self.depth = int(p.depth)
        self.stop_grace = float(p.stop_grace)
        self.stop_timeout = float(p.stop_timeout)
        self.match_timeout = float(p.match_timeout)
        self.flush_period = float(p.flush_period)
        self.skip_bad = p.skip_bad
        diagnostics_period = float(p.diagnostics_period)
        self._throttle = Throttle()
        self._last_bag = ""  # the last ~/stop's outcome, for /diagnostics
        self._last_error = ""
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.topics: list[TopicRecorder] = []
        self.subset = False
        self.error = ""
        try:
            if not self.robots_file:
                raise RobotSetError("no robot set: set the 'robots' parameter to a robot-set YAML file")
            robots = load_robot_set(resolve_config(self.robots_file))
            wanted = [n.strip() for n in record.split(",") if n.strip()] or robots.names
            self.topics = [TopicRecorder(robots[n]) for n in wanted]
            self.subset = len(self.topics) < len(robots)
        except (RobotSetError, KeyError) as exc:
            self.error = str(exc).strip('"')
            self.get_logger().error(self.error)
        if not _valid_period(self.flush_period):
            text = f"flush_period must be a number of seconds >= 0 (got {self.flush_period})"
            self.error = self.error or text
            self.get_logger().error(text)
        self.writer: BagWriter | None = None
        self.bag_path: Path | None = None
        self._stop_ns: int | None = None
        self._start_ns = 0
        self.diagnostics = Diagnostics(self, self._diagnostics, diagnostics_period) if diagnostics_period > 0 else None
        self.create_service(Trigger, "~/start", self._srv_start, qos_profile=SERVICE_QOS)
        self.create_service(Trigger, "~/stop", self._srv_stop, qos_profile=SERVICE_QOS)
        self._discover()
        wall_timer(self, 0.5, self._discover)
        # Writes bound the wait while messages flow; this bounds it in quiet spells too.
        wall_timer(self, 0.1, self._flush_tick)
        self._recover()
        names = ", ".join(f"{t.robot.name} ({t.robot.state_topic})" for t in self.topics) or "nothing"
        self.get_logger().info(
            f"ready: recording {names} into {self.output} on ~/start .. ~/stop "
            f"(flushed to disk every {self.flush_period:g} s)"
        )

    def _on_set_parameters(self, params):
        """Check every value of the call first; apply them only if all are good (nothing half-applied)."""
        from rcl_interfaces.msg import SetParametersResult

        why, self.parameters = refusal(self.parameters, params)
        if why is not None:
            return SetParametersResult(successful=False, reason=why + " (nothing was changed)")
        for p in params:
            if p.name == "task":
                self.task = str(p.value)
            elif p.name == "output":
                self.output = Path(str(p.value)).expanduser()
            elif p.name == "prefix":
                self.prefix = str(p.value)
            elif p.name in ("stop_grace", "stop_timeout", "match_timeout"):
                setattr(self, p.name, float(p.value))
            elif p.name == "skip_bad":
                self.skip_bad = bool(p.value)
            elif p.name == "flush_period":
                self.flush_period = float(p.value)
                if self.writer is not None:
                    self.writer.flush_period = self.flush_period
            else:
                continue
            self.get_logger().info(f"{p.name} = {p.value}")
        return SetParametersResult(successful=True)

    def _diagnostics(self) -> list:
        silent = [t.robot.state_topic for t in self.topics if t.subscription is None]
        skipped = {
            f"left out on {t.robot.state_topic}": ", ".join(f"{n} {k}" for k, n in sorted(t.skipped.items()))
            for t in self.topics
            if t.skipped
        }
        values = {
            "output": str(self.output),
            "flush period (s)": self.flush_period,
            "topics without a publisher": ", ".join(silent) or "none",
            "last bag": self._last_bag or "none",
            "last error": self.error or self._last_error or "none",
            **skipped,
        }
        if self.writer is not None:
            pending, age = self.writer.unflushed()
            values.update(
                {
                    "bag": str(self.bag_path),
                    "messages not yet in the file": pending,
                    "oldest unflushed message age (s)": age,
                    **{f"messages from {t.robot.name}": t.count for t in self.topics},
                }
            )
        if self.error:
            level, message = DIAG_ERROR, f"cannot record: {self.error}"
        elif self.writer is None:
            level, message = (
                (DIAG_WARN, f"idle; the last ~/stop wrote no bag: {self._last_error}")
                if self._last_error
                else (DIAG_OK, "idle")
            )
        else:
            quiet = [t.robot.name for t in self.topics if not t.count]
            level, message = DIAG_OK, f"recording to {self.bag_path.name}"
            if quiet or skipped:
                level = DIAG_WARN
                message += "".join(
                    [
                        f"; nothing yet from {', '.join(quiet)}" if quiet else "",
                        "; leaving out unusable messages" if skipped else "",
                    ]
                )
        return [("recording", level, message, values)]

    # ------------------------------------------------------------- crash safety

    def _flush_tick(self) -> None:
        if self.writer is not None:
            self.writer.flush_if_due()

    def _recover(self) -> None:
        """Turn `.partial` bags that dead recorders left in the output folder into complete bags
        (the step `corr-transfer repair FOLDER` runs: corr_transfer.data.repair.repair_folder)."""
        own = self.writer.staging if self.writer is not None else None
        for outcome in repair_folder(self.output, skip=[own] if own else ()):
            if outcome.status == "in use":
                self.get_logger().info(f"left {outcome.path} alone: another recorder is writing it")
            elif outcome.status == "failed":
                self.get_logger().error(f"could not recover {outcome.path}, left it as it is: {outcome.text}")
            elif outcome.status == "repaired":
                self.get_logger().warning(f"recovered an unfinished recording: {outcome.text}")

    # --------------------------------------------------------------------- services

    def _next_path(self) -> Path:
        base = _safe(self.prefix or self.task or "demo")
        if self.subset:  # robots recorded apart: say whose bag it is
            base += "_" + "+".join(t.robot.name for t in self.topics)
        n = 0
        while True:
            path = self.output / f"{base}_{n:03d}"
            if not any(
                p.exists()
                for p in (
                    path,
                    path.with_name(path.name + PARTIAL_SUFFIX),
                    path.with_name(path.name + RECOVERING_SUFFIX),
                )
            ):
                return path
            n += 1

    def _srv_start(self, request, response):
        if self.error:
            response.success, response.message = False, self.error
        elif self.writer is not None:
            response.success, response.message = False, f"already recording to {self.bag_path}; call ~/stop first"
        else:
            self._recover()  # the output folder may have changed, or another recorder died meanwhile
            try:
                path = self._next_path()
                self.writer = BagWriter(path, task=self.task or None, flush_period=self.flush_period)
            except (BagError, OSError) as exc:
                response.success, response.message = False, f"cannot open a bag in {self.output}: {exc}"
            else:
                unmatched = self._match_publishers()
                self.bag_path, self._stop_ns, self._start_ns = path, None, time.time_ns()
                for topic in self.topics:
                    topic.count = 0
                    topic.skipped = {}
                silent = [t.robot.state_topic for t in self.topics if t.subscription is None]
                response.success = True
                response.message = (
                    f"recording {', '.join(t.robot.name for t in self.topics)} to {path}"
                    + (f" (task '{self.task}')" if self.task else " (no task label)")
                    + (f"; no publisher yet on {', '.join(silent)}" if silent else "")
                    + (
                        f"; not matched with its publishers within {self.match_timeout:g} s: "
                        f"{', '.join(unmatched)} (messages before the match are lost)"
                        if unmatched
                        else ""
                    )
                )
        log_response(self, "~/start", response)
        return response

    def _srv_stop(self, request, response):
        if self.writer is None:
            response.success, response.message = False, "not recording; call ~/start first"
            log_response(self, "~/stop", response)
            return response
        # Everything published up to now belongs to this demonstration: drain until it has arrived.
        self._stop_ns = time.time_ns()
        begin = time.monotonic()
        for topic in self.topics:
            topic.seen_after_stop = False
        while True:
            self._drain()
            now = time.monotonic()
            pending = [
                t
                for t in self.topics
                if t.subscription is not None
                and not t.seen_after_stop
                and now - max(t.last_received, begin) < self.stop_grace
            ]
            if not pending or now - begin > self.stop_timeout:
                break
            time.sleep(0.005)
        path = self.bag_path
        response.success, response.message = self._finish()
        self._last_bag, self._last_error = (str(path), "") if response.success else (self._last_bag, response.message)
        log_response(self, "~/stop", response)
        return response

    def _finish(self) -> tuple[bool, str]:
        writer, path = self.writer, self.bag_path
        self.writer, self._stop_ns = None, None
        counts = {t.robot.name: t.count for t in self.topics}
        skipped = "; ".join(
            f"{t.robot.state_topic}: " + ", ".join(f"{n} {k}" for k, n in sorted(t.skipped.items()))
            for t in self.topics
            if t.skipped
        )
        skipped = f"; left out as unusable: {skipped}" if skipped else ""
        if not any(counts.values()):
            writer.abort()
            topics = ", ".join(t.robot.state_topic for t in self.topics)
            return False, f"no {'usable ' if skipped else ''}messages received on {topics}; nothing written{skipped}"
        try:
            writer.close()
        except Exception as exc:  # the data stays in the .partial folder; the next start recovers it
            return False, f"could not finish {path}: {exc!r}; its data is kept in {writer.staging}"
        missing = [n for n, c in counts.items() if not c]
        return True, (
            f"wrote {path}: "
            + ", ".join(f"{n} {c} messages" for n, c in counts.items() if c)
            + (f"; nothing from {', '.join(missing)}" if missing else "")
            + skipped
        )

    def close(self) -> None:
        """On shutdown, keep what was recorded rather than lose the demonstration."""
        if self.writer is not None:
            self._drain()
            ok, text = self._finish()
            if ok:
                self.get_logger().info(f"stopped while recording: {text}")
            else:
                self.get_logger().warning(f"stopped while recording: {text}")


def _valid_period(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value >= 0


def main(args: list[str] | None = None) -> int:
    return run(RecorderNode, args)


if __name__ == "__main__":
    sys.exit(main())
