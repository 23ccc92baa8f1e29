"""A model file's format names and its metadata record, read without torch.

A model file is one safetensors file: raw tensors and a JSON record under META_KEY (model/checkpoint.py
writes and loads it). The record alone answers `corr-transfer inspect` and lets the CLI refuse a
missing or foreign model file before torch is imported.
"""

from __future__ import annotations

import json
from pathlib import Path

from safetensors import SafetensorError, safe_open

from corr_transfer.model.errors import ModelFileError

FORMAT = "corr_transfer.model/1"
# A model with a closed-form head (model/heads.py): a reader of format 1 refuses it by its format, rather than
# decoding its network alone, which was trained on the head's residual or not at all.
FORMAT_WITH_HEAD = "corr_transfer.model/2"
FORMATS = (FORMAT, FORMAT_WITH_HEAD)
META_KEY = "corr_transfer"


def read_record(path: Path) -> str | None:
    """The raw JSON record of a safetensors file (None when it has none); ModelFileError if unreadable."""
    try:
        with safe_open(str(path), framework="numpy") as f:  # numpy: the header alone, torch not needed
            return (f.metadata() or {}).get(META_KEY)
    except (SafetensorError, OSError, ValueError) as exc:
        raise ModelFileError(f"{path}: not a readable model file (truncated or another format): {exc}") from None


def read_metadata(path: str | Path) -> dict:
    """The metadata record of a model file (no tensors loaded)."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"model file not found: {path}")
    raw = read_record(path)
    if raw is None:
        raise ModelFileError(f"{path}: a safetensors file, but not a corr_transfer model (no metadata)")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{path}: damaged model metadata: {exc}") from None
    if meta.get("format") not in FORMATS:
        raise ModelFileError(
            f"{path}: model format {meta.get('format')!r}, this version reads {' and '.join(map(repr, FORMATS))}"
        )
    return meta
