"""transfer_node's parameters: their declarations (descriptions, ranges, choices, which are read-only)
and the checks a set-parameters call passes as a whole before any of it is applied.

transfer_node declares them through `declare_parameters` and validates each call through `validate`;
applying what was validated (swapping models, moving the model, new publishers) is the node's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from corr_transfer.data.conditioning import parse_names, parse_phases, parse_weights
from corr_transfer.data.limits import POLICIES
from corr_transfer.data.tracking import TrackerSettings
from corr_transfer.model.choices import DEVICES
from corr_transfer.model.device import resolve_device
from corr_transfer.model.errors import DeviceError
from corr_transfer.model.knots import MIN_KNOTS, RECOMMENDED_KNOTS
from corr_transfer.nodes.common import declare

MAX_POINTS = 100000  # the `points` parameter's maximum, also for Condition requests
# Parameters held under another attribute name (node.model is the loaded model).
ATTRIBUTES = {"model": "model_path"}
ONLINE_STARTS = ("first_publication", "first_observation")
# Parameters a change of which loads and checks the model and its sources again (node._prepare, _apply).
SOURCE_PARAMETERS = ("model", "source", "robots", "sources", "source_weights")
CONTROLLER_INTERFACES = ("topic", "action")
LOADED = ("inactive", "active")  # the lifecycle states in which a model may be loaded


def declare_parameters(node) -> dict:
    """Declare every parameter of `node`, with its range or choices; the read-only ones are returned (and set
    on the node as attributes of their names), the rest set on the node (ATTRIBUTES: under another name)."""

    def p(name, default, text, read_only=False, **limits):
        value = declare(node, name, default, text, read_only, **limits)
        if not read_only:
            setattr(node, ATTRIBUTES.get(name, name), value)
        return value

    p(
        "model",
        "",
        "path of the model file (.safetensors) to transfer with; several, comma-separated: their average",
    )
    p("source", "", "name of the source robot, as in the model's robot set")
    p(
        "sources",
        "",
        "several source robots, comma-separated (e.g. arm2,base): one subscription each, their latents "
        "blended; empty: `source` alone",
    )
    p(
        "source_weights",
        "",
        "blend weights of `sources`, NAME=W,... (one positive number each, normalised to sum 1); "
        "empty: each source's share of the observations conditioned on",
    )
    p(
        "robots",
        "",
        "robot-set file matching the model's robots, adding what real robots need (controllers, "
        "cmd_vel_topic, limits); empty: the model's own robot set",
    )
    p("online", False, "re-condition and republish as observations arrive")
    p("points", 100, "points per published trajectory", minimum=2, maximum=MAX_POINTS)
    p(
        "decode_knots",
        0,
        f"0: decode every point (as `corr-transfer transfer`); else run the decoders at this many evenly "
        f"spaced phases (at least {MIN_KNOTS}) and pass a cubic spline through them to the `points`, for "
        f"speed at many points ({RECOMMENDED_KNOTS}: within a few percent of the predicted std)",
        minimum=0,
        maximum=MAX_POINTS,
    )
    p("min_observations", 1, "online mode: observations needed before the first publication", minimum=1)
    p(
        "online_min_phase",
        0.0,
        "online mode: publish once the source has reached this phase",
        minimum=0.0,
        maximum=10.0,
    )
    p("online_start", "first_publication", "online mode: start of the trajectories", choices=ONLINE_STARTS)
    p(
        "max_conditioning",
        100,
        "most observations given to the model (spread evenly over those held; 0: all)",
        minimum=0,
    )
    p(
        "condition_phases",
        "",
        "comma-separated phases to condition at (nearest observations); empty: all observations",
    )
    p(
        "max_phase",
        1.5,
        "observations past this phase are skipped (the source ran longer than demonstrated)",
        minimum=0.0,
    )
    p("start_delay", 0.0, "~/condition: seconds from now to the trajectories' start", minimum=0.0, maximum=3600.0)
    p("publish_std", True, "also publish the standard deviations on ~/<robot>/std (Float64MultiArray)")
    p(
        "limit_policy",
        "clip",
        "generated values outside the robot set's joint_limits: 'clip' them, or 'refuse' that robot's trajectory",
        choices=POLICIES,
    )
    p(
        "max_stamp_age",
        60.0,
        "skip observations stamped more than this many seconds before the node's clock "
        "(0: no check; replay old bags with use_sim_time)",
        minimum=0.0,
    )
    p(
        "max_stamp_lead",
        1.0,
        "skip observations stamped more than this many seconds after the node's clock (0: no check)",
        minimum=0.0,
    )
    p(
        "approach_time",
        1.0,
        "seconds in which a trajectory goes from the target's current state to the "
        "generated one (0: start at the generated start)",
        minimum=0.0,
        maximum=600.0,
    )
    p(
        "require_current_state",
        True,
        "refuse a target's trajectory while its current state is unknown (false: splice it onto the last "
        "one sent, or start it at the generated start and say so: a real controller's reference then jumps)",
    )
    p(
        "max_state_age",
        1.0,
        "a target state stamped more than this many seconds before the node's clock "
        "counts as unknown (0: the latest one counts, however old)",
        minimum=0.0,
    )
    p(
        "lead_time",
        0.1,
        "seconds from publishing a trajectory to its first point: time for it to reach the controller, "
        "which interpolates from its reference to that point (must be > 0)",
        minimum=0.001,
        maximum=10.0,
    )
    p(
        "odom_timeout",
        1.0,
        "path tracker: seconds without odometry (steady clock) before it stops the base",
        minimum=0.0,
    )
    p(
        "lookahead_time",
        TrackerSettings.lookahead_time,
        "path tracker: seconds ahead on the path it steers to",
        minimum=0.0,
        maximum=10.0,
    )
    p(
        "goal_tolerance",
        TrackerSettings.goal_tolerance,
        "path tracker: metres from the path's end at which it stops",
        minimum=0.001,
        maximum=10.0,
    )
    p(
        "device",
        "auto",
        "where inference runs: auto (CUDA when torch sees a GPU, else the CPU), cpu or cuda; "
        "a device this machine lacks is refused",
        choices=DEVICES,
    )
    d = {
        "online_rate": p(
            "online_rate",
            20.0,
            "online mode: most re-conditionings per second (Hz)",
            True,
            minimum=0.01,
            maximum=1000.0,
        ),
        "queue_depth": p(
            "queue_depth",
            50,
            "source subscription queue (sensor-data QoS, best effort): "
            "messages that may wait while the node conditions",
            True,
            minimum=1,
            maximum=100000,
        ),
        "buffer_size": p(
            "buffer_size",
            20000,
            "most observations held per source; beyond, every second one is dropped",
            True,
            minimum=16,
            maximum=10_000_000,
        ),
        "model_topic": p(
            "model_topic",
            "",
            "std_msgs/String topic announcing new model paths to switch to (e.g. /trainer_node/model); empty: none",
            True,
        ),
        "threads": p(
            "threads",
            1,
            "torch CPU threads for inference (small networks: 1 is fastest)",
            True,
            minimum=1,
            maximum=256,
        ),
        "status_rate": p(
            "status_rate", 1.0, "~/status messages per second (0: none)", True, minimum=0.0, maximum=100.0
        ),
        "diagnostics_period": p(
            "diagnostics_period",
            1.0,
            "seconds between /diagnostics messages (0: none)",
            True,
            minimum=0.0,
            maximum=3600.0,
        ),
        "control_rate": p(
            "control_rate",
            20.0,
            "path tracker: velocity commands per second (Hz)",
            True,
            minimum=1.0,
            maximum=1000.0,
        ),
        "controller_interface": p(
            "controller_interface",
            "topic",
            "with controllers in the robot set: "
            "'topic' (<controller>/joint_trajectory) or 'action' (FollowJointTrajectory "
            "goals; needs control_msgs, else the topic)",
            True,
            choices=CONTROLLER_INTERFACES,
        ),
        "autostart": p(
            "autostart",
            True,
            "configure and activate at start-up (false: wait for the lifecycle transitions)",
            True,
        ),
    }
    for name in (
        "online_rate",
        "queue_depth",
        "buffer_size",
        "model_topic",
        "control_rate",
        "controller_interface",
        "autostart",
    ):
        setattr(node, name, d[name])
    return d


def check_values(values: Mapping[str, Any]) -> str | None:
    """Why these new values are not acceptable, or None (nothing is applied here)."""
    for name, value in values.items():
        if name == "condition_phases":
            try:
                parse_phases(str(value))
            except ValueError as exc:
                return str(exc)
        elif name == "sources" and str(value).strip():
            try:
                parse_names(str(value), name)
            except ValueError as exc:
                return str(exc)
        elif name == "source_weights":
            try:
                parse_weights(str(value), name)
            except ValueError as exc:
                return str(exc)
        elif name == "online_start" and value not in ONLINE_STARTS:
            return f"online_start must be one of {', '.join(ONLINE_STARTS)}, got '{value}'"
        elif name == "limit_policy" and value not in POLICIES:
            return f"limit_policy must be one of {', '.join(POLICIES)}, got '{value}'"
        elif name == "device":
            try:
                resolve_device(str(value))
            except DeviceError as exc:
                return str(exc)  # names the device and why
        elif name == "points" and int(value) < 2:
            return "points must be at least 2"
        elif name == "decode_knots" and 0 < int(value) < MIN_KNOTS:
            return f"decode_knots must be 0 (decode every point) or at least {MIN_KNOTS}, got {int(value)}"
        elif isinstance(value, float) and not math.isfinite(value):
            return f"{name} must be finite, got {value}"
    return None


def validate(
    values: Mapping[str, Any], current: Mapping[str, Any], lifecycle: str, prepare: Callable[..., tuple]
) -> tuple[str | None, tuple | None]:
    """A set-parameters call checked as a whole: (why it is refused or None, what `prepare` made of the
    model and sources when the call changes them while a model may be loaded, else None).

    `current` holds the node's values of SOURCE_PARAMETERS and `device` (by parameter name); `prepare`
    is the node's _prepare(path, source, robots, force=, sources=, weights=, device=), which loads and
    checks without changing anything and raises ValueError saying why not.
    """
    why = check_values(values)
    if why is not None or lifecycle not in LOADED or not set(SOURCE_PARAMETERS) & set(values):
        return why, None

    def value(name: str) -> str:
        return str(values.get(name, current[name]))

    try:
        prepared = prepare(
            value("model"),
            value("source"),
            value("robots"),
            force="model" in values,
            sources=value("sources"),
            weights=value("source_weights"),
            device=value("device"),
        )
    except ValueError as exc:
        return str(exc), None
    return None, prepared


def assign(node, values: Mapping[str, Any], skip: tuple[str, ...] = ()) -> None:
    """Set the node's attribute of each validated value (ATTRIBUTES: under another name), of its type;
    `skip` those applied otherwise."""
    for name, value in values.items():
        attr = ATTRIBUTES.get(name, name)
        if name not in skip and hasattr(node, attr):
            setattr(node, attr, type(getattr(node, attr))(value))
