"""Model files: one safetensors file holding the weights and a JSON metadata record.

safetensors stores raw tensors and string metadata only, so loading a model never
unpickles (and so never runs) code. Files are written atomically: a reader sees
the old model or the new one, never half of one.
"""

from __future__ import annotations

import glob
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from corr_transfer.model.correspondence import CorrespondenceModel
from corr_transfer.model.errors import ModelFileError, TrainingCheckpointError
from corr_transfer.model.heads import ROLES, head_from_record, head_record
from corr_transfer.model.model_file import FORMAT, FORMAT_WITH_HEAD, META_KEY, read_metadata
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.normalization import Normalizer
from corr_transfer.robots import RobotSet, RobotSetError, robot_set_from_dict


def save_model(model: CorrespondenceModel, path: str | Path) -> Path:
    path = Path(path)
    tensors = {f"net.{k}": v.detach().contiguous() for k, v in model.network.state_dict().items()}
    for name, norm in zip(model.robots.names, model.normalizers):
        tensors[f"norm.{name}.mean"] = torch.tensor(norm.mean, dtype=torch.float64)
        tensors[f"norm.{name}.std"] = torch.tensor(norm.std, dtype=torch.float64)
        if norm.constant_std is not None:
            tensors[f"norm.{name}.constant_std"] = torch.tensor(norm.constant_std, dtype=torch.float64)
        tensors[f"norm.{name}.std_scale"] = torch.tensor(norm.std_scale, dtype=torch.float64)
    head = None
    if model.head is not None:
        arrays, record = head_record(model.head)
        tensors.update({k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float64)) for k, v in arrays.items()})
        head = {**record, "role": model.head_role}
    meta = {
        "format": FORMAT if head is None else FORMAT_WITH_HEAD,
        "robots": model.robots.to_dict(),
        "method": model.method,
        "hyperparameters": model.hyperparameters,
        "durations": model.durations,
        "encoder_layers": _layer_sizes(model.network.encoder(0))[1:],
        "decoder_layers": _layer_sizes(model.network.decoder(0))[1:-1],
        "aggregation": model.network.aggregation,
        "phase_features": model.network.phase_features,
        "linear_paths": model.network.linear_paths,
        "info": model.info,
    }
    if head is not None:
        meta["head"] = head
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    _write_atomically(tensors, meta, Path(tmp), path)
    return path


def _write_atomically(tensors: dict[str, torch.Tensor], meta: dict, tmp: Path, path: Path) -> None:
    """Write to `tmp`, flush it to disk, rename it over `path`: readers see old or new, never half."""
    try:
        save_file(tensors, str(tmp), metadata={META_KEY: json.dumps(meta)})
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable (power loss); a process kill needs no more than the rename
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def remove_stale_temporaries(path: str | Path, older_than: float = 60.0) -> list[Path]:
    """Remove temporaries that a process killed inside save_model left beside `path`.

    They never replace a model (the rename did not happen), they only take space. A save
    takes well under a second, so one older than `older_than` seconds is nobody's any more.
    """
    path = Path(path)
    removed = []
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        try:
            if time.time() - tmp.stat().st_mtime > older_than:
                tmp.unlink()
                removed.append(tmp)
        except OSError:
            pass
    return removed


def _layer_sizes(seq: torch.nn.Sequential) -> list[int]:
    linears = [m for m in seq if isinstance(m, torch.nn.Linear)]
    return [linears[0].in_features] + [m.out_features for m in linears]


def load_model(path: str | Path, expected_robots: RobotSet | None = None) -> CorrespondenceModel:
    """Load a model; with `expected_robots`, refuse a model trained on another robot set."""
    path = Path(path)
    meta = read_metadata(path)
    try:
        robots = robot_set_from_dict(meta["robots"], f"{path} (robot set)")
    except RobotSetError as exc:
        raise ModelFileError(str(exc)) from None
    if expected_robots is not None:
        diffs = robots.differences(expected_robots)
        if diffs:
            raise ModelFileError(f"{path}: trained for another robot set: " + "; ".join(diffs))
    try:
        with safe_open(str(path), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise ModelFileError(f"{path}: damaged model weights: {exc}") from None
    # Models saved before the aggregation, phase features or linear paths were recorded pooled by
    # the plain mean, gave their decoders the bare phase and had no linear paths.
    try:
        network = CorrespondenceNetwork(
            [r.state_size for r in robots],
            meta["encoder_layers"],
            meta["decoder_layers"],
            meta.get("aggregation", "mean"),
            meta.get("phase_features", 0),
            meta.get("linear_paths", 0),
        )
    except ValueError as exc:
        raise ModelFileError(f"{path}: {exc}") from None
    state = {k[4:]: v for k, v in tensors.items() if k.startswith("net.")}
    try:
        network.load_state_dict(state)
    except RuntimeError as exc:
        raise ModelFileError(f"{path}: weights do not fit the recorded network: {exc}") from None
    try:
        # Files written before constant dimensions were held at their mean have no constant_std, those
        # written before the std was calibrated no std_scale (1: as it was then).
        normalizers = [
            Normalizer(
                tensors[f"norm.{n}.mean"].numpy().astype(np.float64),
                tensors[f"norm.{n}.std"].numpy().astype(np.float64),
                _optional(tensors, f"norm.{n}.constant_std"),
                _std_scale(tensors, f"norm.{n}.std_scale", path),
            )
            for n in robots.names
        ]
    except KeyError as exc:
        raise ModelFileError(f"{path}: missing normalisation {exc}") from None
    head, role = None, "alone"
    if meta.get("head") is not None:
        record = meta["head"]
        role = record.get("role", "alone")
        if role not in ROLES:
            raise ModelFileError(f"{path}: unknown head role {role!r} (this version knows {', '.join(ROLES)})")
        arrays = {k: v.numpy() for k, v in tensors.items() if not k.startswith(("net.", "norm."))}
        try:
            head = head_from_record(robots, arrays, record)
        except (ValueError, KeyError) as exc:
            raise ModelFileError(f"{path}: damaged head: {exc}") from None
    return CorrespondenceModel(
        robots,
        network,
        normalizers,
        {k: float(v) for k, v in meta["durations"].items()},
        meta["method"],
        meta.get("hyperparameters", {}),
        meta.get("info", {}),
        head,
        role,
    )


# ------------------------------------------------------------------ training checkpoints
#
# A training checkpoint is the state a training needs to continue exactly where it was:
# weights, Adam moments, RNG states (uint8 tensors) and the best state so far as tensors,
# and the rest (stage, step, history, config, dataset digest, robot set) as JSON metadata.
# Same safetensors container as a model file, so resuming never unpickles either.

TRAINING_FORMAT = "corr_transfer.training/1"


def training_checkpoint_path(output: str | Path) -> Path:
    """Where training into `output` keeps its checkpoint: `<output>.training`, beside the model.

    Not `*.safetensors`, so a glob for model files never picks a checkpoint up.
    """
    output = Path(output)
    return output.with_name(output.name + ".training")


def _temporary(path: Path) -> Path:
    # A fixed name, not mkstemp: a temporary left by a kill mid-write is overwritten by the
    # next checkpoint (and removed with the checkpoint) instead of piling up.
    return path.with_name(f".{path.name}.tmp")


def save_training_state(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict) -> Path:
    """Write a training checkpoint atomically (temporary file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous() for k, v in tensors.items()}
    _write_atomically(tensors, {"format": TRAINING_FORMAT, **meta}, _temporary(path), path)
    return path


def read_training_metadata(path: str | Path) -> dict:
    """The JSON record of a training checkpoint (no tensors loaded)."""
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get(META_KEY)
        meta = json.loads(raw) if raw is not None else {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise TrainingCheckpointError(f"{path}: not a readable training checkpoint: {exc}") from None
    if meta.get("format") != TRAINING_FORMAT:
        raise TrainingCheckpointError(
            f"{path}: training checkpoint format {meta.get('format')!r}, this version reads {TRAINING_FORMAT!r}"
        )
    return meta


def load_training_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, metadata) of a training checkpoint."""
    meta = read_training_metadata(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise TrainingCheckpointError(f"{path}: damaged training checkpoint: {exc}") from None
    return tensors, meta


def remove_training_state(path: str | Path) -> bool:
    """Remove a checkpoint and any temporary a kill left beside it; True if a checkpoint was there."""
    path = Path(path)
    _temporary(path).unlink(missing_ok=True)
    existed = path.exists()
    path.unlink(missing_ok=True)
    return existed


def _optional(tensors: dict[str, torch.Tensor], key: str) -> np.ndarray | None:
    """A float64 array of the tensor under `key`, or None when the file has none."""
    return tensors[key].numpy().astype(np.float64) if key in tensors else None


def _std_scale(tensors: dict[str, torch.Tensor], key: str, path: Path) -> float:
    """The calibration factor under `key` (1.0 when the file has none); a damaged one is an error."""
    if key not in tensors:
        return 1.0
    value = float(tensors[key].double().reshape(-1)[0]) if tensors[key].numel() == 1 else float("nan")
    if not (np.isfinite(value) and value > 0):
        raise ModelFileError(f"{path}: {key} must be one positive finite number, got {tensors[key].tolist()}")
    return value
