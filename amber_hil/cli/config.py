"""`amber-hil config`: the robot file's JSON Schema, and a check of a file merged over the packaged one.

    amber-hil config schema              the JSON Schema (Draft 2020-12) of a robot file, for editors
    amber-hil config check [FILE]        validate FILE merged over amber3.toml; print the merged file as TOML

`check` exits 0 and prints the merged, validated file (every default filled in, a valid robot file
itself); a bad file exits 2 with one line per problem (file, table, field, value, what is allowed).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("config", help="robot file: JSON Schema, check a file")
    sub = p.add_subparsers(dest="config_command", metavar="TOOL", required=True)
    s = sub.add_parser("schema", help="print the JSON Schema of a robot file")
    s.set_defaults(func=run_schema)
    c = sub.add_parser("check", help="validate a robot file merged over the packaged amber3.toml; print the result")
    c.add_argument("file", nargs="?", default=None, help="robot file (default: only the packaged amber3.toml)")
    c.set_defaults(func=run_check)


def run_schema(args: argparse.Namespace) -> int:  # noqa: ARG001 (sub-command signature)
    from amber_hil.config import robot_file_json_schema

    print(json.dumps(robot_file_json_schema(), indent=2, allow_nan=False))
    return 0


def run_check(args: argparse.Namespace) -> int:
    from amber_hil.config import load_app_config

    app = load_app_config(args.file)  # the URDF, COB-IDs and bus budget too, as `sim`/`run` load it
    app.controller_config()
    print(f"# {app.source}: valid", file=sys.stderr)
    sys.stdout.write(to_toml(app.file.model_dump(exclude_none=True)))
    return 0


# ------------------------------------------------------------------ a small TOML writer
def to_toml(doc: dict[str, Any]) -> str:
    """The document as TOML: scalars and arrays of scalars, tables, nested tables and arrays of tables."""
    lines: list[str] = []
    _table(lines, (), doc)
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_table_array(value: Any) -> bool:
    return isinstance(value, (list, tuple)) and bool(value) and all(isinstance(v, dict) for v in value)


def _table(lines: list[str], path: tuple[str, ...], table: dict[str, Any]) -> None:
    plain = {k: v for k, v in table.items() if not isinstance(v, dict) and not _is_table_array(v)}
    if path and (plain or not any(isinstance(v, dict) or _is_table_array(v) for v in table.values())):
        lines += ["", f"[{'.'.join(path)}]"]
    lines += [f"{k} = {_value(v)}" for k, v in plain.items()]
    for key, value in table.items():
        if isinstance(value, dict):
            _table(lines, (*path, key), value)
        elif _is_table_array(value):
            for entry in value:
                lines += ["", f"[[{'.'.join((*path, key))}]]"]
                lines += [f"{k} = {_value(v)}" for k, v in entry.items()]


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")
