"""The loop's settings: the robot file's [loop] table (`amber_hil.schema.loop.LoopSettings`) and the
real-time set-up of the loop thread it implies.
"""

from __future__ import annotations

from amber_hil.loop.rt import RtSettings
from amber_hil.schema.loop import LoopSettings

__all__ = ["LoopSettings", "rt_settings"]


def rt_settings(settings: LoopSettings) -> RtSettings:
    """[loop] fifo_priority 0 and cpu -1 mean "leave it alone"."""
    return RtSettings(
        fifo_priority=settings.fifo_priority or None,
        lock_memory=settings.lock_memory,
        cpu=None if settings.cpu < 0 else settings.cpu,
    )
