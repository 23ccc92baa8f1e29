"""Training presets: YAML files of TrainConfig settings under config/train/.

A preset is named by its file's stem (`paper` is config/train/paper.yaml) or given as a path.
Each file says in its opening comment how its values were chosen and on which data.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from corr_transfer import settings
from corr_transfer.model.config import SearchConfig, TrainConfig

PRESET_FOLDER = Path("config") / "train"


def preset_folders() -> list[Path]:
    """Where presets are looked up: the installed package's share/ folder, then the source tree's."""
    folders = []
    try:
        from ament_index_python.packages import get_package_share_directory

        folders.append(Path(get_package_share_directory("corr_transfer")) / PRESET_FOLDER)
    except Exception:  # not installed through colcon, or no AMENT_PREFIX_PATH
        pass
    folders.append(Path(__file__).resolve().parents[2] / PRESET_FOLDER)
    return [folder for folder in folders if folder.is_dir()]


def preset_names() -> list[str]:
    names: set[str] = set()
    for folder in preset_folders():
        names.update(path.stem for path in folder.glob("*.yaml"))
    return sorted(names)


def preset_path(name_or_file: str | Path) -> Path:
    """The file of a preset name, or the path given if it is a file; SettingsError if neither."""
    path = Path(name_or_file).expanduser()
    if path.suffix in (".yaml", ".yml") or path.is_file():
        if not path.is_file():
            raise settings.SettingsError(f"recipe file {path} does not exist")
        return path
    for folder in preset_folders():
        candidate = folder / f"{name_or_file}.yaml"
        if candidate.is_file():
            return candidate
    raise settings.SettingsError(
        f"unknown recipe '{name_or_file}' (presets: auto, {', '.join(preset_names())}; or a YAML file)"
    )


def load_preset(name_or_file: str | Path) -> dict[str, Any]:
    """A preset's settings, checked: unknown keys and bad values raise SettingsError naming them."""
    path = preset_path(name_or_file)
    values = settings.read_yaml(path, TrainConfig)
    try:
        settings.build(TrainConfig, values)
    except settings.SettingsError as exc:
        raise settings.SettingsError(f"{path}: {exc}") from None
    return values


def scaled_to(values: dict[str, Any], steps: int) -> dict[str, Any]:
    """A preset run for `steps` instead of its own step count: its squared-error warm-up keeps its
    share of the steps (a preset that fits by squared error throughout still does)."""
    own = int(values.get("steps", TrainConfig().steps))
    warmup = int(values.get("mse_warmup", TrainConfig().mse_warmup))
    return {**values, "steps": steps, "mse_warmup": min(steps, round(warmup * steps / own)) if own else warmup}


def resolve_settings(recipe: str, *layers: dict[str, Any]) -> tuple[dict[str, Any], TrainConfig | None, SearchConfig]:
    """Training's settings layered the one way `corr-transfer train` and trainer_node both take: the
    defaults < the recipe (`auto`: none, the search chooses) < each layer in turn (a file, then flags;
    or parameters, then a goal's), every layer mixing training and search settings.

    Returns (the training settings the layers fix, the config of a fixed recipe or None for auto, the
    search's settings), checked (SettingsError naming the key) before any data is read."""
    fixed: dict[str, Any] = {}
    searched: dict[str, Any] = {}
    for layer in layers:
        train_part, search_part = settings.split(layer, TrainConfig)
        fixed.update(train_part)
        searched.update(search_part)
    search = settings.build(SearchConfig, searched)
    if recipe == "auto":
        settings.build(TrainConfig, fixed)
        return fixed, None, search
    return fixed, settings.build(TrainConfig, load_preset(recipe), fixed), search
