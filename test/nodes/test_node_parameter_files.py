"""The parameter files the package ships (config/<node>.yaml) hold only parameters their node defines, each
of its exact ROS type, in its range and choices, passing its checks: read against the one definition of the
node's parameters (corr_transfer/model/transfer_settings.py, corr_transfer/nodes/node_parameters.py), the
definition a node declares its parameters from."""

from __future__ import annotations

from pathlib import Path

import pytest

from corr_transfer import settings
from corr_transfer.model.transfer_settings import TransferParameters
from corr_transfer.nodes.node_parameters import DEFINITIONS

CONFIG = Path(__file__).resolve().parents[2] / "config"


@pytest.mark.parametrize("node", sorted(DEFINITIONS))
def test_shipped_parameter_file_fits_the_node_definition(node):
    values = settings.read_parameter_file(CONFIG / f"{node}.yaml", node, *DEFINITIONS[node])
    assert values


def test_every_node_with_a_parameter_file_has_a_definition():
    assert sorted(p.stem for p in CONFIG.glob("*_node.yaml")) == sorted(DEFINITIONS)


@pytest.mark.parametrize(
    "line, says",
    [
        ("online_rat: 20.0", "online_rat: no such parameter"),
        ("online_rate: 20", "online_rate: a float parameter, given 20 (int)"),
        ("points: 1", "points: Input should be greater than or equal to 2"),
        ("limit_policy: clamp", "limit_policy must be one of clip, refuse, got 'clamp'"),
        ("decode_knots: 2", "decode_knots must be 0 (decode every point) or at least 4, got 2"),
    ],
)
def test_a_bad_parameter_file_is_refused_naming_the_key(tmp_path, line, says):
    shipped = (CONFIG / "transfer_node.yaml").read_text()
    bad = tmp_path / "transfer_node.yaml"
    bad.write_text(shipped + f"    {line}\n")
    with pytest.raises(settings.SettingsError) as error:
        settings.read_parameter_file(bad, "transfer_node", TransferParameters)
    assert says in str(error.value) and str(bad) in str(error.value)


def test_the_trainer_file_sets_its_own_parameters_beside_the_training_settings(tmp_path):
    bad = tmp_path / "trainer_node.yaml"
    bad.write_text((CONFIG / "trainer_node.yaml").read_text() + "    steps: 0\n")
    with pytest.raises(settings.SettingsError, match="steps"):
        settings.read_parameter_file(bad, "trainer_node", *DEFINITIONS["trainer_node"])
