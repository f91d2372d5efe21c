"""Cross-field problems as validation errors, so they come out with the field errors in one format.

A model validator collects every problem it finds and raises them together (`raise_problems`):
pydantic prefixes each location with the path of the table, so `amber_hil.config` reports them like
any field error (file, table, field, value, what is allowed; docs/config.md "Errors").
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from pydantic import ValidationError
from pydantic_core import InitErrorDetails, PydanticCustomError

T = TypeVar("T")
# One problem: (location inside the model, the offending value, what is wrong and what would be right).
Problem = tuple[tuple[str | int, ...], Any, str]


def raise_problems(title: str, problems: Sequence[Problem]) -> None:
    """Raise every problem at once as one ValidationError (nothing if the list is empty)."""
    if not problems:
        return
    raise ValidationError.from_exception_data(
        title,
        [
            InitErrorDetails(
                type=PydanticCustomError("cross_field", "{problem}", {"problem": message}), loc=tuple(loc), input=value
            )
            for loc, value, message in problems
        ],
    )


def at(prefix: tuple[str | int, ...], build: Callable[[], T]) -> T:
    """`build()` (e.g. a table's `updated(...)`), its validation errors located under `prefix` in the file."""
    try:
        return build()
    except ValidationError as exc:
        raise ValidationError.from_exception_data(
            exc.title,
            [
                InitErrorDetails(
                    type=PydanticCustomError(e["type"], "{problem}", {**e.get("ctx", {}), "problem": e["msg"]}),
                    loc=(*prefix, *e["loc"]),
                    input=e["input"],
                )
                for e in exc.errors(include_url=False)
            ],
        ) from None


# ------------------------------------------------------------------ the one error format
# Every config error is one line: `FILE: TABLE FIELD = VALUE: what is wrong; what is allowed`, e.g.
# `robot.toml: [[drives]] #4 (right_hip) directon: unknown field; allowed: joint, channel, ...`.
# What is allowed is read from the JSON Schema of the model, so the message and `config schema` agree.

Location = tuple[str | int, ...]


def format_errors(exc: ValidationError, doc: Any, schema: dict, source: Callable[[Location], str]) -> list[str]:
    """One line per problem of `exc` (from validating `doc` against the model whose JSON Schema is `schema`).

    `source(loc)` names the file a location came from (the user's file or the packaged one).
    """
    lines: list[str] = []
    errors = exc.errors(include_url=False)
    inner = {tuple(e["loc"][:k]) for e in errors for k in range(len(e["loc"]))}
    for err in errors:
        if err["type"] == "too_short" and tuple(err["loc"]) in inner:
            continue  # pydantic's echo of an entry that failed: the list looks shorter
        loc = _trim(tuple(err["loc"]), doc)
        line = f"{source(loc)}: {_describe(err, loc, doc, schema)}"
        if line not in lines:
            lines.append(line)
    return lines


def toml_value(value: Any) -> str:
    """A value as it would be written in TOML (inf, nan, true, "text", [1, 2])."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value) if value == 0 or 1e-4 <= abs(value) < 1e6 else _num(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "a table"
    return repr(value)


def _num(x: float) -> str:
    """A bound as a person writes it: 0.5, 1000, 1e9."""
    return re.sub(r"e\+?(-?)0*(\d)", r"e\1\2", f"{x:g}")


def _trim(loc: Location, doc: Any) -> Location:
    """Drop what the document does not have: a scalar given for a per-joint list errs at every index."""
    node = doc
    for i, part in enumerate(loc):
        if isinstance(part, int):
            if not isinstance(node, (list, tuple)) or part >= len(node):
                return loc[:i]
        elif not isinstance(part, str) or not isinstance(node, dict) or part not in node:
            return loc[: i + 1] if isinstance(part, str) and isinstance(node, dict) else loc[:i]
        node = node[part]
    return loc


def _lookup(doc: Any, loc: Location) -> Any:
    for part in loc:
        doc = doc[part]
    return doc


def _resolve(node: dict, schema: dict) -> dict:
    while "$ref" in node:
        node = schema["$defs"][node["$ref"].rsplit("/", 1)[1]]
    return node


def _options(node: dict, schema: dict) -> list[dict]:
    node = _resolve(node, schema)
    if "anyOf" in node and "properties" not in node:
        return [_resolve(o, schema) for o in node["anyOf"] if o.get("type") != "null"]
    return [node]


def _child(node: dict, part: str | int, schema: dict) -> dict | None:
    for option in _options(node, schema):
        if isinstance(part, str) and part in option.get("properties", {}):
            return option["properties"][part]
        if isinstance(part, str) and isinstance(option.get("additionalProperties"), dict):
            return option["additionalProperties"]  # a table of named tables ([links.torso] of a plant file)
        if isinstance(part, int) and option.get("type") == "array":
            prefix = option.get("prefixItems")
            if prefix is not None:
                return prefix[part] if part < len(prefix) else None
            return option.get("items")
    return None


def _is_table(node: dict | None, schema: dict) -> bool:
    return node is not None and any(
        "properties" in o or isinstance(o.get("additionalProperties"), dict) for o in _options(node, schema)
    )


def _where(loc: Location, doc: Any, schema: dict) -> tuple[str, str, dict | None]:
    """(table as written in TOML, field within it, the field's schema node)."""
    node: dict | None = schema
    table: list[str] = []
    array_index: tuple[int, Any] | None = None
    split = 0  # loc[:split] is the table
    for i, part in enumerate(loc):
        child = _child(node, part, schema) if node is not None else None
        if isinstance(part, int):
            if _is_table(child, schema):
                array_index = (part, _lookup(doc, loc[: i + 1]) if _has(doc, loc[: i + 1]) else None)
                split = i + 1
        elif _is_table(child, schema) or (child is not None and _is_table(_child(child, 0, schema), schema)):
            table.append(part)
            array_index = None
            split = i + 1
        node = child
    if (
        table
        and split == len(loc)
        and array_index is None
        and loc
        and loc[-1] == table[-1]
        and node is not None
        and _is_table(_child(node, 0, schema), schema)
    ):
        return f"[[{'.'.join(table)}]]", "", node  # the array of tables as a whole
    if array_index is not None:
        index, entry = array_index
        label = entry.get("joint", entry.get("name")) if isinstance(entry, dict) else None
        name = f"[[{'.'.join(table)}]] #{index + 1}" + (f" ({label})" if isinstance(label, str) else "")
    elif table:
        name = f"[{'.'.join(table)}]"
    else:
        name = ""
    field = "".join(f"[{p}]" if isinstance(p, int) else ("." if k else "") + p for k, p in enumerate(loc[split:]))
    return name, field, node


def _has(doc: Any, loc: Location) -> bool:
    try:
        _lookup(doc, loc)
        return True
    except (KeyError, IndexError, TypeError):
        return False


def _describe(err: dict, loc: Location, doc: Any, schema: dict) -> str:
    table, field, node = _where(loc, doc, schema)
    kind = err["type"]
    if kind == "extra_forbidden":
        parent = _child_of(loc[:-1], schema)
        keys = [k for o in _options(parent, schema) for k in o.get("properties", {})] if parent else []
        if not table:  # a top-level key that is no table of the file
            return f"[{loc[-1]}]: unknown table; allowed: {', '.join(f'[{k}]' for k in keys)}"
        return f"{table} {field}: unknown field; allowed: {', '.join(keys)}"
    head = " ".join(p for p in (table, field) if p) or "the file"
    if kind == "missing":
        return f"{head}: missing; required: {_allowed(node, schema)}"
    value = f" = {toml_value(err['input'])}" if _has(doc, loc) and err["input"] is not None else ""
    if kind == "cross_field":
        return f"{head}{value}: {err['ctx']['problem']}"
    if kind == "value_error":  # a plain ValueError of a validator
        return f"{head}{value}: {err['msg'].removeprefix('Value error, ')}"
    if node is None:
        return f"{head}{value}: {err['msg']}"
    return f"{head}{value}: must be {_allowed(node, schema)}"


def _child_of(loc: Location, schema: dict) -> dict | None:
    node: dict | None = schema
    for part in loc:
        if node is None:
            return None
        node = _child(node, part, schema)
    return node


def _allowed(node: dict | None, schema: dict) -> str:
    if node is None:
        return "a valid value"
    described = _resolve(node, schema)
    text = " or ".join(_kind(o, schema) for o in _options(node, schema))
    note = described.get("description")
    if not note or "properties" in described:
        return text
    return f"{text}; {note[0].lower() + note[1:].rstrip('.')}"


def _kind(node: dict, schema: dict) -> str:
    if "enum" in node:
        return "one of " + ", ".join(toml_value(v) for v in node["enum"])
    if "const" in node:
        return toml_value(node["const"])
    kind = node.get("type")
    if kind == "boolean":
        return "true or false"
    if kind in ("integer", "number"):
        noun = "an integer" if kind == "integer" else ("a number" if node.get("allowInfinity") else "a finite number")
        lo, hi = node.get("minimum"), node.get("maximum")
        if kind == "integer" and lo is not None and hi is not None:
            return f"{noun} from {_num(lo)} to {_num(hi)}"
        bounds = [
            f"{op} {_num(node[key])}"
            for key, op in (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="), ("exclusiveMaximum", "<"))
            if key in node
        ]
        return noun + (" " + " and ".join(bounds) if bounds else "")
    if kind == "string":
        return "a non-empty string" if node.get("minLength") else "a string"
    if kind == "array":
        if "prefixItems" in node:
            items = [_kind(_resolve(i, schema), schema) for i in node["prefixItems"]]
            same = all(i == items[0] for i in items)
            return f"a list of {len(items)}, each {items[0]}" if same else "[" + ", ".join(items) + "]"
        items = node.get("items")
        count = node.get("minItems")
        each = _kind(_resolve(items, schema), schema) if items else "value"
        if count is not None and count == node.get("maxItems"):
            return f"a list of {count}, each {each}"
        return f"a list, each {each}" + (f", at least {count}" if count else "")
    if "properties" in node:
        return "a table"
    return "a valid value"
