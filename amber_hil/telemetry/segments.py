"""The .rrd side of a recording: a folder of closed segments, so a killed run keeps all but its last moments.

An .rrd file is readable (`rerun rrd verify`) only once its footer is written, which a SIGKILL never
allows. So the recording is written as a sequence of files `DIR/0000.rrd`, `DIR/0001.rrd`, ...: one
`RecordingStream` whose file sink is replaced at each rotation; each segment holds the static data
(the URDF, series styles, state colours, the blueprint) so it opens alone, is written as
`NNNN.rrd.part` and renamed to `NNNN.rrd` once its footer is on disk. The telemetry thread closes a segment every
`segment_s` of wall time; a hard kill loses the open `.part` file only (docs/telemetry.md,
"Crash safety"). `rerun DIR/*.rrd` opens the whole run as one recording.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import rerun as rr

PART_SUFFIX = ".part"


class RecordingFolderError(ValueError):
    """The recording folder cannot take a new recording (a file, or it already holds one)."""


def segment_files(folder: Path | str) -> list[Path]:
    """The closed segments of a recording folder, in order."""
    return sorted(Path(folder).glob("[0-9]*.rrd"))


def check_folder(folder: Path | str) -> None:
    """A folder that a new recording may be written to: absent, or a folder without segments."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise RecordingFolderError(
            f"--rrd {folder}: is a file; the recording is a folder of segments, give a folder name"
        )
    if folder.is_dir():
        old = segment_files(folder) + sorted(folder.glob(f"[0-9]*.rrd{PART_SUFFIX}"))
        if old:
            raise RecordingFolderError(
                f"--rrd {folder}: already holds a recording ({len(old)} segment file(s)); give a new folder"
            )


class SegmentedRecording:
    """Closed .rrd segments in one folder; `stream` is the open segment's RecordingStream."""

    def __init__(
        self,
        folder: Path | str,
        application_id: str,
        recording_id: str,
        segment_s: float,
        on_open: Callable[[rr.RecordingStream], None],
        pause: Callable[[], None] = lambda: None,
    ) -> None:
        """`pause`: called before each call into Rerun (the recorder's telemetry.quiet gate)."""
        self.folder = Path(folder)
        self._pause = pause
        self.application_id = application_id
        self.recording_id = recording_id
        self.segment_s = segment_s
        self._on_open = on_open
        self.closed: list[Path] = []
        self.stream: rr.RecordingStream | None = None
        self._part: Path | None = None
        self._opened_at = 0.0
        self._index = 0
        self.written = False  # something was sent to the open segment since it opened (set by the writer)

    def open(self) -> None:
        check_folder(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        # One stream for the whole recording; a segment is a sink. A RecordingStream per segment
        # would leave two native threads behind for each (rerun 0.41: they outlive disconnect and
        # the Python object), thousands in an hour's run.
        self.stream = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        self._open_next()

    def _open_next(self) -> None:
        """Point the stream at the next segment's file (finishing the previous one) and re-send the
        static data there, so the segment opens alone."""
        rec = self.stream
        if rec is None:
            raise RuntimeError("the recording is closed")
        part = self.folder / f"{self._index:04d}.rrd{PART_SUFFIX}"
        self._pause()
        rec.set_sinks(rr.FileSink(str(part)))  # drops the previous file sink: its footer is written
        self._on_open(rec)
        self._part = part
        self._opened_at = time.monotonic()
        self._index += 1
        self.written = False

    def due(self) -> bool:
        """The open segment has data and is `segment_s` old: time to close it."""
        return self.written and time.monotonic() - self._opened_at >= self.segment_s

    def rotate(self) -> None:
        rec, previous = self.stream, self._part
        if rec is None or previous is None:
            return
        self._pause()
        rec.flush()  # everything logged so far into the segment that is closing
        self._open_next()
        self._finish(previous)

    def _finish(self, part: Path) -> None:
        final = part.with_name(part.name[: -len(PART_SUFFIX)])
        os.replace(part, final)
        self.closed.append(final)

    def _close_current(self) -> None:
        rec, part = self.stream, self._part
        if rec is None or part is None:
            return
        self.stream = self._part = None
        self._pause()
        rec.flush()
        self._pause()
        rec.disconnect()  # writes the footer and closes the file
        self._finish(part)

    def close(self) -> list[Path]:
        """Close the open segment; returns every closed segment."""
        self._close_current()
        return self.closed
