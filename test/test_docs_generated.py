"""The generated references in docs/ are what their scripts write from the code, so they cannot drift:
settings.md (the settings' one definition), cli.md (the `corr-transfer` parser) and nodes.md (the
nodes, constructed here with real rclpy). When one fails, regenerate it with the script it names."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

from ros_helpers import pick_domain_id

DOCS = Path(__file__).resolve().parents[1] / "docs"


def generator(name: str):
    """docs/<name>.py, imported as a module (docs/ is no package; registered, as dataclasses need)."""
    spec = importlib.util.spec_from_file_location(name, DOCS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_the_settings_reference_is_what_the_code_defines():
    """docs/settings.md is generated from the settings' one definition; regenerate it when they change."""
    module = generator("make_settings_reference")
    assert module.OUT.read_text() == module.reference(), "run: python docs/make_settings_reference.py"


def test_the_cli_reference_is_what_the_parser_defines():
    """docs/cli.md lists every subcommand (demo's from its entry point too) and flag of the parser."""
    module = generator("make_cli_reference")
    text = module.reference()
    for command in ("demo", "train", "transfer", "inspect", "repair"):
        assert f"## `corr-transfer {command}`" in text
    assert "`--steps`" in text and "settings.md" in text
    assert module.OUT.read_text() == text, "run: python docs/make_cli_reference.py"


def test_the_node_reference_is_what_the_nodes_declare_and_create():
    """docs/nodes.md is read from real nodes, started in this process in a private rclpy context (this
    session's domain, discovery off) that is shut down afterwards; the environment is left as it was."""
    import rclpy

    pick_domain_id()
    before = (dict(os.environ), rclpy.ok())
    module = generator("make_node_reference")
    text = module.reference(domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    assert (dict(os.environ), rclpy.ok()) == before
    for node in ("recorder_node", "trainer_node", "transfer_node", "bridge_node"):
        assert f"## {node}" in text and f"### Parameters of {node}" in text
    assert "| action server | `/trainer_node/train_model` | `corr_transfer_interfaces/action/Train` |" in text
    assert module.OUT.read_text() == text, "run: python docs/make_node_reference.py (in bash run.sh shell)"
