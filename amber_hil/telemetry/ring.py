"""A preallocated single-producer / single-consumer ring of snapshot rows.

The loop thread is the only writer of `_head`, the telemetry thread the only writer of `_tail`.
Each is a plain int rebound after the row it guards is complete, and the GIL orders those stores, so
neither side ever waits on the other. A full ring never blocks the loop: the row is dropped and
counted (docs/design.md §6: telemetry must not cost the loop its period).
"""

from __future__ import annotations

import numpy as np


class TelemetryBuffer:
    def __init__(self, dtype: np.dtype, capacity: int) -> None:
        if capacity < 2:
            raise ValueError(f"telemetry ring capacity must be at least 2 rows, got {capacity}")
        self.capacity = int(capacity)
        self.rows = np.zeros(self.capacity, dtype=dtype)
        self._head = 0  # rows ever written (loop thread only)
        self._tail = 0  # rows ever consumed (telemetry thread only)
        self.dropped = 0  # rows refused because the ring was full (loop thread only)

    # -- producer (loop thread) -------------------------------------------------------------
    def record(self, snapshot_values: np.ndarray) -> bool:
        """Copy one 0-d structured row into the ring; False (and counted) if the ring is full."""
        head = self._head
        if head - self._tail >= self.capacity:
            self.dropped += 1
            return False
        self.rows[head % self.capacity] = snapshot_values
        self._head = head + 1
        return True

    # -- consumer (telemetry thread) --------------------------------------------------------
    def available(self) -> int:
        return self._head - self._tail

    def peek(self, max_rows: int) -> np.ndarray:
        """A view of the oldest unread rows, contiguous (stops at the wrap), at most max_rows."""
        tail, head = self._tail, self._head
        start = tail % self.capacity
        n = min(head - tail, max_rows, self.capacity - start)
        return self.rows[start : start + n]

    def release(self, n: int) -> None:
        """Give n rows (returned by peek and copied out) back to the producer."""
        self._tail += n

    @property
    def written(self) -> int:
        return self._head
