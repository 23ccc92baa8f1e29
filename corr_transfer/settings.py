"""Settings defined once, as pydantic models, and derived everywhere else.

A settings class (TrainConfig, SearchConfig, a node's parameters) declares each setting once: name,
type, default, allowed range or choices, whether it is read-only, and its help. From that one
declaration this module derives the command-line flags of `corr-transfer train` and `transfer`, the
YAML files under config/train/, `--set KEY=VALUE` parsing, the specs the nodes turn into ROS parameter
descriptors and the checks of a set-parameters call (`checked_update`); none keeps a copy.

Precedence is the usual one: the class's defaults < a YAML file < flags and --set. Unknown keys
and out-of-range values raise SettingsError naming the key, before anything runs.
"""

from __future__ import annotations

import argparse
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

Settings = TypeVar("Settings", bound=BaseModel)


# json_schema_extra of a Field that can only be set at start-up (a read-only ROS parameter).
READ_ONLY: dict[str, Any] = {"read_only": True}


class SettingsError(ValueError):
    """A setting that does not exist, or a value it does not take; says which and why."""


@dataclass(frozen=True)
class SettingSpec:
    """One setting as the command line, a ROS parameter and a YAML file see it."""

    name: str
    kind: type  # bool, int, float, str, or tuple (of ints)
    default: Any
    help: str
    choices: tuple[str, ...] | None = None
    minimum: float | None = None
    maximum: float | None = None
    read_only: bool = False

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def range_text(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.minimum is None and self.maximum is None:
            return ""
        low = "-inf" if self.minimum is None else _number(self.minimum)
        high = "inf" if self.maximum is None else _number(self.maximum)
        return f"in [{low}, {high}]"

    def parse(self, text: str) -> Any:
        """A value as written on a command line or after --set KEY=."""
        try:
            if self.kind is bool:
                lowered = text.strip().lower()
                if lowered not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError
                return lowered in ("true", "1", "yes")
            if self.kind is tuple:
                return tuple(int(part) for part in text.split(","))
            return self.kind(text)
        except ValueError:
            example = {bool: "true or false", tuple: "a comma-separated list such as 64,64,16"}
            raise SettingsError(f"{self.name}: '{text}' is not {example.get(self.kind, self.kind.__name__)}") from None

    def text(self, value: Any) -> str:
        """A value as the command line writes it."""
        if self.kind is tuple:
            return ",".join(str(v) for v in value)
        if self.kind is bool:
            return "true" if value else "false"
        return str(value)


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def _bound(info: FieldInfo, names: tuple[str, ...]) -> float | None:
    for meta in info.metadata:
        for name in names:
            value = getattr(meta, name, None)
            if value is not None:
                return float(value)
    return None


def _kind(annotation: Any) -> tuple[type, tuple[str, ...] | None]:
    if typing.get_origin(annotation) is Literal:
        return str, tuple(typing.get_args(annotation))
    if typing.get_origin(annotation) is tuple:
        return tuple, None
    if annotation in (bool, int, float, str):
        return annotation, None
    if isinstance(annotation, types.UnionType):
        raise TypeError(f"settings take no optional types ({annotation})")
    raise TypeError(f"unsupported setting type {annotation}")


def specs(cls: type[BaseModel]) -> list[SettingSpec]:
    """Every setting of `cls`, in declaration order."""
    out = []
    for name, info in cls.model_fields.items():
        kind, choices = _kind(info.annotation)
        out.append(
            SettingSpec(
                name,
                kind,
                info.get_default(call_default_factory=True),
                info.description or "",
                choices,
                _bound(info, ("ge", "gt")),
                _bound(info, ("le", "lt")),
                isinstance(info.json_schema_extra, dict) and bool(info.json_schema_extra.get("read_only")),
            )
        )
    return out


def spec(cls: type[BaseModel], name: str) -> SettingSpec:
    """The setting `name` of `cls`."""
    found = [s for s in specs(cls) if s.name == name]
    if not found:
        raise KeyError(f"{cls.__name__} has no setting '{name}'")
    return found[0]


def _readable(error: ValidationError, own_words: bool = False) -> str:
    """Each error as `key: message (got value)`; with `own_words`, a validator's message (which names the
    key) as it is, and a value not among a Literal's choices as `key must be one of a, b, got 'c'`."""
    parts = []
    for item in error.errors():
        key = ".".join(str(p) for p in item["loc"]) or "settings"
        message = item["msg"].removeprefix("Value error, ")
        if own_words and item["type"] == "value_error":
            parts.append(message)
            continue
        if own_words and item["type"] == "literal_error":
            expected = item["ctx"]["expected"].replace("'", "").replace(" or ", ", ")
            parts.append(f"{key} must be one of {expected}, got '{item['input']}'")
            continue
        if item["type"] == "extra_forbidden":
            message = "no such setting"
        parts.append(f"{key}: {message}" + ("" if item["type"] == "extra_forbidden" else f" (got {item['input']!r})"))
    return "; ".join(parts)


def build(cls: type[Settings], *layers: dict[str, Any]) -> Settings:
    """`cls` from its defaults overridden by each layer in turn; SettingsError names every bad key."""
    merged: dict[str, Any] = {}
    for layer in layers:
        merged.update(layer)
    unknown = sorted(set(merged) - set(cls.model_fields))
    if unknown:
        raise SettingsError(
            f"unknown setting{'s' * (len(unknown) > 1)} {', '.join(unknown)} (known: {', '.join(cls.model_fields)})"
        )
    try:
        return cls.model_validate(merged)
    except ValidationError as exc:
        raise SettingsError(_readable(exc)) from None


def checked_update(settings: Settings, values: Mapping[str, Any]) -> Settings:
    """A copy of `settings` with `values`, each checked as its field checks it (type, range, choices,
    validators); the others are not checked again. SettingsError says each value refused, in the
    validators' words: a set-parameters call is refused whole, before any of it applies. `settings`'s
    class validates assignment (ConfigDict(validate_assignment=True))."""
    unknown = sorted(set(values) - set(type(settings).model_fields))
    if unknown:
        raise SettingsError(f"unknown setting{'s' * (len(unknown) > 1)} {', '.join(unknown)}")
    updated, refused = settings.model_copy(), []
    for name, value in values.items():
        try:
            setattr(updated, name, value)
        except ValidationError as exc:
            refused.append(_readable(exc, own_words=True))
    if refused:
        raise SettingsError("; ".join(refused))
    return updated


def record(settings: BaseModel) -> dict[str, Any]:
    """The settings as plain JSON/YAML values (tuples as lists)."""
    return settings.model_dump(mode="json")


def changed(settings: BaseModel) -> dict[str, Any]:
    """Only the settings that differ from their class's defaults (as plain values)."""
    defaults = record(type(settings)())
    return {k: v for k, v in record(settings).items() if defaults[k] != v}


def _load_yaml(path: Path, what: str) -> Any:
    """A YAML file's content ({} when empty); SettingsError naming the file when it is missing or not YAML."""
    try:
        return yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise SettingsError(f"{path}: no such {what}") from None
    except yaml.YAMLError as exc:
        raise SettingsError(f"{path}: not valid YAML ({exc})") from None


def read_yaml(path: str | Path, *classes: type[BaseModel]) -> dict[str, Any]:
    """A settings file's mapping, its keys checked against those of `classes` (values are checked by
    build)."""
    path = Path(path)
    data = _load_yaml(path, "settings file")
    if not isinstance(data, dict):
        raise SettingsError(f"{path}: a settings file holds a mapping of setting: value")
    known = set().union(*(cls.model_fields for cls in classes))
    unknown = sorted(set(data) - known)
    if unknown:
        raise SettingsError(f"{path}: unknown setting{'s' * (len(unknown) > 1)} {', '.join(map(str, unknown))}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}


def read_parameter_file(path: str | Path, node: str, *classes: type[BaseModel]) -> dict[str, Any]:
    """A ROS parameter file's `node: ros__parameters:` mapping, checked against the parameters' definitions
    (`classes`) as the node would take it: every key one of theirs, each value of its parameter's type
    exactly (ROS refuses 1 for a float parameter), within its range and choices, passing its checks.
    SettingsError names the file and each bad key."""
    path = Path(path)
    data = _load_yaml(path, "parameter file")
    values = data.get(node, {}).get("ros__parameters") if isinstance(data.get(node), dict) else None
    if not isinstance(values, dict):
        raise SettingsError(f"{path}: no `{node}: ros__parameters:` mapping")
    by_name = {spec.name: (cls, spec) for cls in classes for spec in specs(cls)}
    problems = [f"{key}: no such parameter" for key in values if key not in by_name]
    for key, value in values.items():
        if key in by_name:
            kind = by_name[key][1].kind
            expected = list if kind is tuple else kind
            if type(value) is not expected:
                problems.append(f"{key}: a {kind.__name__} parameter, given {value!r} ({type(value).__name__})")
    for cls in classes:
        own = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in cls.model_fields}
        try:
            if cls.model_config.get("validate_assignment"):
                checked_update(cls.model_construct(), own)
            else:
                build(cls, own)
        except SettingsError as exc:
            problems.append(str(exc))
    if problems:
        raise SettingsError(f"{path}: " + "; ".join(problems))
    return values


def split(values: dict[str, Any], cls: type[BaseModel]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the values that are settings of `cls`, the others)."""
    return (
        {k: v for k, v in values.items() if k in cls.model_fields},
        {k: v for k, v in values.items() if k not in cls.model_fields},
    )


def parse_assignments(items: list[str], *classes: type[BaseModel]) -> dict[str, Any]:
    """['steps=300', 'normalization=task'] -> {'steps': 300, 'normalization': 'task'}."""
    by_name = {spec.name: spec for cls in classes for spec in specs(cls)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise SettingsError(f"--set {item}: write KEY=VALUE")
        if key not in by_name:
            raise SettingsError(f"--set {item}: unknown setting '{key}'")
        out[key] = by_name[key].parse(text)
    return out


def add_flags(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type[BaseModel]) -> None:
    """One flag per setting. Its default is SUPPRESS, so a parsed namespace holds only the flags
    given: they override a YAML file, and `--recipe auto` leaves them out of its search."""
    for setting in specs(cls):
        add_flag(parser, setting)


def add_flag(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    setting: SettingSpec,
    flag: str | None = None,
    default: Any = argparse.SUPPRESS,
    help: str | None = None,
    metavar: str | None = None,
    in_range: bool = False,
) -> None:
    """The flag of one setting (`flag`: under another name than its own), its value parsed as the
    setting's (`in_range`: and refused outside its range, else build checks it); `default` SUPPRESS leaves
    it out of the namespace unless given. The help is the setting's (or `help`) with its default and range."""
    extra = f", {setting.range_text}" if setting.range_text and not setting.choices else ""
    shown = '""' if setting.default == "" else setting.text(setting.default)
    helptext = f"{help or setting.help} (default: {shown}{extra})".replace("%", "%%")
    flag = flag or setting.flag
    if setting.kind is bool:
        parser.add_argument(
            flag, dest=setting.name, action=argparse.BooleanOptionalAction, default=default, help=helptext
        )
        return

    def parse(text: str) -> Any:
        try:
            value = setting.parse(text)
        except SettingsError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        low, high = setting.minimum, setting.maximum
        if in_range and ((low is not None and value < low) or (high is not None and value > high)):
            raise argparse.ArgumentTypeError(f"{flag} must be {setting.range_text}, got {text}")
        return value

    parser.add_argument(
        flag,
        dest=setting.name,
        type=parse,
        choices=setting.choices,
        default=default,
        metavar=None if setting.choices else metavar or ("N,N,..." if setting.kind is tuple else setting.name.upper()),
        help=helptext,
    )


def given_flags(args: argparse.Namespace, cls: type[BaseModel]) -> dict[str, Any]:
    """The settings of `cls` that the command line gave explicitly."""
    return {name: getattr(args, name) for name in cls.model_fields if hasattr(args, name)}


def flags_for(values: dict[str, Any], cls: type[BaseModel]) -> list[str]:
    """The command-line flags that set `values` (the inverse of add_flags)."""
    out: list[str] = []
    for spec in specs(cls):
        if spec.name not in values:
            continue
        value = values[spec.name]
        if spec.kind is bool:
            out.append(spec.flag if value else "--no-" + spec.flag[2:])
        else:
            out += [spec.flag, spec.text(tuple(value) if spec.kind is tuple else value)]
    return out
