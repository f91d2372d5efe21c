"""One run of `amber-hil sim` or `amber-hil run`: wire the parts, run the loop, report.

sim: choose the bus (`--bus auto` says which and why), start the plant (a subprocess on socketcan or
udp_multicast, a thread on virtual), open the controller's own buses, run `HilLoop` in its own
thread (the main thread handles SIGINT/SIGTERM and draws the progress line), stop the plant, read
its summary, write the JSON summary and print the final table.
run: the same without a plant, on the robot file's own channels, realtime.

The exit status is 0 only when the verdict (loop.verdict) is OK: completed, no fall, no fault, every
requested step seen landing by the loop's estimate; the same rule for sim and run. A fall is what
the loop's estimate saw (loop.fall); in sim the plant's own fall report (truth, read after the run)
is merged in, so a fall the estimate missed still fails the run and says so.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from amber_hil.config import AppConfig, BusOverride, load_app_config
from amber_hil.loop.bus_select import BusChoice, select_bus, sim_namespace
from amber_hil.loop.options import RunOptions
from amber_hil.loop.progress import Progress, RunProgress
from amber_hil.loop.runs import new_run_folder, prune_runs
from amber_hil.loop.signals import stop_handler
from amber_hil.loop.summary import RunSummary, format_table, write_summary

RUNS_DIR = Path("runs")
# Beside the .rrd segments of a recording folder: the run's summary and the plant's truth per cycle.
RUN_SUMMARY = "summary.json"
PLANT_TRACE = "plant_trace.npz"


def _say(text: str) -> None:
    print(f"amber-hil: {text}", file=sys.stderr, flush=True)


def default_rrd(options: RunOptions) -> Path:
    """The run's own recording folder under runs/."""
    return new_run_folder(RUNS_DIR, options.controller, os.getpid())


def _can_summary(
    app: AppConfig, bus: Any, summary: RunSummary, plant: dict[str, Any] | None, raw: dict[str, Any] | None = None
) -> dict[str, Any]:
    from amber_hil.drivers.budget import layout_load

    counters = {name: c.as_dict() for name, c in bus.counters.items()}
    for name, c in counters.items():
        # udp_multicast loops every frame back to its sender; the driver counts those in frames_rx and
        # separately as echo. rx here is what others sent, so one run counts the same on every transport.
        c["frames_rx"] -= c["echo"]
        # drivers.transports.MulticastBus drops its echoes before they are decoded: still echoes
        c["echo"] += int(getattr((raw or {}).get(name), "echoes_dropped", 0))
    checked = (
        "duplicate",
        "bad_statusword",
        "position_jump",
        "foreign_nmt",
        "foreign_sync",
        "foreign_command",
        "emcy",
    )
    total = {
        k: sum(c[k] for c in counters.values())
        for k in ("frames_tx", "frames_rx", "unknown", "bad_length", "late", "late_samples", "echo", *checked)
    }
    loads = {load.channel.name: round(load.load_pct, 2) for load in layout_load(app.can)}
    out = {
        **{k: total[k] for k in ("frames_tx", "frames_rx", "unknown", "bad_length", "echo", *checked)},
        # Feedback windows (drive x cycle) that did not complete by their deadline: lost or late frames.
        "lost": summary.timing.stale_drive_samples,
        "late": total["late"],
        # Of those, the drive x cycles whose feedback was the drive's late answer to the SYNC before.
        "late_samples": total["late_samples"],
        "load_pct": loads,
        "load_note": "worst-case load of the configured layout (drivers.budget), not measured on this transport",
        # How each cycle's feedback window closed: complete, by the lockstep plant's served frames
        # with frames lost, or at the deadline (drivers.actuator_bus CycleCounters).
        "feedback_windows": bus.cycles.as_dict(),
        "channels": counters,
    }
    if plant:
        pc = plant.get("can", {})
        out["plant"] = {
            k: pc.get(k)
            for k in ("rx", "tx", "unknown_id", "bad_length", "tx_lost", "rx_lost", "watchdog_quick_stops", "faults")
        }
    return out


class Session:
    """`on_plant(plant)` and `on_parts(parts)` are called once each after they are built (before the
    run starts): a seam for tests that inject drive faults into the plant or failures into the loop."""

    def __init__(self, options: RunOptions, on_plant=None, on_parts=None) -> None:
        self.options = options
        self.stop_request = threading.Event()
        self.on_plant = on_plant
        self.on_parts = on_parts
        self.summary_dict: dict[str, Any] | None = None

    # ------------------------------------------------------------------------------ set-up
    def _bus(self, channel_names: list[str]) -> tuple[BusChoice | None, str]:
        o = self.options
        if not o.plant:
            return None, "robot file channels"
        choice = select_bus(o.bus, channel_names)
        return choice, f"{choice.interface}, {choice.reason}"

    def run(self) -> int:
        o = self.options
        app, choice, bus_text, namespace, notes = self._preflight()
        o = self.options
        interface = choice.interface if choice else None
        note = "".join(f"; {n}" for n in notes)
        _say(f"bus {bus_text}; {o.controller} controller, {o.mode} at {app.rate_hz:g} Hz{note}")
        summary = RunSummary(
            controller=o.controller,
            bus=interface or ",".join(sorted({c.interface for c in app.can.channels})),
            mode=o.mode,
            rate_hz=app.rate_hz,
            steps_requested=o.steps_requested,
            torque_limit_nm=float(app.robot.limits.torque_nm.max()),
            bus_reason=bus_text,
            seed=o.seed if o.plant else None,
            terminal_constraints=o.terminal_constraints,
            duration_s=o.duration_s if o.walking else o.static_duration_s,
            disturbances=o.disturbances.as_dict() if o.plant else {},
        )
        mpc = app.file.mpc  # what `amber-hil plot` needs to put the plan's first sample at its time
        summary.extra["mpc"] = {"dt_s": mpc.dt, "terminal_constraints": mpc.terminal_constraints}
        loop, parts = self._build(app, summary, namespace, interface)
        plant = None
        plant_summary: dict[str, Any] | None = None
        prepared, go = threading.Event(), threading.Event()
        thread = threading.Thread(target=loop.run, args=(prepared, go), name="hil-loop")
        restore_signals = self._signals(loop)
        undo_helpers = None
        try:
            if self.on_parts is not None:
                self.on_parts(parts)
            thread.start()
            prepared.wait()
            if o.plant and not self.stop_request.is_set():
                from amber_hil.loop.plant_runner import make_plant

                trace = None if o.rrd is None else Path(o.rrd) / PLANT_TRACE
                plant = make_plant(o, interface, namespace, app.rate_hz, trace, app.loop)
                if self.on_plant is not None:
                    self.on_plant(plant)
                plant.start()
                _say(plant.description)
            if o.mode == "realtime":  # after the plant's spawn, which must not inherit the helpers' set-up
                helpers, undo_helpers = self._helpers(app.loop, thread.native_id)
                wait = "busy-polled" if parts.bus is not None and parts.bus.spin_wait else "waited for in select"
                # read back from the kernel (loop.rt)
                _say(f"loop thread {summary.realtime_note}; {helpers}; feedback {wait}")
            go.set()
            self._wait_loop(thread, loop)
        finally:
            if not go.is_set():  # set-up failed: let the loop thread end through its safe stop
                self.stop_request.set()
                go.set()
            thread.join()
            if undo_helpers is not None:
                undo_helpers()
            try:
                if plant is not None:
                    plant_summary = plant.stop()
                summary.extra["telemetry"] = parts.close()
            finally:
                restore_signals()
        summary.plant = plant_summary
        if plant_summary and plant_summary.get("fell") and not summary.fell:
            fall = plant_summary.get("fall") or {}
            summary.fell = True
            summary.fall_reason = f"plant reported a fall the estimate did not see: {fall.get('reason')}"
            summary.fall_time_s = fall.get("t")
            if summary.stopped_by == "completed":
                summary.stopped_by = "fall"
        summary.extra["fall_detected_by"] = (
            None
            if not summary.fell
            else ("plant" if summary.fall_reason and summary.fall_reason.startswith("plant") else "estimate")
        )
        summary.can = _can_summary(app, parts.bus, summary, plant_summary, parts.buses)
        summary.rrd = parts.rrd
        if loop.error is not None:
            summary.extra["error"] = repr(loop.error)
        result = summary.as_dict()
        self.summary_dict = result
        if o.summary is not None:
            write_summary(o.summary, result)
        if o.rrd is not None and Path(o.rrd).is_dir():  # the recording folder: `amber-hil plot` reads both
            write_summary(Path(o.rrd) / RUN_SUMMARY, result)
        print(format_table(result))
        return 0 if result["ok"] else 1

    @staticmethod
    def _helpers(loop, loop_tid: int | None) -> str:
        """The realtime set-up of the process's other threads and the GIL switch interval (loop.rt)."""
        from amber_hil.loop.rt import pin_helper_threads

        interval = sys.getswitchinterval()
        sys.setswitchinterval(loop.switch_interval_us * 1e-6)
        line, restore = pin_helper_threads(
            loop.cpu if loop.cpu >= 0 else None, loop.helper_fifo_priority or None, {loop_tid} if loop_tid else set()
        )

        def undo() -> None:  # the process outlives the run (tests, campaigns): put it back as it was
            restore()
            sys.setswitchinterval(interval)

        return f"{line}; GIL switch interval {loop.switch_interval_us} µs", undo

    def _build(self, app: AppConfig, summary: RunSummary, namespace: str, interface: str | None):
        from amber_hil.loop.parts import build_parts

        parts = build_parts(self.options, app, summary, namespace, interface, self.stop_request)
        return parts.loop, parts

    def _preflight(self):
        """Everything the run needs, checked before anything starts (no plant, bus or file yet):
        output paths, the ops endpoint, the whole robot file (the controller tables too, whatever
        the controller), and for sim the plant's own configuration and a rate it can step."""
        from amber_hil.loop.preflight import (
            check_output_path,
            check_rate_fits_substep,
            plant_substep_s,
            sim_realtime_cpus,
            sim_realtime_feedback_fraction,
            sim_realtime_rate,
            sim_realtime_rpdo_timeout,
            sim_realtime_stale_budget,
        )

        o = self.options
        for flag, path in (("--summary", o.summary), ("--rrd", o.rrd), ("--candump", o.candump)):
            if path is not None:
                check_output_path(flag, path)
        if o.ops_endpoint is not None:
            from amber_hil.ops.session import OpsConfigError, check_endpoint

            try:
                check_endpoint(o.ops_endpoint)
            except OpsConfigError as exc:
                raise OpsConfigError(f"--ops: {exc}") from None
        # the robot file's own [[can.channels]] are checked too, although sim replaces the interface
        as_written = load_app_config(o.config, rate_hz=o.rate_hz, check_budget=False)
        if o.ops_endpoint is not None:
            from amber_hil.ops.security import ops_security_for

            try:  # the loopback rule for this endpoint and [ops], and the credential files it names
                ops_security_for(o.ops_endpoint, as_written.file.ops)
            except OpsConfigError as exc:
                raise OpsConfigError(f"--ops: {exc}") from None
        names = [c.name for c in as_written.can.channels]
        choice, bus_text = self._bus(names)
        interface = choice.interface if choice else None
        notes: list[str] = []
        rate_hz = o.rate_hz
        if o.plant and o.mode == "realtime" and rate_hz is None:
            rate_hz, note = sim_realtime_rate(as_written.rate_hz, interface)
            if note is not None:
                notes.append(note)
        app = load_app_config(
            o.config,
            rate_hz=rate_hz,
            steps=o.steps if o.walking else None,
            terminal_constraints=o.terminal_constraints,
            bus=BusOverride(interface) if interface else None,
        )
        app.controller_config()  # validated for hold/limp too: a robot file is right or wrong as a whole
        if o.plant:
            from amber_hil.cli import build_parser
            from amber_hil.cli.plant import build
            from amber_hil.loop.plant_runner import plant_argv

            check_rate_fits_substep(
                app.rate_hz, plant_substep_s(o.plant_file), "--rate" if o.rate_hz is not None else "[can] rate_hz"
            )
            build(
                build_parser().parse_args(
                    ["plant", *plant_argv(o, interface, "check", app.rate_hz, Path("unused.json"))]
                )
            )
            if o.mode == "realtime":
                explicit = "stale_budget_cycles" in app.loop.model_fields_set
                cycles, note = sim_realtime_stale_budget(app.loop.stale_budget_cycles, app.rate_hz, interface, explicit)
                if note is not None:
                    app = app.with_tables(loop=app.loop.updated(stale_budget_cycles=cycles))
                    notes.append(note)
                explicit = "feedback_fraction" in app.loop.model_fields_set
                fraction, note = sim_realtime_feedback_fraction(app.loop.feedback_fraction, interface, explicit)
                if note is not None:
                    app = app.with_tables(loop=app.loop.updated(feedback_fraction=fraction))
                    notes.append(note)
                loop_cpu, plant_cpu, note = sim_realtime_cpus(app.loop.cpu, app.loop.sim_plant_cpu)
                if choice is not None and not choice.separate_process:  # the plant is a thread: a helper
                    plant_cpu = app.loop.sim_plant_cpu
                    note = None if loop_cpu == app.loop.cpu else f"loop on CPU {loop_cpu}, the plant thread beside it"
                if (loop_cpu, plant_cpu) != (app.loop.cpu, app.loop.sim_plant_cpu):
                    app = app.with_tables(loop=app.loop.updated(cpu=loop_cpu, sim_plant_cpu=plant_cpu))
                if note is not None:
                    notes.append(note)
                explicit = "rpdo_timeout_ms" in app.file.can.model_fields_set
                timeout_ms, note = sim_realtime_rpdo_timeout(
                    app.can.rpdo_timeout_ms, app.loop.stale_budget_cycles / app.rate_hz, interface, explicit
                )
                if note is not None:
                    app = dataclasses.replace(app, can=dataclasses.replace(app.can, rpdo_timeout_ms=timeout_ms))
                    notes.append(note)
        if o.rrd is not None:
            from amber_hil.telemetry.segments import check_folder

            check_folder(o.rrd)
        elif o.record:  # the default folder, relative to the current directory
            RUNS_DIR.mkdir(exist_ok=True)
            check_output_path("--rrd", RUNS_DIR / "x.rrd")
            removed = prune_runs(RUNS_DIR, o.keep_runs - 1)  # with this run, keep_runs remain
            if removed:
                _say(
                    f"{RUNS_DIR}/: removed the {len(removed)} oldest run(s) to keep the last {o.keep_runs} "
                    f"(--keep-runs): {', '.join(p.name for p in removed)}"
                )
            self.options = dataclasses.replace(o, rrd=default_rrd(o))
        # A sim run's buses are its own (several runs share a host); `run` uses the real channel names.
        namespace = sim_namespace(interface or "", names, os.getpid()) if o.plant else ""
        return app, choice, bus_text, namespace, notes

    # ------------------------------------------------------------------------------ running
    def _wait_loop(self, thread: threading.Thread, loop) -> None:
        """Main thread while the loop runs: the progress line (signals: see `_signals`)."""
        o = self.options
        progress = Progress(live=o.progress, stream=sys.stderr)  # sys.stderr now: a caller may have redirected it
        wall0 = time.perf_counter()
        try:
            while thread.is_alive():
                thread.join(0.2)
                progress.update(
                    RunProgress(
                        loop.steps_completed,
                        o.steps_requested,
                        loop.clock.time_s,
                        None if o.walking else o.static_duration_s,
                        time.perf_counter() - wall0,
                        loop.modes.mode.value,
                    )
                )
        finally:
            progress.close()

    def _signals(self, loop):
        """SIGINT/SIGTERM become a stop request for the whole run (start-up included); returns a restorer."""

        def note(signum: int) -> None:
            loop.stop_reason = signal.Signals(signum).name

        on_signal = stop_handler(self.stop_request, note)  # takes no lock (loop.signals)
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

        def restore() -> None:
            for s, h in previous.items():
                signal.signal(s, h)

        return restore


def run_session(options: RunOptions) -> int:
    return Session(options).run()
