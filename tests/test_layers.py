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


def test_the_rule_catches_a_forbidden_import(tmp_path: Path) -> None:
    fake = PACKAGE / "controller" / "_layer_probe.py"
    try:
        fake.write_text("def f():\n    from amber_hil.drivers import cia402\n")
        assert "drivers" in _project_imports(fake)
    finally:
        fake.unlink()
