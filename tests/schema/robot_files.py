"""Robot-file documents for the schema tests: the packaged file, changed by a test, validated as sim/run do."""

from pathlib import Path

from amber_hil.config import AppConfigError, read_robot_document, validate_robot_file

PACKAGED = read_robot_document().doc


def problems(doc) -> list[str]:
    """Every line the loader reports for `doc` (empty: valid)."""
    try:
        validate_robot_file(doc, lambda loc: "robot.toml")
    except AppConfigError as exc:
        return exc.lines
    return []


def write(tmp_path: Path, text: str, name: str = "robot.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path
