"""Build the controller side of a run from its options and config: buses, actuator bus, controller,
estimator, setpoint path, clock, telemetry and ops, and the `HilLoop` that ties them together.

`Parts.close()` releases everything it opened (buses, candump writer, telemetry, ops), whatever
happened in the run.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

from amber_hil.config import AppConfig
from amber_hil.loop.clock import ClockSettings, LoopClock
from amber_hil.loop.hil_loop import HilLoop
from amber_hil.loop.options import RunOptions
from amber_hil.loop.summary import RunSummary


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

    def close(self) -> None:
        from drivers.bus import close_buses

        for close in self.closers:
            close()
        if self.candump is not None:
            self.candump.close()
        close_buses(self.buses)


def build_parts(
    options: RunOptions,
    app: AppConfig,
    summary: RunSummary,
    namespace: str,
    interface: str | None,
    stop_request: threading.Event,
) -> Parts:
    from amber_hil.estimator import StateEstimator
    from controller.setpoints import SetpointConverter
    from controller.smoothing import SetpointSmoother
    from drivers.actuator_bus import ActuatorBus
    from drivers.bus import open_buses

    robot = app.robot
    controller = None
    converter = None
    if options.walking:
        from controller import make_controller

        controller = make_controller(options.controller, robot, app.controller_config())
        converter = SetpointConverter(robot, app.setpoints)
    smoother = SetpointSmoother(app.smoothing, app.period_s)
    clock = LoopClock(ClockSettings(
        mode=options.mode, rate_hz=app.rate_hz, feedback_fraction=app.loop.feedback_fraction,
        lockstep_timeout_s=app.loop.lockstep_timeout_s,
    ))
    buses = open_buses(app.can, interface, namespace)
    candump = None
    try:
        io_buses = buses
        if options.candump is not None:
            from amber_hil.loop.candump import CandumpWriter

            candump = CandumpWriter(options.candump)
            io_buses = candump.wrap(buses)
        bus = ActuatorBus(app.can, io_buses)
        loop = HilLoop(
            robot=robot, settings=app.loop, clock=clock, bus=bus, controller_name=options.controller,
            controller=controller, estimator=StateEstimator(robot), converter=converter, smoother=smoother,
            summary=summary, steps=options.steps_requested,
            duration_s=options.duration_s if options.walking else options.static_duration_s,
            stop_request=stop_request, rt=app.loop.rt_settings(),
        )
    except BaseException:
        if candump is not None:
            candump.close()
        from drivers.bus import close_buses

        close_buses(buses)
        raise
    return Parts(loop=loop, bus=bus, buses=buses, candump=candump)
