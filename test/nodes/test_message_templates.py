"""corr_transfer.nodes.message_templates: serialised command messages equal to the built ones.

No DDS: rclpy's (de)serialisation only. The node-level check (successive publications over real DDS,
spliced onto the trajectory the node kept) is in test_nodes_transfer.py.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from corr_transfer.data.approach import SplicedTrajectory
from corr_transfer.data.trajectory import GeneratedTrajectory
from corr_transfer.nodes import message_templates
from corr_transfer.nodes.common import ros_types
from corr_transfer.nodes.controller_outputs import command_message, controller_part
from corr_transfer.nodes.message_templates import MessageTemplates


def spliced(robot, n: int, rng: np.random.Generator) -> SplicedTrajectory:
    dims = robot.state_size
    mean = rng.normal(size=(n, dims)) * 3.0  # yaw beyond +-pi too
    return SplicedTrajectory(
        robot.name,
        np.linspace(0.0, 1.0, n),
        np.cumsum(rng.uniform(0.001, 0.3, n)),
        mean,
        np.abs(mean),
        velocities=rng.normal(size=(n, dims)),
        accelerations=rng.normal(size=(n, dims)),
    )


def same(data, built) -> bool:
    """`data` (bytes or a message) is the message `built`, field by field."""
    cls = type(built)
    got = (
        deserialize_message(data, cls) if isinstance(data, bytes) else deserialize_message(serialize_message(data), cls)
    )
    return got == deserialize_message(serialize_message(built), cls)


@pytest.mark.parametrize("name", ["arm3", "arm2", "base"])
def test_filled_messages_are_the_built_ones_at_every_point_count(synthetic_robots, name):
    robot, types = synthetic_robots[name], ros_types()
    templates, rng = MessageTemplates(types), np.random.default_rng(0)
    # Fewer points than the template's first size, one, then more (the template grows), then fewer again.
    for n in (40, 39, 7, 1, 2, 40, 57, 3, 57):
        trajectory, start = spliced(robot, n, rng), float(rng.uniform(0.0, 2e9))
        data = templates.command(robot, trajectory, start)
        assert isinstance(data, bytes)
        assert same(data, command_message(types, robot, trajectory, start)), n


def test_controller_parts_are_the_built_ones(synthetic_robots):
    robot, types = synthetic_robots["arm3"], ros_types()
    templates, rng = MessageTemplates(types), np.random.default_rng(1)
    controllers = [SimpleNamespace(joints=["j3", "j1"]), SimpleNamespace(joints=["j2"])]
    for n in (30, 12, 31):
        trajectory, start = spliced(robot, n, rng), float(rng.uniform(0.0, 2e9))
        full = command_message(types, robot, trajectory, start)
        for controller in controllers:
            data = templates.controller(robot, controller, trajectory, start)
            assert isinstance(data, bytes)
            assert same(data, controller_part(types, robot, controller, full))


def test_a_publication_never_changes_an_earlier_one(synthetic_robots):
    """What is returned is the message's bytes, immutable: the template is refilled for the next one,
    and nothing it returned before (or the trajectory it was filled from) changes."""
    robot, types = synthetic_robots["arm3"], ros_types()
    templates, rng = MessageTemplates(types), np.random.default_rng(2)
    first = spliced(robot, 20, rng)
    kept = (first.times.copy(), first.mean.copy(), first.velocities.copy(), first.accelerations.copy())
    data = templates.command(robot, first, 100.0)
    copy = bytes(data)
    second = templates.command(robot, spliced(robot, 15, rng), 200.0)
    assert data == copy and second != data
    assert same(data, command_message(types, robot, first, 100.0))
    for before, now in zip(kept, (first.times, first.mean, first.velocities, first.accelerations)):
        assert np.array_equal(before, now)


def test_what_a_template_cannot_carry_is_built(synthetic_robots, monkeypatch):
    arm, base, types = synthetic_robots["arm3"], synthetic_robots["base"], ros_types()
    templates, rng = MessageTemplates(types), np.random.default_rng(3)
    # Without velocities (command_message then leaves them out of the points): built.
    plain = GeneratedTrajectory("arm3", np.linspace(0, 1, 5), np.linspace(0, 1, 5), np.ones((5, 3)), np.ones((5, 3)))
    built = templates.command(arm, plain, 10.0)
    assert not isinstance(built, bytes) and same(built, command_message(types, arm, plain, 10.0))
    # Stamps a builtin_interfaces Time cannot hold (past 2038 in int32 seconds): built, as before.
    assert not isinstance(templates.command(base, spliced(base, 5, rng), 2.2e9), bytes)
    # More points than a template is made for: built.
    monkeypatch.setattr(message_templates, "TEMPLATE_MAX_POINTS", 10)
    assert not isinstance(MessageTemplates(types).command(arm, spliced(arm, 11, rng), 10.0), bytes)


def test_a_template_that_fails_its_check_is_not_used(synthetic_robots, monkeypatch):
    robot, types = synthetic_robots["arm3"], ros_types()
    said = []
    logger = SimpleNamespace(warning=said.append)
    real = message_templates.SerializedTemplate.fill

    def wrong(self, values, n):  # a layout that came out wrong: the first position's bytes elsewhere
        return real(self, {**values, "positions": values["positions"][::-1]}, n)

    monkeypatch.setattr(message_templates.SerializedTemplate, "fill", wrong)
    templates, rng = MessageTemplates(types, logger), np.random.default_rng(4)
    trajectory = spliced(robot, 8, rng)
    data = templates.command(robot, trajectory, 5.0)
    assert not isinstance(data, bytes) and same(data, command_message(types, robot, trajectory, 5.0))
    assert len(said) == 1 and "differs from the built message" in said[0] and "built for each publication" in said[0]
    templates.command(robot, spliced(robot, 6, rng), 5.0)
    assert len(said) == 1  # said once: the robot's messages are built from then on
