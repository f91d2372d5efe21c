"""Operator gait sets: each `set` command is held, then applied or refused, once.

A set arrives as HELD or is REFUSED at once; a held set becomes APPLIED (when the robot next stands
before a walk) or REFUSED (the controller rejected the values, or the run ended). APPLIED and REFUSED
are final: a second transition is a programming error and raises.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any


class GaitSetStatus(Enum):
    HELD = "held"
    APPLIED = "applied"
    REFUSED = "refused"


@dataclass
class GaitSet:
    """One operator `set` and what became of it."""

    id: int | None
    t_received: float
    params: dict[str, float | int]  # validated gait parameters (loop.behaviour.GaitValues)
    mode_received: str
    status: GaitSetStatus = GaitSetStatus.HELD
    reason: str = ""
    t_applied: float | None = None
    rebuild_ms: float | None = None
    rebuild_overran_period: bool | None = None
    _final: bool = field(default=False, repr=False)

    def hold(self, reason: str) -> None:
        self._move(GaitSetStatus.HELD, reason)

    def refuse(self, reason: str) -> None:
        self._move(GaitSetStatus.REFUSED, reason)

    def apply(self, t: float, rebuild_ms: float, overran: bool, reason: str) -> None:
        self._move(GaitSetStatus.APPLIED, reason)
        self.t_applied, self.rebuild_ms, self.rebuild_overran_period = round(t, 6), round(rebuild_ms, 3), overran

    def _move(self, status: GaitSetStatus, reason: str) -> None:
        if self._final:
            raise RuntimeError(f"gait set {self.id} is already {self.status.value}; cannot become {status.value}")
        self.status, self.reason = status, reason
        self._final = status is not GaitSetStatus.HELD

    @property
    def held(self) -> bool:
        return self.status is GaitSetStatus.HELD

    def as_dict(self) -> dict[str, Any]:
        """The summary's and the ops state's form (JSON)."""
        d: dict[str, Any] = {
            "id": self.id,
            "t_received": round(self.t_received, 6),
            "params": dict(self.params),
            "status": self.status.value,
            "mode_received": self.mode_received,
            "reason": self.reason,
        }
        if self.status is GaitSetStatus.APPLIED:
            d.update(
                t_applied=self.t_applied, rebuild_ms=self.rebuild_ms, rebuild_overran_period=self.rebuild_overran_period
            )
        return d
