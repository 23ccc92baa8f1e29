"""Progress bars that stay readable when the demo runs sections in parallel processes.

Each worker process gets its own terminal line (tqdm's `position`) and a prefix
naming its section; in the main process bars behave as plain tqdm bars.
"""

from __future__ import annotations

from collections.abc import Iterable

from tqdm import tqdm

_line: int | None = None  # this process's terminal line, when it is a demo worker
_prefix = ""


def set_worker_line(line: int) -> None:
    """Draw this process's bars on terminal line `line`."""
    global _line
    _line = line


def set_prefix(prefix: str) -> None:
    global _prefix
    _prefix = prefix


def progress_bar(iterable: Iterable | None = None, desc: str = "", **kwargs) -> tqdm:
    """tqdm, on this worker's own line (a finished bar is cleared so the next one can take it)."""
    if _line is not None:
        kwargs.setdefault("position", _line)
        kwargs.setdefault("leave", False)
    return tqdm(iterable, desc=f"{_prefix}{desc}", **kwargs)
