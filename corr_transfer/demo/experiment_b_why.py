"""Why B's targets miss: the source whose transfers miss most, and what its observations tell.

Its transfers on its own training tasks (fitting or generalising), a linear probe of the cup's place
from each source's observations (demo/probes.py), how strongly they show the cup's distance against its
bearing, and whether each target's own demonstrator, planned at the place the probe reads, would do.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from corr_transfer.demo.goals import B_GOAL_ERROR_M
from corr_transfer.demo.probes import linear_probe, linear_probe_errors, observation_slopes, observed_features
from corr_transfer.demo.runner import fitting_or_generalising
from corr_transfer.demo.transfers import PAPER_OBSERVATIONS, TransferRun, cup_missed, transfer_and_execute
from corr_transfer.progress import progress_bar

if TYPE_CHECKING:
    from corr_transfer.data.demonstration import Demonstration
    from corr_transfer.model.correspondence import CorrespondenceModel
    from corr_transfer.robots import RobotSet
    from corr_transfer.sim.experiments import CupTask, Experiment


class WorstSource(NamedTuple):
    """B's Why line, the source it is about, and each target's cup error (cm) when planned by its own
    demonstrator at the place a linear regression reads from that source's observations."""

    text: str
    source: str
    planned_at_probe_cm: dict[str, float]


def worst_source(
    exp: Experiment[CupTask],
    model: CorrespondenceModel,
    runs: list[TransferRun],
    train_demos: list[Demonstration],
    test_demos: list[Demonstration],
    robots: RobotSet,
    diagnosed_tasks: int | None = None,
    progress: bool = False,
) -> WorstSource:
    """Why B's targets miss: the source whose transfers miss most, the targets' errors without it,
    its transfers on its own training tasks (as bad there: fitting, not generalising; the first
    `diagnosed_tasks` are executed), how well each source's observations place the test cups, and
    whether the targets could be placed from the place they tell."""
    blend = [r for r in runs if r.method == "blend"]

    def mean_cm(group: list[TransferRun]) -> float:
        return 100 * float(np.mean([r.outcome.goal_error_m for r in group]))

    source_cm = {s: mean_cm([r for r in blend if r.source == s]) for s in robots.names}
    worst = max(robots.names, key=source_cm.get)
    others = [n for n in robots.names if n != worst]
    without = {t: mean_cm([r for r in blend if r.target == t and r.source != worst]) for t in robots.names}
    train_tasks = {t.label: t for t in exp.train_tasks()}
    diagnosed = train_demos[:diagnosed_tasks]
    on_train = [
        r
        for d in progress_bar(diagnosed, desc="why: training tasks", disable=not progress, unit="task")
        for r in transfer_and_execute(exp, model, "blend", train_tasks[d.task], d, worst)
    ]
    trained = {t: mean_cm([r for r in on_train if r.target == t]) for t in others}
    tested = {t: mean_cm([r for r in blend if r.source == worst and r.target == t]) for t in others}
    # Each source's states at the observation phases, (training, test) rows: the three probes below share them.
    observed = {s: (observed_features(train_demos, s), observed_features(test_demos, s)) for s in robots.names}
    planned_text, planned_cm = _planned_at_probe(exp, train_demos, test_demos, observed[worst], worst, progress)
    text = (
        f"Why: the source whose transfers miss most is {worst} ({source_cm[worst]:.1f} cm mean). Without its "
        "transfers the targets' mean cup errors would be "
        + ", ".join(f"{t} {v:.1f}" for t, v in without.items())
        + " cm. "
        f"Transferred from {worst} on its own {len(diagnosed)} training tasks the errors are "
        + ", ".join(f"{t} {trained[t]:.1f}" for t in others)
        + " cm (test places: "
        + ", ".join(f"{t} {tested[t]:.1f}" for t in others)
        + " cm): "
        + fitting_or_generalising(np.mean(list(trained.values())), np.mean(list(tested.values())), "places")
        + " "
        + _cup_probe(exp, train_demos, test_demos, observed, worst, source_cm)
        + " "
        + _distance_against_bearing(exp, train_demos, observed, worst)
        + " "
        + planned_text
    )
    return WorstSource(text, worst, planned_cm)


def _cup_probe(
    exp: Experiment[CupTask],
    train_demos: list[Demonstration],
    test_demos: list[Demonstration],
    observed: dict[str, tuple[np.ndarray, np.ndarray]],
    worst: str,
    source_cm: dict[str, float],
) -> str:
    """Whether the worst source's observations tell the cup places apart (demo/probes.py), against the
    least telling of the other sources and how well blend transfers from that one (source_cm).
    observed: each source's observed features of the training and the test demonstrations."""
    train_y, test_y = (np.array([exp.task(d.task).cup for d in demos]) for demos in (train_demos, test_demos))
    probe = {
        s: 100 * float(np.mean(linear_probe_errors(train_x, train_y, test_x, test_y)))
        for s, (train_x, test_x) in observed.items()
    }
    vague = max((s for s in probe if s != worst), key=probe.get)
    if probe[worst] <= 1.5 * probe[vague]:
        verdict = (
            f"{worst}'s tell them about as well as {vague}'s, from which blend's transfers miss by "
            f"{source_cm[vague]:.1f} cm, so blend does not carry into the latent what {worst}'s tell"
        )
    else:
        verdict = f"{worst}'s tell them less well than any other source's: part of its miss is in what it observes"
    places = ", ".join(f"{s} {v:.1f}" for s, v in probe.items())
    return (
        f"A ridge regression from each source's {len(PAPER_OBSERVATIONS)} observations to the cup's place, "
        f"fitted on the training demonstrations, places the test cups within {places} cm (mean): {verdict}."
    )


def _distance_against_bearing(
    exp: Experiment[CupTask],
    train_demos: list[Demonstration],
    observed: dict[str, tuple[np.ndarray, np.ndarray]],
    worst: str,
) -> str:
    """How strongly each source's observations change with the cup's distance from the goal, against
    its bearing (demo/probes.py observation_slopes), over the steps the training places take in each:
    a source that shows the distance only as small differences of its observations is read less well."""
    offsets = np.array([np.subtract(exp.task(d.task).cup, exp.task(d.task).goal) for d in train_demos])
    params = np.column_stack(
        [np.degrees(np.arctan2(offsets[:, 1], offsets[:, 0])), 100 * np.hypot(offsets[:, 0], offsets[:, 1])]
    )
    bearings, distances = (np.unique(np.round(params[:, k], 1)) for k in (0, 1))
    if len(bearings) < 2 or len(distances) < 2:  # nothing to compare against
        return ""
    bearing_step, distance_step = float(np.diff(bearings).min()), float(np.ptp(distances))
    ratio = {}
    for s, (train_x, _) in observed.items():
        per_degree, per_cm = observation_slopes(train_x, params)
        ratio[s] = per_cm * distance_step / (per_degree * bearing_step)
    faintest_other = min(v for s, v in ratio.items() if s != worst)
    if ratio[worst] < 0.5 * faintest_other:
        verdict = (
            f"{worst}'s show it {faintest_other / ratio[worst]:.1f} times more faintly than any other "
            "source's, so the model must read it from small differences of its observations"
        )
    else:
        verdict = f"{worst}'s show it about as strongly as the others'"
    return (
        "Against the bearing, how strongly each source's observations show the cup's distance from the goal "
        f"(least-squares slopes over the training places, the {distance_step:.0f} cm between their distances "
        f"against the {bearing_step:.0f} deg between neighbouring bearings; 1: as strongly): "
        + ", ".join(f"{s} {v:.2f}" for s, v in ratio.items())
        + f": {verdict}."
    )


def _planned_at_probe(
    exp: Experiment[CupTask],
    train_demos: list[Demonstration],
    test_demos: list[Demonstration],
    observed: tuple[np.ndarray, np.ndarray],
    worst: str,
    progress: bool = False,
) -> tuple[str, dict[str, float]]:
    """Whether reading the cup's place from the worst source's observations as well as the linear probe
    does would be enough: each other target's own demonstrator plans for the place the probe reads from
    them, and that plan is executed on the real cup (no learned model in the loop). The sentence, and
    each target's mean cup error so (cm). observed: the worst source's observed features of the
    training and the test demonstrations."""
    train_y = np.array([exp.task(d.task).cup for d in train_demos])
    read = linear_probe(observed[0], train_y, observed[1])
    tasks = [exp.task(d.task) for d in test_demos]
    off = 100 * np.linalg.norm(read - np.array([t.cup for t in tasks]), axis=1)
    outcomes: dict[str, list] = {}
    jobs = [(target, task, place) for target in exp.robot_names if target != worst for task, place in zip(tasks, read)]
    for target, task, place in progress_bar(jobs, desc="why: plan at the probe's place", disable=not progress):
        times, states = exp.reference(replace(task, cup=(float(place[0]), float(place[1]))), target)
        outcomes.setdefault(target, []).append(exp.execute(task, target, times, states))
    spread = f"{off.min():.1f}" if len(off) == 1 else f"{off.min():.1f}-{off.max():.1f}"
    error_cm = {t: 100 * float(np.mean([o.goal_error_m for o in group])) for t, group in outcomes.items()}
    over = [t for t, error in error_cm.items() if error >= 100 * B_GOAL_ERROR_M]
    if over:
        verdict = (
            f"{', '.join(over)} {'lands' if len(over) == 1 else 'land'} 3 cm or more off even so: a transfer "
            f"from {worst} into {'it' if len(over) == 1 else 'them'} needs the place read more precisely than a "
            "linear regression on the same demonstrations reads it"
        )
    else:
        verdict = f"every target lands within 3 cm so: what {worst}'s observations tell is enough for them"
    return (
        f"Planned by each target's own demonstrator at the place that regression reads from {worst}'s "
        f"observations ({spread} cm off) and executed on the real cup, the cups end "
        + ", ".join(f"{t} {error_cm[t]:.1f} ({sum(cup_missed(o) for o in g)} missed)" for t, g in outcomes.items())
        + f" cm from the goal: {verdict}."
    ), error_cm
