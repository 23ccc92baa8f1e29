"""A search record (model/search.py) in a few lines, as `train` and `inspect` print it."""

from __future__ import annotations


def search_summary(record: dict, every_trial: bool = False) -> str:
    """A few lines on a search record: trials run, the winner and its settings (and each trial)."""
    states = [t["state"] for t in record["trials"]]
    counts = ", ".join(f"{states.count(s)} {s.lower()}" for s in sorted(set(states)))
    winner = record["winner"]
    choice = record.get("choice")  # records written before the closed-form heads have none
    lines = [
        f"{len(states)} trials ({counts}) in {record['seconds']:.0f} s of a {record['budget_s']:g} s budget, "
        f"{record['folds']}-fold; study {record['study']}" + (f" in {record['storage']}" if record["storage"] else ""),
    ]
    if choice:
        lines.append(
            f"chose {choice['chosen']} ({choice['rule']}): "
            + ", ".join(f"{k} {v:.4g}" for k, v in sorted(choice["scores"].items(), key=lambda kv: kv[1]))
        )
    if choice and (loo := choice.get("loo")):  # records written before the closed forms' leave-one-out have none
        lines.append(
            "leave-one-out: "
            + ", ".join(f"{k} {v:.4g}" for k, v in sorted(loo["scores"].items(), key=lambda kv: kv[1]))
            + f" (the mix's weight on the head {loo['weight']:g})"
        )
    lines += [
        f"winner: trial {winner['number']}"
        + (f" (preset {winner['preset']})" if winner.get("preset") else "")
        + f", score {winner['score']:.4g}, stopped at step {winner['best_step']}",
        "its settings: "
        + (", ".join(f"{k}={v}" for k, v in sorted((winner["settings"] or {}).items())) or "the defaults"),
    ]
    if confirmation := record.get("confirmation"):
        scored = "; ".join(
            f"trial {e['number']} {e['first']:.4g} / {e['second']:.4g} -> {e['combined']:.4g}"
            for e in confirmation["trials"]
        )
        chosen = next(e for e in confirmation["trials"] if e["number"] == confirmation["winner"])
        lines.append(
            f"second split (first / second -> mean): {scored}; the winner refits to step {chosen['best_step']}"
        )
    if every_trial:
        lines.append(f"{'trial':>5}  {'state':<8} {'score':>9} {'seconds':>7}  preset / settings")
        for t in record["trials"]:
            score = f"{t['score']:.4g}" if t["score"] is not None else "-"
            what = t.get("preset") or ", ".join(f"{k}={v}" for k, v in sorted((t.get("settings") or {}).items()))
            lines.append(f"{t['number']:>5}  {t['state']:<8} {score:>9} {t.get('seconds') or 0:>7}  {what}")
    return "\n".join(lines)
