"""transfer_node's parameters on the node: declared from their one definition
(corr_transfer.model.transfer_settings.TransferParameters) and each set-parameters call checked with it as
a whole before any of it is applied (then, when the call changes the model or its sources, they are loaded
and checked by the node's _prepare). Applying what was validated (swapping models, moving the model, new
publishers) is the node's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from corr_transfer import settings
from corr_transfer.model.transfer_settings import MAX_POINTS, TransferParameters
from corr_transfer.nodes.common import declare_parameters as declare_from

__all__ = ["LOADED", "MAX_POINTS", "NAME", "SOURCE_PARAMETERS", "assign", "declare_parameters", "own", "validate"]

NAME = "transfer_node"  # the node's name, as its responses and logs say it
# Parameters held under another attribute name (node.model is the loaded model).
ATTRIBUTES = {"model": "model_path"}
# Parameters a change of which loads and checks the model and its sources again (node._prepare, _apply).
SOURCE_PARAMETERS = ("model", "source", "robots", "sources", "source_weights")
LOADED = ("inactive", "active")  # the lifecycle states in which a model may be loaded


def declare_parameters(node) -> dict[str, Any]:
    """Declare every parameter of `node` and return their values by name; each is also set on the node
    as an attribute of its name (ATTRIBUTES: under another), which `assign` keeps up to date."""
    parameters = dict(declare_from(node, TransferParameters))
    for name, value in parameters.items():
        setattr(node, ATTRIBUTES.get(name, name), value)
    return parameters


def own(params: list) -> dict[str, Any]:
    """The values of a set-parameters call (rclpy Parameters) that are transfer_node's parameters, by name;
    rclpy's own (use_sim_time, ...) are left to rclpy."""
    return {p.name: p.value for p in params if p.name in TransferParameters.model_fields}


def validate(
    values: Mapping[str, Any], current: Mapping[str, Any], lifecycle: str, prepare: Callable[..., tuple]
) -> tuple[str | None, tuple | None]:
    """A set-parameters call checked as a whole: (why it is refused or None, what `prepare` made of the
    model and sources when the call changes them while a model may be loaded, else None).

    Each value is checked as its definition checks it (the others are not checked again); `current`
    holds the node's values of SOURCE_PARAMETERS and `device` (by parameter name); `prepare` is the
    node's _prepare(path, source, robots, force=, sources=, weights=, device=), which loads and checks
    without changing anything and raises ValueError saying why not.
    """
    try:
        settings.checked_update(TransferParameters.model_construct(), values)
    except settings.SettingsError as exc:
        return str(exc), None
    if lifecycle not in LOADED or not set(SOURCE_PARAMETERS) & set(values):
        return None, None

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
