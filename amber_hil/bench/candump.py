"""What `--candump` costs: the loop thread's per-frame cost, and the writer thread's per frame and format.

- ``hot``: CPU time (thread_time) of `RecordingBus.send` over a bus whose own `send` does nothing,
  minus the same loop on the bare bus: what logging adds to each frame the loop sends or receives
  (a tuple and a copy of the payload into a deque).
- ``writer_<fmt>``: CPU time of the writer thread's drain per frame for .log, .asc and .blf (building
  the python-can message and formatting, compressing and writing it), 12-byte FD frames of the AMBER 3
  layout; a 1 kHz cycle moves 13 frames.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import can

from amber_hil.bench import main, percentiles_us

NAME = "candump"
DESCRIPTION = "--candump: per-frame cost on the loop thread, writer-thread cost per frame (.log/.asc/.blf)"


class _NullBus:
    def send(self, msg, timeout=None) -> None:
        return None


def _per_frame_s(send, msg, n: int, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(n):
            send(msg)
        out.append((time.thread_time() - t0) / n)
    return out


def run(args) -> dict:
    from amber_hil.loop.candump import CandumpWriter, RecordingBus

    n, repeats = (2000, 5) if args.quick else (20000, 20)
    msg = can.Message(
        arbitration_id=0x201, data=bytes(range(12)), is_fd=True, bitrate_switch=True, is_extended_id=False
    )
    result: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        writer = CandumpWriter(Path(tmp) / "hot.log")
        writer._stop.set()  # measure the loop side only: nothing drains while we push
        bare = _per_frame_s(_NullBus().send, msg, n, repeats)
        wrapped = _per_frame_s(RecordingBus(_NullBus(), "can0", writer).send, msg, n, repeats)
        added = sorted(w - b for w, b in zip(sorted(wrapped), sorted(bare), strict=True))
        result |= percentiles_us(added, "hot_added_per_frame")
        writer._queue.clear()
        writer.close()
        for suffix in (".log", ".asc", ".blf"):
            w = CandumpWriter(Path(tmp) / f"run{suffix}")
            w._stop.set()
            w._thread.join()
            per_frame = []
            for _ in range(repeats):
                for k in range(n):
                    w.push(1000.0 + k * 1e-4, "can0", msg, bool(k % 2))
                t0 = time.thread_time()
                w._drain()
                per_frame.append((time.thread_time() - t0) / n)
            w._writer.stop()
            result |= percentiles_us(per_frame, f"writer_{suffix[1:]}_per_frame")
    return result


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
