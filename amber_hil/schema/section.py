"""The base of every table of the schema: unknown keys refused, non-finite numbers refused, frozen."""

from __future__ import annotations

from typing import Any, Self

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """One table of a robot or plant file. A field that may be infinite says so with its own type."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=False,
                              validate_default=True, use_attribute_docstrings=True)

    def updated(self, **changes: Any) -> Self:
        """A copy with `changes` applied and the whole table validated again (model_copy does not validate)."""
        return type(self).model_validate({**self.model_dump(exclude_unset=True), **changes})
