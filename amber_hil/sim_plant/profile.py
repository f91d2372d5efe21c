"""Read a plant file: a packaged profile by name (`realistic`, `ideal`) or a TOML file by path.

A file may name a packaged profile as its `base`: its tables then update the base's tables one level
deep (a table given replaces the keys it names, `[links.X]` / `[joints.X]` replace that link or
joint), so a variant lists only what it changes. Errors name the file, the field and what is allowed,
on one line. The result is the typed `schema.plant.PlantFile`; nothing reads the TOML after this.
"""

from __future__ import annotations

import functools
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from amber_hil.config import merge_robot_files
from amber_hil.schema.errors import format_errors
from amber_hil.schema.plant import PlantFile

PROFILES_DIR = Path(__file__).with_name("profiles")
DEFAULT_PROFILE = "realistic"


class PlantFileError(ValueError):
    """A plant file is missing, not TOML, or has a wrong field; the message says which and what is allowed."""


def profile_names() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in PROFILES_DIR.glob("*.toml")))


def _path(spec: str | Path) -> Path:
    text = str(spec)
    if "/" not in text and not text.endswith(".toml"):
        path = PROFILES_DIR / f"{text}.toml"
        if not path.is_file():
            raise PlantFileError(
                f"--plant {text}: no such profile; packaged profiles: {', '.join(profile_names())} "
                f"(or give a .toml file path)"
            )
        return path
    path = Path(spec)
    if not path.is_file():
        raise PlantFileError(
            f"--plant {path}: no such file (give a plant .toml file or one of {', '.join(profile_names())})"
        )
    return path


def _read(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise PlantFileError(f"plant file {path} is not valid TOML: {exc}") from None


def _resolved(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    raw = _read(path)
    base = raw.get("base")
    if base is None:
        return raw
    if not isinstance(base, str) or "/" in base or base.endswith(".toml"):
        raise PlantFileError(
            f"plant file {path}: base must name a packaged profile ({', '.join(profile_names())}), got {base!r}"
        )
    base_path = _path(base)
    if base_path in seen or base_path == path:
        raise PlantFileError(f"plant file {path}: base {base!r} leads back to itself")
    parent = _resolved(base_path, (*seen, path))
    parent.pop("base", None)
    return merge_robot_files(parent, raw)  # the robot file's rule (docs/config.md)


def validate_plant_table(raw: Mapping[str, Any], source: str) -> PlantFile:
    """`raw` as a PlantFile, or PlantFileError with every problem in the robot file's one-line format."""
    try:
        return PlantFile.model_validate(dict(raw))
    except ValidationError as exc:
        lines = format_errors(exc, dict(raw), _schema(), lambda loc: f"plant file {source}")
        raise PlantFileError(lines[0] if len(lines) == 1 else f"{len(lines)} problems: " + " | ".join(lines)) from None


@functools.cache
def _schema() -> dict[str, Any]:
    return PlantFile.model_json_schema()


def load_plant_file(spec: str | Path | None = None) -> PlantFile:
    """The plant file `spec` (a packaged profile's name or a path; None: the default profile)."""
    path = _path(DEFAULT_PROFILE if spec is None else spec)
    return validate_plant_table(_resolved(path), str(path if "/" in str(spec or "") else (spec or DEFAULT_PROFILE)))
