"""The HIL loop (docs/design.md §6): one thread owns the period.

Each tick reads top to bottom as the data flows:
frames in (SYNC, feedback by the deadline) → drive checks (drivers.drive_lifecycle: EMCY, stale budget,
CiA 402 states) → state (encoders + IMU pitch + stance-foot kinematics, contact estimate; never
simulator truth) → fall and limit checks → command (the `Behaviour`: hold, limp or a walking
controller) → frames out (RPDOs) → the observer (telemetry, ops; never blocks) → next deadline.

The run ends in STOPPING (completed, duration, signal, operator stop) or FAULT (drive fault/EMCY,
stale feedback, QP fault, limit breach, fall, e-stop, an exception in the tick). Either way the
`finally` of `run()` quick-stops every drive until each confirms (`DriveLifecycle.safe_stop`), so
the last torque command never stays on the bus. Operator gait sets are held and applied only while
standing before a walk.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from typing import TYPE_CHECKING

import numpy as np

from amber_hil.controller.types import RobotState, Setpoints
from amber_hil.drivers.drive_lifecycle import DriveLifecycle, Expect
from amber_hil.drivers.feedback import JointFeedback
from amber_hil.drivers.seams import DriveBus
from amber_hil.estimator import StateEstimator
from amber_hil.loop import cycle_profile
from amber_hil.loop.behaviour import Behaviour, GaitValues
from amber_hil.loop.clock import LoopClock
from amber_hil.loop.contact import ContactEstimator
from amber_hil.loop.fall import FallDetector
from amber_hil.loop.gait_sets import GaitSet, GaitSetStatus
from amber_hil.loop.modes import Mode, ModeMachine
from amber_hil.loop.observer import MODE_NAMES, Observer
from amber_hil.loop.rt import RtSettings, apply_realtime, release_realtime
from amber_hil.loop.safety import SafetyMonitor
from amber_hil.loop.settings import LoopSettings
from amber_hil.loop.stale_joints import StaleImuPredictor, StaleJointPredictor
from amber_hil.loop.summary import RunSummary
from amber_hil.robot.description import RobotDescription
from amber_hil.robot.model_terms import ModelTermsPass

if TYPE_CHECKING:
    from amber_hil.ops.commands import Command
    from amber_hil.ops.server import OpsServer

__all__ = ["MODE_NAMES", "HilLoop", "ModeMachine"]

log = logging.getLogger("amber_hil.loop")

StopReport = dict[str, float | int | str | None]  # an operator stop's crouch, for the summary (JSON)


class HilLoop:
    """Runs one session from INIT to DISABLED or FAULT; implements `behaviour.ModeRequests`."""

    def __init__(
        self,
        robot: RobotDescription,
        settings: LoopSettings,
        clock: LoopClock,
        drives: DriveLifecycle,
        summary: RunSummary,  # also the lifecycle's record
        behaviour: Behaviour,
        observer: Observer,
        stop_request: threading.Event,
        wait_for_start: bool = False,  # STANDING waits for the operator's "start" before walking
        rt: RtSettings | None = None,
        model_pass: ModelTermsPass | None = None,  # the walking controller's, shared
    ) -> None:
        self.robot = robot
        self.settings = settings
        self.clock = clock
        self.drives = drives
        self.bus: DriveBus = drives.bus
        self.summary = summary
        self.behaviour = behaviour
        self.observer = observer
        self.ops: OpsServer | None = observer.ops
        self.stop_request = stop_request
        self.stop_reason = "signal"
        self.rt = rt
        self.modes = ModeMachine()
        # one model evaluation a tick for the state estimate, the contact estimate and the controller
        model_pass = ModelTermsPass(robot) if model_pass is None else model_pass
        self.estimator = StateEstimator(robot, model_pass)
        self.contacts = ContactEstimator(robot, period_s=clock.period_s, model_pass=model_pass)
        self.stale_joints = StaleJointPredictor(robot.n_joints, clock.period_s)
        self.stale_imu = StaleImuPredictor(clock.period_s)
        self.safety = SafetyMonitor(robot, settings)
        self.falls = FallDetector(robot, settings, clock.period_s)
        self.state = RobotState()
        self.setpoints = Setpoints()
        self.setpoints.position[:] = robot.initial_pose_rad
        self.steps_completed = 0  # min(seen, planned): what the progress line and ops show
        self.mode_since = 0.0
        self.start_requested = not wait_for_start  # the operator's "start" sets it
        self.tick = 0
        self.overrun = False
        self.cycle_us = 0.0
        self._profile: cycle_profile.CycleProfile | None = None
        self.gait_sets: list[GaitSet] = []  # every operator `set`: held, then applied or refused
        self.estop_taken = False
        self.controlled_stop: StopReport | None = None  # an operator stop that crouched (summary)
        self._weight_n = robot.total_mass * 9.81
        self.stopped_by: str | None = None
        self.error: BaseException | None = None

    # ------------------------------------------------------------------------------ the run
    def run(self, prepared: threading.Event | None = None, go: threading.Event | None = None) -> RunSummary:
        """Blocking; call from the thread that should own the period.

        Real-time set-up (mlockall can take a while) happens first; then `prepared` is set and the
        loop waits for `go`, so a realtime plant is started only once the loop is ready to serve it.
        """
        s = self.summary
        if self.clock.realtime and self.rt is not None:
            s.realtime_note = apply_realtime(self.rt).line()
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
            configured = not self.stop_request.is_set() and self._configure()
            self.clock.start()
            if self.stop_request.is_set() and not self.modes.terminal:  # a signal during start-up: never enable
                self.stop("signal", f"stop requested ({self.stop_reason}) before the loop started", 0.0)
            elif configured:
                self._start(0.0)  # NMT start before the first SYNC, so the first SYNC is already answered
            while self.modes.mode not in (Mode.STOPPING, Mode.FAULT, Mode.DISABLED):
                self._tick()
        except BaseException as exc:  # noqa: BLE001 (any failure of the tick must end in a safe stop)
            self.error = exc
            self.fault("loop", f"exception in the tick: {exc!r}", "fault", self.clock.time_s)
            s.extra["traceback"] = traceback.format_exc()
            log.error("exception in the loop; drives are being quick-stopped\n%s", s.extra["traceback"])
        finally:
            self._safe_stop()
            self.observer.loop_ended()
            s.wall_time_s = time.perf_counter() - wall0
            if self.clock.realtime and self.rt is not None:
                release_realtime()
        self._report()
        return s

    @property
    def profile(self) -> cycle_profile.CycleProfile | None:
        """loop.cycle_profile marks of each cycle's parts (bench cycle); None in ordinary runs."""
        return self._profile

    @profile.setter
    def profile(self, profile: cycle_profile.CycleProfile | None) -> None:
        self._profile = profile
        self.behaviour.profile = profile  # the controller's step is marked where it runs

    # ------------------------------------------------------------------------------ one tick
    def _tick(self) -> None:
        clock, bus = self.clock, self.bus
        prof = self._profile
        t = clock.time_s
        if prof is not None:
            prof.mark(cycle_profile.START)
        t_start = time.perf_counter()
        self.observer.tick_starts()
        # frames in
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
        self._check_drives(fb, t)
        # state, falls, limits
        if not self.modes.terminal and self.modes.mode is not Mode.STOPPING:
            self._estimate(fb, t)
        if prof is not None:
            prof.mark(cycle_profile.ESTIMATED)
        # command
        if self.modes.mode in (Mode.STANDING, Mode.WALKING):
            self.behaviour.command(t, t - self.mode_since, self.state, self.setpoints, self)
            self.steps_completed = self.behaviour.steps_completed
        if prof is not None:
            prof.mark(cycle_profile.COMMANDED)
        self._operator(t)
        if prof is not None:
            prof.mark(cycle_profile.OPERATOR)
        # frames out
        sp = self.setpoints
        bus.send_setpoints(sp.position, sp.velocity, sp.torque_offset)
        self.cycle_us = (time.perf_counter() - t_start) * 1e6
        if prof is not None:
            prof.mark(cycle_profile.SENT)
        n_stale = fb.n - int(np.count_nonzero(fb.fresh)) + (0 if fb.imu_fresh else 1)
        self.summary.timing.record_tick(self.cycle_us, (t_fb - t_start) * 1e6, n_stale)
        # observe
        self.observer.observe(self, t, fb, prof)
        if prof is not None:
            prof.end_cycle()
        self.tick += 1
        self.overrun = clock.wait_next()

    def _check_drives(self, fb: JointFeedback, t: float) -> None:
        d = self.drives
        intrusion = self.bus.intrusion
        if intrusion is not None:
            self.fault("bus", intrusion, "fault", t)
            return
        emcy = d.new_emcy(fb)
        for f in emcy:
            self.fault(f.source, f.reason, "fault", t)
        if emcy:
            return
        mode = self.modes.mode
        if mode is Mode.ENABLING:
            expect = Expect.ENABLING
        elif mode in (Mode.STANDING, Mode.WALKING) and self.behaviour.enables_drives:
            expect = Expect.ENABLED
        else:
            expect = Expect.NOTHING  # limp, or no drive is commanded in this mode
        f = d.check(fb, expect, t, self.mode_since)
        if f is not None:
            self.fault(f.source, f.reason, "fault", t)
        elif mode is Mode.ENABLING and d.all_enabled:
            self.behaviour.enabled(fb.position)
            self.to(Mode.STANDING, "all drives in operation enabled", t)

    def _estimate(self, fb: JointFeedback, t: float) -> None:
        b = self.behaviour
        b.advance(t)
        # Base from the feet believed on the ground (last tick's contact estimate), then contact anew
        # from the drives' torques and the kinematics (loop.contact): no force sensor, no truth.
        c = self.contacts.contact
        before = (bool(c[0]), bool(c[1]))
        # A drive whose frame was lost this cycle is predicted, not taken at its frozen last angle.
        joints = self.stale_joints
        joints.update(fb.position, fb.velocity, fb.fresh)
        imu = self.stale_imu
        imu.update(fb.imu_pitch, fb.imu_rate, fb.imu_fresh)
        if not self.estimator.levelled:  # level the IMU only on loaded feet (estimator._level)
            self.estimator.level_gate = self.ground_load >= self.settings.stand_load_fraction
        self.estimator.update(t, joints.position, joints.velocity, imu.pitch, imu.rate, before, self.state)
        if not self.drives.seen_feedback:
            return  # nothing measured yet: the estimate is the reset pose
        self.contacts.update(self.state.q, self.state.v, fb.torque, b.acceleration())
        self.state.contact[:] = self.contacts.contact
        b.observe_contact(before, self.contacts.contact)
        why = self.falls.check(t, self.state, self.contacts.contact, self.estimator.sole_pitch)
        if why is not None:
            s = self.summary
            s.fell, s.fall_reason, s.fall_time_s = True, why, t
            self.fault("estimator", f"fall: {why}", "fall", t)
            return
        why = self.safety.joint_limits(self.state)
        if why is None and self.modes.mode is not Mode.ENABLING:
            why = self.safety.torque(fb.torque, "measured")
        if why is not None:
            self.fault("limits", why, "fault", t)
            return
        if self.modes.commanding:
            self.summary.record_torque(float(np.abs(fb.torque).max()))

    # ------------------------------------------------------------------------------ start, stop
    def _configure(self) -> bool:
        refused = self.drives.configure()
        if refused is not None:
            self.fault("drive set-up", refused, "refused", 0.0)
            return False
        self._announce(0.0, self.drives.setup_line, "INFO")
        log.info("%s", self.drives.setup_line)
        return True

    def _start(self, t: float) -> None:
        enable = self.behaviour.enables_drives
        self.drives.start(enable)
        if enable:
            self.to(Mode.ENABLING, "NMT start; CiA 402 shutdown -> switch on -> enable, actual position as target", t)
        else:
            self.to(Mode.STANDING, f"{self.behaviour.name}: NMT start, drives left disabled (no torque)", t)

    def _safe_stop(self) -> None:
        confirmed = self.drives.safe_stop(lambda source, reason, t: self.fault(source, reason, "fault", t))
        if self.modes.mode is Mode.STOPPING:
            if not self.drives.nmt_started:
                why = "drives never started"
            elif confirmed:
                why = "every drive in quick stop"
            else:
                why = "quick stop requested (not confirmed by every drive)"
            self.to(Mode.DISABLED, why, self.clock.time_s)

    def _report(self) -> None:
        s = self.summary
        steps = self.behaviour.steps()
        s.sim_time_s = self.clock.time_s
        s.steps_completed = self.steps_completed
        s.steps_seen, s.steps_planned = steps.seen, steps.planned
        s.stopped_by = self.stopped_by
        s.extra["stale_joint_cycles_predicted"] = self.stale_joints.predicted_count
        s.extra["stale_imu_cycles_predicted"] = self.stale_imu.predicted_count
        s.extra["imu_pitch_bias_rad"] = self.estimator.imu_bias
        s.timing.overruns = self.clock.overruns
        s.timing.skipped_periods = self.clock.skipped_periods
        s.modes = [
            {"t": round(h.t, 6), "from": h.source.value, "to": h.target.value, "reason": h.reason}
            for h in self.modes.history
        ]
        for e in self.gait_sets:
            if e.held:
                e.hold(e.reason + "; not applied: the run ended before the robot stood before another walk")
        s.extra["gait_sets"] = [e.as_dict() for e in self.gait_sets]
        self.behaviour.report(s)
        s.extra["controlled_stop"] = self._controlled_stop_report(s)
        s.extra["emcy"] = list(self.bus.emcy_log)
        s.extra["drive_states_at_end"] = self.drives.states_at_end()

    def _controlled_stop_report(self, s: RunSummary) -> StopReport | None:
        """The operator stop's crouch: when asked, when the crouch started and ended, how long the
        robot then held it with the drives enabled, and whether a quick stop came before the run's end."""
        c = self.controlled_stop
        if c is None:
            return None
        crouches = [m for m in (s.extra.get("ruckig") or {}).get("moves", ()) if m["kind"] == "crouch"]
        move = crouches[-1] if crouches else {}
        reached = move.get("t_end")
        end = next((h.t for h in self.modes.history if h.target in (Mode.STOPPING, Mode.FAULT)), self.clock.time_s)
        return {
            **c,
            "crouch_started_s": move.get("t_start"),
            "crouch_reached_s": reached,
            "crouch_s": move.get("duration_s"),
            "held_s": None if reached is None else round(max(end - reached, 0.0), 6),
            "ended_s": round(end, 6),
        }

    # ------------------------------------------------------------------------------ ModeRequests
    @property
    def mode(self) -> Mode:
        return self.modes.mode

    @property
    def terminal(self) -> bool:
        return self.modes.terminal

    def to(self, target: Mode, reason: str, t: float) -> None:
        self.modes.to(target, reason, t)
        self.mode_since = t
        self._announce(t, f"mode {target.value}: {reason}", "INFO")

    def stop(self, stopped_by: str, reason: str, t: float) -> None:
        if self.stopped_by is None:
            self.stopped_by = stopped_by
        self.to(Mode.STOPPING, reason, t)

    def fault(self, source: str, reason: str, stopped_by: str, t: float) -> None:
        self.summary.add_fault(t, source, reason)
        if self.stopped_by is None or self.stopped_by in ("completed", "duration"):
            self.stopped_by = stopped_by
        if self.modes.mode is not Mode.FAULT:
            self.modes.fault(f"{source}: {reason}", t)
            self.mode_since = t
        self._announce(t, f"fault {source}: {reason}", "ERROR")

    def event(self, t: float, text: str) -> None:
        log.info("t=%.3f s %s", t, text)
        self._announce(t, text, "INFO")

    @property
    def ground_load(self) -> float:
        return self.contacts.legs_normal_force() / self._weight_n

    def _announce(self, t: float, text: str, level: str) -> None:
        self.observer.event(t, text, level)
        self.observer.status(self)

    # ------------------------------------------------------------------------------ the operator
    def _operator(self, t: float) -> None:
        if self.stop_request.is_set() and not self.modes.terminal and self.modes.mode is not Mode.STOPPING:
            self.stop("signal", f"stop requested ({self.stop_reason})", t)
        if self.ops is None:
            return
        command = self.ops.poll_command()
        if command is None:
            return
        name = command.name
        self.observer.event(t, f"operator command {name} {dict(command.params) or ''}".strip())
        if name == "set":
            self._gait_set(command, t)
            return
        if self.modes.terminal or self.modes.mode is Mode.STOPPING:
            return
        if name == "estop":
            self.estop_taken = True
            self.fault("ops", f"e-stop from the operator (command {command.id})", "estop", t)
        elif name == "stop":
            self._operator_stop(command.id, t)
        elif name == "start":
            self.start_requested = True

    def _operator_stop(self, command_id: int | None, t: float) -> None:
        """A controlled stop: the behaviour crouches and holds the crouch with the drives enabled (no
        quick stop: that is for faults and e-stops); the run then ends when it would have (duration,
        signal, e-stop). A behaviour that cannot crouch (limp, or a second stop while crouching)
        stops the run the usual way: STOPPING, every drive quick-stopped."""
        if self.modes.mode in (Mode.STANDING, Mode.WALKING) and self.behaviour.crouch(
            t, self.state, self.setpoints, self
        ):
            if self.stopped_by is None:
                self.stopped_by = "operator"
            self.controlled_stop = {"requested_s": round(t, 6), "command": command_id, "mode": self.modes.mode.value}
            self._announce(t, f"operator stop (command {command_id}): controlled stop, crouching", "INFO")
            return
        self.stop("operator", f"stop from the operator (command {command_id})", t)

    # ------------------------------------------------------------------------------ gait sets
    def _gait_set(self, command: Command, t: float) -> None:
        """An operator `set` (validated by amber_hil.ops against GAIT_PARAMETERS): refused in FAULT /
        DISABLED and by a behaviour without a gait, otherwise held and applied at the next safe point:
        STANDING before the walk (`apply_held_gait_sets`), never during a walk or its final stand."""
        entry = GaitSet(command.id, round(t, 6), dict(command.params), self.modes.mode.value)
        self.gait_sets.append(entry)
        mode = self.modes.mode
        if self.modes.terminal:
            entry.refuse(f"the loop is in {mode.value}: no walk will follow")
        elif not self.behaviour.accepts_gait:
            entry.refuse(f"the {self.behaviour.name} controller has no gait")
        elif mode is Mode.STOPPING:
            entry.refuse("the run is stopping: no walk will follow")
        elif mode is Mode.STANDING and self.behaviour.plan() is None:
            entry.hold("standing: applied at the next tick, before the walk starts")
        else:
            where = "STANDING after the walk" if mode is Mode.STANDING else mode.value
            entry.hold(f"received in {where}: applied when the robot next stands before a walk")
        self._announce_gait_set(entry, t)

    def _announce_gait_set(self, entry: GaitSet, t: float) -> None:
        level = "WARN" if entry.status is GaitSetStatus.REFUSED else "INFO"
        self._announce(t, f"gait set {entry.id} {entry.params} {entry.status.value}: {entry.reason}", level)

    def apply_held_gait_sets(self, t: float) -> bool:
        """Apply every held set, merged in arrival order (a later value wins), by building a new
        controller on the replaced [gait] (its schedule, swing profile and QPs are built from the
        config at construction). Runs on the loop thread in STANDING before the walk, where the tick
        only holds the squat; its time is measured and a tick it made overrun is counted by the clock."""
        held = [e for e in self.gait_sets if e.held]
        if not held:
            return False
        params: GaitValues = {}
        for e in held:
            params.update(e.params)
        t0 = time.perf_counter()
        try:
            n_steps, gait = self.behaviour.rebuild(params)
        except ValueError as exc:  # the schema's [gait] ranges or the controller's own checks
            for e in held:
                e.refuse(f"the controller refused {params}: {exc}")
                self._announce_gait_set(e, t)
            return True
        rebuild_ms = (time.perf_counter() - t0) * 1e3
        self.summary.steps_requested = n_steps
        period = self.clock.period_s
        overran = rebuild_ms * 1e-3 > period
        note = ""
        if overran:
            note = f" (longer than the {period * 1e3:g} ms period: " + (
                "the clock counts the overrun; the drives hold the squat meanwhile)"
                if self.clock.realtime
                else "lockstep: the plant waits for the next SYNC)"
            )
        for e in held:
            reason = f"new {self.behaviour.name} controller with gait {params} built in {rebuild_ms:.1f} ms{note}"
            e.apply(t, rebuild_ms, overran, reason)
            self._announce_gait_set(e, t)
        self.summary.extra["gait"] = gait
        return True
