"""`corr-transfer transfer`: generate every other robot's trajectory from a bag of one source robot (or several)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from corr_transfer.cli.errors import CliError
from corr_transfer.data.conditioning import nearest_indices, parse_names, parse_phases, parse_weights
from corr_transfer.model.model_file import read_metadata
from corr_transfer.robots import load_robot_set


def cmd_transfer(args: argparse.Namespace) -> int:
    expected = load_robot_set(args.robots) if args.robots else None
    names = [r["name"] for r in read_metadata(args.model[0])["robots"]["robots"]]
    for path in args.model[1:]:
        read_metadata(path)  # missing or foreign files are refused here, before torch loads
    sources = parse_names(args.source)
    for name in sources:
        if name not in names:
            raise CliError(f"unknown source robot '{name}' (model has {', '.join(names)})")
    if len(sources) == len(names):
        raise CliError(f"--source names every robot of the model ({', '.join(sources)}): none is left to generate")
    weights = parse_weights(args.source_weights)
    bag = Path(args.bag)
    if not (bag / "metadata.yaml").is_file():
        raise CliError(f"--bag {bag}: not a rosbag2 bag folder (no metadata.yaml)")
    wanted = parse_phases(args.condition_phases)
    from corr_transfer.data.bag_writer import STD_NODE, std_topic
    from corr_transfer.data.dataset import DatasetError, read_robot
    from corr_transfer.data.limits import check_trajectories
    from corr_transfer.data.trajectory import write_commands_bag
    from corr_transfer.model.correspondence import blend_text, check_weights, generate_from
    from corr_transfer.model.ensemble import load_models

    if weights is not None:
        check_weights(weights, sources, "--weights")
    model = load_models(args.model, expected, device=args.device)
    recordings, observations = {}, {}
    for name in sources:  # each source's phase runs from its own first to its last message
        try:
            recordings[name] = recording = read_robot(bag, model.robots[name]).trajectory
        except DatasetError as exc:
            raise CliError(f"{exc}") from None
        idx = nearest_indices(recording.phases, wanted)
        observations[name] = (recording.phases[idx], recording.states[idx])
    blend = weights if len(sources) > 1 else None  # one source: p = 1
    generated = generate_from(model, observations, points=args.points, weights=blend)
    # The same check transfer_node makes before publishing: what goes into the bag may be executed.
    checks = check_trajectories(model.robots, generated, args.limit_policy)
    trajectories = {name: c.trajectory for name, c in checks.items() if c.trajectory is not None}
    if not trajectories:
        raise CliError(
            "every generated trajectory was refused: " + "; ".join(f"{name} {c.note}" for name, c in checks.items())
        )
    out = Path(args.out)
    start = min(float(r.stamps[0]) for r in recordings.values())
    # Each command with its std on the topic transfer_node publishes it on, so offline users get it too.
    write_commands_bag(out, model.robots, trajectories, start, overwrite=args.force, std_node=STD_NODE)
    for name, check in checks.items():
        target, traj = model.robots[name], check.trajectory
        if traj is not None:
            print(
                f"{name:>12}: {len(traj.times)} points over {traj.duration:.2f} s on {target.command_topic} "
                f"({target.command_type}), mean std {float(np.mean(traj.std)):.3g} on {std_topic(name)}"
            )
        if check.note:
            print(f"{name:>12}: {check.note}", file=sys.stderr)
    used = " and ".join(f"{len(observations[n][0])} of {len(recordings[n].phases)} '{n}'" for n in sources)
    shares = f" ({blend_text(observations, blend, '--weights')})" if len(sources) > 1 else ""
    print(f"conditioned on {used} messages{shares}; wrote {out}")
    return 0
