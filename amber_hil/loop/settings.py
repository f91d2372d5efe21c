"""The `[loop]` table of the robot file: the loop's safety budgets and real-time set-up.

Every field has a default that suits AMBER 3 in the simulator; a robot overrides them in its file.
Errors name the field and the allowed range (`LoopConfigError`, a ValueError: exit status 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

from amber_hil.loop.rt import RtSettings


class LoopConfigError(ValueError):
    """A [loop] field is wrong; the message names it and what is allowed."""


@dataclass(frozen=True)
class LoopSettings:
    # Realtime: feedback must be in by this fraction of the period after SYNC.
    feedback_fraction: float = 0.5
    # Lockstep: wall seconds to wait for the plant's replies before they count as missing.
    lockstep_timeout_s: float = 0.5
    # A drive (or the IMU) without fresh feedback for this many consecutive ticks is a FAULT.
    stale_budget_cycles: int = 5
    # Fall detection from the estimate (never simulator truth): torso pitch beyond ±fall_pitch_rad,
    # or the estimated hip height more than fall_height_drop_m below the start squat.
    fall_pitch_rad: float = 0.6
    fall_height_drop_m: float = 0.15
    # A measured joint position this far outside [limits] is a breach; a measured or commanded torque
    # above torque_limit_factor · [limits] torque_nm is a breach.
    joint_limit_margin_rad: float = 0.05
    torque_limit_factor: float = 1.10
    # Hold the squat this long after enabling before the walk starts; stand this long after the gait's
    # final double support before disabling.
    stand_s: float = 0.3
    settle_s: float = 0.5
    # All drives must reach "operation enabled" within this (simulated / loop) time.
    enable_timeout_s: float = 1.0
    # Real-time set-up of the loop thread in realtime mode (SCHED_FIFO priority 1..99 or 0 = off).
    fifo_priority: int = 80
    lock_memory: bool = True
    cpu: int = -1  # -1: leave the affinity alone; else pin the loop thread to this CPU

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, allowed: str) -> None:
            if not ok:
                raise LoopConfigError(f"[loop] {name} = {getattr(self, name)!r}: allowed {allowed}")

        need(0.05 <= self.feedback_fraction <= 0.95, "feedback_fraction", "0.05..0.95 (of the period)")
        need(0 < self.lockstep_timeout_s <= 60, "lockstep_timeout_s", "0 < s <= 60")
        need(1 <= self.stale_budget_cycles <= 10000, "stale_budget_cycles", "an integer 1..10000")
        need(0 < self.fall_pitch_rad < math.pi / 2, "fall_pitch_rad", "0 < rad < pi/2")
        need(0 < self.fall_height_drop_m < 1, "fall_height_drop_m", "0 < m < 1")
        need(0 <= self.joint_limit_margin_rad <= 0.5, "joint_limit_margin_rad", "0..0.5 rad")
        need(1.0 <= self.torque_limit_factor <= 2.0, "torque_limit_factor", "1.0..2.0")
        need(0 <= self.stand_s <= 60, "stand_s", "0..60 s")
        need(0 <= self.settle_s <= 60, "settle_s", "0..60 s")
        need(0 < self.enable_timeout_s <= 60, "enable_timeout_s", "0 < s <= 60")
        need(0 <= self.fifo_priority <= 99, "fifo_priority", "0 (off) or 1..99")
        need(self.cpu >= -1, "cpu", "-1 (no pinning) or a CPU index >= 0")

    def rt_settings(self) -> RtSettings:
        return RtSettings(
            fifo_priority=self.fifo_priority or None,
            lock_memory=self.lock_memory,
            cpu=None if self.cpu < 0 else self.cpu,
        )

    @classmethod
    def from_toml(cls, table: Mapping[str, Any] | None) -> "LoopSettings":
        table = {} if table is None else table
        if not isinstance(table, Mapping):
            raise LoopConfigError(f"[loop] must be a table, got {type(table).__name__}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(table) - set(known))
        if unknown:
            raise LoopConfigError(f"[loop] unknown field(s) {', '.join(unknown)}; allowed: {', '.join(known)}")
        values = {}
        for name, value in table.items():
            default = getattr(cls, name)
            if isinstance(default, bool):
                ok = isinstance(value, bool)
                kind = "true or false"
            elif isinstance(default, int):
                ok = isinstance(value, int) and not isinstance(value, bool)
                kind = "an integer"
            else:
                ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                kind = "a finite number"
                value = float(value) if ok else value
            if not ok:
                raise LoopConfigError(f"[loop] {name} = {value!r}: expected {kind}")
            values[name] = value
        return cls(**values)
