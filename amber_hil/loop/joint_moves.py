"""The behaviours' joint moves in sequence: stand-up, blend into the walk, walk-out, crouch (docs/drives.md).

`Moves` plans one Ruckig move at a time (controller.moves.JointMove: one offline calculate per
move, at a transition) and samples it into the setpoints each tick; `blend_move` is the 0 → 1
weight of the blend into the walk; `hold_squat` holds a pose at rest; `filter_report` says what
the per-tick setpoint filter did. Used by loop.behaviour.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from amber_hil.controller.moves import JointMove, crouch_pose, squat_height_pose
from amber_hil.controller.types import RobotState, Setpoints

if TYPE_CHECKING:
    from amber_hil.controller.smoothing import SetpointSmoother
    from amber_hil.robot.description import RobotDescription
    from amber_hil.schema.controller import MovesConfig


class LegLoad(Protocol):
    """What the stand-up's probe reads of the loop (loop.behaviour.ModeRequests has it)."""

    @property
    def ground_load(self) -> float:
        """The share of the robot's weight the legs carry."""
        ...


class Moves:
    """The behaviours' Ruckig joint moves (controller.moves) and what they did, for the summary.

    One move at a time: `start` plans it (a transition: the only allocation is the plan's), `command`
    samples it each tick into the setpoints (velocity set-point = the trajectory's velocity) and then
    holds its target. The torque offset is left as it was: zero at enable and in mode "setpoints";
    in mode "feedforward" a crouch or the walk-out keeps the walk's last u*, so the torque it held
    does not step. The setpoint filter sees every sample, so its state is the stream's when the walk
    takes over. The stand-up is planned only after `stand_up_probe_s` holding the pose the drives
    enabled at: before the drives carry anything the load estimate cannot tell hanging from standing."""

    def __init__(self, config: MovesConfig, robot: RobotDescription) -> None:
        self.config = config
        self.robot = robot
        self.move = JointMove.from_config(config)
        self.lower = robot.limits.position_rad[:, 0].copy()
        self.upper = robot.limits.position_rad[:, 1].copy()
        self.joint_names = robot.joint_names
        self.kind: str | None = None
        self.t0: float | None = None  # None: planned, starts at the next command
        self.done = True
        self.probing = False  # the stand-up's probe: holding the enable pose, the move not planned yet
        self.probe_t0: float | None = None
        self.log: list[dict] = []  # one entry per move: kind, times, duration, scale, slowest joint
        self._target = np.zeros(robot.n_joints)
        self._zero = np.zeros(robot.n_joints)
        self._enabled_at = np.zeros(robot.n_joints)
        self._stand_pose = np.zeros(robot.n_joints)

    def start(
        self, kind: str, t: float | None, position: np.ndarray, velocity: np.ndarray, target: np.ndarray, scale: float
    ) -> float:
        np.clip(target, self.lower, self.upper, out=self._target)
        duration = self.move.plan(position, velocity, self._target, scale)
        mins = self.move.independent_min_durations()
        self.kind, self.t0, self.done, self.probing = kind, t, False, False
        self.log.append(
            {
                "kind": kind,
                "t_start": None if t is None else round(t, 6),
                "duration_s": round(duration, 6),
                "scale": scale,
                "slowest_joint": self.joint_names[int(np.argmax(mins))],
                "max_distance_rad": round(float(np.abs(self._target - position).max()), 6),
                "t_end": None,
            }
        )
        return duration

    def stand_up(self, position: np.ndarray, pose: np.ndarray) -> None:
        """From the pose the drives enabled at (their own target then: no torque step) to `pose`: first
        the probe (`command` holds `position` for `stand_up_probe_s`), then the move at
        `stand_up_loaded_scale` if the legs carry `stand_up_load_fraction` of the weight (a robot
        enabled standing on the floor: the move lifts or lowers all of it), else `stand_up_scale`."""
        np.copyto(self._enabled_at, position)
        np.copyto(self._stand_pose, pose)
        self.kind, self.t0, self.done, self.probing, self.probe_t0 = "stand_up", None, False, True, None

    def crouch(self, t: float, setpoints: Setpoints, state: RobotState) -> None:
        """From the last set-point sent (so the torque it held does not step) moving at the measured
        joint velocity, to the crouch below the measured pose (controller.moves.crouch_pose) plus the
        set-point's offset from it: the drives keep the torque they held, the pose goes down."""
        target = crouch_pose(
            self.robot, state.q[3:], float(state.q[2]), self.config.crouch_drop_m, np.empty_like(self._zero)
        )
        self._from_sent("crouch", t, setpoints, state, target, self.config.crouch_scale)

    def walk_out(self, t: float, setpoints: Setpoints, state: RobotState) -> None:
        """Out of the walk's final double support, like the crouch (from the last set-point sent, at the
        measured joint velocity, keeping its offset from the measured pose) to the squat's height and
        upright torso, the feet where they landed (controller.moves.squat_height_pose)."""
        target = squat_height_pose(self.robot, state.q[3:], float(state.q[2]), np.empty_like(self._zero))
        self._from_sent("walk_out", t, setpoints, state, target, self.config.walk_out_scale)

    def _from_sent(
        self, kind: str, t: float, setpoints: Setpoints, state: RobotState, pose: np.ndarray, scale: float
    ) -> None:
        pose += setpoints.position
        pose -= state.q[3:]
        self.start(kind, t, setpoints.position, state.v[3:], pose, scale)

    def command(self, t: float, setpoints: Setpoints, smoother: SetpointSmoother, loop: LegLoad | None = None) -> bool:
        """Sample the move at `t` into `setpoints` (filtered); True once it is over (holding its target).
        During the stand-up's probe `loop` gives the legs' load (`LegLoad.ground_load`)."""
        if self.probing:
            if self.probe_t0 is None:
                self.probe_t0 = t
            if t - self.probe_t0 < self.config.stand_up_probe_s - 1e-9:  # tick times are float sums
                hold_squat(setpoints, self._enabled_at, smoother)
                return False
            if loop is None:
                raise ValueError("the stand-up's probe needs the loop's load estimate")
            self._plan_stand_up(t, loop.ground_load)
        if self.t0 is None:
            self.t0 = t
            self.log[-1]["t_start"] = round(t, 6)
        finished = self.move.sample(t - self.t0, setpoints.position, setpoints.velocity)
        smoother.filter(setpoints)
        if finished and not self.done:
            self.done = True
            self.log[-1]["t_end"] = round(t, 6)
        return finished

    def _plan_stand_up(self, t: float, load: float) -> None:
        c = self.config
        loaded = load >= c.stand_up_load_fraction
        scale = c.stand_up_loaded_scale if loaded else c.stand_up_scale
        self.start("stand_up", t, self._enabled_at, self._zero, self._stand_pose, scale)
        self.log[-1] |= {"probe_s": round(t - self.probe_t0, 6), "load": round(load, 4), "loaded": loaded}

    def report(self) -> dict:
        return {
            "limits": {
                "max_velocity": list(self.config.max_velocity),
                "max_acceleration": list(self.config.max_acceleration),
                "max_jerk": list(self.config.max_jerk),
            },
            "plans": self.move.plans,
            "moves": list(self.log),
        }


def filter_report(smoother: SetpointSmoother, joint_names: tuple[str, ...]) -> dict:
    """What the Ruckig setpoint filter did: ticks passed unchanged, re-planned, rate-limited."""
    return {
        "updates": smoother.updates,
        "passed": smoother.passed,
        "replanned": smoother.updates - smoother.passed - smoother.failures,
        "failures": smoother.failures,
        "velocity_clips": dict(zip(joint_names, smoother.velocity_clip_counts.tolist())),
        "limits": {
            "max_velocity": list(smoother.config.max_velocity),
            "max_acceleration": list(smoother.config.max_acceleration),
            "max_jerk": list(smoother.config.max_jerk),
        },
    }


def hold_squat(setpoints: Setpoints, pose: np.ndarray, smoother: SetpointSmoother) -> None:
    setpoints.position[:] = pose
    setpoints.velocity[:] = 0.0
    setpoints.torque_offset[:] = 0.0
    smoother.filter(setpoints)


def blend_move(blend_s: float) -> JointMove:
    """A 1-DoF move of the blend weight 0 → 1 taking exactly `blend_s`: only the jerk limit binds
    (distance 1 = j T³ / 32 for the four equal jerk phases), velocity and acceleration limits are
    set twice above the profile's peaks (2 / T, 8 / T²)."""
    return JointMove([4.0 / blend_s], [16.0 / blend_s**2], [32.0 / blend_s**3])
