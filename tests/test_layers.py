"""The import rules of docs/design.md §1, read from the source (every import, also inside functions)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "amber_hil"

# package -> the project packages it must never import
FORBIDDEN = {
    "robot": {
        "drivers",
        "controller",
        "sim_plant",
        "loop",
        "telemetry",
        "ops",
        "cli",
        "bench",
        "campaign",
        "config",
        "schema",
        "analysis",
    },
    # the schema is a leaf too: every layer reads its own tables' types from it
    "schema": {
        "robot",
        "drivers",
        "controller",
        "sim_plant",
        "loop",
        "telemetry",
        "ops",
        "cli",
        "bench",
        "campaign",
        "config",
        "estimator",
        "closed_loop",
        "analysis",
    },
    "controller": {"analysis", "drivers", "sim_plant", "loop", "telemetry", "ops", "cli", "bench", "campaign"},
    "sim_plant": {"analysis", "controller", "loop", "telemetry", "ops", "cli", "bench", "campaign"},
    "drivers": {"analysis", "controller", "sim_plant", "loop", "telemetry", "ops", "cli", "bench", "campaign"},
}


def _project_imports(path: Path) -> set[str]:
    """The `amber_hil.<package>` names a module imports (absolute or relative)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    rel = path.relative_to(PACKAGE.parent).with_suffix("").parts
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = rel[: len(rel) - node.level]
                names = [".".join((*base, node.module or ""))]
            else:
                names = [node.module or ""]
        for name in names:
            parts = name.split(".")
            if parts[0] == "amber_hil" and len(parts) > 1:
                found.add(parts[1])
            elif parts[0] in {"controller", "drivers", "sim_plant"}:
                found.add("top-level " + parts[0])  # the old top-level names must not come back
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_keeps_its_import_rules(package: str) -> None:
    bad = []
    for path in sorted((PACKAGE / package).rglob("*.py")):
        imported = _project_imports(path)
        wrong = {p for p in imported if p in FORBIDDEN[package] or p.startswith("top-level")}
        if wrong:
            bad.append(f"{path.relative_to(PACKAGE.parent)} imports {sorted(wrong)}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    ("package", "source", "forbidden"),
    [
        ("controller", "def f():\n    from amber_hil.drivers import cia402\n", "drivers"),
        # the bus layer programs against its own Protocols (drivers.seams), never the loop's types,
        # not even for type checking
        (
            "drivers",
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..loop.clock import LoopClock\n",
            "loop",
        ),
        ("drivers", "import amber_hil.sim_plant.drives\n", "sim_plant"),
        ("drivers", "def f():\n    from amber_hil.controller import types\n", "controller"),
    ],
)
def test_the_rule_catches_a_forbidden_import(package: str, source: str, forbidden: str) -> None:
    fake = PACKAGE / package / "_layer_probe.py"
    try:
        fake.write_text(source)
        assert forbidden in _project_imports(fake) and forbidden in FORBIDDEN[package]
    finally:
        fake.unlink()
