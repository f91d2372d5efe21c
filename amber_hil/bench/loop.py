"""The loop's own tick, without a plant or a bus: `HilLoop` holding the squat on an in-memory bus
whose six drives and IMU answer every SYNC at once (enabled, standing still).

What is timed is the loop's part of a tick, from the feedback being in to the setpoints being sent:
drive checks, state estimate, contact estimate, fall and limit checks, the behaviour's command
(hold: the squat through Ruckig), the operator poll. Wall time (`tick_us_*`) and the loop thread's
CPU time (`tick_cpu_us_*`, less sensitive to other processes on a shared machine). The controller's
QP is `amber-hil bench controller`; the bus and the plant are `drivers` and `plant`.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

from amber_hil.bench import main, percentiles_us

NAME = "loop"
DESCRIPTION = "the loop's tick without plant or bus: checks, estimate, contact, falls, hold command (wall and CPU)"


class _SetupReport:
    def as_dict(self) -> dict:
        return {"drives": [], "sdo_transfers": 0, "wall_s": 0.0}

    def line(self) -> str:
        return "in-memory drives: no SDO set-up"


class _InstantBus:
    """The ActuatorBus calls the loop makes, answered from memory; times each tick's loop part."""

    def __init__(self, app, robot) -> None:
        from amber_hil.drivers.cia402 import State
        from amber_hil.drivers.feedback import JointFeedback

        self._enabled = int(State.OPERATION_ENABLED)
        self._quick_stop = int(State.QUICK_STOP_ACTIVE)
        self.cfg = app.can
        self.channel_names = tuple(c.name for c in app.can.channels)
        self.feedback = fb = JointFeedback(robot.n_joints)
        fb.position[:] = robot.initial_pose_rad
        fb.fresh[:] = True
        fb.imu_fresh = True
        fb.state[:] = self._enabled
        self.all_enabled = True
        self.intrusion: str | None = None  # no stranger on an in-memory bus
        self.emcy_log: list[dict] = []
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self._t: tuple[float, float] | None = None

    def configure_drives(self, parameters) -> _SetupReport:
        return _SetupReport()

    def enable(self) -> None:
        pass

    def disable(self) -> None:
        pass

    def nmt(self, command: int, node_id: int = 0) -> None:
        pass

    def quick_stop(self) -> None:
        self.feedback.state[:] = self._quick_stop

    def send_sync(self) -> None:
        pass

    def collect(self, deadline: float):
        self._t = (time.perf_counter(), time.thread_time())
        return self.feedback

    def send_setpoints(self, position, velocity, torque_offset) -> None:
        if self._t is not None and self.feedback.state[0] == self._enabled:
            self.wall.append(time.perf_counter() - self._t[0])
            self.cpu.append(time.thread_time() - self._t[1])
        self._t = None


def run(args: argparse.Namespace) -> dict[str, float]:
    from amber_hil.config import load_app_config
    from amber_hil.controller.smoothing import SetpointSmoother
    from amber_hil.drivers.drive_lifecycle import DriveLifecycle
    from amber_hil.loop.behaviour import HoldBehaviour
    from amber_hil.loop.clock import ClockSettings, LoopClock
    from amber_hil.loop.hil_loop import HilLoop
    from amber_hil.loop.observer import Observer
    from amber_hil.loop.settings import lifecycle_limits
    from amber_hil.loop.summary import RunSummary

    app = load_app_config(None)
    robot = app.robot
    ticks = 500 if args.quick else args.loop_ticks
    bus = _InstantBus(app, robot)
    summary = RunSummary("hold", "in-memory", "lockstep", app.rate_hz, 0, float(robot.limits.torque_nm.max()))
    clock = LoopClock(ClockSettings(mode="lockstep", rate_hz=app.rate_hz))
    smoother = SetpointSmoother(app.smoothing, app.period_s)
    loop = HilLoop(
        robot,
        app.loop,
        clock,
        DriveLifecycle(bus, robot.joint_names, lifecycle_limits(app.loop), clock, summary),
        summary,
        HoldBehaviour(robot.initial_pose_rad, smoother, ticks * app.period_s),
        Observer(None, None, app.period_s, np.zeros(len(bus.channel_names))),
        threading.Event(),
    )
    loop.run()
    if not summary.ok:
        raise RuntimeError(f"bench loop: the hold run did not complete: {summary.verdict.reason}")
    skip = min(10, len(bus.wall) // 10)  # the first ticks warm caches up
    out = {"ticks_count": len(bus.wall) - skip}
    out.update(percentiles_us(bus.wall[skip:], "tick"))
    out.update(percentiles_us(bus.cpu[skip:], "tick_cpu"))
    return out


def add_arguments(parser) -> None:
    parser.add_argument("--loop-ticks", type=int, default=5000, help="hold ticks to time (default 5000)")


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
