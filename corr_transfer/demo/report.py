"""The demo's report files: each seed's README.md, and the summary of a run over several seeds.

A seed's report is rewritten as each of its sections finishes, so that a later section's failure
keeps what is done; the sections' own lines come from demo/experiment_*.py and demo/external_data.py.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from corr_transfer.demo import SEEDLESS_SECTIONS
from corr_transfer.demo.goals import goal_table
from corr_transfer.demo.sections import SectionResult

# The table of what `--recipe auto` chose for each section's main model (rows: runner.choice_row).
CHOICE_HEADING = "## What `--recipe auto` chose for the main models"
CHOICE_HEADER = [
    "| section | chosen | cross-validated score (lower is better) | search budget, used | network trials completed |",
    "|---|---|---|---|---|",
]

if TYPE_CHECKING:
    from corr_transfer.demo.goals import Goal


@dataclass
class SeedReport:
    """One seed's report (README.md in its folder), rewritten as each of its sections finishes."""

    path: Path
    seed: int
    head: list[str]
    sections: list[str]
    done: dict[str, SectionResult] = field(default_factory=dict)
    extra_goals: list = field(default_factory=list)

    @property
    def goals(self) -> list:
        return [g for s in self.sections if s in self.done for g in self.done[s].goals] + list(self.extra_goals)

    @property
    def choices(self) -> list[str]:
        return [row for s in self.sections if s in self.done for row in self.done[s].choices]

    def write(self, extra: list[str] = ()) -> list[str]:
        body = [line for s in self.sections if s in self.done for line in self.done[s].lines]
        chosen = [CHOICE_HEADING, "", *CHOICE_HEADER, *self.choices, ""] if self.choices else []
        lines = (
            self.head
            + [
                "## Goals (the issue's) and what this run achieved",
                "",
                "Means over this run's test transfers (one seed); a missed goal says by how much.",
                "",
                *goal_table(self.goals),
            ]
            + chosen
            + body
            + list(extra)
        )
        self.path.write_text("\n".join(lines))  # keep what is done if a later section fails
        # The same goals as numbers, for a summary over seeds (and docs/make_results.py).
        self.path.with_name("goals.json").write_text(
            json.dumps(
                {"seed": self.seed, "goals": [asdict(g) for g in self.goals], "choices": self.choices},
                indent=1,
                default=lambda x: x.item(),  # numpy's scalars (a goal's met is often a numpy bool)
            )
        )
        return lines


def seeds_summary(
    path: Path,
    command: str,
    seeds: list[int],
    reports: dict[int, SeedReport],
    averaged: list,
    machine: str,
    machine_time: str,
    total: float,
    averaging_seconds: float,
) -> list[str]:
    """The report of a run over several seeds: each goal per seed, their mean and spread, by how many
    seeds it was met, and what the average of the seeds' models achieved."""
    per_seed = {seed: {g.name: g for g in reports[seed].goals} for seed in seeds}
    per_seed["average"] = {g.name: g for g in averaged}
    first = reports[seeds[0]].goals
    lines = [
        "# corr_transfer demo report, several seeds",
        "",
        f"{command} for seeds {', '.join(map(str, seeds))}: one training per seed, otherwise as a single-seed "
        f"run. Every figure below was measured in this run, {machine}",
        "",
        "## Goals per seed",
        "",
        "One training gives one sample: the same code with another seed, or on other numeric kernels, "
        "trains another model, so a goal met by one seed only is not met reliably. The last column is "
        "the average of the seeds' models (corr_transfer/model/ensemble.py: their generated means "
        "averaged), transferred and executed as each seed's model was. Every seed transfers the same test "
        "tasks (TEST_TASK_SEED); the last column says what each seed's mean is over.",
        "",
        "| goal | target | "
        + " | ".join(f"seed {s}" for s in seeds)
        + " | mean of the seeds | spread (lowest to highest) | met by | average of the models | each seed's mean over"
        + " |",
        "|---|---|" + "---|" * len(seeds) + "---|---|---|---|---|",
    ]

    def shown(g: Goal | None) -> str:
        return f"{g.achieved} ({'met' if g.met else 'missed'})" if g else "-"

    for goal in first:
        cells = [per_seed[s].get(goal.name) for s in seeds]
        values = [g.value for g in cells if g is not None and g.value is not None]
        mean = goal.shown(sum(values) / len(values)) if values else "-"
        spread = f"{goal.shown(min(values))} to {goal.shown(max(values))}" if values else "-"
        lines.append(
            f"| {goal.name} | {goal.target} | " + " | ".join(shown(g) for g in cells) + f" | {mean} | {spread} | "
            f"{sum(bool(g and g.met) for g in cells)} of {len(seeds)} | "
            f"{shown(per_seed['average'].get(goal.name))} | {goal.covers or '-'} |"
        )
    if any(reports[s].choices for s in seeds):
        lines += ["", CHOICE_HEADING + ", per seed", "", "| seed " + CHOICE_HEADER[0], "|---" + CHOICE_HEADER[1]]
        lines += [f"| {s} " + row for s in seeds for row in reports[s].choices]
    lines += [
        "",
        "Each seed's full report: " + ", ".join(f"[seed {s}](seed_{s}/README.md)" for s in seeds),
        "",
        "## Run time",
        "",
        machine_time,
        "",
        "| section | " + " | ".join(f"seed {s} s" for s in seeds) + " |",
        "|---|" + "---|" * len(seeds),
    ]
    for section in reports[seeds[0]].sections:
        lines.append(
            f"| {section} | " + " | ".join(section_seconds(reports[s], section, seeds[0]) for s in seeds) + " |"
        )
    lines += [
        f"| total (wall, all seeds) | {total:.0f} |" + " |" * (len(seeds) - 1),
        f"| the average of the models, after | {averaging_seconds:.0f} |" + " |" * (len(seeds) - 1),
        "",
    ]
    path.write_text("\n".join(lines))
    return lines


def section_seconds(report: SeedReport, section: str, first_seed: int) -> str:
    """A section's time in a seed's report; a seedless section ran once, for the first seed."""
    seconds = f"{report.done[section].seconds:.0f}"
    return seconds if section not in SEEDLESS_SECTIONS or report.seed == first_seed else f"(seed {first_seed}'s run)"
