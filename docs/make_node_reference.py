"""Write docs/nodes.md, the interface of each node, from the nodes themselves: each node's module docstring
(its prose, and docs/interfaces/<node>.txt where the node's topics and services are described apart), then
what the node declares and creates when it starts, read from a real instance. A test
checks the file is what this script writes, so the reference cannot drift from the code.

Every node is constructed in this process, in a private rclpy context with automatic discovery off
(ROS_AUTOMATIC_DISCOVERY_RANGE=OFF while the context starts: the nodes see no other process, so what
they create does not depend on what runs on the machine), with its parameter file config/<node>.yaml.
It is never spun; then it is closed and destroyed, and the context shut down. The parameters come from
the declarations (name, type, default, range, read-only, description: the descriptors `ros2 param
describe` shows, which the nodes derive from their parameters' one definition), the publishers,
subscriptions, services and action servers from what the node made.

Needs the ROS environment, with corr_transfer_interfaces built (run.sh builds it into .colcon/ and
exports the paths):

    bash run.sh shell, then: python docs/make_node_reference.py
"""

from __future__ import annotations

import importlib
import inspect
import os
import tempfile
import textwrap
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

OUT = Path(__file__).with_name("nodes.md")
REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config"
# The ranges a descriptor has for a bound left open (corr_transfer/nodes/common.py, descriptor()).
OPEN_INTEGER = (-(2**63), 2**63 - 1)
OPEN_FLOAT = 1e308


@dataclass
class Setup:
    """How a node is started for the reference: its module, class, and what is given beside its config file."""

    name: str
    module: str
    cls: str
    # What the reference says about the configuration beyond config/<name>.yaml, from the started node.
    how: Callable[[Any], str] = lambda node: ""
    overrides: dict[str, str] = field(default_factory=dict)  # parameter -> value; "{tmp}" is a fresh folder
    # The node's topics and services described beside its module docstring (docs/interfaces/<name>.txt,
    # written as a docstring is), when the docstring keeps to what the node is.
    interface: str = ""


def _recorder_how(node) -> str:
    topics = ", ".join(f"`{t.robot.state_topic}`" for t in node.topics)
    return (
        "`output` a fresh empty folder. With no publisher on its graph it has no subscription yet: it "
        f"subscribes to each recorded state_topic ({topics}) once a publisher of it appears"
    )


def _transfer_how(node) -> str:
    source = node.get_parameter("source").value
    targets = ", ".join(n for n in node.robot_set.names if n != source)
    return (
        "`model` an untrained model of experiment C's robot set (config/robots_c.yaml; the weights do not "
        "change the interface) and `robots` config/robots_c_ros2_control.yaml (which adds controllers, "
        f"cmd_vel_topic and limits). `autostart` has configured and activated it. The source is `{source}`, "
        f"so the robots it drives are: {targets}"
    )


NODES = (
    Setup(
        "recorder_node",
        "corr_transfer.nodes.recorder_node",
        "RecorderNode",
        _recorder_how,
        {"output": "{tmp}/demonstrations"},
    ),
    Setup("trainer_node", "corr_transfer.nodes.trainer_node", "TrainerNode"),
    Setup(
        "transfer_node",
        "corr_transfer.nodes.transfer_node",
        "TransferNode",
        _transfer_how,
        {"model": "{tmp}/placeholder.safetensors", "robots": str(CONFIG / "robots_c_ros2_control.yaml")},
        "interfaces/transfer_node.txt",
    ),
    Setup("bridge_node", "corr_transfer.nodes.bridge_node", "BridgeNode", lambda node: "PyBullet in DIRECT mode"),
)


@dataclass
class Parameter:
    name: str
    type: str
    default: Any
    range: str
    read_only: bool
    description: str


@dataclass
class Entity:
    kind: str  # publisher, subscription, service, service client, action server, action client
    name: str
    type: str
    qos: str = ""


@dataclass
class NodeRecord:
    setup: Setup
    doc: str
    how: str
    parameters: list[Parameter]
    entities: list[Entity]


# ------------------------------------------------------------------------------------------------ reading


@contextmanager
def isolated_context(domain_id: int | None = None) -> Iterator[Any]:
    """An initialised private rclpy Context that discovers no other process; shut down on exit."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    saved = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"  # read by rcl when the context starts
    try:
        rclpy.init(args=[], context=context, domain_id=domain_id)
    finally:
        if saved is None:
            del os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = saved
    try:
        yield context
    finally:
        if context.ok():
            rclpy.shutdown(context=context)


def definitions(setup: Setup) -> list[Any]:
    """The settings specs of the node's parameters, from their one definition, in declaration order."""
    from corr_transfer import settings
    from corr_transfer.nodes.node_parameters import DEFINITIONS

    return [spec for cls in DEFINITIONS[setup.name] for spec in settings.specs(cls)]


def write_placeholder_model(path: Path) -> None:
    """An untrained model of experiment C's robot set: what transfer_node needs to create its per-robot
    interface (topics come from the robot set, not the weights)."""
    import numpy as np

    from corr_transfer.model.checkpoint import save_model
    from corr_transfer.model.correspondence import CorrespondenceModel
    from corr_transfer.model.network import CorrespondenceNetwork
    from corr_transfer.model.normalization import Normalizer
    from corr_transfer.robots import load_robot_set

    robots = load_robot_set(CONFIG / "robots_c.yaml")
    network = CorrespondenceNetwork([r.state_size for r in robots], (8,), (8,))
    normalizers = [Normalizer(np.zeros(r.state_size), np.ones(r.state_size)) for r in robots]
    save_model(CorrespondenceModel(robots, network, normalizers, {n: 10.0 for n in robots.names}), path)


def qos_text(profile) -> str:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    reliability = {ReliabilityPolicy.RELIABLE: "reliable", ReliabilityPolicy.BEST_EFFORT: "best effort"}
    durability = {DurabilityPolicy.VOLATILE: "volatile", DurabilityPolicy.TRANSIENT_LOCAL: "transient local"}
    history = "keep all" if profile.history == HistoryPolicy.KEEP_ALL else f"keep last {profile.depth}"
    return ", ".join(
        (
            reliability.get(profile.reliability, profile.reliability.name.lower()),
            durability.get(profile.durability, profile.durability.name.lower()),
            history,
        )
    )


def range_text(descriptor) -> str:
    parts = []
    for bounds, open_low, open_high in (
        (descriptor.integer_range, OPEN_INTEGER[0], OPEN_INTEGER[1]),
        (descriptor.floating_point_range, -OPEN_FLOAT, OPEN_FLOAT),
    ):
        for r in bounds:
            low = "-inf" if r.from_value <= open_low else number(r.from_value)
            high = "inf" if r.to_value >= open_high else number(r.to_value)
            parts.append(f"in [{low}, {high}]" + (f", step {number(r.step)}" if r.step else ""))
    if descriptor.additional_constraints:
        parts.append(descriptor.additional_constraints)
    return "; ".join(parts)


def graph_qos_text(infos) -> str:
    """Reliability and durability as the graph reports them (it does not carry the history depth)."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    reliability = {ReliabilityPolicy.RELIABLE: "reliable", ReliabilityPolicy.BEST_EFFORT: "best effort"}
    durability = {DurabilityPolicy.VOLATILE: "volatile", DurabilityPolicy.TRANSIENT_LOCAL: "transient local"}
    return "; ".join(
        f"{reliability.get(i.qos_profile.reliability, '?')}, {durability.get(i.qos_profile.durability, '?')}"
        for i in infos
    )


def node_entities(node, own: set[tuple[str, str]]) -> list[Entity]:
    """What the node has on the ROS graph, less what every rclpy node has (`own`: (kind, name relative
    to the node)) and the hidden topics and services inside its actions. Names and types come from the
    graph, which also holds what rcl creates (a lifecycle node's transition_event); the QoS of a topic
    from the node's own publisher or subscription object, else (reliability and durability) the graph's."""
    from rclpy.action.graph import get_action_client_names_and_types_by_node, get_action_server_names_and_types_by_node

    name, namespace = node.get_name(), node.get_namespace()
    prefix = f"/{name}/" if namespace == "/" else f"{namespace}/{name}/"
    profiles = {
        "publisher": {p.topic_name: p.qos_profile for p in node.publishers},
        "subscription": {s.topic_name: s.qos_profile for s in node.subscriptions},
    }
    infos = {"publisher": node.get_publishers_info_by_topic, "subscription": node.get_subscriptions_info_by_topic}
    found = [
        ("publisher", node.get_publisher_names_and_types_by_node(name, namespace)),
        ("subscription", node.get_subscriber_names_and_types_by_node(name, namespace)),
        ("service", node.get_service_names_and_types_by_node(name, namespace)),
        ("service client", node.get_client_names_and_types_by_node(name, namespace)),
        ("action server", get_action_server_names_and_types_by_node(node, name, namespace)),
        ("action client", get_action_client_names_and_types_by_node(node, name, namespace)),
    ]
    entities = []
    for kind, names_and_types in found:
        for entity_name, types in names_and_types:
            if "/_action/" in entity_name or (kind, entity_name.removeprefix(prefix)) in own:
                continue
            qos = ""
            if kind in profiles:
                profile = profiles[kind].get(entity_name)
                mine = [i for i in infos[kind](entity_name) if i.node_name == name and i.node_namespace == namespace]
                qos = qos_text(profile) if profile is not None else graph_qos_text(mine)
            entities += [Entity(kind, entity_name, t, qos) for t in types]
    kinds = [kind for kind, _ in found]
    return sorted(entities, key=lambda e: (kinds.index(e.kind), e.name, e.type))


def plain_node(context) -> tuple[set[str], set[tuple[str, str]]]:
    """(parameter names, (kind, relative name) of the entities) that every rclpy node has."""
    import rclpy

    node = rclpy.create_node("plain", context=context)
    try:
        names = set(node._parameters)
        entities = {(e.kind, e.name.removeprefix("/plain/")) for e in node_entities(node, set())}
    finally:
        node.destroy_node()
    return names, entities


def read_node(setup: Setup, context, tmp: str, own_parameters: set[str], own_entities: set) -> NodeRecord:
    """Construct the node with config/<name>.yaml and the setup's overrides, read it, close and destroy it."""
    cls = getattr(importlib.import_module(setup.module), setup.cls)
    args = ["--ros-args", "--params-file", str(CONFIG / f"{setup.name}.yaml")]
    for key, value in setup.overrides.items():
        args += ["-p", f"{key}:={value.format(tmp=tmp)}"]
    node = cls(context=context, cli_args=args)
    try:
        specs = definitions(setup)
        declared = sorted(set(node._parameters) - own_parameters)
        if declared != sorted(s.name for s in specs):  # a parameter declared outside its definition
            raise RuntimeError(f"{setup.name} declares {declared}, its definitions {sorted(s.name for s in specs)}")
        defaults = [list(s.default) if s.kind is tuple else s.default for s in specs]
        parameters = [
            Parameter(spec.name, type_label(d.type), default, range_text(d), d.read_only, d.description)
            for spec, default, d in zip(specs, defaults, node.describe_parameters([s.name for s in specs]))
        ]
        entities = node_entities(node, own_entities)
        how = setup.how(node)
    finally:
        try:
            close = getattr(node, "close", None)
            if close is not None:
                close()
        finally:
            node.destroy_node()
    doc = inspect.getdoc(importlib.import_module(setup.module)) or ""
    if setup.interface:
        doc += "\n\n" + (OUT.parent / setup.interface).read_text()
    return NodeRecord(setup, doc, how, parameters, entities)


def read_nodes(domain_id: int | None = None) -> tuple[list[NodeRecord], set[str], set[tuple[str, str]]]:
    """Every node of NODES, read in one private context; (records, rclpy's own parameters, its own entities)."""
    from corr_transfer.nodes import interfaces

    if interfaces.typed() is None:
        raise RuntimeError(
            "corr_transfer_interfaces is not usable here "
            f"({interfaces.unavailable_reason()}): run in the environment run.sh sets up (bash run.sh shell)"
        )
    import torch

    threads = torch.get_num_threads()  # transfer_node sets its `threads`: give the caller's back
    try:
        with tempfile.TemporaryDirectory() as tmp, isolated_context(domain_id) as context:
            write_placeholder_model(Path(tmp) / "placeholder.safetensors")
            own_parameters, own_entities = plain_node(context)
            records = [read_node(setup, context, tmp, own_parameters, own_entities) for setup in NODES]
    finally:
        torch.set_num_threads(threads)
    return records, own_parameters, own_entities


def type_label(parameter_type: int) -> str:
    from rclpy.parameter import Parameter as RosParameter

    return RosParameter.Type(parameter_type).name.lower()


# ------------------------------------------------------------------------------------------------ writing


def number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() and abs(value) < 1e15 else repr(float(value))


def value_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"' if value == "" else value
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(value_text(v) for v in value) + "]"
    return str(value)


def escaped(text: str, table: bool = False) -> str:
    """Markdown for plain text: `<` and `*` escaped outside code spans (and `|` in a table cell)."""
    parts = text.split("`")
    for i in range(0, len(parts), 2):
        parts[i] = parts[i].replace("<", "\\<").replace("*", "\\*")
    text = "`".join(parts)
    return " ".join(text.replace("|", "\\|").split()) if table else text


def code(value: Any) -> str:
    return "`" + value_text(value).replace("|", "\\|") + "`"


def prose(doc: str) -> list[str]:
    """A docstring as Markdown: unindented paragraphs as text; a heading line over indented lines as the
    heading in bold over the lines as preformatted text (indented blocks that follow join that block)."""
    lines: list[str] = []
    fence: list[str] | None = None

    def close_fence() -> None:
        nonlocal fence
        if fence is not None:
            lines.extend(["```text", *textwrap.dedent("\n".join(fence)).splitlines(), "```", ""])
            fence = None

    for block in doc.strip().split("\n\n"):
        rows = block.splitlines()
        indented = [row.startswith(" ") for row in rows]
        if all(indented) and fence is not None:
            fence += ["", *rows]
        elif not any(indented):
            close_fence()
            lines += [escaped(" ".join(row.strip() for row in rows)), ""]
        else:
            close_fence()
            if not indented[0]:
                lines += [f"**{escaped(rows[0].strip())}**", ""]
                rows = rows[1:]
            fence = rows
    close_fence()
    return lines


def parameters_table(record: NodeRecord) -> list[str]:
    config_file = CONFIG / f"{record.setup.name}.yaml"
    configured = yaml.safe_load(config_file.read_text())[record.setup.name]["ros__parameters"]
    lines = [
        f"| parameter | type | default | config/{config_file.name} | range | read-only | description |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in record.parameters:
        lines.append(
            f"| `{p.name}` | {p.type} | {code(p.default)} | "
            + (code(configured[p.name]) if p.name in configured else "")
            + f" | {escaped(p.range, table=True)} | {'yes' if p.read_only else ''} | "
            f"{escaped(p.description, table=True)} |"
        )
    return lines


def type_text(entity: Entity) -> str:
    """The entity's type as the docs give it: the bridge's controller state is whichever of two types the
    environment has (control_msgs importable or not), so the page names both, whatever this process has."""
    from corr_transfer.nodes.bridge_node import CONTROL_MSGS_STATE, FALLBACK_STATE

    if entity.type in (CONTROL_MSGS_STATE, FALLBACK_STATE) and entity.name.endswith("/controller_state"):
        return f"`{CONTROL_MSGS_STATE}` (without control_msgs: `{FALLBACK_STATE}`)"
    return f"`{entity.type}`"


def entities_table(record: NodeRecord) -> list[str]:
    lines = ["| kind | name | type | QoS |", "|---|---|---|---|"]
    for e in record.entities:
        lines.append(f"| {e.kind} | `{e.name}` | {type_text(e)} | {e.qos} |")
    return lines


def reference(domain_id: int | None = None) -> str:
    records, own_parameters, own_entities = read_nodes(domain_id)
    own_services = sorted(name for kind, name in own_entities if kind == "service")
    own_topics = sorted(name for kind, name in own_entities if kind == "publisher")
    lines = [
        "# The nodes",
        "",
        "Generated by `docs/make_node_reference.py` from the nodes (`corr_transfer/nodes/`); do not edit.",
        "",
        "For each node: its module docstring (what it does, its topics, services and actions), then what a "
        "real instance declares and creates. Each node was constructed in one process with its parameter "
        "file `config/<node>.yaml` (and what its section says), with no other node on its graph, and not "
        "spun: the interface is the one it has at start-up with that configuration. Other parameters (a "
        "robot set, `experiment`, `controllers`, ...) give other topics. Names are resolved for the default "
        "node names and no namespace; `~/x` in the prose is `/<node>/x`.",
        "",
        "The parameter tables list each parameter's declared default (what it is without a parameter file) "
        "beside the value `config/<node>.yaml` gives it, the range or choices from its descriptor, and "
        "whether it is read-only (set at start-up only). Every node also has rclpy's own parameters ("
        + ", ".join(f"`{name}`" for name in sorted(own_parameters))
        + "), publishes "
        + ", ".join(f"`{name}`" for name in own_topics)
        + " and offers the services "
        + ", ".join(f"`~/{name}`" for name in own_services)
        + "; the tables leave those out.",
        "",
        "Contents: " + ", ".join(f"[{r.setup.name}](#{r.setup.name})" for r in records) + ".",
        "",
    ]
    for record in records:
        name = record.setup.name
        lines += [f"## {name}", "", f"`ros2 run corr_transfer {name}` (`{record.setup.module}`)", ""]
        lines += prose(record.doc)
        lines += [f"### Parameters of {name}", "", *parameters_table(record), ""]
        lines += [
            f"### What {name} creates",
            "",
            f"With config/{name}.yaml" + (f"; {record.how}" if record.how else "") + ":",
            "",
            *entities_table(record),
            "",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    OUT.write_text(reference())
    print(f"wrote {OUT}")
