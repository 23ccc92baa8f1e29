"""The settings of a transfer, defined once: transfer_node's parameters and `corr-transfer transfer`'s flags.

Each field is one parameter of transfer_node: name, type, default, range or choices, whether it is
read-only (settings.READ_ONLY: set at start-up only) and its help, which is the parameter's descriptor
text and its row in docs/nodes.md. The node declares its parameters from this class and checks a
set-parameters call with it (corr_transfer.settings.checked_update); `corr-transfer transfer`'s flags
that mirror a parameter (--points, --times, --weights, --limits, --device) take their default, choices
and help from it; config/transfer_node.yaml is checked against it (test/nodes/test_node_parameter_files.py).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from corr_transfer.data.conditioning import parse_names, parse_phases, parse_weights
from corr_transfer.data.limits import LimitPolicy
from corr_transfer.data.tracking import TrackerSettings
from corr_transfer.model.choices import Device
from corr_transfer.model.errors import DeviceError
from corr_transfer.model.knots import MIN_KNOTS, RECOMMENDED_KNOTS
from corr_transfer.settings import READ_ONLY

MAX_POINTS = 100000  # the `points` parameter's maximum, also for Condition requests
OnlineStart = Literal["first_publication", "first_observation"]
ControllerInterface = Literal["topic", "action"]
_SWAPPED = (
    "; set at run time, the model and sources are loaded and checked again and swapped without a restart "
    "(what cannot be loaded is refused and the old kept)"
)


class TransferParameters(BaseModel):
    """transfer_node's parameters (config/transfer_node.yaml), in the order the node declares them."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    model: str = Field(
        "",
        description="path of the model file (.safetensors) to transfer with; several, comma-separated: "
        "their average; ~/reload reads it again (e.g. after retraining)" + _SWAPPED,
    )
    source: str = Field("", description="name of the source robot, as in the model's robot set" + _SWAPPED)
    sources: str = Field(
        "",
        description="several source robots, comma-separated (e.g. arm2,base): one subscription each, their "
        "latents blended; empty: `source` alone" + _SWAPPED,
    )
    source_weights: str = Field(
        "",
        description="blend weights of `sources`, NAME=W,... (one positive number each, normalised to sum 1); "
        "empty: each source's share of the observations conditioned on (a source with no observations yet is "
        "left out)" + _SWAPPED,
    )
    robots: str = Field(
        "",
        description="robot-set file matching the model's robots (robots, kinds, joints and state/command "
        "topics), adding what real robots need (controllers, cmd_vel_topic, limits, max_start_jump); empty: the "
        "model's own robot set" + _SWAPPED,
    )
    online: bool = Field(False, description="re-condition and republish as observations arrive")
    points: int = Field(100, ge=2, le=MAX_POINTS, description="points per generated trajectory")
    decode_knots: int = Field(
        0,
        ge=0,
        le=MAX_POINTS,
        description=f"0: decode every point (as `corr-transfer transfer`); else run the decoders at this many "
        f"evenly spaced phases (at least {MIN_KNOTS}) and pass a cubic spline through them to the `points`, for "
        f"speed at many points ({RECOMMENDED_KNOTS}: within a few percent of the predicted std)",
    )
    min_observations: int = Field(1, ge=1, description="online mode: observations needed before the first publication")
    online_min_phase: float = Field(
        0.0, ge=0.0, le=10.0, description="online mode: publish once the source has reached this phase"
    )
    online_start: OnlineStart = Field(
        "first_publication",
        description="online mode: start of the trajectories: each republication is stamped now, on the time "
        "line of the first publication since the reset (first_publication, once the source has reached "
        "`online_min_phase`) or of the source's first observation (first_observation: the targets join the "
        "source's time line within `approach_time`; predicted points already past are dropped); the final "
        "~/condition after online publications keeps that time line",
    )
    max_conditioning: int = Field(
        100, ge=0, description="most observations given to the model (spread evenly over those held; 0: all)"
    )
    condition_phases: str = Field(
        "",
        description="comma-separated phases in [0, 1] to condition at (nearest observations); empty: all observations",
    )
    max_phase: float = Field(
        1.5,
        ge=0.0,
        description="observations past this phase are skipped (the source ran longer than demonstrated)",
    )
    start_delay: float = Field(
        0.0,
        ge=0.0,
        le=3600.0,
        description="~/condition: seconds from now to the trajectories' start (it stamps them now + start_delay "
        "and starts the prediction, phase 0, there)",
    )
    publish_std: bool = Field(
        True, description="also publish the standard deviations on ~/<robot>/std (Float64MultiArray)"
    )
    limit_policy: LimitPolicy = Field(
        "clip",
        description="generated values outside the robot set's joint_limits: 'clip' them, or 'refuse' that "
        "robot's trajectory",
    )
    max_stamp_age: float = Field(
        60.0,
        ge=0.0,
        description="skip observations stamped more than this many seconds before the node's clock "
        "(0: no check; replay old bags with use_sim_time)",
    )
    max_stamp_lead: float = Field(
        1.0,
        ge=0.0,
        description="skip observations stamped more than this many seconds after the node's clock (0: no check)",
    )
    approach_time: float = Field(
        1.0,
        ge=0.0,
        le=600.0,
        description="seconds in which a trajectory goes from the target's current state to the generated one "
        "(0: start at the generated start): from where the controller's reference will be when it lands (the "
        "last trajectory sent, as a joint_trajectory_controller samples it, or the current state when none was "
        "sent since activate or ~/reset) it fades into the prediction along a minimum-jerk curve",
    )
    require_current_state: bool = Field(
        True,
        description="refuse a target's trajectory while its current state is unknown (false: splice it onto "
        "the last one sent, or start it at the generated start and say so: a real controller's reference then "
        "jumps); keep it on for real controllers",
    )
    max_state_age: float = Field(
        1.0,
        ge=0.0,
        description="a target state stamped more than this many seconds before the node's clock counts as "
        "unknown (0: the latest one counts, however old)",
    )
    lead_time: float = Field(
        0.1,
        ge=0.001,
        le=10.0,
        description="seconds from publishing a trajectory to its first point: time for it to reach the "
        "controller (longer than the network's delivery time), which interpolates from its reference to that "
        "point (must be > 0)",
    )
    odom_timeout: float = Field(
        1.0,
        ge=0.0,
        description="path tracker: seconds without odometry (steady clock) before it stops the base",
    )
    lookahead_time: float = Field(
        TrackerSettings.lookahead_time,
        ge=0.0,
        le=10.0,
        description="path tracker: seconds ahead on the path it steers to",
    )
    goal_tolerance: float = Field(
        TrackerSettings.goal_tolerance,
        ge=0.001,
        le=10.0,
        description="path tracker: metres from the path's end at which it stops",
    )
    device: Device = Field(
        "auto",
        description="where inference runs: auto (CUDA when torch sees a GPU, else the CPU), cpu or cuda; the "
        "model is loaded onto it, and moved when it changes; a device this machine lacks is refused as a bad "
        "value, changing nothing",
    )
    online_rate: float = Field(
        20.0,
        ge=0.01,
        le=1000.0,
        json_schema_extra=READ_ONLY,
        description="online mode: most re-conditionings per second (Hz)",
    )
    queue_depth: int = Field(
        50,
        ge=1,
        le=100000,
        json_schema_extra=READ_ONLY,
        description="source subscription queue (sensor-data QoS, best effort): messages that may wait while "
        "the node conditions",
    )
    buffer_size: int = Field(
        20000,
        ge=16,
        le=10_000_000,
        json_schema_extra=READ_ONLY,
        description="most observations held per source; beyond, every second one is dropped",
    )
    model_topic: str = Field(
        "",
        json_schema_extra=READ_ONLY,
        description="std_msgs/String topic announcing new model paths to switch to (e.g. /trainer_node/model); "
        "empty: none",
    )
    threads: int = Field(
        1,
        ge=1,
        le=256,
        json_schema_extra=READ_ONLY,
        description="torch CPU threads for inference (small networks: 1 is fastest)",
    )
    status_rate: float = Field(
        1.0, ge=0.0, le=100.0, json_schema_extra=READ_ONLY, description="~/status messages per second (0: none)"
    )
    diagnostics_period: float = Field(
        1.0,
        ge=0.0,
        le=3600.0,
        json_schema_extra=READ_ONLY,
        description="seconds between /diagnostics messages (0: none)",
    )
    control_rate: float = Field(
        20.0,
        ge=1.0,
        le=1000.0,
        json_schema_extra=READ_ONLY,
        description="path tracker: velocity commands per second (Hz)",
    )
    controller_interface: ControllerInterface = Field(
        "topic",
        json_schema_extra=READ_ONLY,
        description="with controllers in the robot set: 'topic' (<controller>/joint_trajectory) or 'action' "
        "(FollowJointTrajectory goals; needs control_msgs, else the topic)",
    )
    autostart: bool = Field(
        True,
        json_schema_extra=READ_ONLY,
        description="configure and activate at start-up (false: wait for the lifecycle transitions)",
    )

    # Before the type and range checks: these say what was wrong in the words the node always used.
    @field_validator("*", mode="before")
    @classmethod
    def _finite(cls, value: Any, info: ValidationInfo) -> Any:
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{info.field_name} must be finite, got {value}")
        return value

    @field_validator("condition_phases")
    @classmethod
    def _phases(cls, value: str) -> str:
        parse_phases(value)
        return value

    @field_validator("sources")
    @classmethod
    def _sources(cls, value: str) -> str:
        if value.strip():
            parse_names(value, "sources")
        return value

    @field_validator("source_weights")
    @classmethod
    def _weights(cls, value: str) -> str:
        parse_weights(value, "source_weights")
        return value

    @field_validator("decode_knots")
    @classmethod
    def _knots(cls, value: int) -> int:
        if 0 < value < MIN_KNOTS:
            raise ValueError(f"decode_knots must be 0 (decode every point) or at least {MIN_KNOTS}, got {value}")
        return value

    @field_validator("device", mode="before")
    @classmethod
    def _device(cls, value: Any) -> Any:
        from corr_transfer.model.device import resolve_device  # torch: only once a device is checked

        try:
            resolve_device(str(value))
        except DeviceError as exc:
            raise ValueError(str(exc)) from None  # names the device and why
        return value
