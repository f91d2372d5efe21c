"""Telemetry to Rerun, drained off the hot path (docs/design.md §6 "Telemetry").

The loop calls `TelemetryRecorder.record(snapshot)` once per tick: one structured-row copy into a
preallocated ring, never a wait. A telemetry thread takes rows out in blocks (at most `block_rows`,
or fewer after `max_latency_s` so a live viewer and the crash-safe file keep up), copies them out
of the ring, and logs each entity with ONE `send_columns` call per block on the timelines
`sim_time` (duration) and `tick` (sequence): scalar series, the robot's joint transforms
(`robot3d`), the loop mode and drive states by name (`states`), and the world view (ZMP, support
segment, MPC plans) at `world_rate_hz` of simulated time. Every stream gets the viewer layout of
`blueprint`. The .rrd side is a folder of closed segments (`segments`); entity paths are listed in
docs/telemetry.md.
"""

from __future__ import annotations

import collections
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr

from amber_hil.robot.description import RobotDescription
from amber_hil.telemetry import states
from amber_hil.telemetry.blueprint import BlueprintSender, default_blueprint
from amber_hil.telemetry.quiet import AlwaysOpen, TelemetryGate
from amber_hil.telemetry.ring import TelemetryBuffer
from amber_hil.telemetry.robot3d import WORLD_FRAME, WORLD_PATH, RobotPose
from amber_hil.telemetry.rrd import rerun_cli
from amber_hil.telemetry.segments import SegmentedRecording, check_folder
from amber_hil.telemetry.snapshot import Field, Snapshot, snapshot_dtype, snapshot_fields

CIA402_STATE_NAMES = states.CIA402_STATE_NAMES
_FAULT_WORDS = ("fault", "quick_stop")
LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
VIEWER_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")

# Entities drawn by the recorder itself (not from a Field's plots).
EVENTS_PATH = "events"
MODE_PATH = "loop/mode"
DRIVE_STATE_PATH = "drives/{joint}/state"
TORQUE_LIMIT_PATH = "joints/{joint}/torque/limit"
PERIOD_PATH = "loop/period_us"
GROUND_PATH = f"{WORLD_PATH}/ground"
WORLD_ZMP_PATH = f"{WORLD_PATH}/zmp/measured"
WORLD_BOUNDS_PATH = f"{WORLD_PATH}/zmp/bounds"
COM_PLAN_PATH = f"{WORLD_PATH}/mpc/com_plan"
ZMP_PLAN_PATH = f"{WORLD_PATH}/mpc/zmp_plan"
OVERRUNS_PATH = "loop/overruns"
DROPPED_PATH = "telemetry/dropped_rows"

# Series colours by series name: measurement blue, reference orange, bounds red.
_BLUE, _ORANGE, _RED = [31, 119, 180], [255, 127, 14], [214, 39, 40]
_SERIES_COLOURS = {
    "actual": _BLUE,
    "measured": _BLUE,
    "desired": _ORANGE,
    "planned": _ORANGE,
    "lower": _RED,
    "upper": _RED,
    "period": _RED,
}


class TelemetryError(ValueError):
    """Bad telemetry settings (sink, rates, sizes); the message names the setting and what is allowed."""


@dataclass(frozen=True)
class TelemetrySinks:
    """Where the recording goes: any combination of a folder of .rrd segments, a spawned viewer, a remote viewer."""

    rrd: Path | None = None  # the recording folder: closed segments NNNN.rrd
    spawn: bool = False
    spawn_port: int = 9876
    connect: str | None = None  # e.g. rerun+http://laptop:9876/proxy

    def __post_init__(self) -> None:
        if self.rrd is None and not self.spawn and self.connect is None:
            raise TelemetryError("telemetry needs a sink: an .rrd folder, spawn=True or a connect URL")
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
    max_latency_s: float = 0.25  # wall time after which a partial block is sent
    poll_s: float = 0.02  # how often the telemetry thread looks at the ring
    segment_s: float = 0.5  # wall time after which the open .rrd segment is closed (crash safety)
    world_rate_hz: float = 30.0  # world-view ZMP and support segment, per second of simulated time
    plan_rate_hz: float = 10.0  # MPC plan strips
    horizon: int = 30  # MPC samples in com_plan / zmp_plan
    scalar_every: int = 1  # log scalar series and robot poses on ticks divisible by this (1: every tick)

    def __post_init__(self) -> None:
        positive = {
            "capacity": self.capacity,
            "block_rows": self.block_rows,
            "max_latency_s": self.max_latency_s,
            "poll_s": self.poll_s,
            "segment_s": self.segment_s,
            "world_rate_hz": self.world_rate_hz,
            "plan_rate_hz": self.plan_rate_hz,
            "horizon": self.horizon,
            "scalar_every": self.scalar_every,
        }
        for name, value in positive.items():
            if not value > 0:
                raise TelemetryError(f"telemetry {name} must be > 0, got {value}")
        if self.block_rows > self.capacity:
            raise TelemetryError(f"telemetry block_rows ({self.block_rows}) must not exceed capacity ({self.capacity})")


@dataclass
class TelemetryStats:
    rows_recorded: int = 0
    rows_logged: int = 0
    rows_dropped: int = 0
    blocks: int = 0
    world_frames: int = 0
    events: int = 0
    segments: list[Path] = field(default_factory=list)  # closed .rrd segments, in order
    block_log_s: list[float] = field(default_factory=list)  # wall time to log each block
    rotate_s: list[float] = field(default_factory=list)  # wall time to close a segment and open the next
    error: str | None = None  # set when the telemetry thread failed (the loop is unaffected)

    def block_log_ms(self, q: float) -> float:
        return float(np.percentile(self.block_log_s, q) * 1e3) if self.block_log_s else float("nan")


# The packaged robot's buses, for a recorder not told the run's [[can.channels]] (benches, tests).
DEFAULT_CHANNEL_NAMES = ("can0", "can1")


def _xyz(x: np.ndarray, z: np.ndarray | float, y: float = 0.0) -> np.ndarray:
    """World points in the sagittal plane (y = 0 unless given), float32 for Rerun."""
    x = np.asarray(x, dtype=np.float32)
    out = np.empty(x.shape + (3,), dtype=np.float32)
    out[..., 0], out[..., 1], out[..., 2] = x, y, z
    return out


class TelemetryRecorder:
    """Owns the ring, the Rerun recording streams and the telemetry thread."""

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
        period_s: float | None = None,
        application_id: str = "amber_hil",
        recording_name: str | None = None,
        gate: TelemetryGate | None = None,
    ) -> None:
        """`gate`: asked before every call into Rerun (telemetry.quiet; default never waits)."""
        self.robot = robot
        self.gate: TelemetryGate = AlwaysOpen() if gate is None else gate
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
            raise TelemetryError(
                f"ground profile must be an (n >= 2, 2) array of (x, z) points, got {self.ground.shape}"
            )
        if period_s is not None and not period_s > 0:
            raise TelemetryError(f"telemetry period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self.application_id = application_id
        self.recording_name = recording_name
        self.recording_id = str(uuid.uuid4())
        self.stats = TelemetryStats()
        self.pose = RobotPose(robot)
        self.blueprint = default_blueprint(robot.joint_names, self.pose.torso_path)
        self._blueprint_sender = BlueprintSender(application_id, self.blueprint)
        self._events: collections.deque[tuple[float, str, str]] = collections.deque()
        self._static: list[tuple[str, tuple]] | None = None
        self._file: SegmentedRecording | None = None
        self._live: rr.RecordingStream | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        # Carried across blocks by the telemetry thread.
        self._last_mode: int | None = None
        self._last_drive_state: np.ndarray | None = None
        self._overruns = 0
        self._last_world_bucket = -1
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
        if self.sinks.rrd is not None:
            try:
                check_folder(self.sinks.rrd)
            except ValueError as exc:
                raise TelemetryError(str(exc)) from None
        live_sinks = []
        if self.sinks.spawn:
            try:
                # The venv's viewer, found even when the venv is not on PATH.
                rr.spawn(port=self.sinks.spawn_port, connect=False, executable_path=rerun_cli())
            except Exception as exc:  # the viewer binary or a display may be missing
                raise TelemetryError(f"could not spawn a Rerun viewer on port {self.sinks.spawn_port}: {exc}") from exc
            live_sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{self.sinks.spawn_port}/proxy"))
        if self.sinks.connect is not None:
            live_sinks.append(rr.GrpcSink(self.sinks.connect))
        if live_sinks:
            live = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
            live.set_sinks(*live_sinks)
            self._log_static(live)
            self._live = live
        if self.sinks.rrd is not None:
            self._file = SegmentedRecording(
                self.sinks.rrd,
                self.application_id,
                self.recording_id,
                self.config.segment_s,
                self._log_static,
                pause=self.gate.wait,
            )
            self._file.open()
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 30.0, flush_timeout_s: float = 5.0) -> TelemetryStats:
        """Drain everything recorded, flush, and close the last segment. Never raises; returns the stats.

        A viewer that went away (or never came up) makes the flush time out: that is reported in
        `stats.error` and the .rrd segments are still finished.
        """
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout_s)
            self._thread = None
        if self._live is not None:
            try:
                self._live.flush(timeout_sec=flush_timeout_s)
            except RuntimeError as exc:  # rerun: "Flush timed out - not all log messages were sent"
                note = f"flush to the viewer failed ({exc}); the viewer may miss the end of the run"
                self.stats.error = self.stats.error or note
            self._live.disconnect()
            self._live = None
        if self._file is not None:
            self.stats.segments = list(self._file.close())
            self._file = None
        self.stats.rows_recorded = self.buffer.written
        self.stats.rows_dropped = self.buffer.dropped
        return self.stats

    def __enter__(self) -> TelemetryRecorder:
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
            if not final and self._file is not None and self._file.due():
                # Checked before every block, not only once the ring is empty: a thread that is
                # behind (a loaded machine) drains for long, and the segment must still close.
                t0 = time.perf_counter()
                self._file.rotate()
                self.stats.rotate_s.append(time.perf_counter() - t0)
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

    def _streams(self) -> list[rr.RecordingStream]:
        out = []
        if self._file is not None and self._file.stream is not None:
            out.append(self._file.stream)
            self._file.written = True
        if self._live is not None:
            out.append(self._live)
        return out

    def _send(self, path: str, index: list, columns) -> None:
        for rec in self._streams():
            self.gate.wait()
            rec.send_columns(path, indexes=index, columns=columns)

    def _send_scalars(self, path: str, index: list, values: np.ndarray) -> None:
        values = np.ascontiguousarray(values, dtype=np.float64)
        columns = rr.Scalars.columns(scalars=values.reshape(-1))
        if values.ndim == 2 and values.shape[1] > 1:
            columns = columns.partition(np.full(values.shape[0], values.shape[1]))
        self._send(path, index, columns)

    @staticmethod
    def _index(t: np.ndarray, tick: np.ndarray) -> list:
        return [rr.TimeColumn("sim_time", duration=t), rr.TimeColumn("tick", sequence=tick)]

    def _log_block(self, block: np.ndarray) -> None:
        t, tick = block["t"], block["tick"]
        overruns = self._overruns + np.cumsum(block["overrun"], dtype=np.int64)
        self._overruns = int(overruns[-1])
        every = self.config.scalar_every
        if every > 1:  # decimate the scalar series and poses only; transitions and world views see every row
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
            for rec in self._streams():
                self.pose.send(rec, index, scalars["q"], self.gate.wait)
            self._log_bounds(scalars["t"][[0, -1]], scalars["tick"][[0, -1]])
        dropped = self.buffer.dropped
        self._send_scalars(DROPPED_PATH, self._index(t[-1:], tick[-1:]), np.array([dropped]))
        if dropped > self._last_dropped:
            self.event(
                t[-1], f"telemetry ring full: {dropped - self._last_dropped} rows dropped (total {dropped})", "WARN"
            )
            self._last_dropped = dropped
        self._log_transitions(block)
        self._log_world(block)

    def _log_bounds(self, t: np.ndarray, tick: np.ndarray) -> None:
        """Constant reference lines (torque limits, loop period): the first and last row of each block,
        which the time series view joins into one line over the run."""
        index = self._index(t, tick)
        limits = self.robot.limits.torque_nm
        for i, joint in enumerate(self.robot.joint_names):
            self._send_scalars(TORQUE_LIMIT_PATH.format(joint=joint), index, np.array([[-limits[i], limits[i]]] * 2))
        if self.period_s is not None:
            self._send_scalars(PERIOD_PATH, index, np.full(2, self.period_s * 1e6))

    def _log_transitions(self, block: np.ndarray) -> None:
        """Mode and drive state changes: named lanes of the state timeline, and text log entries."""
        t = block["t"]
        modes = block["mode"]
        rows = states.changes(modes, self._last_mode)
        if len(rows):
            names = [states.name_of(self.mode_names, int(modes[i])) for i in rows]
            self._send(MODE_PATH, self._index(t[rows], block["tick"][rows]), rr.StateChange.columns(state=names))
            for i, name in zip(rows, names, strict=True):
                if i == 0 and self._last_mode is None:
                    self.event(t[0], f"mode {name}", "INFO")
                else:
                    old = states.name_of(self.mode_names, int(modes[i - 1]) if i else self._last_mode)
                    self.event(t[i], f"mode {old} -> {name}", "INFO")
        self._last_mode = int(modes[-1])

        codes = block["drive_state"]
        last = self._last_drive_state
        for d, joint in enumerate(self.robot.joint_names):
            column = codes[:, d]
            rows = states.changes(column, None if last is None else int(last[d]))
            if not len(rows):
                continue
            names = [states.name_of(self.drive_state_names, int(column[i])) for i in rows]
            path = DRIVE_STATE_PATH.format(joint=joint)
            self._send(path, self._index(t[rows], block["tick"][rows]), rr.StateChange.columns(state=names))
            for i, new in zip(rows, names, strict=True):
                if last is None and i == 0:
                    continue  # the first state is a lane's start, not a change
                old = states.name_of(self.drive_state_names, int(column[i - 1]) if i else int(last[d]))
                level = "WARN" if any(w in new for w in _FAULT_WORDS) else "INFO"
                self.event(t[i], f"drive {joint}: {old} -> {new}", level)
        self._last_drive_state = codes[-1].copy()

    def _select(self, t: np.ndarray, rate_hz: float, last_bucket: int) -> tuple[np.ndarray, int]:
        """Rows where simulated time enters a new 1/rate bucket: a rate limit in simulated time."""
        bucket = np.floor(t * rate_hz).astype(np.int64)
        previous = np.concatenate(([last_bucket], bucket[:-1]))
        return np.flatnonzero(bucket != previous), int(bucket[-1])

    def _log_world(self, block: np.ndarray) -> None:
        t, tick = block["t"], block["tick"]
        rows, self._last_world_bucket = self._select(t, self.config.world_rate_hz, self._last_world_bucket)
        if len(rows):
            index = self._index(t[rows], tick[rows])
            self._send(WORLD_ZMP_PATH, index, rr.Points3D.columns(positions=_xyz(block["zmp_measured"][rows], 0.0)))
            bounds = block["zmp_bounds"][rows]
            segments = _xyz(bounds, 0.002)  # (n, 2, 3): lower and upper end of the support segment
            self._send(WORLD_BOUNDS_PATH, index, rr.LineStrips3D.columns(strips=list(segments)))
            self.stats.world_frames += len(rows)

        rows, self._last_plan_bucket = self._select(t, self.config.plan_rate_hz, self._last_plan_bucket)
        if len(rows):
            index = self._index(t[rows], tick[rows])
            com_strips = [_xyz(block["com_plan"][i], self.pose.com(block["q"][i])[1]) for i in rows]
            zmp_strips = [_xyz(block["zmp_plan"][i], 0.001) for i in rows]
            self._send(COM_PLAN_PATH, index, rr.LineStrips3D.columns(strips=com_strips))
            self._send(ZMP_PLAN_PATH, index, rr.LineStrips3D.columns(strips=zmp_strips))

    def _log_events(self) -> None:
        if not self._events:
            return
        items = []
        while self._events:
            items.append(self._events.popleft())
        items.sort(key=lambda e: e[0])
        self._send(
            EVENTS_PATH,
            [rr.TimeColumn("sim_time", duration=[e[0] for e in items])],
            rr.TextLog.columns(text=[e[1] for e in items], level=[e[2] for e in items]),
        )
        self.stats.events += len(items)

    def _log_static(self, rec: rr.RecordingStream) -> None:
        """What every stream and every segment carries: names, styles, geometry, layout."""
        if self.recording_name:
            rec.send_recording_name(self.recording_name)
        if self._static is None:  # built once: a segment is opened every segment_s
            self._static = self._static_entities()
        wait = self.gate.wait
        for path, archetypes in self._static:
            wait()
            rec.log(path, *archetypes, static=True)
        wait()
        self.pose.log_static(rec)
        wait()
        self._blueprint_sender.send(rec)

    def _static_entities(self) -> list[tuple[str, tuple]]:
        out: list[tuple[str, tuple]] = []
        for f in self.fields:
            for s in f.plots:
                known = all(n in _SERIES_COLOURS for n in s.names)  # else Rerun's own distinct colours
                colours = [_SERIES_COLOURS[n] for n in s.names] if known else None
                out.append((s.path, (rr.SeriesLines(names=list(s.names), colors=colours),)))
        drive_states = states.drive_configuration(self.drive_state_names)
        for joint in self.robot.joint_names:
            out.append(
                (
                    TORQUE_LIMIT_PATH.format(joint=joint),
                    (rr.SeriesLines(names=["lower limit", "upper limit"], colors=[_RED, _RED]),),
                )
            )
            out.append((DRIVE_STATE_PATH.format(joint=joint), (drive_states,)))
        in_world = rr.CoordinateFrame(WORLD_FRAME)
        ground = rr.LineStrips3D([_xyz(self.ground[:, 0], self.ground[:, 1])], colors=[[60, 160, 60]], radii=0.004)
        out += [
            (MODE_PATH, (states.mode_configuration(self.mode_names),)),
            (PERIOD_PATH, (rr.SeriesLines(names=["period"], colors=[_RED]),)),
            (OVERRUNS_PATH, (rr.SeriesLines(names=["overruns"]),)),
            (DROPPED_PATH, (rr.SeriesLines(names=["dropped"]),)),
            (WORLD_PATH, (rr.ViewCoordinates.RIGHT_HAND_Z_UP,)),
            (GROUND_PATH, (ground, in_world)),
            (WORLD_ZMP_PATH, (rr.Points3D.from_fields(colors=[[220, 30, 30]], radii=0.02), in_world)),
            (WORLD_BOUNDS_PATH, (rr.LineStrips3D.from_fields(colors=[[220, 30, 30, 160]], radii=0.008), in_world)),
            (COM_PLAN_PATH, (rr.LineStrips3D.from_fields(colors=[[150, 50, 200]], radii=0.005), in_world)),
            (ZMP_PLAN_PATH, (rr.LineStrips3D.from_fields(colors=[[200, 120, 120]], radii=0.004), in_world)),
        ]
        return out
