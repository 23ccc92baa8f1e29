"""What transfer_node reports: its counters (observations received and skipped, conditionings and
their timings, the last result and error), the ~/status record they make (JSON, and the typed
TransferStatus beside it) and its /diagnostics entries.

The node hands over what it is (a Snapshot: lifecycle state, model, sources, buffers) and each
target's state (TargetReport); nothing here reaches into the node.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from typing import Any

import numpy as np

from corr_transfer.nodes.common import DIAG_ERROR, DIAG_OK, DIAG_WARN
from corr_transfer.robots import Robot, RobotSet

ERROR_SHOWN = 30.0  # seconds an error stays in the conditioning diagnostics


@dataclasses.dataclass
class Counters:
    """What the node counts as it runs. Skips are counted since the last reset, the rest since start;
    lags and conditioning times since the last status."""

    conditionings: int = 0
    received: int = 0
    skipped: int = 0
    last_skip: str = ""
    lags: deque = dataclasses.field(default_factory=lambda: deque(maxlen=5000))
    condition_ms: deque = dataclasses.field(default_factory=lambda: deque(maxlen=1000))
    last_condition_ms: float | None = None
    last_condition_stamp: float = 0.0  # node clock (s) of the last conditioning; 0: none yet
    last_result: str = ""
    error: tuple[str, float] = ("", -1e9)  # (text, steady seconds)

    def count_conditioning(self, start: float, now: float) -> float:
        """Count a conditioning that began at perf_counter() `start` (`now`: the node's clock, s); its
        duration (ms)."""
        self.conditionings += 1
        took = 1e3 * (time.perf_counter() - start)
        self.condition_ms.append(took)
        self.last_condition_ms = took
        self.last_condition_stamp = now
        return took

    def skip(self, text: str) -> None:
        self.skipped += 1
        self.last_skip = text

    def reset_skips(self) -> None:
        self.skipped, self.last_skip = 0, ""

    def set_error(self, text: str) -> None:
        self.error = (text, time.monotonic())

    def recent_error(self) -> str:
        return self.error[0] if time.monotonic() - self.error[1] < ERROR_SHOWN else ""


@dataclasses.dataclass
class Snapshot:
    """The node as its reports show it."""

    lifecycle: str
    model: Any  # the loaded model, or None
    model_path: str
    model_error: str
    source: str  # as the parameters name it: `sources`, or `source`
    robots_file: str
    robot_set: RobotSet | None
    online: bool
    held: int
    decimations: int
    source_publishers: int
    buffer_size: int
    buffer_capacity: int
    queue_depth: int


@dataclasses.dataclass
class TargetReport:
    """One target robot as its diagnostics show it."""

    robot: Robot
    state: np.ndarray | None
    why: str  # why its current state is unknown ('' when known)
    output: str  # what happened to its last trajectory
    tracker: Any = None  # its PathTracker, or None
    tracker_note: str = ""
    controller_results: dict[str, str] = dataclasses.field(default_factory=dict)  # action -> latest result
    controller_failure: str = ""  # the failed results of its controllers' latest goals


def stats(values) -> dict | None:
    if not len(values):
        return None
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
        "n": int(len(values)),
    }


def status_record(snap: Snapshot, counts: Counters) -> tuple[dict, dict]:
    """(the ~/status JSON record, the typed status's record: the same plus what the JSON leaves out);
    the lags and conditioning times are taken (cleared)."""
    lags, times = np.array(counts.lags), np.array(counts.condition_ms)
    counts.lags.clear()
    counts.condition_ms.clear()
    record = {
        "model": snap.model_path,
        "source": snap.source,
        "online": snap.online,
        "lifecycle": snap.lifecycle,
        "held": snap.held,
        "received": counts.received,
        "skipped": counts.skipped,
        # Publishers of the source topic matched now: 0 means nothing this node would hear.
        "source_publishers": snap.source_publishers,
        "decimations": snap.decimations,
        "conditionings": counts.conditionings,
        "lag_s": stats(lags),
        "condition_ms": stats(times),
        "error": snap.model_error,
        # What the last ~/condition, online conditioning or Condition request did, or why not (a refusal's reason).
        "last_result": counts.last_result[:1000],
    }
    typed = {
        **record,
        "buffer_capacity": snap.buffer_capacity,
        "queue_depth": snap.queue_depth,
        "last_skip": counts.last_skip,
        "last_condition_ms": counts.last_condition_ms,
        "last_condition_stamp": counts.last_condition_stamp,
        "model_loaded": snap.model is not None,
    }
    return record, typed


def diagnostics(snap: Snapshot, counts: Counters, targets: list[TargetReport]) -> list:
    """[(what, level, message, {key: value})] for common.Diagnostics: the model, conditioning, each target."""
    entries = []
    loaded = snap.model is not None
    if snap.lifecycle == "unconfigured":
        level = DIAG_ERROR if snap.model_error.startswith("configure failed") else DIAG_WARN
    else:
        level = DIAG_OK if loaded and not snap.model_error else DIAG_WARN
    message = f"{snap.lifecycle}: " + (snap.model_error or f"model loaded, source '{snap.source}'")
    entries.append(
        (
            "model",
            level,
            message,
            {
                "lifecycle state": snap.lifecycle,
                "model loaded": loaded,
                "model": snap.model_path or "none",
                "method": getattr(snap.model, "method", "") if loaded else "",
                "source": snap.source,
                "robot set": snap.robots_file or ("the model's" if loaded else "none"),
                "robots": ", ".join(snap.robot_set.names) if snap.robot_set else "",
            },
        )
    )
    recent_error = counts.recent_error()
    last = counts.last_condition_ms
    entries.append(
        (
            "conditioning",
            DIAG_WARN if recent_error else DIAG_OK,
            recent_error or (f"last condition {last:.1f} ms" if last is not None else "no condition yet"),
            {
                "last condition latency (ms)": last if last is not None else "none",
                "conditionings": counts.conditionings,
                "online": snap.online,
                "observations held": snap.held,
                "buffer size": snap.buffer_size,
                "source queue depth": snap.queue_depth,
                "observations received": counts.received,
                "messages skipped": counts.skipped,
                "last skip": counts.last_skip or "none",
                "buffer decimations": snap.decimations,
                "source publishers": snap.source_publishers,
                "last result": counts.last_result[:500] or "none",
                "last error": counts.error[0] or "none",
            },
        )
    )
    for t in targets:
        values = {
            "current state": "unknown" if t.state is None else " ".join(f"{v:.4g}" for v in t.state),
            "state topic": t.robot.state_topic,
            "last output": t.output[:500],
        }
        if t.tracker is not None:
            values["tracker"] = t.tracker.status
            values["tracker note"] = t.tracker_note
            values["cmd_vel (v, w)"] = f"{t.tracker.v:.3f} {t.tracker.w:.3f}"
        values.update(t.controller_results)
        warn = (
            t.output.startswith(("refused", "not sent"))
            or "stopped: no odometry" in t.tracker_note
            or t.controller_failure
        )
        message = t.why or t.output[:200]
        if t.controller_failure:
            message = f"{t.controller_failure}; {message}"[:200]
        entries.append((f"target {t.robot.name}", DIAG_WARN if warn else DIAG_OK, message, values))
    return entries
