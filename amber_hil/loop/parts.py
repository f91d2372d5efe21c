"""Build the controller side of a run from its options and config: buses, actuator bus, controller,
estimator, setpoint path, clock, telemetry and ops, and the `HilLoop` that ties them together.

`Parts.close()` releases everything it opened (buses, candump writer, telemetry, ops), whatever
happened in the run.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import can

from amber_hil.config import AppConfig
from amber_hil.loop.clock import ClockSettings, LoopClock
from amber_hil.loop.hil_loop import HilLoop
from amber_hil.loop.options import RunOptions
from amber_hil.loop.settings import lifecycle_limits, rt_settings
from amber_hil.loop.summary import RunSummary
from amber_hil.telemetry.quiet import AlwaysOpen, QuietWindow, TelemetryGate


class BusOpenError(ValueError):
    """The configured CAN channels cannot be opened; the message says which and what to do."""


@dataclass
class Parts:
    loop: HilLoop
    bus: Any
    buses: dict
    candump: Any = None
    telemetry: Any = None
    ops: Any = None
    rrd: str | None = None
    closers: list = field(default_factory=list)

    def close(self) -> dict[str, Any]:
        """Release everything; returns what telemetry reports about itself (rows, drops, errors)."""
        from amber_hil.drivers.bus import close_buses

        report: dict[str, Any] = {}
        try:
            if self.telemetry is not None:
                stats = self.telemetry.close()
                report = {
                    "rows_recorded": stats.rows_recorded,
                    "rows_logged": stats.rows_logged,
                    "rows_dropped": stats.rows_dropped,
                    "blocks": stats.blocks,
                    "block_log_ms_p50": stats.block_log_ms(50),
                    "block_log_ms_p99": stats.block_log_ms(99),
                    "error": stats.error,
                }
        finally:
            if self.ops is not None:
                self.ops.close()
            if self.candump is not None:
                self.candump.close()
                report["candump_frames"] = self.candump.frames
            close_buses(self.buses)
        return report


def build_parts(
    options: RunOptions,
    app: AppConfig,
    summary: RunSummary,
    namespace: str,
    interface: str | None,
    stop_request: threading.Event,
) -> Parts:
    from amber_hil.controller.setpoints import SetpointConverter, drive_gains
    from amber_hil.controller.smoothing import SetpointSmoother
    from amber_hil.drivers.actuator_bus import ActuatorBus
    from amber_hil.drivers.bus import open_buses
    from amber_hil.loop.behaviour import Behaviour, HoldBehaviour, LimpBehaviour, WalkBehaviour
    from amber_hil.loop.joint_moves import Moves
    from amber_hil.robot.model_terms import ModelTermsPass

    robot = app.robot
    model_pass = ModelTermsPass(robot)  # the loop's estimators' and the controller's: once a tick
    smoother = SetpointSmoother(app.smoothing, app.period_s)
    moves = Moves(app.moves, robot)
    behaviour: Behaviour
    if options.walking:
        from amber_hil.controller import make_controller

        behaviour = WalkBehaviour(
            options.controller,
            robot,
            make_controller(options.controller, robot, app.controller_config(), model_pass),
            SetpointConverter(robot, drive_gains(robot, app.file.drives), app.period_s, app.setpoints),
            smoother,
            app.loop,
            summary,
            steps=options.steps_requested,
            duration_s=options.duration_s,
            moves=moves,
        )
    elif options.controller == "limp":
        behaviour = LimpBehaviour(robot.initial_pose_rad, smoother, options.static_duration_s)
    else:
        behaviour = HoldBehaviour(robot.initial_pose_rad, smoother, options.static_duration_s, moves)
    clock = LoopClock(
        ClockSettings(
            mode=options.mode,
            rate_hz=app.rate_hz,
            feedback_fraction=app.loop.feedback_fraction,
            lockstep_timeout_s=app.loop.lockstep_timeout_s,
        )
    )
    try:
        # a sim's own plant reads several frames per datagram on udp_multicast (drivers.transports)
        buses = open_buses(app.can, interface, namespace, batches=options.plant)
    except (OSError, ImportError, can.CanError) as exc:
        kinds = interface or ", ".join(sorted({c.interface for c in app.can.channels}))
        raise BusOpenError(
            f"cannot open the CAN channels {', '.join(c.name for c in app.can.channels)} ({kinds}): {exc}; "
            "on the robot bring the links up first (deploy/can-setup.sh); without kernel CAN use "
            "`amber-hil sim --bus udp_multicast` or `--bus virtual`"
        ) from None
    candump = telemetry = ops = None
    rrd = None
    # Realtime: telemetry holds the GIL only between the tick's setpoints and the next SYNC.
    quiet = QuietWindow() if options.mode == "realtime" else None
    try:
        if options.rrd is not None or options.spawn or options.connect:
            telemetry, rrd = _telemetry(options, app, AlwaysOpen() if quiet is None else quiet)
        if options.ops_endpoint is not None:
            from amber_hil.ops.security import ops_security_for
            from amber_hil.ops.server import OpsServer

            security = ops_security_for(options.ops_endpoint, app.file.ops)
            ops = OpsServer(robot.name, options.ops_endpoint, security=security).start()
        io_buses = buses
        if options.candump is not None:
            from amber_hil.loop.candump import CandumpWriter

            max_mb = options.candump_max_mb
            candump = CandumpWriter(options.candump, max_bytes=0 if max_mb is None else int(max_mb * 1e6))
            io_buses = candump.wrap(buses)
        # The served frame is the lockstep plant's (docs/plant.md, "Clock modes"), never a robot's.
        bus = ActuatorBus(
            app.can,
            io_buses,
            served_frames=options.plant and options.mode == "lockstep",
            spin_wait=_spins(options, app, interface),
        )
        from amber_hil.drivers.drive_lifecycle import DriveLifecycle
        from amber_hil.drivers.drive_objects import drive_parameters
        from amber_hil.loop.observer import Observer

        limits = lifecycle_limits(app.loop)
        drives = DriveLifecycle(
            bus, robot.joint_names, limits, clock, summary, drive_parameters(app.can, robot.limits.torque_nm)
        )
        loop = HilLoop(
            robot,
            app.loop,
            clock,
            drives,
            summary,
            behaviour,
            Observer(telemetry, ops, app.period_s, _bus_load(app), quiet if telemetry is not None else None),
            stop_request,
            wait_for_start=ops is not None and not options.plant,
            rt=rt_settings(app.loop),
            model_pass=model_pass,
        )
    except BaseException:
        Parts(loop=None, bus=None, buses=buses, candump=candump, telemetry=telemetry, ops=ops).close()
        raise
    return Parts(loop=loop, bus=bus, buses=buses, candump=candump, telemetry=telemetry, ops=ops, rrd=rrd)


def _spins(options: RunOptions, app: AppConfig, interface: str | None) -> bool:
    """Whether the realtime loop busy-polls for its feedback: only on a CPU of its own, and never with
    the plant as a thread of this process (it needs the GIL and maybe the CPU the loop would spin on)."""
    loop = app.loop
    if options.mode != "realtime" or not loop.feedback_spin or loop.cpu < 0:
        return False
    if not options.plant:
        return True  # the robot: the frames come from the drives
    kind = interface or app.can.channels[0].interface
    return kind != "virtual" and 0 <= loop.sim_plant_cpu != loop.cpu


def _bus_load(app: AppConfig):
    import numpy as np

    from amber_hil.drivers.budget import layout_load

    return np.array([load.load_pct for load in layout_load(app.can)], dtype=float)


def _telemetry(options: RunOptions, app: AppConfig, gate: TelemetryGate):
    """A started TelemetryRecorder on the run's sinks (.rrd file, spawned or remote viewer)."""
    import numpy as np

    from amber_hil.loop.hil_loop import MODE_NAMES
    from amber_hil.telemetry.recorder import TelemetryConfig, TelemetryRecorder, TelemetrySinks

    step = options.disturbances.ground_step
    ground = None
    if step is not None:
        ground = np.array([[-1.0, 0.0], [step.x_m, 0.0], [step.x_m, step.height_m], [50.0, step.height_m]])
    recorder = TelemetryRecorder(
        app.robot,
        TelemetrySinks(rrd=options.rrd, spawn=options.spawn, connect=options.connect),
        TelemetryConfig(horizon=app.file.mpc.n),
        channel_names=[c.name for c in app.can.channels],
        mode_names=MODE_NAMES,
        ground=ground,
        period_s=app.period_s,
        recording_name=f"amber-hil {'sim' if options.plant else 'run'} {options.controller}",
        gate=gate,
    )
    recorder.start()
    return recorder, None if options.rrd is None else str(options.rrd)
