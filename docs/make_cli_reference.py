"""Write docs/cli.md, the reference of every `corr-transfer` subcommand and flag, from the parser itself
(corr_transfer.cli.main.build_parser, with the subcommands that installed packages add through the
entry-point group corr_transfer.commands: the demo's). A test checks the file is what this script writes,
so the reference cannot drift from the code.

It walks the parser's actions (names, metavar, type, choices, default, help) instead of pasting
`--help`, whose layout follows the terminal's width. Run it where corr_transfer is installed (run.sh does
`pip install -e .`), or the entry-point subcommands are missing:

    .venv/bin/python docs/make_cli_reference.py
"""

from __future__ import annotations

import argparse
import importlib.metadata
from pathlib import Path

from corr_transfer import settings
from corr_transfer.cli.main import COMMAND_GROUP, build_parser
from corr_transfer.model.config import SearchConfig, TrainConfig

OUT = Path(__file__).with_name("cli.md")
SETTINGS_SECTIONS = {
    TrainConfig: "Training (`TrainConfig`)",
    SearchConfig: "The search (`SearchConfig`, used by `--recipe auto`)",
}


def cell(text: str) -> str:
    """Text for a Markdown table cell: one line, `|` escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def expanded_help(action: argparse.Action, prog: str) -> str:
    """The action's help with its %(...)s filled in as argparse fills them (HelpFormatter._expand_help)."""
    if not action.help:
        return ""
    params = dict(vars(action), prog=prog)
    params = {k: v for k, v in params.items() if v is not argparse.SUPPRESS}
    params = {k: getattr(v, "__name__", v) for k, v in params.items()}
    if params.get("choices") is not None:
        params["choices"] = ", ".join(str(c) for c in params["choices"])
    return action.help % params


def value_word(action: argparse.Action) -> str:
    """What follows the flag on the command line (or stands for a positional), as argparse names it."""
    if action.nargs == 0:
        return ""
    if action.metavar is not None:
        name = action.metavar
    elif action.choices is not None:
        name = "{" + ",".join(str(c) for c in action.choices) + "}"
    else:
        name = action.dest.upper()
    if action.nargs == "+":
        name = f"{name} [{name} ...]"
    elif action.nargs == "*":
        name = f"[{name} ...]"
    elif action.nargs == "?":
        name = f"[{name}]"
    return name


def value_text(action: argparse.Action) -> str:
    """value_word, with the type when argparse converts to int or float."""
    word = value_word(action)
    if not word:
        return ""
    kind = action.type.__name__ if action.type in (int, float) else ""
    return f"`{cell(word)}`" + (f" ({kind})" if kind else "")


def default_text(action: argparse.Action) -> str:
    if action.required:
        return "required"
    default = action.default
    if default is argparse.SUPPRESS or default is None or default == []:
        return "—"
    if isinstance(default, bool):
        return f"`{str(default).lower()}`"
    return '`""`' if default == "" else f"`{default}`"


def names_text(action: argparse.Action) -> str:
    return ", ".join(f"`{name}`" for name in action.option_strings)


def sentence(text: str) -> str:
    text = cell(text)
    return text[:1].upper() + text[1:] + ("" if text.endswith(".") else ".")


def usage(name: str, parser: argparse.ArgumentParser) -> str:
    """The subcommand's positionals and required flags, then [options]: a width-free usage line."""
    words = [parser.prog]
    for action in parser._actions:
        if not action.option_strings:
            words.append(value_word(action))
        elif action.required:
            words.append(f"{action.option_strings[0]} {value_word(action)}".strip())
    return " ".join(words) + " [options]"


def settings_class(group: argparse._ArgumentGroup) -> type | None:
    """The settings class whose flags (settings.add_flags) fill this group, if it is such a group."""
    actions = group._group_actions
    if not actions:
        return None
    for cls in SETTINGS_SECTIONS:
        flags = {spec.flag for spec in settings.specs(cls)}
        if all(action.option_strings and action.option_strings[0] in flags for action in actions):
            return cls
    return None


def positionals_table(actions: list[argparse.Action], prog: str) -> list[str]:
    lines = ["| argument | what it does |", "|---|---|"]
    for action in actions:
        lines.append(f"| `{cell(value_word(action))}` | {cell(expanded_help(action, prog))} |")
    return lines


def options_table(actions: list[argparse.Action], prog: str) -> list[str]:
    lines = ["| flag | value | default | what it does |", "|---|---|---|---|"]
    for action in actions:
        lines.append(
            f"| {names_text(action)} | {value_text(action)} | {default_text(action)} | "
            f"{cell(expanded_help(action, prog))} |"
        )
    return lines


def settings_table(actions: list[argparse.Action], cls: type) -> list[str]:
    lines = [
        f"Derived from `{cls.__name__}` (`corr_transfer/model/config.py`): each flag's default, allowed values "
        f"and meaning are in [settings.md](settings.md), section {SETTINGS_SECTIONS[cls]}. A flag given here "
        "overrides `--recipe` and `--config`; with `--recipe auto` it is kept, not searched. The parser "
        "leaves a setting that is not given unset, so that the recipe's or file's value holds.",
        "",
        "| flag | value | type |",
        "|---|---|---|",
    ]
    specs = {spec.flag: spec for spec in settings.specs(cls)}
    for action in actions:
        spec = specs[action.option_strings[0]]
        kind = {tuple: "list of int", bool: "on / off"}.get(spec.kind, spec.kind.__name__)
        lines.append(f"| {names_text(action)} | {value_text(action)} | {kind} |")
    return lines


def subcommand(name: str, summary: str, parser: argparse.ArgumentParser) -> list[str]:
    lines = [f"## `corr-transfer {name}`", "", sentence(summary), "", f"    {usage(name, parser)}", ""]
    for group in parser._action_groups:
        actions = [a for a in group._group_actions if not isinstance(a, argparse._HelpAction)]
        if not actions:
            continue
        title = {"positional arguments": "Positional arguments", "options": "Options"}.get(group.title, group.title)
        lines += [f"### {title[0].upper() + title[1:]}", ""]
        cls = settings_class(group)
        if cls is not None:
            lines += settings_table(actions, cls)
        elif all(not a.option_strings for a in actions):
            lines += positionals_table(actions, parser.prog)
        else:
            lines += options_table(actions, parser.prog)
        lines.append("")
    return lines


def reference() -> str:
    if not list(importlib.metadata.entry_points(group=COMMAND_GROUP)):
        raise SystemExit(
            f"no subcommands registered under the entry-point group {COMMAND_GROUP}: install corr_transfer "
            "(pip install -e ., as run.sh does) so that `demo` is in the reference"
        )
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    summaries = {choice.dest: choice.help for choice in sub._choices_actions}
    lines = [
        "# The `corr-transfer` command",
        "",
        "Generated by `docs/make_cli_reference.py` from the parser (`corr_transfer/cli/parser.py`, and "
        "`corr_transfer/demo/command.py` through the entry-point group "
        f"`{COMMAND_GROUP}`); do not edit.",
        "",
        cell(parser.description),
        "",
        "    corr-transfer SUBCOMMAND [options]",
        "",
        "Every subcommand also takes `-h`/`--help`. A user's error (a bad file, an unknown robot, an "
        "out-of-range setting) ends with one line on stderr and exit status 2.",
        "",
        "| subcommand | what it does |",
        "|---|---|",
        *(f"| [`{name}`](#corr-transfer-{name}) | {cell(summaries.get(name, ''))} |" for name in sub.choices),
        "",
    ]
    for name, subparser in sub.choices.items():
        lines += subcommand(name, summaries.get(name, ""), subparser)
    return "\n".join(lines)


if __name__ == "__main__":
    OUT.write_text(reference())
    print(f"wrote {OUT}")
