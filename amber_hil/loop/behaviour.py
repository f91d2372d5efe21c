"""What the loop commands in STANDING and WALKING: one `Behaviour` per `--controller` (docs/design.md §6).

- `HoldBehaviour` (hold): the squat as the drives' target until the run's duration is over;
- `LimpBehaviour` (limp): the nodes report (NMT start) but the drives are never enabled;
- `WalkBehaviour` (unified, sequential): stand `stand_s` in the squat, walk the gait with the
  controller (torques → setpoints → Ruckig), stand `settle_s` in the final double support.
The loop never asks which one it has: it calls the Protocol's methods, and a behaviour asks for mode
changes through `ModeRequests` (the loop's own methods). Each call does a fixed amount of work on
preallocated arrays; strings are built only on a transition.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from amber_hil.controller.types import ControlResult, RobotState, Setpoints
from amber_hil.loop import cycle_profile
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

    def fault(self, source: str, reason: str, stopped_by: str, t: float) -> None: ...

    def apply_held_gait_sets(self, t: float) -> bool:
        """Apply the operator's held gait sets now (the safe point); True if there were any."""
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


def _done(duration_s: float | None, t: float) -> bool:
    return duration_s is not None and t >= duration_s


class HoldBehaviour:
    """The squat as the drives' target (their own PD law holds it) until `duration_s`."""

    name = "hold"
    enables_drives = True
    accepts_gait = False
    steps_completed = 0
    profile: CycleProfile | None = None

    def __init__(self, pose: np.ndarray, smoother: SetpointSmoother, duration_s: float | None) -> None:
        self.pose = pose.copy()
        self.smoother = smoother
        self.duration_s = duration_s

    def enabled(self, position: np.ndarray) -> None:
        self.smoother.reset(position, np.zeros_like(position))

    def advance(self, t: float) -> None:
        pass

    def acceleration(self) -> np.ndarray | None:
        return None

    def observe_contact(self, before: tuple[bool, bool], after: np.ndarray) -> None:
        pass

    def command(self, t: float, elapsed: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        hold_squat(setpoints, self.pose, self.smoother)
        if _done(self.duration_s, t):
            loop.stop("completed", f"{self.name}: {t:.3f} s done", t)

    def plan(self) -> ControlResult | None:
        return None

    def steps(self) -> StepCount:
        return StepCount(0, 0, 0)

    def rebuild(self, params: GaitValues) -> tuple[int, GaitValues]:
        raise ValueError(f"the {self.name} controller has no gait")

    def report(self, summary: RunSummary) -> None:
        pass


class LimpBehaviour(HoldBehaviour):
    """NMT start so the nodes report, the drives never enabled: no torque (the bus sends each drive
    its actual position as the target, CiA 402 rule for a drive that is not enabled)."""

    name = "limp"
    enables_drives = False

    def command(self, t: float, elapsed: float, state: RobotState, setpoints: Setpoints, loop: ModeRequests) -> None:
        if _done(self.duration_s, t):
            loop.stop("completed", f"limp: {t:.3f} s done", t)


def hold_squat(setpoints: Setpoints, pose: np.ndarray, smoother: SetpointSmoother) -> None:
    setpoints.position[:] = pose
    setpoints.velocity[:] = 0.0
    setpoints.torque_offset[:] = 0.0
    smoother.filter(setpoints)


class WalkingController(Protocol):
    """What the loop uses of `controller.make_controller(...)` (UnifiedController, SequentialController)."""

    config: ControllerConfig
    schedule: GaitSchedule
    counters: Counters
    faulted: bool

    def reset(self, state: RobotState, t0: float) -> None: ...

    def step(self, state: RobotState, out: ControlResult) -> ControlResult: ...


class WalkBehaviour:
    """Stand `stand_s`, walk the gait, stand `settle_s`: the walking controllers (unified, sequential)."""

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

    # ---------------------------------------------------------------- the Protocol
    def enabled(self, position: np.ndarray) -> None:
        self.smoother.reset(position, np.zeros_like(position))

    def advance(self, t: float) -> None:
        if self.phase is not None:
            self.phase = self.controller.schedule.phase(t - self.walk_t0)

    def acceleration(self) -> np.ndarray | None:
        return self.result.acceleration if self.phase is not None else None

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
        if mode is Mode.STANDING and self.phase is None:  # before the walk: hold the squat
            hold_squat(setpoints, self.pose, self.smoother)
            if loop.apply_held_gait_sets(t):
                return  # the safe point; the walk may start from the next tick
            if elapsed >= self.settings.stand_s and loop.start_requested:
                self.walk_t0 = t
                self.controller.reset(state, t)
                self.phase = self.controller.schedule.phase(0.0)
                loop.to(
                    Mode.WALKING,
                    f"stood {self.settings.stand_s} s in the squat; walking {self.steps_requested} steps",
                    t,
                )
                self._control(t, state, setpoints, loop)
            return
        self._control(t, state, setpoints, loop)
        if loop.terminal:
            return
        ph = self.phase
        # A step is planned when the gait has moved past its swing, seen when the swing foot was
        # seen landing (contact estimate); the verdict wants every requested step seen.
        done = ph.step_index if ph.domain == "DS" else ph.step_index - 1
        self.steps_planned = max(self.steps_planned, min(max(done, 0), self.steps_requested))
        self.steps_seen = min(self.touchdowns, self.steps_requested)
        completed = self.steps_completed = min(self.steps_planned, self.steps_seen)
        if mode is Mode.WALKING and ph.finished:
            loop.to(Mode.STANDING, f"gait finished: {completed} steps, standing in double support", t)
        elif mode is Mode.STANDING and elapsed >= self.settings.settle_s:
            loop.stop("completed", f"walked {completed} steps and stood {self.settings.settle_s} s", t)
        elif _done(self.duration_s, t):
            loop.stop("duration", f"--duration {self.duration_s} s reached after {completed} steps", t)

    def plan(self) -> ControlResult | None:
        return self.result if self.phase is not None else None

    def steps(self) -> StepCount:
        return StepCount(self.steps_requested, self.steps_seen, self.steps_planned)

    def rebuild(self, params: GaitValues) -> tuple[int, GaitValues]:
        from amber_hil.controller import make_controller

        config = self.controller.config.with_gait(**params)
        controller = make_controller(self.name, self.robot, config)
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
        self.smoother.filter(setpoints)


def gait_dict(gait: GaitParams) -> GaitValues:
    """The gait parameters the operator may set (amber_hil.ops GAIT_PARAMETERS) as they were run."""
    from amber_hil.ops.commands import GAIT_PARAMETERS

    return {k: getattr(gait, k) for k in GAIT_PARAMETERS}
