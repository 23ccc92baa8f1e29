"""The nodes declare their parameters from the one definition of each (corr_transfer/nodes/node_parameters.py
DEFINITIONS) and check a set-parameters call with it as a whole: nodes built in this process, in a private
rclpy context with discovery off, never spun."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from rclpy.parameter import Parameter

from corr_transfer import settings
from corr_transfer.nodes.node_parameters import DEFINITIONS

from ros_helpers import pick_domain_id

RCLPY_OWN = {"use_sim_time", "start_type_description_service"}  # what every rclpy node declares
NODES = {
    "transfer_node": ("corr_transfer.nodes.transfer_node", "TransferNode", ["-p", "autostart:=false"]),
    "bridge_node": ("corr_transfer.nodes.bridge_node", "BridgeNode", []),
    "recorder_node": ("corr_transfer.nodes.recorder_node", "RecorderNode", []),
    "trainer_node": ("corr_transfer.nodes.trainer_node", "TrainerNode", []),
}


@pytest.fixture(scope="module")
def context() -> Iterator[object]:
    import rclpy
    from rclpy.context import Context

    pick_domain_id()
    context = Context()
    saved = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"
    try:
        rclpy.init(args=[], context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    finally:
        if saved is None:
            del os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = saved
    yield context
    rclpy.shutdown(context=context)


def started(context, name: str):
    import importlib

    module, cls, args = NODES[name]
    return getattr(importlib.import_module(module), cls)(context=context, cli_args=["--ros-args", *args])


@pytest.fixture
def node(request, context):
    made = started(context, request.param)
    yield made
    close = getattr(made, "close", None)
    if close is not None:
        close()
    made.destroy_node()


@pytest.mark.parametrize("node", sorted(NODES), indirect=True)
def test_declarations_are_the_definition(node):
    """Each definition's setting is a parameter of its default, range, choices and read-only-ness, and the
    node declares no other (but rclpy's own)."""
    specs = [spec for cls in DEFINITIONS[node.get_name()] for spec in settings.specs(cls)]
    assert set(node._parameters) - RCLPY_OWN == {s.name for s in specs}
    for spec, descriptor in zip(specs, node.describe_parameters([s.name for s in specs])):
        value = node.get_parameter(spec.name).value
        given = {"autostart": False} if node.get_name() == "transfer_node" else {}  # NODES' arguments
        assert given.get(spec.name, list(spec.default) if spec.kind is tuple else spec.default) == value, spec.name
        assert descriptor.read_only == spec.read_only, spec.name
        bounds = descriptor.integer_range or descriptor.floating_point_range
        if spec.minimum is not None:
            assert bounds[0].from_value == spec.minimum, spec.name
        if spec.maximum is not None:
            assert bounds[0].to_value == spec.maximum, spec.name
        if spec.minimum is None and spec.maximum is None:
            assert not bounds, spec.name
        assert descriptor.additional_constraints == ("one of " + ", ".join(spec.choices) if spec.choices else "")
        assert descriptor.description.startswith(spec.help), spec.name


@pytest.mark.parametrize("node", ["transfer_node"], indirect=True)
def test_transfer_call_is_refused_whole_in_the_definition_words(node):
    result = node.set_parameters_atomically([Parameter("points", value=50), Parameter("decode_knots", value=2)])
    assert not result.successful and result.reason == "decode_knots must be 0 (decode every point) or at least 4, got 2"
    assert node.points == 100 and node.get_parameter("points").value == 100
    result = node.set_parameters_atomically([Parameter("online_start", value="later")])
    assert result.reason == "online_start must be one of first_publication, first_observation, got 'later'"
    assert node.set_parameters_atomically([Parameter("use_sim_time", value=True)]).successful  # rclpy's own
    assert node.set_parameters_atomically([Parameter("points", value=50)]).successful and node.points == 50


@pytest.mark.parametrize("node", ["recorder_node"], indirect=True)
def test_recorder_call_names_every_bad_value(node):
    result = node.set_parameters_atomically(
        [
            Parameter("prefix", value="p"),
            Parameter("flush_period", value=-1.0),
            Parameter("stop_grace", value=float("inf")),
        ]
    )
    assert result.reason == (
        "flush_period must be a number of seconds >= 0 (got -1.0); stop_grace must be a number of seconds >= 0 "
        "(got inf) (nothing was changed)"
    )
    assert node.prefix == "" and node.flush_period == node.parameters.flush_period == 0.5
