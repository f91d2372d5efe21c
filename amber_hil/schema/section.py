"""The base of every table of the schema: unknown keys refused, non-finite numbers refused, strict types, frozen.

Strict: TOML has real booleans, integers and floats, so a string never stands for a number or a
boolean ("1000", "yes" are refused; lax pydantic would take them) and true is not the integer 1. An
integer is still a valid float. TOML arrays arrive as lists and become the tables' tuples.
"""

from __future__ import annotations

from typing import Any, Self

from pydantic import BaseModel, ConfigDict, model_validator


class Section(BaseModel):
    """One table of a robot or plant file. A field that may be infinite says so with its own type."""

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        frozen=True,
        strict=True,
        validate_default=True,
        use_attribute_docstrings=True,
    )

    @model_validator(mode="before")
    @classmethod
    def _arrays_as_tuples(cls, data: Any) -> Any:
        if isinstance(data, dict):
            return {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return data

    def updated(self, **changes: Any) -> Self:
        """A copy with `changes` applied and the whole table validated again (model_copy does not validate)."""
        return type(self).model_validate({**self.model_dump(exclude_unset=True), **changes})
