"""The issue's goals for each experiment: what each targets, what a run achieved, by how much it missed.

The report's goal table and the average of the seeds' models (demo/ensemble.py) score the same goals
from these functions; lengths read in cm as everywhere in the report.
"""

from __future__ import annotations

from dataclasses import dataclass

B_GOAL_ERROR_M = 0.03  # the goal for B: mean cup error under 3 cm per target


@dataclass
class Goal:
    """One of the issue's goals, with what this run achieved and by how much it missed."""

    name: str
    target: str
    achieved: str
    met: bool
    gap: str = ""  # how far from the target, when missed
    # The figure `achieved` shows as a number (a ratio, cm, deg, s), so that several seeds' runs can be
    # averaged (demo/report.py's summary, from each seed's goals.json).
    value: float | None = None
    covers: str = ""  # what the mean is over, e.g. "4 test tasks, 4 transfers"
    unit: str = ""  # value's: "" (a ratio), "x ProMP's", "cm", "deg" or "s"

    def shown(self, value: float) -> str:
        """`value` written as this goal's figure is (several seeds' mean and spread)."""
        if self.unit == "x ProMP's":
            return f"{value:.2f}x ProMP's"
        digits = {"": 3, "deg": 2, "cm": 1, "s": 0}.get(self.unit, 3)
        return f"{value:.{digits}f} {self.unit}".rstrip()


def goal_table(goals: list[Goal]) -> list[str]:
    lines = ["| goal | target | achieved | met | gap |", "|---|---|---|---|---|"]
    lines += [
        f"| {g.name} | {g.target} | {g.achieved} | {'yes' if g.met else 'no'} | {g.gap if not g.met else '-'} |"
        for g in goals
    ]
    return lines + [""]


def a_goals(
    blend: tuple[float, float], acnmp: tuple[float, float], promp: tuple[float, float], covers: str = ""
) -> list[Goal]:
    """A's goals from the test MSEs (base, arm) of blend, acnmp and the ProMP."""
    goals = []
    for i, part in enumerate(("base", "arm")):
        ratio = blend[i] / acnmp[i]
        goals.append(
            Goal(
                f"A: blend/acnmp test MSE, {part}",
                "<= 0.50",
                f"{ratio:.3f}",
                ratio <= 0.5,
                f"{ratio - 0.5:.3f} over (blend {blend[i]:.4g}, acnmp {acnmp[i]:.4g})",
                ratio,
                covers,
            )
        )
        goals.append(
            Goal(
                f"A: blend vs ProMP test MSE, {part}",
                "blend < ProMP",
                f"{blend[i]:.4g} vs {promp[i]:.4g}",
                blend[i] < promp[i],
                f"blend {blend[i] / promp[i]:.1f}x ProMP's error",
                blend[i] / promp[i],  # as a ratio, which several seeds' runs average
                covers,
                "x ProMP's",
            )
        )
    return goals


def b_goal(target: str, error: float, own: float, why: str = "", covers: str = "") -> Goal:
    """B's goal for one target: its mean cup error (m), beside its own demonstration's."""
    return Goal(
        f"B: mean cup error, target {target}",
        "< 3 cm",
        f"{cm(error)} cm",
        error < B_GOAL_ERROR_M,
        f"{miss_size(error - B_GOAL_ERROR_M)} over (own demonstration: {cm(own)} cm{why})",
        100 * error,
        covers,
        "cm",
    )


def c_goals(
    target: str,
    direction: float,
    position: float,
    own_direction: float,
    own_position: float,
    why: str = "",
    covers: str = "",
) -> list[Goal]:
    """C's two goals for one target: mean direction (deg) and position (m) errors."""
    return [
        Goal(
            f"C: mean direction error, target {target}",
            "< 2 deg",
            f"{direction:.2f} deg",
            direction < 2,
            f"{direction - 2:.2f} deg over (own demonstration: {own_direction:.2f} deg{why})",
            direction,
            covers,
            "deg",
        ),
        Goal(
            f"C: mean position error, target {target}",
            "< 4 cm",
            f"{cm(position)} cm",
            position < 0.04,
            f"{miss_size(position - 0.04)} over (own demonstration: {cm(own_position)} cm{why})",
            100 * position,
            covers,
            "cm",
        ),
    ]


def cm(x: float) -> str:
    return f"{100 * x:.1f}"


def miss_size(metres: float) -> str:
    """A miss's size: in cm, or in mm when it would read as 0.0 cm."""
    return f"{100 * metres:.1f} cm" if metres >= 0.0005 else f"{1000 * metres:.1f} mm"
