"""The simulated AMBER 3 on CAN: `MujocoPlant` + `DriveBank` behind python-can buses, as a thread or a process.

Clock modes (docs/plant.md, "Clock modes"): ``lockstep``, the master's SYNC is the clock (one control
period per SYNC on every channel, deterministic for a seed; a served frame per SYNC channel closes
the master's cycle at once); ``realtime``, one period per period of wall time from the master's
first SYNC on. SDO requests are answered at once without advancing time. A fall does not end the
simulation: the robot lies where it fell and the drives keep answering (docs/plant.md, "Events and
falls"). Bad frames are counted, never fatal.

Public API: `BusSpec`, `open_buses(spec, can_config) -> dict[str, Bus]`, `PlantProcess(robot,
can_config, buses, mode="lockstep", ...)` with `.run(stop_event=None) -> dict` (blocking),
`.start()` / `.stop(timeout=5.0) -> dict` (as a thread), `.summary()`, `.done` (set when the loop has
ended), `.error`. With `trace_path` the plant writes its per-cycle truth as .npz (`sim_plant.trace`).
"""

from __future__ import annotations

import dataclasses
import select
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from amber_hil.drivers import bus as bus_io
from amber_hil.drivers import lockstep as lockstep_frame
from amber_hil.drivers.config import CanConfig
from amber_hil.robot.description import RobotDescription
from amber_hil.schema.plant import PlantFile
from amber_hil.schema.plant_drives import PlantDrives
from amber_hil.sim_plant.drives import DriveBank
from amber_hil.sim_plant.physics import MujocoPlant
from amber_hil.sim_plant.profile import load_plant_file
from amber_hil.sim_plant.trace import PlantTrace

MODES = ("lockstep", "realtime")
INTERFACES = ("socketcan", "virtual", "udp_multicast")
_IDLE_WAIT_S = 0.002  # realtime: longest wait for a frame before the period's deadline is looked at again
_POLL_S = 0.005  # how long one blocking receive waits before the stop flag is looked at again
SYNC_TO_STEP = 0.5  # realtime: where in the period, after the master's SYNC grid, the plant steps
_STEP_TIMES_KEPT = 1 << 16  # the step-time percentiles are over the latest 65536 cycles (fixed memory)


class PlantProcessError(ValueError):
    """Bad arguments to the plant process; the message names what is wrong and what is allowed."""


@dataclass(frozen=True)
class BusSpec:
    """How to open the buses.

    `interface`: socketcan | virtual | udp_multicast. `channels`: robot channel name → python-can
    channel (socketcan link, virtual bus name, or udp_multicast "group" / "group:port"); channels not
    listed use `drivers.bus.open_bus` naming (the robot channel name, with `namespace` for virtual and
    udp_multicast, so the loop and the plant pick the same group and port). `port`: udp_multicast
    port for groups given without one.
    """

    interface: str
    channels: Mapping[str, str] = field(default_factory=dict)
    port: int | None = None
    namespace: str = ""


def open_buses(spec: BusSpec, can_config: CanConfig) -> dict[str, can.BusABC]:
    """One bus per configured channel (FD as configured). Closes what it opened if one fails."""
    if spec.interface not in INTERFACES:
        raise PlantProcessError(f"--bus must be one of {', '.join(INTERFACES)}, got {spec.interface!r}")
    unknown = sorted(set(spec.channels) - {c.name for c in can_config.channels})
    if unknown:
        raise PlantProcessError(
            f"channel(s) {unknown} are not in the robot file; configured: {[c.name for c in can_config.channels]}"
        )
    buses: dict[str, can.BusABC] = {}
    try:
        for ch in can_config.channels:
            alias = spec.channels.get(ch.name)
            if alias is None:
                buses[ch.name] = bus_io.open_bus(ch, spec.interface, spec.namespace)
            elif spec.interface == "udp_multicast":
                group, _, port = alias.partition(":")
                port_number = int(port) if port else (spec.port or bus_io.UDP_PORT_BASE)
                buses[ch.name] = bus_io.HostUdpMulticastBus(channel=group, port=port_number, fd=ch.fd)
            else:
                buses[ch.name] = bus_io.open_bus(dataclasses.replace(ch, name=alias), spec.interface, spec.namespace)
    except (OSError, can.CanError, ValueError, ImportError) as exc:
        bus_io.close_buses(buses)
        raise PlantProcessError(
            f"cannot open {spec.interface} bus for channels {dict(spec.channels) or 'as configured'}: {exc}"
        ) from None
    return buses


class PlantProcess:
    """The plant's loop on CAN; see the module docstring."""

    def __init__(
        self,
        robot: RobotDescription,
        can_config: CanConfig,
        buses: Mapping[str, can.BusABC],
        mode: str = "lockstep",
        plant: PlantFile | None = None,
        drive_config: PlantDrives | None = None,
        seed: int = 0,
        rate_hz: float | None = None,
        q0: np.ndarray | None = None,
        duration_s: float | None = None,
        trace_path: Path | str | None = None,
    ) -> None:
        """`plant`: a `schema.plant.PlantFile` (default: the default profile); `drive_config`: default its
        [drives] table; `q0`: default the plant file's start; `rate_hz`: default [can] rate_hz."""
        if mode not in MODES:
            raise PlantProcessError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
        missing = [c.name for c in can_config.channels if c.name not in buses]
        if missing:
            raise PlantProcessError(f"no bus for channel(s) {missing}; give one bus per [[can.channels]]")
        self.mode = mode
        self.seed = seed
        self.can_config = can_config
        self.buses = dict(buses)
        plant = load_plant_file() if plant is None else plant
        self.plant = MujocoPlant(robot, plant)
        self.plant.reset(q0)
        if drive_config is None:
            drive_config = plant.drives
        self.bank = DriveBank(robot, can_config, drive_config, seed)
        self.rate_hz = float(rate_hz or can_config.rate_hz)
        self.period = 1.0 / self.rate_hz
        try:
            n = self.plant.substeps(self.period)
        except ValueError as exc:
            raise PlantProcessError(f"--rate {self.rate_hz:g} Hz: {exc}") from None
        if n < 1:
            raise PlantProcessError(f"control period {self.period} s is shorter than the plant's physics step")
        self.duration_s = duration_s
        self.cycles = 0
        self.cycles_served = 0  # lockstep: cycles whose answers have been sent (tests wait on it)
        self.t = 0.0
        self.late_periods = 0
        self.tx_errors = 0
        self.wall_time_s = 0.0
        self.held_wall_s = 0.0  # realtime: wall time spent holding still before the first SYNC
        self.stopped_by = "running"
        self.done = threading.Event()
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._out: list[tuple[str, can.Message]] = []
        self._batching = {c: b for c, b in self.buses.items() if isinstance(b, bus_io.FrameBatching)}
        self._batch: list[can.Message] = []
        fd = {c.name: c.fd for c in can_config.channels}
        self._served = {c: lockstep_frame.served_message(fd[c]) for c in self.bank.sync_channels}
        self._fds: list[int] = []
        try:
            self._fds = [b.fileno() for b in self.buses.values()]
        except (NotImplementedError, AttributeError, OSError):
            pass
        if any(fd < 0 for fd in self._fds):  # python-can's -1: no descriptor to wait on
            self._fds = []
        self._step_times = np.zeros(_STEP_TIMES_KEPT)  # ring buffer, written in place every cycle
        # The robot's truth per cycle for `amber-hil plot` (sim_plant.trace), written when the run ends.
        self.trace_path = None if trace_path is None else Path(trace_path)
        self.trace = PlantTrace() if trace_path is not None else None
        self.trace_error: str | None = None
        if self.trace is not None:
            self.trace.record(self.plant)
        self.bank.set_plant_state(self.plant.q, self.plant.v, self.plant.torso_pitch, self.plant.torso_pitch_rate)

    # ------------------------------------------------------------------------------- control
    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("plant already started")
        self._thread = threading.Thread(target=self._thread_main, name="sim-plant", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> dict[str, Any]:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        return self.summary()

    def _thread_main(self) -> None:
        try:
            self.run(self._stop)
        except BaseException as exc:  # reported by summary(); a thread has nobody else to tell
            self.error = exc
            self.stopped_by = "error"
            self.done.set()

    def run(self, stop_event: threading.Event | None = None) -> dict[str, Any]:
        """Serve the buses until `stop_event` is set (or `duration_s` of simulated time has passed)."""
        stop = stop_event or self._stop
        start = time.perf_counter()
        self._housekeeping()
        try:
            if self.mode == "lockstep":
                self._lockstep(stop)
            else:
                self._realtime(stop, start)
        finally:
            self.wall_time_s = time.perf_counter() - start - self.held_wall_s
            if self.stopped_by == "running":
                self.stopped_by = "stop"
            if self.trace is not None:
                try:
                    self.trace.save(self.trace_path)
                except OSError as exc:  # the run's result stands; the summary says the trace is missing
                    self.trace_error = f"could not write the plant trace {self.trace_path}: {exc}"
            self.done.set()
        return self.summary()

    # ------------------------------------------------------------------------------ internals
    def _send(self) -> None:
        out = self._out
        if not out:
            return
        for channel, bus in self._batching.items():  # each bus's frames in one transfer, in order
            frames = self._batch
            frames.extend(msg for c, msg in out if c == channel)
            if frames:
                try:
                    bus.send_batch(frames)
                except can.CanError:
                    self.tx_errors += len(frames)
                frames.clear()
        for channel, msg in out:
            if channel in self._batching:
                continue
            try:
                self.buses[channel].send(msg)
            except can.CanError:
                self.tx_errors += 1
        out.clear()

    def _housekeeping(self) -> None:
        self.bank.housekeeping(self.t, self._out)
        self._send()

    def _answer_cycle(self) -> None:
        """Lockstep: this cycle's answers, then on every SYNC channel the served frame saying so."""
        self.bank.feedback(self.t, self._out)
        self.bank.housekeeping(self.t, self._out)
        for c, msg in self._served.items():
            sent = sum(1 for channel, _ in self._out if channel == c)
            # the SYNC count these answers belong to (the master's): the period is stepped after them
            lockstep_frame.pack_served(msg.data, self.cycles + 1, sent)
            self._out.append((c, msg))
        self._send()

    def _advance(self) -> None:
        t0 = time.perf_counter()
        self.plant.monitor.cop_tracking = self.bank.all_enabled()
        self.plant.advance(self.period, self.bank)
        self._step_times[self.cycles % _STEP_TIMES_KEPT] = time.perf_counter() - t0
        self.cycles += 1
        self.t = self.cycles * self.period
        p = self.plant
        self.bank.set_plant_state(p.q, p.v, p.torso_pitch, p.torso_pitch_rate)
        if self.trace is not None:
            self.trace.record(p)

    def _finished(self) -> bool:
        if self.duration_s is not None and self.t >= self.duration_s - 1e-12:
            self.stopped_by = "duration"
            return True
        return False

    def _lockstep(self, stop: threading.Event) -> None:
        bank = self.bank
        sync_channels = bank.sync_channels
        channels = tuple(self.buses)
        synced = {c: False for c in sync_channels}
        mit_seen: set[int] = set()
        while not stop.is_set():
            for c in channels:
                if synced.get(c):
                    continue
                msg = self.buses[c].recv(timeout=0.0)
                while msg is not None:
                    kind = bank.handle(c, msg, self.t)
                    if kind == "sync":
                        synced[c] = True
                        break
                    if kind == "mit":
                        mit_seen.add(msg.arbitration_id)
                        self._housekeeping()  # the motor answers each command at once
                    elif kind == "sdo":
                        self._housekeeping()  # an SDO server answers each request at once
                    msg = self.buses[c].recv(timeout=0.0)
            ready = all(synced.values()) if sync_channels else (bank.mit and len(mit_seen) >= len(bank.mit))
            if ready:
                # As a CiA 402 drive in synchronous mode: at the SYNC it applies the RPDOs received
                # before it and answers with the state sampled at the SYNC; the period that follows
                # is stepped after the answers are out, while the master computes its next setpoints.
                bank.commit(self.t)
                self._answer_cycle()
                self._advance()
                self.cycles_served = self.cycles
                for c in synced:
                    synced[c] = False
                mit_seen.clear()
                if self._finished():
                    return
                continue
            waiting = next((c for c in channels if not synced.get(c)), channels[0])
            msg = self.buses[waiting].recv(timeout=_POLL_S)
            if msg is not None:
                kind = bank.handle(waiting, msg, self.t)
                if kind == "sync":
                    synced[waiting] = True
                elif kind == "mit":
                    mit_seen.add(msg.arbitration_id)
                    self._housekeeping()
                elif kind == "sdo":
                    self._housekeeping()

    def _serve_waiting(self, until_first: bool) -> tuple[bool, bool]:
        """Handle every frame waiting on the buses; a SYNC is answered at once, an MIT command gets
        housekeeping. Returns (any frame came, a SYNC or MIT command came); with `until_first` it
        returns right after the first SYNC or MIT command."""
        bank = self.bank
        got = clocked = False
        for c, bus in self.buses.items():
            msg = bus.recv(timeout=0.0)
            while msg is not None:
                got = True
                kind = bank.handle(c, msg, self.t)
                if kind == "sync":
                    bank.commit(self.t, c)
                    bank.feedback(self.t, self._out, c)
                    self._send()
                    clocked = True
                elif kind == "mit":
                    self._housekeeping()
                    clocked = True
                elif kind == "sdo":
                    self._housekeeping()
                if clocked and until_first:
                    return got, clocked
                msg = bus.recv(timeout=0.0)
        return got, clocked

    def _wait_for_frames(self, timeout: float) -> None:
        """Block until a frame is queued on a bus or `timeout` passed: a SYNC is answered when it
        comes, not at the end of a polling sleep. Buses without a descriptor are polled every 0.2 ms."""
        if self._fds:
            if self._batching and any(b.frames_queued for b in self._batching.values()):
                return  # the rest of a batch already read: no descriptor would show it
            try:
                select.select(self._fds, [], [], timeout)
                return
            except (OSError, ValueError):  # a bus shut down under us: the serve loop will say so
                pass
        time.sleep(min(timeout, 0.0002))

    def _hold_until_first_sync(self, stop: threading.Event) -> bool:
        """Serve frames without advancing time until the first SYNC (or MIT command). False if stopped first."""
        while not stop.is_set():
            got, clocked = self._serve_waiting(until_first=True)
            if clocked:
                return True
            self._housekeeping()
            if not got:
                time.sleep(0.0005)
        return False

    def _realtime(self, stop: threading.Event, start: float) -> None:
        if not self._hold_until_first_sync(stop):
            self.held_wall_s = time.perf_counter() - start
            return
        now = time.perf_counter()
        self.held_wall_s = now - start
        period = self.period
        # The period from SYNC k to k+1 is simulated half a period after SYNC k, so a SYNC never
        # waits behind a physics step: its answer (the state at SYNC k) is ready when it comes, and
        # the setpoints it commits act from SYNC k on, as a CiA 402 drive's synchronous RPDOs do.
        # The step follows each period's SYNC as it came (a drive in cyclic synchronous mode locks
        # its cycle to SYNC); a period without one, or a plant behind its steps, keeps the grid.
        deadline = now + SYNC_TO_STEP * period
        phased = True
        while not stop.is_set():
            while True:
                # Frames first, even with the step due: a waiting SYNC is answered before any step.
                got, clocked = self._serve_waiting(until_first=False)
                now = time.perf_counter()
                if clocked and not phased:
                    phased = True
                    if now < deadline:
                        deadline = now + SYNC_TO_STEP * period
                remaining = deadline - now
                if remaining <= 0:
                    break
                if not got:
                    self._wait_for_frames(min(remaining, _IDLE_WAIT_S))
            self._advance()
            self._housekeeping()
            phased = False
            deadline += period
            if time.perf_counter() > deadline:
                self.late_periods += 1
            if self._finished():
                return

    # -------------------------------------------------------------------------------- summary
    def summary(self) -> dict[str, Any]:
        p, b = self.plant, self.bank
        steps = self._step_times[: min(self.cycles, _STEP_TIMES_KEPT)] if self.cycles else np.zeros(1)
        return {
            "mode": self.mode,
            "seed": self.seed,
            "rate_hz": self.rate_hz,
            "plant": p.plant.name,
            "timestep_s": p.timestep_s,
            "stopped_by": self.stopped_by,
            "error": None if self.error is None else repr(self.error),
            "sim_time_s": self.t,
            "plant_time_s": p.t,
            "cycles": self.cycles,
            "wall_time_s": self.wall_time_s,
            "real_time_factor": self.t / self.wall_time_s if self.wall_time_s > 0 else None,
            "step_us_p50": float(np.percentile(steps, 50) * 1e6),
            "step_us_p99": float(np.percentile(steps, 99) * 1e6),
            "late_periods": self.late_periods,
            "held_wall_s": self.held_wall_s,
            "trace": None if self.trace_path is None else str(self.trace_path),
            "trace_error": self.trace_error,
            "fell": p.fallen,
            "fall": None if p.fall is None else {"reason": p.fall.reason, "t": p.fall.t},
            "state": {
                "t": p.t,
                "x_m": float(p.q[0]),
                "z_m": float(p.q[1]),
                "pitch_rad": p.torso_pitch,
                "joints_rad": [float(x) for x in p.q[3:]],
                "feet_loaded": [bool(c) for c in p.contact],
            },
            "events": dict(p.counters),
            "cop_margin_min_m": p.cop_margin_min_m,
            "event_log": [{"t": e.t, "kind": e.kind, "side": e.side, "detail": e.detail} for e in p.events[:200]],
            "support": {"phase": p.support.phase, "phases": p.describe()["support_phases"]},
            "can": {**b.counters, "tx_errors": self.tx_errors},
            "drive_states": b.drive_states(),
            "drives": b.report(),
            "drive_model": b.model(),
            "drive_events": list(b.events),
            "emcy": list(b.emcy_log),
            "disturbances": {
                **p.describe(),
                "encoder_noise_counts": b.settings.encoder_noise_counts,
                "imu_pitch_noise_rad": b.settings.imu_pitch_noise_rad,
                "imu_rate_noise_rad_s": b.settings.imu_rate_noise_rad_s,
                "imu_pitch_bias_rad": b.settings.imu_pitch_bias_rad,
                "tx_loss": b.settings.tx_loss,
                "rx_loss": b.settings.rx_loss,
                "feedback_delay_cycles": b.settings.feedback_delay_cycles,
            },
        }
