"""The parameters of bridge_node, recorder_node and trainer_node, each defined once (transfer_node's, which
`corr-transfer transfer` shares, are corr_transfer.model.transfer_settings.TransferParameters).

A field is a parameter: name, type, default, range or choices (a Literal), whether it is read-only
(settings.READ_ONLY) and its help. From these classes come each node's declarations and descriptors
(common.declare_parameters), the check of a set-parameters call (common.refusal), the check of the shipped
config/<node>.yaml (test/nodes/test_node_parameter_files.py) and the tables of docs/nodes.md, which
read DEFINITIONS. trainer_node's training settings are TrainConfig's and SearchConfig's, declared beside
its own.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from corr_transfer.data.bag_writer import DEFAULT_FLUSH_PERIOD
from corr_transfer.model.config import SearchConfig, TrainConfig
from corr_transfer.model.transfer_settings import TransferParameters
from corr_transfer.nodes.common import diagnostics_period_field
from corr_transfer.settings import READ_ONLY

BaseInput = Literal["path", "cmd_vel"]


class BridgeParameters(BaseModel):
    """bridge_node's parameters (config/bridge_node.yaml)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    experiment: str = Field("C", json_schema_extra=READ_ONLY, description="simulated experiment: A, B or C")
    robots: str = Field(
        "", json_schema_extra=READ_ONLY, description="comma-separated robots to simulate; empty: all of the experiment"
    )
    task: str = Field("", description="task instance label (e.g. C-test-00); empty: the first test task")
    publish_rate: float = Field(30.0, json_schema_extra=READ_ONLY, description="state messages per simulated second")
    real_time_factor: float = Field(
        1.0,
        description="simulated seconds per wall second (more than 1 needs publish_clock); 0: as fast as possible",
    )
    publish_clock: bool = Field(False, json_schema_extra=READ_ONLY, description="publish /clock (simulated time)")
    outcome_rate: float = Field(2.0, json_schema_extra=READ_ONLY, description="~/outcome messages per wall second")
    demo_robots: str = Field("", description="~/play_demo: comma-separated robots; empty: every simulated robot")
    teleport_to_start: bool = Field(
        False,
        description="put an arm that has not moved since the reset at the first state of its first trajectory "
        "(hides the jump a real arm would make to it)",
    )
    controller_rate: float = Field(
        120.0,
        ge=1.0,
        le=240.0,
        json_schema_extra=READ_ONLY,
        description="Hz of the bridge's clock at which each arm's simulated joint_trajectory_controller samples "
        "its trajectory and publishes ~/<robot>/controller_state (rounded to whole 1/240 s physics steps)",
    )
    start_at_demo_pose: bool = Field(
        True,
        description="after a reset, put each arm where the task's demonstration starts (as a demonstrator would)",
    )
    pause_when_idle: bool = Field(
        False,
        json_schema_extra=READ_ONLY,
        description="simulate only while a demonstration or trajectory runs (plus settle_time): recordings then "
        "hold no idle lead-in or tail",
    )
    settle_time: float = Field(
        2.0,
        ge=0.0,
        description="pause_when_idle: seconds simulated after a trajectory ends (a pushed cup comes to rest)",
    )
    base_input: BaseInput = Field(
        "path",
        json_schema_extra=READ_ONLY,
        description="what drives a simulated base: 'path' (it follows the timed nav_msgs/Path on its "
        "command_topic) or 'cmd_vel' (geometry_msgs/TwistStamped velocity commands, as a real base driver takes)",
    )
    controllers_from: str = Field(
        "",
        json_schema_extra=READ_ONLY,
        description="robot-set file (a bare name is looked up in config/) whose arms' `controllers` the bridge "
        "simulates, each on its own topic; empty: one controller per arm, on its command_topic",
    )
    diagnostics_period: float = diagnostics_period_field()

    @field_validator("real_time_factor")
    @classmethod
    def _pace(cls, value: float) -> float:
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"real_time_factor must be 0 (as fast as possible) or positive, got {value}")
        return value


class RecorderParameters(BaseModel):
    """recorder_node's parameters (config/recorder_node.yaml)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    robots: str = Field(
        "", json_schema_extra=READ_ONLY, description="robot-set YAML file: whose state topics to record"
    )
    output: str = Field("demonstrations", description="folder to write bags into")
    task: str = Field(
        "",
        description="task label stored as corr_transfer.task in each bag (pairs robots recorded apart); "
        "empty: no label",
    )
    record: str = Field(
        "", json_schema_extra=READ_ONLY, description="comma-separated robot names to record; empty: all"
    )
    prefix: str = Field("", description="bag name prefix; empty: the task label, or 'demo'")
    depth: int = Field(1000, json_schema_extra=READ_ONLY, description="subscription queue depth (messages)")
    # Above Fast DDS's default writer heartbeat period (3 s): a reliable sample the transport dropped in a
    # burst is sent again only after the next heartbeat, so a shorter quiet time can close the bag before it
    # arrives (a burst stopped at once lost states with 1 s, none with 3.5 s). A robot that keeps publishing
    # ends the wait sooner, with its first state after the request.
    stop_grace: float = Field(
        3.5,
        description="~/stop: a topic counts as complete after this many quiet seconds (or once a message "
        "published after the request arrives)",
    )
    stop_timeout: float = Field(
        5.0, description="~/stop: most seconds to wait for messages published before the request"
    )
    match_timeout: float = Field(
        2.0,
        description="~/start: most seconds to wait for publishers seen on the graph to match the recorder's "
        "subscriptions",
    )
    flush_period: float = Field(
        DEFAULT_FLUSH_PERIOD,
        description="seconds a received message may wait in memory before it is written to the bag file: what a "
        "crash can lose (0: write each message at once: about 4x the write cost and a 40 % larger file, docs/usage.md)",
    )
    skip_bad: bool = Field(
        True,
        description="leave out messages that give no state (what the dataset reader and transfer_node skip: "
        "missing joints, NaN, an orientation that is no rotation)",
    )
    diagnostics_period: float = diagnostics_period_field()

    @field_validator("flush_period", "stop_grace", "stop_timeout", "match_timeout")
    @classmethod
    def _seconds(cls, value: float, info: ValidationInfo) -> float:
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{info.field_name} must be a number of seconds >= 0 (got {value!r})")
        return value


class TrainerParameters(BaseModel):
    """trainer_node's own parameters (config/trainer_node.yaml), beside its training settings."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    robots: str = Field("", description="robot-set YAML file the dataset is recorded for")
    dataset: str = Field("", description="folder of rosbag2 MCAP demonstration bags (as recorder_node writes)")
    output: str = Field("model.safetensors", description="model file to write (atomically)")
    recipe: str = Field(
        "auto",
        description="auto: choose the settings by cross-validation over the bags (those set here, away from "
        "their defaults, are kept); or a preset of config/train/ or a YAML file",
    )
    extend: str = Field(
        "",
        description="a trained model file to add `new_robot` to instead of training a model (corr-transfer "
        "extend): only its encoder and decoder train, on the model's own settings with those set here over them; "
        "`robots` is then the bags' robot set (the new robot and the model's robots it is paired with)",
    )
    new_robot: str = Field("", description="with `extend`: the robot of `robots` to add to the model")
    threads: int = Field(1, description="torch CPU threads for training (leave cores for the other nodes)")
    save_on_cancel: bool = Field(False, description="write the best model so far when cancelled")
    resume: bool = Field(
        True,
        description="continue from the checkpoint <output>.training that a killed or stopped node left "
        "(false: start afresh and replace it)",
    )


# Each node's parameters, by node name: the classes it declares them from, in that order (the training
# settings beside trainer_node's own).
DEFINITIONS: dict[str, tuple[type[BaseModel], ...]] = {
    "bridge_node": (BridgeParameters,),
    "recorder_node": (RecorderParameters,),
    "trainer_node": (TrainerParameters, TrainConfig, SearchConfig),
    "transfer_node": (TransferParameters,),
}
