"""Imports run one way: the core (robots <- data <- model, sim) never imports an adapter (cli, nodes,
demo), and no adapter imports another. Every import statement of the package is read (also those
inside functions), so a wrong-way edge fails here whatever runs it."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "corr_transfer"
UTILITIES = {"settings", "progress", "plots", "kernels"}  # small shared modules that import no other part
CORE = {"robots": set(), "data": {"robots"}, "model": {"robots", "data"}, "sim": {"robots", "data"}}
ADAPTERS = ("cli", "nodes", "demo")
# What each part may import (besides itself): the utilities everywhere; the adapters the whole core. The
# console scripts' module pins the kernels and reaches the commands by name (importlib), not by import.
ALLOWED = {
    **{part: set() for part in UTILITIES},
    **{part: below | UTILITIES for part, below in CORE.items()},
    **{part: set(CORE) | UTILITIES for part in ADAPTERS},
    "entry_points": {"kernels"},
    "__init__": set(),
}


def part_of(module: str) -> str:
    """'corr_transfer.model.training' -> 'model'; the package's own __init__ -> '__init__'."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def imported_modules(path: Path, module: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every corr_transfer module the file imports."""
    found = []
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1]) if node.level else ""
            name = ".".join(p for p in (base, node.module or "") if p)
            if name == "corr_transfer":  # `from corr_transfer import settings`: the submodules named
                found += [(node.lineno, f"corr_transfer.{alias.name}") for alias in node.names]
            else:
                found.append((node.lineno, name))
    return [(line, name) for line, name in found if name.split(".")[0] == "corr_transfer"]


def wrong_way_edges() -> list[str]:
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")
        source = part_of(module)
        for line, name in imported_modules(path, module):
            target = part_of(name)
            if target != source and target not in ALLOWED.get(source, set()):
                wrong.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {source} imports {name}")
    return wrong


def test_every_part_of_the_package_is_placed():
    parts = {
        p.stem if p.is_file() else p.name
        for p in PACKAGE.iterdir()
        if (p.suffix == ".py" or (p / "__init__.py").exists())
    }
    assert parts <= set(ALLOWED), f"place these in ALLOWED: {sorted(parts - set(ALLOWED))}"


def test_imports_run_one_way():
    assert wrong_way_edges() == []


def test_a_wrong_way_edge_would_be_found(tmp_path, monkeypatch):
    """The check itself: a core module importing the CLI inside a function, and an adapter importing
    another (relative import), are both reported."""
    fake = tmp_path / "corr_transfer"
    for folder in ("model", "nodes", "cli"):
        (fake / folder).mkdir(parents=True)
        (fake / folder / "__init__.py").write_text("")
    (fake / "__init__.py").write_text("")
    (fake / "model" / "bad.py").write_text("def f():\n    from corr_transfer.cli.main import main\n")
    (fake / "nodes" / "worse.py").write_text("from ..cli import main\nfrom . import common\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    assert wrong_way_edges() == [
        "corr_transfer/model/bad.py:2: model imports corr_transfer.cli.main",
        "corr_transfer/nodes/worse.py:1: nodes imports corr_transfer.cli",
    ]
