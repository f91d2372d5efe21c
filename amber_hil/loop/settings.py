"""The loop's settings: the robot file's [loop] table (`amber_hil.schema.loop.LoopSettings`), the
real-time set-up of the loop thread and the drives' lifecycle bounds it implies.
"""

from __future__ import annotations

from amber_hil.drivers.drive_lifecycle import LifecycleLimits
from amber_hil.loop.rt import RtSettings
from amber_hil.schema.loop import LoopSettings

__all__ = ["LoopSettings", "lifecycle_limits", "rt_settings"]


def rt_settings(settings: LoopSettings) -> RtSettings:
    """[loop] fifo_priority 0 and cpu -1 mean "leave it alone"."""
    return RtSettings(
        fifo_priority=settings.fifo_priority or None,
        lock_memory=settings.lock_memory,
        cpu=None if settings.cpu < 0 else settings.cpu,
    )


def lifecycle_limits(settings: LoopSettings) -> LifecycleLimits:
    """The [loop] bounds the drives' lifecycle checks, as the plain numbers the bus layer takes."""
    return LifecycleLimits(
        stale_budget_cycles=settings.stale_budget_cycles,
        enable_timeout_s=settings.enable_timeout_s,
        lockstep_timeout_s=settings.lockstep_timeout_s,
    )
