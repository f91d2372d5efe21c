"""What the loop commands in STANDING and WALKING: one `Behaviour` per `--controller` (docs/design.md §6).

- `HoldBehaviour` (hold): stand up to the squat (a Ruckig move from the pose the drives enabled
  at), hold it until the run's duration is over;
- `LimpBehaviour` (limp): the nodes report (NMT start) but the drives are never enabled;
- `WalkBehaviour` (unified, sequential): stand up, stand `stand_s` in the squat with the feet
  carrying the weight, blend into the walk, walk the gait with the controller (torques → setpoints
  → Ruckig filter), at the end of the final double support's transfer move to the squat's height
  with the feet where they landed (`loop.joint_moves.Moves.walk_out`) and hold it `settle_s`.
An operator stop crouches (`Moves.crouch`: in double support during a walk) and holds the crouch.
The loop never asks which one it has: it calls the Protocol's methods, and a behaviour asks for mode
changes through `ModeRequests` (the loop's own methods). Each call does a fixed amount of work on
preallocated arrays; strings are built only on a transition.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from amber_hil.controller.types import ControlResult, RobotState, Setpoints
from amber_hil.loop import cycle_profile
from amber_hil.loop.joint_moves import Moves, blend_move, filter_report, hold_squat
from amber_hil.loop.modes import Mode
from amber_hil.loop.verdict import StepCount

GaitValues = dict[str, float | int]  # operator-settable gait parameters (amber_hil.ops GAIT_PARAMETERS)

if TYPE_CHECKING:
    from amber_hil.controller.config import ControllerConfig, GaitParams
    from amber_hil.controller.gait import GaitPhase, GaitSchedule
    from amber_hil.controller.setpoints import SetpointConverter
    from amber_hil.controller.smoothing import SetpointSmoother
    from amber_hil.controller.unified import Counters
    from amber_hil.loop.cycle_profile import CycleProfile
    from amber_hil.loop.settings import LoopSettings
    from amber_hil.loop.summary import RunSummary
    from amber_hil.robot.description import RobotDescription
    from amber_hil.robot.model_terms import ModelTermsPass


class ModeRequests(Protocol):
    """What a behaviour may ask of the loop (HilLoop implements it)."""

    @property
    def mode(self) -> Mode: ...

    @property
    def terminal(self) -> bool: ...

    @property
    def start_requested(self) -> bool:
        """False while an operator's "start" is awaited before the walk (`run` with ops)."""
        ...

    def to(self, target: Mode, reason: str, t: float) -> None: ...

    def stop(self, stopped_by: str, reason: str, t: float) -> None: ...

    def event(self, t: float, text: str) -> None:
        """Log and announce `text` (a transition within a mode; strings only then)."""
        ...

    def fault(self, source: str, reason: str, stopped_by: str, t: float) -> None: ...

    def apply_held_gait_sets(self, t: float) -> bool:
        """Apply the operator's held gait sets now (the safe point); True if there were any."""
        ...

    @property
    def ground_load(self) -> float:
        """The share of the robot's weight the legs carry (loop.contact `legs_normal_force`)."""
        ...


class Behaviour(Protocol):
    name: str
    enables_drives: bool  # False: limp (the drives stay disabled, never checked for operation enabled)
    accepts_gait: bool  # True: operator gait sets apply (walking controllers)
    steps_completed: int  # min(seen, planned), kept current every tick (progress line, ops)
    profile: CycleProfile | None  # bench cycle: marks around the controller's step; None in ordinary runs

    def enabled(self, position: np.ndarray) -> None:
        """Every drive just reached operation enabled at `position` (measured)."""

    def advance(self, t: float) -> None:
        """Start of a tick: move the behaviour's own clock (gait phase) to `t`."""

    def acceleration(self) -> np.ndarray | None:
        """The predicted q̈ of the last command (for the contact estimate), None if there is none."""

    def observe_contact(self, before: tuple[bool, bool], after: np.ndarray) -> None:
        """The contact belief went from `before` to `after` (left, right) this tick."""

    def command(self, t: float, elapsed: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        """STANDING / WALKING: fill `setpoints`; `elapsed` is the time in the current mode."""

    def plan(self) -> ControlResult | None:
        """The controller's result while a gait runs (telemetry, ops), else None."""

    def steps(self) -> StepCount: ...

    def rebuild(self, params: GaitValues) -> tuple[int, GaitValues]:
        """A new controller on the gait with `params` replaced: (steps requested, gait dict).
        Raises ValueError when refused."""

    def report(self, summary: RunSummary) -> None:
        """At the end of the run: the behaviour's own counters into the summary."""

    def crouch(self, t: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> bool:
        """An operator stop: crouch and hold the crouch, drives enabled (`setpoints`: the last sent).
        False if the behaviour cannot (no moves, drives not enabled, already crouching): the loop
        then stops the run its usual way."""


def _done(duration_s: float | None, t: float) -> bool:
    return duration_s is not None and t >= duration_s


class HoldBehaviour:
    """Stand up to the squat (with `moves`), the squat as the drives' target (their own PD law holds
    it) until `duration_s`; an operator stop crouches and holds the crouch."""

    name = "hold"
    enables_drives = True
    accepts_gait = False
    steps_completed = 0
    profile: CycleProfile | None = None

    def __init__(
        self, pose: np.ndarray, smoother: SetpointSmoother, duration_s: float | None, moves: Moves | None = None
    ) -> None:
        self.pose = pose.copy()
        self.smoother = smoother
        self.duration_s = duration_s
        self.moves = moves
        self.crouching = False

    def enabled(self, position: np.ndarray) -> None:
        self.smoother.reset(position, np.zeros_like(position))
        if self.moves is not None:
            self.moves.stand_up(position, self.pose)

    def advance(self, t: float) -> None:
        pass

    def acceleration(self) -> np.ndarray | None:
        return None

    def observe_contact(self, before: tuple[bool, bool], after: np.ndarray) -> None:
        pass

    def command(self, t: float, elapsed: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        if self.moves is not None and (self.crouching or not self.moves.done):
            self.moves.command(t, setpoints, self.smoother, loop)
        else:
            hold_squat(setpoints, self.pose, self.smoother)
        if _done(self.duration_s, t):
            loop.stop("completed", f"{self.name}: {t:.3f} s done", t)

    def crouch(self, t: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> bool:
        if self.moves is None or self.crouching or not self.enables_drives:
            return False
        self.crouching = True
        self.moves.crouch(t, setpoints, state)
        return True

    def plan(self) -> ControlResult | None:
        return None

    def steps(self) -> StepCount:
        return StepCount(0, 0, 0)

    def rebuild(self, params: GaitValues) -> tuple[int, GaitValues]:
        raise ValueError(f"the {self.name} controller has no gait")

    def report(self, summary: RunSummary) -> None:
        if self.moves is not None:
            summary.extra["ruckig"] = {
                "filter": filter_report(self.smoother, self.moves.joint_names),
                **self.moves.report(),
            }


class LimpBehaviour(HoldBehaviour):
    """NMT start so the nodes report, the drives never enabled: no torque (the bus sends each drive
    its actual position as the target, CiA 402 rule for a drive that is not enabled)."""

    name = "limp"
    enables_drives = False

    def command(self, t: float, elapsed: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        if _done(self.duration_s, t):
            loop.stop("completed", f"limp: {t:.3f} s done", t)


class WalkingController(Protocol):
    """What the loop uses of `controller.make_controller(...)` (UnifiedController, SequentialController)."""

    config: ControllerConfig
    schedule: GaitSchedule
    counters: Counters
    model_pass: ModelTermsPass
    faulted: bool

    def reset(self, state: RobotState, t0: float) -> None: ...

    def step(self, state: RobotState, out: ControlResult) -> ControlResult: ...


# An operator stop during the walk crouches in double support, once the plan's COM is between the
# feet: from the middle of a DS after a step (the ZMP transfer of eq. 18 is half done), at once in
# DS0 and the final DS. In single support the swing foot is in the air: it lands first.
CROUCH_DS_PROGRESS = 0.5


class WalkBehaviour:
    """Stand up and stand `stand_s` on the feet, blend into the walk, walk the gait, move out of its
    final double support to the squat's height and hold that `settle_s`: the walking controllers
    (unified, sequential)."""

    enables_drives = True
    accepts_gait = True

    def __init__(
        self,
        name: str,
        robot: RobotDescription,
        controller: WalkingController,
        converter: SetpointConverter,
        smoother: SetpointSmoother,
        settings: LoopSettings,
        summary: RunSummary,
        steps: int,
        duration_s: float | None,
        moves: Moves | None = None,
    ) -> None:
        from amber_hil.loop.safety import SafetyMonitor

        self.name = name
        self.robot = robot
        self.controller = controller
        self.converter = converter
        self.smoother = smoother
        self.settings = settings
        self.steps_requested = steps
        self.duration_s = duration_s
        self.pose = robot.initial_pose_rad.copy()
        self.result = ControlResult()
        self.phase: GaitPhase | None = None
        self.walk_t0 = 0.0
        self.touchdowns = 0  # swing-foot landings seen by the contact estimate
        self._last_swing: str | None = None
        self.steps_seen = 0
        self.steps_planned = 0
        self.steps_completed = 0
        self.profile: CycleProfile | None = None
        self.safety = SafetyMonitor(robot, settings)  # the commanded torques' limit check
        self.summary = summary  # QP solve times and ZMP margins go straight in
        self.moves = moves
        self.loaded_since: float | None = None  # the feet have carried the weight since (before the walk)
        self.load_at_walk: float | None = None
        blend_s = moves.config.blend_s if moves is not None else 0.0
        self.blend = blend_move(blend_s) if blend_s > 0 else None
        self._w = np.zeros(1)
        self._w_dot = np.zeros(1)
        self.blend_t0: float | None = None  # the walk's blend started at (None: not blending)
        self.crouch_requested: float | None = None  # an operator stop's time, until the crouch starts
        self.crouching = False
        self.walking_out = False  # the move out of the final double support, then its hold

    # ---------------------------------------------------------------- the Protocol
    def enabled(self, position: np.ndarray) -> None:
        self.smoother.reset(position, np.zeros_like(position))
        if self.moves is not None:
            self.moves.stand_up(position, self.pose)

    def advance(self, t: float) -> None:
        if self.phase is not None and not self.crouching:
            self.phase = self.controller.schedule.phase(t - self.walk_t0)

    def acceleration(self) -> np.ndarray | None:
        controlled = self.phase is not None and not (self.crouching or self.walking_out)
        return self.result.acceleration if controlled else None

    def crouch(self, t: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> bool:
        if self.moves is None or self.crouching or self.crouch_requested is not None:
            return False
        self.crouch_requested = t
        if self.phase is None or self._may_crouch(self.phase):
            self._start_crouch(t, state, setpoints, loop)
        return True

    def _may_crouch(self, ph: GaitPhase) -> bool:
        return ph.domain == "DS" and (ph.step_index == 0 or ph.finished or ph.progress >= CROUCH_DS_PROGRESS)

    def _start_crouch(self, t: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        self.moves.crouch(t, setpoints, state)
        self.crouching = True
        self.walking_out = False
        self.blend_t0 = None
        where = "standing" if self.phase is None else f"{self.phase.domain}{self.phase.step_index}"
        reason = f"operator stop: crouching in {where} ({self.moves.move.duration:.3f} s), then holding the crouch"
        if loop.mode is Mode.WALKING:
            loop.to(Mode.STANDING, reason, t)
        else:
            loop.event(t, reason)

    def observe_contact(self, before: tuple[bool, bool], after: np.ndarray) -> None:
        ph = self.phase
        if ph is None:
            return
        if ph.step_index > self.touchdowns and ph.step_index >= 1:
            # Touchdown of step k: the foot that swung in SS k comes back (rising edge of its contact).
            side = 0 if (ph.swing or self._last_swing) == "left" else 1
            if not before[side] and after[side]:
                self.touchdowns += 1
        if ph.swing is not None:
            self._last_swing = ph.swing

    def command(self, t: float, elapsed: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        mode = loop.mode
        ph = self.phase
        if self.crouch_requested is not None and not self.crouching and ph is not None and self._may_crouch(ph):
            self._start_crouch(t, state, setpoints, loop)
        if self.crouching:  # the operator's stop: crouch, then hold the crouch with the drives enabled
            self.moves.command(t, setpoints, self.smoother, loop)
            if _done(self.duration_s, t):
                loop.stop("duration", f"--duration {self.duration_s} s reached holding the crouch", t)
            return
        if mode is Mode.STANDING and self.phase is None:  # before the walk: stand up, hold the squat
            self._stand(t, elapsed, state, setpoints, loop)
            return
        if not self.walking_out and self.moves is not None and self._may_walk_out(ph):
            self._start_walk_out(t, state, setpoints, loop)
        if self.walking_out:
            self._walk_out(t, setpoints, loop)
            return
        self._control(t, state, setpoints, loop)
        if loop.terminal:
            return
        completed = self._count_steps(self.phase)
        if mode is Mode.WALKING and self.phase.finished:
            loop.to(Mode.STANDING, f"gait finished: {completed} steps, standing in double support", t)
        elif self.moves is None and mode is Mode.STANDING and elapsed >= self.settings.settle_s:
            loop.stop("completed", f"walked {completed} steps and stood {self.settings.settle_s} s", t)
        elif _done(self.duration_s, t):
            loop.stop("duration", f"--duration {self.duration_s} s reached after {completed} steps", t)

    def _count_steps(self, ph: GaitPhase) -> int:
        """A step is planned when the gait has moved past its swing, seen when the swing foot was seen
        landing (contact estimate); the verdict wants every requested step seen. Returns completed."""
        done = ph.step_index if ph.domain == "DS" else ph.step_index - 1
        self.steps_planned = max(self.steps_planned, min(max(done, 0), self.steps_requested))
        self.steps_seen = min(self.touchdowns, self.steps_requested)
        self.steps_completed = min(self.steps_planned, self.steps_seen)
        return self.steps_completed

    def _may_walk_out(self, ph: GaitPhase | None) -> bool:
        """The walk-out starts once the final double support's ZMP transfer (eq. 18, a ramp over t_ds
        to the middle of the feet) is over: the COM stands where the plan's last goal has it, and the
        move then keeps it there (`squat_height_pose`)."""
        return ph is not None and ph.finished and ph.t_in_phase >= self.controller.config.gait.t_ds

    def _start_walk_out(self, t: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        self.moves.walk_out(t, setpoints, state)
        self.walking_out = True
        self.blend_t0 = None
        loop.event(
            t,
            f"final double support: moving to the squat's height ({self.moves.move.duration:.3f} s), "
            f"then holding it {self.settings.settle_s} s",
        )

    def _walk_out(self, t: float, setpoints: Setpoints, loop: ModeRequests) -> None:
        """The walk-out move, then its target held `settle_s`; the steps go on being counted (a last
        landing seen late still counts)."""
        self.moves.command(t, setpoints, self.smoother, loop)
        completed = self._count_steps(self.phase)
        end = self.moves.log[-1]["t_end"]
        if end is not None and t - end >= self.settings.settle_s - 1e-9:
            loop.stop(
                "completed",
                f"walked {completed} steps, moved to the squat's height ({self.moves.move.duration:.3f} s) "
                f"and held it {self.settings.settle_s} s",
                t,
            )
        elif _done(self.duration_s, t):
            loop.stop("duration", f"--duration {self.duration_s} s reached after {completed} steps", t)

    def _stand(self, t: float, elapsed: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        """Before the walk: the stand-up move, then the squat hold; the walk starts once the robot has
        stood [loop] `stand_s` and its legs have carried `stand_load_fraction` of its weight for the
        last `stand_load_s` (on a support start the harness carries it until it has lowered the robot
        onto its feet; on the floor the legs take it within ~60 ms, so `stand_s` alone sets the start)."""
        moving = self.moves is not None and not self.moves.done
        if moving:
            self.moves.command(t, setpoints, self.smoother, loop)
        else:
            hold_squat(setpoints, self.pose, self.smoother)
        if loop.ground_load >= self.settings.stand_load_fraction:
            if self.loaded_since is None:
                self.loaded_since = t
        else:
            self.loaded_since = None
        if loop.apply_held_gait_sets(t):
            return  # the safe point; the walk may start from the next tick
        on_feet = self.loaded_since is not None and t - self.loaded_since >= self.settings.stand_load_s
        if not moving and elapsed >= self.settings.stand_s and on_feet and loop.start_requested:
            self.walk_t0 = t
            self.load_at_walk = loop.ground_load
            self.controller.reset(state, t)
            self.phase = self.controller.schedule.phase(0.0)
            if self.blend is not None:
                self.blend.plan(self._w, self._w, np.ones(1))
                self.blend_t0 = t
            loop.to(
                Mode.WALKING,
                f"stood {elapsed:.3f} s in the squat, {t - self.loaded_since:.3f} s on loaded feet; "
                f"walking {self.steps_requested} steps",
                t,
            )
            self._control(t, state, setpoints, loop)

    def plan(self) -> ControlResult | None:
        return self.result if self.phase is not None else None

    def steps(self) -> StepCount:
        return StepCount(self.steps_requested, self.steps_seen, self.steps_planned)

    def rebuild(self, params: GaitValues) -> tuple[int, GaitValues]:
        from amber_hil.controller import make_controller

        config = self.controller.config.with_gait(**params)
        controller = make_controller(self.name, self.robot, config, self.controller.model_pass)
        self.controller = controller
        self.steps_requested = config.gait.n_steps
        return config.gait.n_steps, gait_dict(config.gait)

    def report(self, summary: RunSummary) -> None:
        summary.extra.setdefault("gait", gait_dict(self.controller.config.gait))
        c = self.controller.counters
        summary.qp_solves = c.solves + c.relaxations
        summary.qp_relaxed = c.relaxations
        summary.qp_failures = c.failures
        summary.qp_fallbacks = c.fallbacks
        summary.extra["qp_counters"] = c.as_dict()
        summary.extra["touchdowns_seen"] = self.touchdowns
        summary.extra["setpoint_clamps"] = dict(zip(self.robot.joint_names, self.converter.clamp_counts.tolist()))
        ruckig_report: dict = {"filter": filter_report(self.smoother, self.robot.joint_names)}
        if self.moves is not None:
            ruckig_report |= self.moves.report()
            ruckig_report["blend_s"] = self.moves.config.blend_s if self.blend is not None else 0.0
            ruckig_report["load_at_walk"] = None if self.load_at_walk is None else round(self.load_at_walk, 4)
        summary.extra["ruckig"] = ruckig_report

    # ---------------------------------------------------------------- the controller's tick
    def _control(self, t: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        r = self.result
        prof = self.profile
        if prof is not None:
            prof.mark(cycle_profile.STEP_BEGIN)
        self.controller.step(state, r)
        if prof is not None:
            prof.mark(cycle_profile.STEP_END)
            prof.solve_time(r.solve_time_s)
        s = self.summary
        s.qp_time.record(r.solve_time_s * 1e6)
        if self.controller.faulted:
            loop.fault(
                "qp",
                f"controller fault: QP status {r.status!r} after {self.controller.counters.fallbacks} fallbacks",
                "fault",
                t,
            )
            return
        why = self.safety.torque(r.torque, "commanded")
        if why is not None:
            loop.fault("limits", why, "fault", t)
            return
        lo, hi = r.zmp_bounds
        if hi > lo:
            s.record_zmp_margin(min(r.zmp - lo, hi - r.zmp))
        self.converter.convert(state, r, setpoints)
        if self.blend_t0 is not None:
            self._blend(t, setpoints)
        self.smoother.filter(setpoints)

    def _blend(self, t: float, setpoints: Setpoints) -> None:
        """The walk's first `blend_s`: the drives' law is linear in (q_d, q̇_d, τ_off), so the stream
        hold + w (walk − hold) gives them (1 − w) × the hold's torque + w × the controller's, w a
        jerk-limited 0 → 1 (`blend_move`); the hold is the squat at rest (`hold_squat`)."""
        if self.blend.sample(t - self.blend_t0, self._w, self._w_dot):
            self.blend_t0 = None
            return
        w = float(self._w[0])
        p = setpoints.position
        np.subtract(p, self.pose, out=p)
        p *= w
        p += self.pose
        setpoints.velocity *= w
        setpoints.torque_offset *= w


def gait_dict(gait: GaitParams) -> GaitValues:
    """The gait parameters the operator may set (amber_hil.ops GAIT_PARAMETERS) as they were run."""
    from amber_hil.ops.commands import GAIT_PARAMETERS

    return {k: getattr(gait, k) for k in GAIT_PARAMETERS}
