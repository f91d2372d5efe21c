"""Start and stop the simulated plant for `amber-hil sim`: a subprocess on shared buses, a thread on virtual.

Both are built from one `amber-hil plant` argument list (sim_plant's own CLI decides what each
disturbance flag means), so the thread and the process are the same plant. The subprocess is ready
when it prints its "amber-hil plant:" line (its buses are open, it waits for the first SYNC in
lockstep); it is stopped with SIGTERM and its JSON summary (fall, events, CAN counters) is read back
from a pipe (`--summary /dev/fd/N`), not a file: a plant whose sim was killed (SIGKILL; the plant then
gets SIGTERM from PR_SET_PDEATHSIG) leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from collections import deque
from pathlib import Path
from typing import Any

from amber_hil.loop.options import RunOptions
from amber_hil.schema.loop import LoopSettings

READY_PREFIX = "amber-hil plant:"
START_TIMEOUT_S = 120.0  # importing pinocchio on a loaded 2-core machine can take a while


class PlantStartError(RuntimeError):
    """The plant did not come up; the message carries its last lines of output."""


def plant_argv(
    options: RunOptions,
    interface: str,
    namespace: str,
    rate_hz: float,
    summary_path: Path | None = None,
    trace_path: Path | None = None,
) -> list[str]:
    d = options.disturbances
    argv = [
        "--bus",
        interface,
        "--namespace",
        namespace,
        "--mode",
        options.mode,
        "--rate",
        repr(float(rate_hz)),
        "--seed",
        str(options.seed),
    ]
    if summary_path is not None:
        argv += ["--summary", str(summary_path)]
    if trace_path is not None:
        argv += ["--trace", str(trace_path)]
    if options.config is not None:
        argv += ["--config", str(options.config)]
    if options.plant_file is not None:
        argv += ["--plant", str(options.plant_file)]
    if options.start is not None:
        argv += ["--start", options.start]
    if d.push is not None:
        argv += ["--push", f"{d.push.time_s!r},{d.push.impulse_ns!r}"]
    if d.mass_scale != 1.0:
        argv += ["--mass-scale", repr(d.mass_scale)]
    if d.frame_loss:
        argv += ["--frame-loss", repr(d.frame_loss)]
    if d.sensor_noise:
        argv += ["--sensor-noise", repr(d.sensor_noise)]
    if d.ground_step is not None:
        argv += ["--ground-step", f"{d.ground_step.x_m!r},{d.ground_step.height_m!r}"]
    if d.friction is not None:
        argv += ["--friction", repr(d.friction)]
    if d.joint_friction is not None:
        argv += ["--joint-friction", f"{d.joint_friction.viscous_nms_per_rad!r},{d.joint_friction.coulomb_nm!r}"]
    if d.delay_cycles:
        argv += ["--delay", str(d.delay_cycles)]
    if d.inertia_scale != 1.0:
        argv += ["--inertia-scale", repr(d.inertia_scale)]
    if d.imu_bias_rad:
        argv += ["--imu-bias", repr(d.imu_bias_rad)]
    return argv


class PlantThread:
    """The plant in this process (virtual bus): `sim_plant.process.PlantProcess` as a thread."""

    def __init__(self, argv: list[str]) -> None:
        from amber_hil.cli import build_parser
        from amber_hil.cli.plant import build
        from amber_hil.sim_plant.process import PlantProcess, open_buses

        args = build_parser().parse_args(["plant", *argv])
        built = build(args)
        self._buses = open_buses(built["spec"], built["can"])
        self.process = PlantProcess(
            built["robot"],
            built["can"],
            self._buses,
            mode=args.mode,
            plant=built["plant"],
            drive_config=built["drives"],
            seed=args.seed,
            rate_hz=args.rate,
            trace_path=args.trace,
        )
        self.description = "plant thread (in-process virtual bus)"

    def start(self) -> None:
        self.process.start()

    def stop(self) -> dict[str, Any]:
        summary = self.process.stop()
        for bus in self._buses.values():
            bus.shutdown()
        return summary


class PlantSubprocess:
    """`amber-hil plant ...` as its own process: the controller and the plant share only CAN."""

    def __init__(self, argv: list[str], start_timeout_s: float = START_TIMEOUT_S) -> None:
        self.argv = argv
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None
        self._lines: deque[str] = deque(maxlen=40)
        self._ready = threading.Event()
        self._reader: threading.Thread | None = None
        self._summary_reader: threading.Thread | None = None
        self._summary_text: list[str] = []
        self._ready_line: str | None = None
        self.description = "plant process"

    def start(self) -> None:
        read_end, write_end = os.pipe()
        cmd = [
            sys.executable,
            "-c",
            "import sys; from amber_hil.cli import main; sys.exit(main(sys.argv[1:]))",
            "plant",
            *self.argv,
            "--summary",
            f"/dev/fd/{write_end}",
        ]
        # One BLAS thread: the plant's matrices are small, and a worker thread is one more thread to
        # keep off the loop's CPU (cli.plant pins whatever threads there are to the plant's CPU).
        env = dict(os.environ, RERUN_ANALYTICS="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        try:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
                start_new_session=True,
                pass_fds=(write_end,),
            )
        finally:
            os.close(write_end)  # the plant holds the only write end: EOF when it exits
        summary_pipe = os.fdopen(read_end, "r")
        self._summary_reader = threading.Thread(
            target=self._read_summary, args=(summary_pipe,), name="plant-summary", daemon=True
        )
        self._summary_reader.start()
        self._reader = threading.Thread(target=self._read, name="plant-stderr", daemon=True)
        self._reader.start()
        if not self._ready.wait(self.start_timeout_s) or self.proc.poll() is not None or self._ready_line is None:
            came_up = self._ready.is_set()
            self.stop()
            why = "" if came_up else f", not ready within {self.start_timeout_s:g} s ([loop] sim_plant_start_timeout_s)"
            raise PlantStartError(
                f"the plant process did not start (exit {self.proc.returncode}{why}); its output:\n"
                + "\n".join(self._lines)
            )
        self.description = f"plant process pid {self.proc.pid}: {self._ready_line}"

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            line = line.rstrip("\n")
            self._lines.append(line)
            if line.startswith(READY_PREFIX) and not self._ready.is_set():
                self._ready_line = line[len(READY_PREFIX) :].strip()
                self._ready.set()
        self._ready.set()  # EOF: the process ended; start() looks at poll()

    def _read_summary(self, pipe) -> None:
        with pipe:  # read while the plant runs: a summary larger than the pipe buffer never blocks it
            self._summary_text.append(pipe.read())

    def stop(self) -> dict[str, Any]:
        proc = self.proc
        if proc is None:
            return {}
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        for reader in (self._reader, self._summary_reader):
            if reader is not None:
                reader.join(2.0)
        try:
            summary = json.loads("".join(self._summary_text))
        except ValueError:
            summary = {"error": f"no plant summary (exit {proc.returncode})", "output": list(self._lines)}
        summary["exit_status"] = proc.returncode
        return summary


def make_plant(
    options: RunOptions,
    interface: str,
    namespace: str,
    rate_hz: float,
    trace_path: Path | None = None,
    loop: LoopSettings | None = None,
):
    """A plant for this run: a thread on the virtual bus, a subprocess otherwise. `trace_path`: where
    the plant writes its truth per cycle (sim_plant.trace) when it stops. A realtime subprocess gets
    `loop`'s sim_plant_fifo_priority and sim_plant_cpu: its physics step must not queue behind the
    loop's tick or another process (the thread shares the loop's process and is left alone)."""
    argv = plant_argv(options, interface, namespace, rate_hz, trace_path=trace_path)
    if interface == "virtual":  # the thread's summary comes back as a value: no file is written
        return PlantThread(argv)
    if options.mode == "realtime" and loop is not None:
        if loop.sim_plant_fifo_priority:
            argv += ["--fifo-priority", str(loop.sim_plant_fifo_priority)]
        if loop.sim_plant_cpu >= 0:
            argv += ["--cpu", str(loop.sim_plant_cpu)]
    return PlantSubprocess(argv, loop.sim_plant_start_timeout_s if loop is not None else START_TIMEOUT_S)
