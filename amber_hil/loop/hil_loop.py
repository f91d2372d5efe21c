"""The HIL loop (docs/design.md §6): one thread owns the period.

Each tick:  SYNC → collect feedback by the deadline → drive checks (EMCY, fault, stale budget) →
state estimate (encoders + IMU pitch + stance-foot kinematics: never simulator truth) → fall and
limit checks → by mode: enable / hold the squat / controller → setpoints → Ruckig → RPDOs →
snapshot to telemetry (never blocks) → wait for the next deadline.

The run ends in STOPPING (completed, duration, signal, operator stop) or FAULT (drive fault/EMCY,
stale feedback, QP fault, limit breach, fall, e-stop, an exception in the tick). Either way the
`finally` of `run()` quick-stops every drive and keeps cycling the bus until each drive reports it
(or a bounded number of cycles passed), so the last torque command never stays on the bus.

Before NMT start, the drives' SDO set-up (`drivers.drive_setup`, docs/drives.md): a drive that does not
hold what the robot file says refuses the start, and nothing is ever enabled.

`hold` keeps the squat (setpoints = the initial pose); `limp` starts the nodes (NMT, so they report)
but never enables the drives. Walking controllers stand `stand_s` in the squat, walk the gait, then
stand `settle_s` in the final double support.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
import traceback
from typing import Any

import numpy as np

from amber_hil.controller.types import ControlResult, RobotState, Setpoints
from amber_hil.drivers.cia402 import NmtCommand, State
from amber_hil.loop import cycle_profile
from amber_hil.loop.clock import LoopClock
from amber_hil.loop.contact import ContactEstimator
from amber_hil.loop.fall import FallDetector
from amber_hil.loop.modes import Mode, ModeMachine
from amber_hil.loop.rt import RtSettings, apply_realtime, release_realtime
from amber_hil.loop.safety import SafetyMonitor
from amber_hil.loop.settings import LoopSettings
from amber_hil.loop.summary import RunSummary
from amber_hil.robot.description import N_BASE, RobotDescription

log = logging.getLogger("amber_hil.loop")

# After the safe stop is requested: how long to keep asking every drive to report quick stop /
# disabled before NMT stop: SAFE_STOP_S of loop time and at least SAFE_STOP_CYCLES cycles, at most
# SAFE_STOP_WALL_S of wall time (a lockstep plant that no longer answers costs a timeout per cycle).
SAFE_STOP_CYCLES = 200
SAFE_STOP_S = 0.5
SAFE_STOP_WALL_S = 3.0
_STOPPED = (
    int(State.QUICK_STOP_ACTIVE),
    int(State.SWITCH_ON_DISABLED),
    int(State.FAULT),
    int(State.FAULT_REACTION_ACTIVE),
    int(State.READY_TO_SWITCH_ON),
    int(State.SWITCHED_ON),
)


MODE_CODES = {m: i for i, m in enumerate(Mode)}
MODE_NAMES = {i: m.value for m, i in MODE_CODES.items()}
# qp_status codes of the telemetry snapshot and the ops state.
QP_NONE, QP_SOLVED, QP_RELAXED, QP_FALLBACK, QP_FAULT = -1, 0, 1, 2, 3
OPS_STATE_STRIDE_HZ = 100.0  # the ops state is filled at ~100 Hz (the publisher sends the latest)


class HilLoop:
    """Runs one session from INIT to DISABLED or FAULT on an `ActuatorBus`-like bus."""

    def __init__(
        self,
        *,
        robot: RobotDescription,
        settings: LoopSettings,
        clock: LoopClock,
        bus: Any,  # drivers.actuator_bus.ActuatorBus
        controller_name: str,
        controller: Any,  # make_controller(...) result, or None for hold / limp
        estimator: Any,  # amber_hil.estimator.StateEstimator
        converter: Any,  # controller.setpoints.SetpointConverter (walking only)
        smoother: Any,  # controller.smoothing.SetpointSmoother
        summary: RunSummary,
        steps: int,
        duration_s: float | None,
        stop_request: threading.Event | None = None,
        telemetry: Any = None,  # amber_hil.telemetry.recorder.TelemetryRecorder (started)
        ops: Any = None,  # amber_hil.ops.server.OpsServer (started)
        wait_for_start: bool = False,  # STANDING waits for the operator's "start" before walking
        bus_load_pct: np.ndarray | None = None,
        rt: RtSettings | None = None,
        drive_parameters: tuple = (),  # drivers.drive_objects.DriveParameters: the SDO set-up before NMT start
    ) -> None:
        self.robot = robot
        self.settings = settings
        self.clock = clock
        self.bus = bus
        self.controller_name = controller_name
        self.controller = controller
        self.walking = controller is not None
        self.limp = controller_name == "limp"
        self.estimator = estimator
        self.converter = converter
        self.smoother = smoother
        self.summary = summary
        self.steps = steps
        self.duration_s = duration_s
        self.stop_request = stop_request or threading.Event()
        self.stop_reason = "signal"
        self.telemetry = telemetry
        self.ops = ops
        self.rt = rt
        self.drive_parameters = drive_parameters
        self._nmt_started = False
        self.modes = ModeMachine()
        self.safety = SafetyMonitor(robot, settings)
        self.contacts = ContactEstimator(robot, period_s=clock.period_s)
        self.falls = FallDetector(robot, settings, clock.period_s)
        n = robot.n_joints
        self.state = RobotState()
        self.result = ControlResult() if self.walking else None
        self.setpoints = Setpoints()
        self.hold_pose = robot.initial_pose_rad.copy()
        self.setpoints.position[:] = self.hold_pose
        self.phase = None
        self.steps_completed = 0  # min(seen, planned): what the progress line and ops show
        self.steps_seen = 0
        self.steps_planned = 0
        self.touchdowns = 0  # swing-foot landings seen by the contact estimate
        self._last_swing: str | None = None
        self.mode_since = 0.0
        self.walk_t0 = 0.0
        self._emcy_seen = np.zeros(n, dtype=np.int64)
        self._imu_emcy_seen = 0
        self._changed = np.zeros(n, dtype=bool)
        self._zeros = np.zeros(n)
        self._imu_stale = 0
        self._seen_feedback = False
        self.wait_for_start = wait_for_start
        self.start_requested = not wait_for_start
        self.tick = 0
        self._overrun = False
        self._cycle_us = 0.0
        self.snap = telemetry.new_snapshot() if telemetry is not None else None
        self.profile: cycle_profile.CycleProfile | None = None  # attach one to time the parts of each cycle
        self._bus_load = np.zeros(len(bus.channel_names)) if bus_load_pct is None else np.asarray(bus_load_pct, float)
        if ops is not None:
            from amber_hil.ops.state import new_state

            self.ops_state = new_state()
            self._ops_stride = max(1, int(round(1.0 / (clock.period_s * OPS_STATE_STRIDE_HZ))))
        self.gait_sets: list[dict[str, Any]] = []  # every operator `set`: applied / held / refused
        self.estop_taken = False
        self.stopped_by: str | None = None
        self.error: BaseException | None = None
        self._fault_source = ""

    # ------------------------------------------------------------------------------ the run
    def run(self, prepared: threading.Event | None = None, go: threading.Event | None = None) -> RunSummary:
        """Blocking; call from the thread that should own the period.

        Real-time set-up (mlockall can take a while) happens first; then `prepared` is set and the
        loop waits for `go`, so a realtime plant is started only once the loop is ready to serve it.
        """
        s = self.summary
        if self.clock.realtime and self.rt is not None:
            report = apply_realtime(self.rt)
            s.realtime_note = report.line()
        else:
            s.realtime_note = "lockstep: no real-time set-up (the plant waits for SYNC)"
        log.info("%s", s.realtime_note)
        self.estimator.reset(self.robot.squat_configuration())
        if prepared is not None:
            prepared.set()
        if go is not None:
            go.wait()
        wall0 = time.perf_counter()
        try:
            configured = not self.stop_request.is_set() and self._configure_drives()
            self.clock.start()
            if self.stop_request.is_set() and not self.modes.terminal:  # a signal during start-up: never enable
                self._stop("signal", f"stop requested ({self.stop_reason}) before the loop started", 0.0)
            elif configured:
                # NMT start goes out before the first SYNC, so the first SYNC is already answered.
                self._start(0.0)
            while self.modes.mode not in (Mode.STOPPING, Mode.FAULT, Mode.DISABLED):
                self._tick()
        except BaseException as exc:  # noqa: BLE001 (any failure of the tick must end in a safe stop)
            self.error = exc
            self._fault("loop", f"exception in the tick: {exc!r}", "fault")
            s.extra["traceback"] = traceback.format_exc()
            log.error("exception in the loop; drives are being quick-stopped\n%s", s.extra["traceback"])
        finally:
            self._safe_stop()
            s.wall_time_s = time.perf_counter() - wall0
            if self.clock.realtime and self.rt is not None:
                release_realtime()
        s.sim_time_s = self.clock.time_s
        s.steps_completed = self.steps_completed
        s.steps_seen = self.steps_seen
        s.steps_planned = self.steps_planned
        s.stopped_by = self.stopped_by
        s.timing.overruns = self.clock.overruns
        s.timing.skipped_periods = self.clock.skipped_periods
        s.modes = [
            {"t": round(h.t, 6), "from": h.source.value, "to": h.target.value, "reason": h.reason}
            for h in self.modes.history
        ]
        for e in self.gait_sets:
            if e["status"] == "held":
                e["reason"] += "; not applied: the run ended before the robot stood before another walk"
        s.extra["gait_sets"] = self.gait_sets
        if self.controller is not None:
            s.extra.setdefault("gait", _gait_dict(self.controller.config.gait))
            c = self.controller.counters
            s.qp_solves = c.solves + c.relaxations
            s.qp_relaxed = c.relaxations
            s.qp_failures = c.failures
            s.qp_fallbacks = c.fallbacks
            s.extra["qp_counters"] = c.as_dict()
            s.extra["touchdowns_seen"] = self.touchdowns
        if self.converter is not None:
            s.extra["setpoint_clamps"] = dict(zip(self.robot.joint_names, self.converter.clamp_counts.tolist()))
        s.extra["emcy"] = list(self.bus.emcy_log)
        s.extra["drive_states_at_end"] = {
            j: State(int(v)).name for j, v in zip(self.robot.joint_names, self.bus.feedback.state)
        }
        return s

    # ------------------------------------------------------------------------------ one tick
    def _tick(self) -> None:
        clock, bus, s = self.clock, self.bus, self.summary
        prof = self.profile  # loop.cycle_profile marks (bench cycle); None in ordinary runs
        t = clock.time_s
        if prof is not None:
            prof.mark(cycle_profile.START)
        t_start = time.perf_counter()
        bus.send_sync()
        if prof is None:
            fb = bus.collect(clock.feedback_deadline())
        else:
            prof.mark(cycle_profile.SYNC)
            bus.await_feedback(clock.feedback_deadline())
            prof.mark(cycle_profile.FEEDBACK)
            fb = bus.close_cycle()
            prof.mark(cycle_profile.DECODED)
        t_fb = time.perf_counter()
        n_stale = fb.n - int(np.count_nonzero(fb.fresh)) + (0 if fb.imu_fresh else 1)
        self._check_drives(fb, t)
        if not self.modes.terminal and self.modes.mode is not Mode.STOPPING:
            self._estimate(fb, t)
        if prof is not None:
            prof.mark(cycle_profile.ESTIMATED)
        if self.modes.mode in (Mode.STANDING, Mode.WALKING, Mode.ENABLING):
            self._command(fb, t)
        if prof is not None:
            prof.mark(cycle_profile.COMMANDED)
        self._operator(t)
        if prof is not None:
            prof.mark(cycle_profile.OPERATOR)
        bus.send_setpoints(self.setpoints.position, self.setpoints.velocity, self.setpoints.torque_offset)
        cycle_us = (time.perf_counter() - t_start) * 1e6
        if prof is not None:
            prof.mark(cycle_profile.SENT)
        s.timing.record_tick(cycle_us, (t_fb - t_start) * 1e6, n_stale)
        self._cycle_us = cycle_us
        if self.snap is not None:
            self._record_telemetry(t, fb)
        if prof is not None:
            prof.mark(cycle_profile.TELEMETRY)
        if self.ops is not None and self.tick % self._ops_stride == 0:
            self._publish_ops(t)
        if prof is not None:
            prof.mark(cycle_profile.OPS)
            prof.end_cycle()
        self.tick += 1
        self._overrun = clock.wait_next()

    def _configure_drives(self) -> bool:
        """Drive lifecycle, before NMT start: the SDO set-up of every CiA 402 drive (drivers.drive_setup).
        A drive that does not hold what the robot file says refuses the start (FAULT, nothing enabled)."""
        from amber_hil.drivers.drive_setup import DriveSetupError

        try:
            report = self.bus.configure_drives(self.drive_parameters)
        except DriveSetupError as exc:
            self.summary.extra["drive_setup"] = {"refused": str(exc)}
            self._fault("drive set-up", f"start refused: {exc}", "refused", 0.0)
            return False
        self.summary.extra["drive_setup"] = report.as_dict()
        self._announce(0.0, report.line(), "INFO")
        log.info("%s", report.line())
        # The set-up's objects (object dictionaries, canopen's network) are garbage now: collect them
        # before the clock starts, not in a pause of the hard-period loop.
        gc.collect()
        return True

    def _start(self, t: float) -> None:
        self._nmt_started = True
        if self.limp:
            # The nodes must be operational to report (TPDOs), but the drives are never enabled.
            self.bus.nmt(NmtCommand.START)
            self.bus.disable()
            self._to(Mode.STANDING, "limp: NMT start, drives left disabled (no torque)", t)
        else:
            self.bus.enable()
            self._to(Mode.ENABLING, "NMT start; CiA 402 shutdown -> switch on -> enable, actual position as target", t)

    def _check_drives(self, fb: Any, t: float) -> None:
        names = self.robot.joint_names
        intrusion = self.bus.intrusion
        if intrusion is not None:
            self._fault("bus", intrusion, "fault", t)
            return
        if self._record_emcy(fb, t):
            return
        budget = self.settings.stale_budget_cycles
        stale = fb.stale_cycles
        if int(stale.max()) >= budget:
            i = int(np.argmax(stale))
            rejected = int(fb.rejected[i])
            self._fault(
                "feedback",
                f"no feedback from drive {names[i]} for {int(stale[i])} cycles (budget {budget})"
                + (f"; {rejected} implausible frame(s) from its node rejected since start" if rejected else ""),
                "fault",
                t,
            )
            return
        self._imu_stale = 0 if fb.imu_fresh else self._imu_stale + 1
        if self._imu_stale >= budget:
            self._fault("feedback", f"no IMU frame for {self._imu_stale} cycles (budget {budget})", "fault", t)
            return
        if fb.fresh.all():
            self._seen_feedback = True
        mode = self.modes.mode
        states = fb.state
        if mode is Mode.ENABLING:
            if (states == int(State.FAULT)).any():
                i = int(np.argmax(states == int(State.FAULT)))
                self._fault(
                    f"drive {names[i]}",
                    f"drive {names[i]} in FAULT while enabling (statusword 0x{int(fb.statusword[i]):04X})",
                    "fault",
                    t,
                )
            elif self.bus.all_enabled:
                self.smoother.reset(fb.position, np.zeros_like(fb.velocity))
                self._to(Mode.STANDING, "all drives in operation enabled", t)
            elif t - self.mode_since > self.settings.enable_timeout_s:
                late = [f"{n} {State(int(v)).name}" for n, v in zip(names, states) if v != int(State.OPERATION_ENABLED)]
                self._fault(
                    "drives", f"not enabled within {self.settings.enable_timeout_s} s: {', '.join(late)}", "fault", t
                )
        elif mode in (Mode.STANDING, Mode.WALKING) and not self.limp:
            off = states != int(State.OPERATION_ENABLED)
            if off.any():
                i = int(np.argmax(off))
                self._fault(
                    f"drive {names[i]}",
                    f"drive {names[i]} left operation enabled: now "
                    f"{State(int(states[i])).name} (statusword 0x{int(fb.statusword[i]):04X})",
                    "fault",
                    t,
                )

    def _record_emcy(self, fb: Any, t: float) -> bool:
        """Every drive (and the IMU) with a new EMCY since the last look becomes a fault entry; True if
        there was one."""
        changed = self._changed
        np.not_equal(fb.emcy_count, self._emcy_seen, out=changed)
        imu = fb.imu_emcy_count != self._imu_emcy_seen
        if imu:
            self._imu_emcy_seen = fb.imu_emcy_count
            self._fault("imu", f"EMCY 0x{fb.imu_emcy_code:04X} from the IMU node", "fault", t)
        if not changed.any():
            return imu
        names = self.robot.joint_names
        for i in np.flatnonzero(changed):
            self._fault(
                f"drive {names[i]}", f"EMCY 0x{int(fb.emcy_code[i]):04X} from the node of {names[i]}", "fault", t
            )
        self._emcy_seen[:] = fb.emcy_count
        return True

    def _estimate(self, fb: Any, t: float) -> None:
        if self.phase is not None:
            self.phase = self.controller.schedule.phase(t - self.walk_t0)
        # Base from the feet believed on the ground (last tick's contact estimate), then contact anew
        # from the drives' torques and the kinematics (loop.contact): no force sensor, no truth.
        c = self.contacts.contact
        self.estimator.update(
            t, fb.position, fb.velocity, fb.imu_pitch, fb.imu_rate, (bool(c[0]), bool(c[1])), self.state
        )
        if self._seen_feedback:
            qdd = self.result.acceleration if self.result is not None and self.phase is not None else None
            before_l, before_r = bool(c[0]), bool(c[1])
            self.contacts.update(self.state.q, self.state.v, fb.torque, qdd)
            self.state.contact[:] = self.contacts.contact
            ph = self.phase
            if ph is not None and ph.step_index > self.touchdowns and ph.step_index >= 1:
                # Touchdown of step k: the foot that swung in SS k comes back (rising edge of its contact).
                side = 0 if (ph.swing or self._last_swing) == "left" else 1
                if (not (before_l, before_r)[side]) and self.contacts.contact[side]:
                    self.touchdowns += 1
            if ph is not None and ph.swing is not None:
                self._last_swing = ph.swing
        if not self._seen_feedback:
            return  # nothing measured yet: the estimate is the reset pose
        why = self.falls.check(t, self.state, self.contacts.contact, self.estimator.sole_pitch)
        if why is not None:
            s = self.summary
            s.fell, s.fall_reason, s.fall_time_s = True, why, t
            self._fault("estimator", f"fall: {why}", "fall", t)
            return
        why = self.safety.joint_limits(self.state)
        if why is None and self.modes.mode is not Mode.ENABLING:
            why = self.safety.torque(fb.torque, "measured")
        if why is not None:
            self._fault("limits", why, "fault", t)
            return
        if self.modes.commanding:
            self.summary.record_torque(float(np.abs(fb.torque).max()))

    def _command(self, fb: Any, t: float) -> None:
        mode = self.modes.mode
        sp = self.setpoints
        if self.limp:
            if self._run_over(t):
                self._stop("completed", f"limp: {t:.3f} s done", t)
            return  # the bus sends the actual position to drives that are not enabled
        if mode is Mode.ENABLING:
            return
        elapsed = t - self.mode_since
        if mode is Mode.STANDING and self.phase is None:
            # Before the walk (or the whole run for `hold`): hold the squat.
            sp.position[:] = self.hold_pose
            sp.velocity[:] = 0.0
            sp.torque_offset[:] = 0.0
            self.smoother.filter(sp)
            if self.walking and any(e["status"] == "held" for e in self.gait_sets):
                self._apply_gait(t)  # the safe point; the walk may start from the next tick
            elif self.walking and elapsed >= self.settings.stand_s and self.start_requested:
                self.walk_t0 = t
                self.controller.reset(self.state, t)
                self.phase = self.controller.schedule.phase(0.0)
                self._to(Mode.WALKING, f"stood {self.settings.stand_s} s in the squat; walking {self.steps} steps", t)
                self._control(t)
            elif not self.walking and self._run_over(t):
                self._stop("completed", f"{self.controller_name}: {t:.3f} s done", t)
            return
        self._control(t)
        if self.modes.terminal:
            return
        ph = self.phase
        # A step counts when the gait has moved past its swing AND the swing foot was seen landing
        # (contact estimate), so a robot that stopped moving does not "complete" steps on the clock.
        done = ph.step_index if ph.domain == "DS" else ph.step_index - 1
        self.steps_planned = max(self.steps_planned, min(max(done, 0), self.steps))
        self.steps_seen = min(self.touchdowns, self.steps)
        self.steps_completed = max(self.steps_completed, min(self.steps_planned, self.steps_seen))
        if mode is Mode.WALKING and ph.finished:
            self._to(Mode.STANDING, f"gait finished: {self.steps_completed} steps, standing in double support", t)
        elif mode is Mode.STANDING and elapsed >= self.settings.settle_s:
            self._stop("completed", f"walked {self.steps_completed} steps and stood {self.settings.settle_s} s", t)
        elif self.duration_s is not None and t >= self.duration_s:
            self._stop("duration", f"--duration {self.duration_s} s reached after {self.steps_completed} steps", t)

    def _control(self, t: float) -> None:
        r, sp = self.result, self.setpoints
        prof = self.profile
        if prof is not None:
            prof.mark(cycle_profile.STEP_BEGIN)
        self.controller.step(self.state, r)
        if prof is not None:
            prof.mark(cycle_profile.STEP_END)
            prof.solve_time(r.solve_time_s)
        s = self.summary
        s.qp_time.record(r.solve_time_s * 1e6)
        if self.controller.faulted:
            self._fault(
                "qp",
                f"controller fault: QP status {r.status!r} after {self.controller.counters.fallbacks} fallbacks",
                "fault",
                t,
            )
            return
        why = self.safety.torque(r.torque, "commanded")
        if why is not None:
            self._fault("limits", why, "fault", t)
            return
        lo, hi = r.zmp_bounds
        if hi > lo:
            s.record_zmp_margin(min(r.zmp - lo, hi - r.zmp))
        self.converter.convert(self.state, r, sp)
        self.smoother.filter(sp)

    def _run_over(self, t: float) -> bool:
        return self.duration_s is not None and t >= self.duration_s

    def _operator(self, t: float) -> None:
        if self.stop_request.is_set() and not self.modes.terminal and self.modes.mode is not Mode.STOPPING:
            self._stop("signal", f"stop requested ({self.stop_reason})", t)
        if self.ops is None:
            return
        command = self.ops.poll_command()
        if command is None:
            return
        name = command.name
        if self.telemetry is not None:
            self.telemetry.event(t, f"operator command {name} {dict(command.params) or ''}".strip())
        if name == "set":
            self._gait_set(command, t)
            return
        if self.modes.terminal or self.modes.mode is Mode.STOPPING:
            return
        if name == "estop":
            self.estop_taken = True
            self._fault("ops", f"e-stop from the operator (command {command.id})", "estop", t)
        elif name == "stop":
            self._stop("operator", f"stop from the operator (command {command.id})", t)
        elif name == "start":
            self.start_requested = True

    # ------------------------------------------------------------------------------ gait sets
    def _gait_set(self, command: Any, t: float) -> None:
        """An operator `set` (validated by amber_hil.ops against GAIT_PARAMETERS): refused in FAULT /
        DISABLED and by hold / limp (no gait), otherwise held and applied at the next safe point:
        STANDING before the walk (`_apply_gait`), never during a walk or its final stand."""
        entry = {
            "id": command.id,
            "t_received": round(t, 6),
            "params": dict(command.params),
            "status": "held",
            "mode_received": self.modes.mode.value,
        }
        self.gait_sets.append(entry)
        if self.modes.terminal:
            self._gait_outcome(entry, "refused", t, f"the loop is in {self.modes.mode.value}: no walk will follow")
        elif not self.walking:
            self._gait_outcome(entry, "refused", t, f"the {self.controller_name} controller has no gait")
        elif self.modes.mode is Mode.STOPPING:
            self._gait_outcome(entry, "refused", t, "the run is stopping: no walk will follow")
        elif self.modes.mode is Mode.STANDING and self.phase is None:
            self._gait_outcome(entry, "held", t, "standing: applied at the next tick, before the walk starts")
        else:
            where = "STANDING after the walk" if self.modes.mode is Mode.STANDING else self.modes.mode.value
            self._gait_outcome(
                entry, "held", t, f"received in {where}: applied when the robot next stands before a walk"
            )

    def _gait_outcome(self, entry: dict, status: str, t: float, reason: str) -> None:
        entry["status"] = status
        entry["reason"] = reason
        level = "WARN" if status == "refused" else "INFO"
        self._announce(t, f"gait set {entry['id']} {entry['params']} {status}: {reason}", level)

    def _apply_gait(self, t: float) -> None:
        """Apply every held set, merged in arrival order (a later value wins), by building a new
        controller on the replaced [gait] (its schedule, swing profile and QPs are built from the
        config at construction). Runs on the loop thread in STANDING before the walk, where the tick
        only holds the squat; its time is measured and a tick it made overrun is counted by the clock."""
        from amber_hil.controller import make_controller

        held = [e for e in self.gait_sets if e["status"] == "held"]
        params: dict[str, Any] = {}
        for e in held:
            params.update(e["params"])
        t0 = time.perf_counter()
        try:
            config = self.controller.config.with_gait(**params)
            gait = config.gait
            controller = make_controller(self.controller_name, self.robot, config)
        except ValueError as exc:  # the schema's [gait] ranges or the controller's own checks
            for e in held:
                self._gait_outcome(e, "refused", t, f"the controller refused {params}: {exc}")
            return
        rebuild_ms = (time.perf_counter() - t0) * 1e3
        self.controller = controller
        self.steps = gait.n_steps
        self.summary.steps_requested = gait.n_steps
        overran = rebuild_ms * 1e-3 > self.clock.period_s
        for e in held:
            e["t_applied"] = round(t, 6)
            e["rebuild_ms"] = round(rebuild_ms, 3)
            e["rebuild_overran_period"] = overran
            self._gait_outcome(
                e,
                "applied",
                t,
                f"new {self.controller_name} controller with gait {params} "
                f"built in {rebuild_ms:.1f} ms"
                + (
                    f" (longer than the {self.clock.period_s * 1e3:g} ms period: "
                    + (
                        "the clock counts the overrun; the drives hold the squat meanwhile)"
                        if self.clock.realtime
                        else "lockstep: the plant waits for the next SYNC)"
                    )
                    if overran
                    else ""
                ),
            )
        self.summary.extra["gait"] = _gait_dict(gait)

    # ------------------------------------------------------------------------------ telemetry, ops
    def _record_telemetry(self, t: float, fb: Any) -> None:
        snap, r, sp = self.snap, self.result, self.setpoints
        snap.t[...] = t
        snap.tick[...] = self.tick
        snap.mode[...] = MODE_CODES[self.modes.mode]
        snap.q[:] = self.state.q
        snap.v[:] = self.state.v
        snap.q_desired[:] = sp.position
        snap.v_desired[:] = sp.velocity
        snap.torque_actual[:] = fb.torque
        snap.drive_state[:] = fb.state
        snap.cycle_s[...] = self._cycle_us * 1e-6
        snap.overrun[...] = self._overrun
        snap.bus_load[:] = self._bus_load
        if r is not None and self.phase is not None:
            snap.torque_desired[:] = r.torque
            # No force sensors: GRFs and the measured ZMP are estimated from the drives' torques
            # (loop.contact); the plant's true CoP is in its own summary.
            snap.grf[:] = self.contacts.force
            snap.zmp_measured[...] = self.contacts.zmp()
            snap.zmp_bounds[:] = r.zmp_bounds
            n = min(len(r.com_plan), len(snap.com_plan))
            snap.com_plan[:n] = r.com_plan[:n]
            snap.zmp_plan[:n] = r.zmp_plan[:n]
            snap.zmp_planned[...] = r.zmp_plan[0] if len(r.zmp_plan) else np.nan
            snap.clf_v[...] = r.clf_value
            snap.clf_delta[...] = r.clf_relaxation
            snap.qp_solve_s[...] = r.solve_time_s
            snap.qp_status[...] = self._qp_code(r)
        else:
            # hold / limp / before the walk: the drives' own PD law, nothing planned.
            snap.torque_desired[:] = fb.torque
            snap.qp_status[...] = QP_NONE
            snap.grf[:] = self.contacts.force
            snap.zmp_measured[...] = self.contacts.zmp()
            for name in ("zmp_planned", "zmp_bounds", "com_plan", "zmp_plan"):
                getattr(snap, name)[...] = np.nan
        self.telemetry.record(snap)

    @staticmethod
    def _qp_code(r: ControlResult) -> int:
        if r.fallback:
            return QP_FALLBACK
        if not r.solved:
            return QP_FAULT
        return QP_RELAXED if r.status.startswith("zmp-relaxed") else QP_SOLVED

    def _publish_ops(self, t: float) -> None:
        m, r = self.ops_state, self.result
        m["estop"] = self.estop_taken
        m["mode"] = MODE_CODES[self.modes.mode]
        m["tick"] = self.tick
        m["t"] = t
        m["steps_completed"] = self.steps_completed
        m["overruns"] = self.clock.overruns
        m["base"][:] = self.state.q[:N_BASE]
        m["base_velocity"][:] = self.state.v[:N_BASE]
        m["q"][:] = self.state.q[N_BASE:]
        m["cycle_us"] = self._cycle_us
        if r is not None and self.phase is not None:
            m["torque"][:] = r.torque
            lo, hi = r.zmp_bounds
            m["zmp_margin"] = min(r.zmp - lo, hi - r.zmp) if hi > lo else np.nan
            m["clf_v"] = r.clf_value
            m["qp_status"] = self._qp_code(r)
        else:
            m["torque"][:] = self.bus.feedback.torque
            m["zmp_margin"] = np.nan
            m["clf_v"] = np.nan
            m["qp_status"] = QP_NONE
        self.ops.publish_state(m)

    def _status(self) -> dict[str, Any]:
        last = self.modes.history[-1] if self.modes.history else None
        return {
            "mode": self.modes.mode.value,
            "since_s": round(self.mode_since, 6),
            "reason": last.reason if last else "",
            "controller": self.controller_name,
            "steps_completed": self.steps_completed,
            "steps_requested": self.steps,
            "faults": [{"time": f.time, "source": f.source, "reason": f.reason} for f in self.summary.faults],
            "gait_sets": [dict(e) for e in self.gait_sets],
            "waiting_for_start": self.modes.mode is Mode.STANDING and self.walking and not self.start_requested,
        }

    # ------------------------------------------------------------------------------ transitions
    def _to(self, target: Mode, reason: str, t: float) -> None:
        self.modes.to(target, reason, t)
        self.mode_since = t
        self._announce(t, f"mode {target.value}: {reason}", "INFO")

    def _announce(self, t: float, text: str, level: str) -> None:
        if self.telemetry is not None:
            self.telemetry.event(t, text, level)
        if self.ops is not None:
            self.ops.set_status(self._status())

    def _stop(self, stopped_by: str, reason: str, t: float) -> None:
        if self.stopped_by is None:
            self.stopped_by = stopped_by
        self._to(Mode.STOPPING, reason, t)

    def _fault(self, source: str, reason: str, stopped_by: str, t: float | None = None) -> None:
        t = self.clock.time_s if t is None else t
        self.summary.add_fault(t, source, reason)
        if self.stopped_by is None or self.stopped_by in ("completed", "duration"):
            self.stopped_by = stopped_by
        if self.modes.mode is not Mode.FAULT:
            self.modes.fault(f"{source}: {reason}", t)
            self.mode_since = t
        self._announce(t, f"fault {source}: {reason}", "ERROR")

    # ------------------------------------------------------------------------------ safe stop
    def _safe_stop(self) -> None:
        """Quick stop every drive, then keep cycling (SYNC, feedback, controlword toward quick stop
        every cycle) until each drive has reported, in a fresh frame, quick stop active or a state
        without torque (CiA 402), or the bound passed (SAFE_STOP_S of loop time, at least
        SAFE_STOP_CYCLES cycles; SAFE_STOP_WALL_S of wall time when the plant does not answer).
        A drive still unconfirmed then gets NMT stop (CiA 301: a node that leaves operational drops
        its PDOs and reacts as to a lost master, i.e. quick stop), the last resort the bus has.
        The summary names what was confirmed, per drive. Never raises.
        """
        bus, s, names = self.bus, self.summary, self.robot.joint_names
        if not self._nmt_started:
            # NMT start was never sent: every node is pre-operational, no PDO, no torque (CiA 301).
            s.extra["quick_stop_confirmed"] = True
            s.extra["quick_stop_drives"] = {j: "confirmed never started (pre-operational)" for j in names}
            if self.modes.mode is Mode.STOPPING:
                self._to(Mode.DISABLED, "drives never started", self.clock.time_s)
            return
        # Lockstep: the plant answers as soon as it has stepped; do not wait the long start-up timeout.
        wait_s = min(self.settings.lockstep_timeout_s, 0.1)
        cycles = max(SAFE_STOP_CYCLES, int(round(SAFE_STOP_S / self.clock.period_s)))
        n = len(names)
        confirmed = np.zeros(n, dtype=bool)
        try:
            bus.quick_stop()
            fb = bus.feedback
            wall0 = time.monotonic()
            for _ in range(cycles):
                bus.send_sync()
                deadline = self.clock.feedback_deadline() if self.clock.realtime else time.monotonic() + wait_s
                fb = bus.collect(deadline)
                bus.send_setpoints(fb.position, self._zeros, self._zeros)
                self._record_emcy(fb, self.clock.time_s)
                # A drive's confirmation is what it last said in a fresh frame (a stale state proves nothing).
                fresh = fb.fresh
                confirmed[fresh] = np.isin(fb.state[fresh], _STOPPED)
                if confirmed.all() or time.monotonic() - wall0 > SAFE_STOP_WALL_S:
                    break
                self.clock.wait_next()
            unconfirmed = [names[i] for i in np.flatnonzero(~confirmed)]
            s.extra["quick_stop_confirmed"] = not unconfirmed
            s.extra["quick_stop_unconfirmed_drives"] = unconfirmed
            s.extra["quick_stop_drives"] = {
                names[i]: ("confirmed " if confirmed[i] else "NOT confirmed, last seen ") + State(int(fb.state[i])).name
                for i in range(n)
            }
            if unconfirmed:
                s.add_fault(
                    self.clock.time_s,
                    "drives",
                    "quick stop not confirmed by "
                    + ", ".join(
                        f"{names[i]} (last seen {State(int(fb.state[i])).name})" for i in np.flatnonzero(~confirmed)
                    )
                    + "; NMT stop sent to their nodes",
                )
                self._nmt_stop(np.flatnonzero(~confirmed))
        except BaseException as exc:  # noqa: BLE001 (the bus itself failed: report, do not mask the first error)
            s.extra["quick_stop_confirmed"] = False
            s.add_fault(self.clock.time_s, "bus", f"quick stop could not be sent: {exc!r}")
        if self.modes.mode is Mode.STOPPING:
            self._to(
                Mode.DISABLED,
                "every drive in quick stop"
                if s.extra.get("quick_stop_confirmed")
                else "quick stop requested (not confirmed by every drive)",
                self.clock.time_s,
            )

    def _nmt_stop(self, indices: np.ndarray) -> None:
        """NMT stop to the nodes of the drives at `indices` (the bus sends it on every channel with
        CANopen nodes, so a node with the same id on another channel stops too: it is already stopped)."""
        drives = self.bus.cfg.drives
        nodes = sorted({int(drives[i].node_id) for i in indices})
        for node in nodes:
            self.bus.nmt(NmtCommand.STOP, node)
        self.summary.extra["nmt_stop_sent"] = {self.robot.joint_names[i]: int(drives[i].node_id) for i in indices}


def _gait_dict(gait: Any) -> dict[str, Any]:
    """The gait parameters the operator may set (amber_hil.ops GAIT_PARAMETERS) as they were run."""
    from amber_hil.ops.commands import GAIT_PARAMETERS

    return {k: getattr(gait, k) for k in GAIT_PARAMETERS}
