"""Telemetry to Rerun, drained off the hot path (docs/design.md §6 "Telemetry").

The loop calls `TelemetryRecorder.record(snapshot)` once per tick: one structured-row copy into a
preallocated ring, never a wait. A telemetry thread takes rows out in blocks (at most `block_rows`,
or fewer after `max_latency_s` so a live viewer keeps up), copies them out of the ring, and logs each
entity with ONE `send_columns` call per block on the timelines `sim_time` (duration) and `tick`
(sequence). Forward kinematics for the stick figure runs here, at `stick_rate_hz` of simulated time.
Entity paths are listed in docs/telemetry.md.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import rerun as rr

from amber_hil.robot.description import RobotDescription
from amber_hil.telemetry.ring import TelemetryBuffer
from amber_hil.telemetry.rrd import rerun_cli
from amber_hil.telemetry.snapshot import Field, Snapshot, snapshot_dtype, snapshot_fields
from amber_hil.telemetry.stick_figure import STRIP_COLORS, STRIP_NAMES, StickFigure, to_view

# CiA 402 power-state machine states (statusword decoding, CiA 402 part 2 §6.5) in the order the
# drivers number them; the loop passes its own mapping if its codes differ.
CIA402_STATE_NAMES: Mapping[int, str] = {
    -1: "unknown",
    0: "not_ready_to_switch_on",
    1: "switch_on_disabled",
    2: "ready_to_switch_on",
    3: "switched_on",
    4: "operation_enabled",
    5: "quick_stop_active",
    6: "fault_reaction_active",
    7: "fault",
}
_FAULT_WORDS = ("fault", "quick_stop")
LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
VIEWER_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")

# Entities drawn by the recorder itself (not from a Field's plots).
EVENTS_PATH = "events"
STICK_PATH = "world/robot"
GROUND_PATH = "world/ground"
WORLD_ZMP_PATH = "world/zmp/measured"
WORLD_BOUNDS_PATH = "world/zmp/bounds"
COM_PLAN_PATH = "world/mpc/com_plan"
ZMP_PLAN_PATH = "world/mpc/zmp_plan"
OVERRUNS_PATH = "loop/overruns"
DROPPED_PATH = "telemetry/dropped_rows"


class TelemetryError(ValueError):
    """Bad telemetry settings (sink, rates, sizes); the message names the setting and what is allowed."""


@dataclass(frozen=True)
class TelemetrySinks:
    """Where the recording goes: any combination of an .rrd file, a spawned viewer, a remote viewer."""

    rrd: Path | None = None
    spawn: bool = False
    spawn_port: int = 9876
    connect: str | None = None  # e.g. rerun+http://laptop:9876/proxy

    def __post_init__(self) -> None:
        if self.rrd is None and not self.spawn and self.connect is None:
            raise TelemetryError("telemetry needs a sink: an .rrd path, spawn=True or a connect URL")
        if self.connect is not None and not self.connect.startswith(VIEWER_URL_SCHEMES):
            raise TelemetryError(
                f"viewer URL {self.connect!r} must start with one of {', '.join(VIEWER_URL_SCHEMES)} "
                "and end in /proxy, e.g. rerun+http://192.168.1.20:9876/proxy"
            )
        if not 0 < self.spawn_port < 65536:
            raise TelemetryError(f"spawn_port must be 1..65535, got {self.spawn_port}")


@dataclass(frozen=True)
class TelemetryConfig:
    capacity: int = 16384  # ring rows: 16 s at 1 kHz (~1 KB a row)
    block_rows: int = 1000  # rows per send_columns batch
    max_latency_s: float = 0.5  # wall time after which a partial block is sent
    poll_s: float = 0.02  # how often the telemetry thread looks at the ring
    stick_rate_hz: float = 30.0  # stick figure and world-view ZMP, per second of simulated time
    plan_rate_hz: float = 10.0  # MPC plan strips
    horizon: int = 30  # MPC samples in com_plan / zmp_plan
    scalar_every: int = 1  # log scalar series on ticks divisible by this (1: every tick; ~1.2 MB/s at 1 kHz)

    def __post_init__(self) -> None:
        positive = {
            "capacity": self.capacity, "block_rows": self.block_rows, "max_latency_s": self.max_latency_s,
            "poll_s": self.poll_s, "stick_rate_hz": self.stick_rate_hz, "plan_rate_hz": self.plan_rate_hz,
            "horizon": self.horizon, "scalar_every": self.scalar_every,
        }
        for name, value in positive.items():
            if not value > 0:
                raise TelemetryError(f"telemetry {name} must be > 0, got {value}")
        if self.block_rows > self.capacity:
            raise TelemetryError(
                f"telemetry block_rows ({self.block_rows}) must not exceed capacity ({self.capacity})"
            )


@dataclass
class TelemetryStats:
    rows_recorded: int = 0
    rows_logged: int = 0
    rows_dropped: int = 0
    blocks: int = 0
    stick_frames: int = 0
    events: int = 0
    block_log_s: list[float] = field(default_factory=list)  # wall time to log each block
    error: str | None = None  # set when the telemetry thread failed (the loop is unaffected)

    def block_log_ms(self, q: float) -> float:
        return float(np.percentile(self.block_log_s, q) * 1e3) if self.block_log_s else float("nan")


# The packaged robot's buses, for a recorder not told the run's [[can.channels]] (benches, tests).
DEFAULT_CHANNEL_NAMES = ("can0", "can1")


class TelemetryRecorder:
    """Owns the ring, the Rerun recording stream and the telemetry thread."""

    def __init__(
        self,
        robot: RobotDescription,
        sinks: TelemetrySinks,
        config: TelemetryConfig = TelemetryConfig(),
        *,
        channel_names: Sequence[str] | None = None,
        mode_names: Mapping[int, str] | None = None,
        drive_state_names: Mapping[int, str] = CIA402_STATE_NAMES,
        ground: np.ndarray | None = None,
        application_id: str = "amber_hil",
        recording_name: str | None = None,
    ) -> None:
        self.robot = robot
        self.sinks = sinks
        self.config = config
        self.channel_names = tuple(channel_names) if channel_names is not None else DEFAULT_CHANNEL_NAMES
        self.fields: tuple[Field, ...] = snapshot_fields(robot.joint_names, self.channel_names, config.horizon)
        self.dtype = snapshot_dtype(self.fields)
        self.buffer = TelemetryBuffer(self.dtype, config.capacity)
        self.mode_names = dict(mode_names or {})
        self.drive_state_names = dict(drive_state_names)
        self.ground = np.array([[-1.0, 0.0], [50.0, 0.0]]) if ground is None else np.asarray(ground, float)
        if self.ground.ndim != 2 or self.ground.shape[1] != 2 or len(self.ground) < 2:
            raise TelemetryError(f"ground profile must be an (n >= 2, 2) array of (x, z) points, got {self.ground.shape}")
        self.application_id = application_id
        self.recording_name = recording_name
        self.stats = TelemetryStats()
        self._events: collections.deque[tuple[float, str, str]] = collections.deque()
        self._stick = StickFigure(robot)
        self._rec: rr.RecordingStream | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        # Carried across blocks by the telemetry thread.
        self._last_mode: int | None = None
        self._last_drive_state: np.ndarray | None = None
        self._overruns = 0
        self._last_stick_bucket = -1
        self._last_plan_bucket = -1
        self._last_dropped = 0

    # -- loop side ----------------------------------------------------------------------------
    def new_snapshot(self) -> Snapshot:
        """A snapshot for the loop to own and fill in place every tick."""
        return Snapshot(self.dtype)

    def record(self, snapshot: Snapshot) -> bool:
        """Hand one tick to telemetry: a row copy, never a wait. False if the ring was full (counted)."""
        return self.buffer.record(snapshot.values)

    def event(self, t: float, text: str, level: str = "INFO") -> None:
        """A text log entry (mode note, fault reason) at simulated time t; safe from any thread."""
        self._events.append((float(t), text, level if level in LEVELS else "INFO"))

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        rec = rr.RecordingStream(self.application_id)
        sinks = []
        if self.sinks.rrd is not None:
            path = Path(self.sinks.rrd)
            path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(path)))
        if self.sinks.spawn:
            try:
                # The venv's viewer, found even when the venv is not on PATH.
                rr.spawn(port=self.sinks.spawn_port, connect=False, executable_path=rerun_cli(), recording=rec)
            except Exception as exc:  # the viewer binary or a display may be missing
                raise TelemetryError(f"could not spawn a Rerun viewer on port {self.sinks.spawn_port}: {exc}") from exc
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{self.sinks.spawn_port}/proxy"))
        if self.sinks.connect is not None:
            sinks.append(rr.GrpcSink(self.sinks.connect))
        rec.set_sinks(*sinks)
        if self.recording_name:
            rec.send_recording_name(self.recording_name)
        self._rec = rec
        self._log_static()
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 30.0, flush_timeout_s: float = 5.0) -> TelemetryStats:
        """Drain everything recorded, flush, and finish the file (footer). Never raises; returns the stats.

        A viewer that went away (or never came up) makes the flush time out: that is reported in
        `stats.error` and the .rrd is still finished.
        """
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout_s)
            self._thread = None
        if self._rec is not None:
            try:
                self._rec.flush(timeout_sec=flush_timeout_s)
            except RuntimeError as exc:  # rerun: "Flush timed out - not all log messages were sent"
                note = f"flush to the viewer failed ({exc}); the viewer may miss the end of the run"
                self.stats.error = self.stats.error or note
            self._rec.disconnect()  # finishes the .rrd (footer) and closes gRPC sinks
            self._rec = None
        self.stats.rows_recorded = self.buffer.written
        self.stats.rows_dropped = self.buffer.dropped
        return self.stats

    def __enter__(self) -> "TelemetryRecorder":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- telemetry thread ---------------------------------------------------------------------
    def _run(self) -> None:
        last_sent = time.monotonic()
        while True:
            stopping = self._stop.wait(self.config.poll_s)
            try:
                last_sent = self._drain(final=stopping, last_sent=last_sent)
            except Exception as exc:  # telemetry must never take the loop down: report, keep draining
                self.stats.error = f"{type(exc).__name__}: {exc}"
                self.buffer.release(self.buffer.available())
            if stopping:
                return

    def _drain(self, final: bool, last_sent: float) -> float:
        cfg = self.config
        while True:
            n = self.buffer.available()
            if n == 0 or (not final and n < cfg.block_rows and time.monotonic() - last_sent < cfg.max_latency_s):
                break
            block = self.buffer.peek(cfg.block_rows).copy()  # own the rows before the ring reuses them
            self.buffer.release(len(block))
            if self.stats.error is None:
                t0 = time.perf_counter()
                self._log_block(block)
                self.stats.block_log_s.append(time.perf_counter() - t0)
                self.stats.rows_logged += len(block)
                self.stats.blocks += 1
            last_sent = time.monotonic()
        if self.stats.error is None:
            self._log_events()
        return last_sent

    def _send_scalars(self, path: str, index: list, values: np.ndarray) -> None:
        values = np.ascontiguousarray(values, dtype=np.float64)
        columns = rr.Scalars.columns(scalars=values.reshape(-1))
        if values.ndim == 2 and values.shape[1] > 1:
            columns = columns.partition(np.full(values.shape[0], values.shape[1]))
        self._rec.send_columns(path, indexes=index, columns=columns)

    @staticmethod
    def _index(t: np.ndarray, tick: np.ndarray) -> list:
        return [rr.TimeColumn("sim_time", duration=t), rr.TimeColumn("tick", sequence=tick)]

    def _log_block(self, block: np.ndarray) -> None:
        t, tick = block["t"], block["tick"]
        overruns = self._overruns + np.cumsum(block["overrun"], dtype=np.int64)
        self._overruns = int(overruns[-1])
        every = self.config.scalar_every
        if every > 1:  # decimate the scalar series only; transitions and world views see every row
            keep = np.flatnonzero(tick % every == 0)
            overruns = overruns[keep]
            scalars = block[keep]
        else:
            scalars = block
        if len(scalars):
            index = self._index(scalars["t"], scalars["tick"])
            for f in self.fields:
                column = scalars[f.name]
                for s in f.plots:
                    values = column if column.ndim == 1 else column[:, s.start : s.stop]
                    self._send_scalars(s.path, index, values * s.scale if s.scale != 1.0 else values)
            self._send_scalars(OVERRUNS_PATH, index, overruns)
        dropped = self.buffer.dropped
        self._send_scalars(DROPPED_PATH, self._index(t[-1:], tick[-1:]), np.array([dropped]))
        if dropped > self._last_dropped:
            self.event(t[-1], f"telemetry ring full: {dropped - self._last_dropped} rows dropped (total {dropped})", "WARN")
            self._last_dropped = dropped
        self._log_transitions(block)
        self._log_world(block)

    def _log_transitions(self, block: np.ndarray) -> None:
        """Mode changes and drive state changes become text log entries."""
        modes = block["mode"]
        first = self._last_mode is None
        prev = np.concatenate(([modes[0] if first else self._last_mode], modes[:-1]))
        if first:
            self.event(block["t"][0], f"mode {self._mode_name(int(modes[0]))}", "INFO")
        for i in np.flatnonzero(modes != prev):
            self.event(block["t"][i], f"mode {self._mode_name(int(prev[i]))} -> {self._mode_name(int(modes[i]))}", "INFO")
        self._last_mode = int(modes[-1])

        states = block["drive_state"]
        prev_states = states[0] if self._last_drive_state is None else self._last_drive_state
        shifted = np.vstack([prev_states[None, :], states[:-1]])
        rows, drives = np.nonzero(states != shifted)
        for i, d in zip(rows, drives):
            new = self.drive_state_names.get(int(states[i, d]), str(int(states[i, d])))
            old = self.drive_state_names.get(int(shifted[i, d]), str(int(shifted[i, d])))
            level = "WARN" if any(w in new for w in _FAULT_WORDS) else "INFO"
            self.event(block["t"][i], f"drive {self.robot.joint_names[d]}: {old} -> {new}", level)
        self._last_drive_state = states[-1].copy()

    def _mode_name(self, code: int) -> str:
        return self.mode_names.get(code, str(code))

    def _select(self, t: np.ndarray, rate_hz: float, last_bucket: int) -> tuple[np.ndarray, int]:
        """Rows where simulated time enters a new 1/rate bucket: a rate limit in simulated time."""
        bucket = np.floor(t * rate_hz).astype(np.int64)
        previous = np.concatenate(([last_bucket], bucket[:-1]))
        return np.flatnonzero(bucket != previous), int(bucket[-1])

    def _log_world(self, block: np.ndarray) -> None:
        t, tick = block["t"], block["tick"]
        rows, self._last_stick_bucket = self._select(t, self.config.stick_rate_hz, self._last_stick_bucket)
        if len(rows):
            strips = [to_view(s) for i in rows for s in self._stick.strips(block["q"][i])]
            index = self._index(t[rows], tick[rows])
            self._rec.send_columns(
                STICK_PATH, indexes=index,
                columns=rr.LineStrips2D.columns(strips=strips).partition(np.full(len(rows), len(STRIP_NAMES))),
            )
            zmp = np.stack([block["zmp_measured"][rows], np.zeros(len(rows))], axis=1)
            self._rec.send_columns(WORLD_ZMP_PATH, indexes=index, columns=rr.Points2D.columns(positions=to_view(zmp)))
            bounds = block["zmp_bounds"][rows]
            segments = [to_view([[lo, 0.0], [hi, 0.0]]) for lo, hi in bounds]
            self._rec.send_columns(WORLD_BOUNDS_PATH, indexes=index, columns=rr.LineStrips2D.columns(strips=segments))
            self.stats.stick_frames += len(rows)

        rows, self._last_plan_bucket = self._select(t, self.config.plan_rate_hz, self._last_plan_bucket)
        if len(rows):
            index = self._index(t[rows], tick[rows])
            com_strips, zmp_strips = [], []
            for i in rows:
                com_z = self._stick.com(block["q"][i])[1]
                com_plan = block["com_plan"][i]
                com_strips.append(to_view(np.stack([com_plan, np.full_like(com_plan, com_z)], axis=1)))
                zmp_plan = block["zmp_plan"][i]
                zmp_strips.append(to_view(np.stack([zmp_plan, np.zeros_like(zmp_plan)], axis=1)))
            self._rec.send_columns(COM_PLAN_PATH, indexes=index, columns=rr.LineStrips2D.columns(strips=com_strips))
            self._rec.send_columns(ZMP_PLAN_PATH, indexes=index, columns=rr.LineStrips2D.columns(strips=zmp_strips))

    def _log_events(self) -> None:
        if not self._events:
            return
        items = []
        while self._events:
            items.append(self._events.popleft())
        items.sort(key=lambda e: e[0])
        self._rec.send_columns(
            EVENTS_PATH,
            indexes=[rr.TimeColumn("sim_time", duration=[e[0] for e in items])],
            columns=rr.TextLog.columns(text=[e[1] for e in items], level=[e[2] for e in items]),
        )
        self.stats.events += len(items)

    def _log_static(self) -> None:
        rec = self._rec
        for f in self.fields:
            for s in f.plots:
                rec.log(s.path, rr.SeriesLines(names=list(s.names)), static=True)
        rec.log(OVERRUNS_PATH, rr.SeriesLines(names=["overruns"]), static=True)
        rec.log(DROPPED_PATH, rr.SeriesLines(names=["dropped"]), static=True)
        rec.log(GROUND_PATH, rr.LineStrips2D([to_view(self.ground)], colors=[[60, 160, 60, 255]]), static=True)
        rec.log(STICK_PATH, rr.LineStrips2D.from_fields(colors=STRIP_COLORS, labels=list(STRIP_NAMES), radii=0.01), static=True)
        rec.log(WORLD_ZMP_PATH, rr.Points2D.from_fields(colors=[[220, 30, 30, 255]], radii=0.015), static=True)
        rec.log(WORLD_BOUNDS_PATH, rr.LineStrips2D.from_fields(colors=[[220, 30, 30, 128]], radii=0.006), static=True)
        rec.log(COM_PLAN_PATH, rr.LineStrips2D.from_fields(colors=[[150, 50, 200, 255]], radii=0.005), static=True)
        rec.log(ZMP_PLAN_PATH, rr.LineStrips2D.from_fields(colors=[[200, 120, 120, 255]], radii=0.004), static=True)
