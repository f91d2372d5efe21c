"""One robot-file table checked before it becomes a typed config: a table, and only known keys."""

from __future__ import annotations

from typing import Any, Mapping, Sequence


def checked_table(section: str, table: Mapping[str, Any] | None, allowed: Sequence[str],
                  error: type[ValueError]) -> dict[str, Any]:
    """`table` as a dict (None gives {}); raises `error` naming the section for a non-table or an unknown key."""
    table = {} if table is None else table
    if not isinstance(table, Mapping):
        raise error(f"[{section}] must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise error(f"[{section}] unknown field(s) {', '.join(unknown)}; allowed: {', '.join(allowed)}")
    return dict(table)
