"""Joint moves: time-optimal, synchronised, jerk-limited trajectories of the six joints (Ruckig).

A move goes from a start state (position, velocity, zero acceleration) to a target pose at rest. It is
planned once with Ruckig's offline `calculate` (one `Trajectory`, every joint arriving together at the
slowest joint's minimum time: `Synchronization.Time`) and then sampled at the time since its start,
one `at_time` per tick: no allocation per tick beyond the lists the binding returns. The limits are
the drives' own ([moves], docs/drives.md "Limits of the moves") times a per-move scale. Used by the
loop's stand-up at enable, the blend into the walk, the move out of it to the squat's height and the
crouch on an operator stop (loop/behaviour.py, docs/design.md §3 "Moves"); `crouch_pose` and
`hip_height` are the leg IK of the last two (the feet stay where they are).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
import ruckig

from amber_hil.schema.controller import MovesConfig

if TYPE_CHECKING:
    from amber_hil.robot.description import RobotDescription


class MoveError(RuntimeError):
    """Ruckig found no trajectory for the move (the message gives its result and the states)."""


class JointMove:
    """One n-DoF offline Ruckig planner and the trajectory of its last `plan`."""

    def __init__(self, max_velocity, max_acceleration, max_jerk) -> None:
        self.v_max = np.asarray(max_velocity, dtype=float).copy()
        self.a_max = np.asarray(max_acceleration, dtype=float).copy()
        self.j_max = np.asarray(max_jerk, dtype=float).copy()
        n = self.v_max.size
        if not (self.a_max.size == n and self.j_max.size == n and n > 0):
            raise ValueError("move limits: velocity, acceleration and jerk need one value per joint each")
        if not (np.all(self.v_max > 0) and np.all(self.a_max > 0) and np.all(self.j_max > 0)):
            raise ValueError("move limits must be > 0")
        self.n = n
        self._ruckig = ruckig.Ruckig(n)
        self._input = ruckig.InputParameter(n)
        self._input.synchronization = ruckig.Synchronization.Time
        self._trajectory = ruckig.Trajectory(n)
        self.start = np.zeros(n)
        self.target = np.zeros(n)
        self.duration = 0.0
        self.scale = 1.0
        self.plans = 0  # trajectories planned (a re-plan is a plan)

    @classmethod
    def from_config(cls, config: MovesConfig) -> JointMove:
        return cls(config.max_velocity, config.max_acceleration, config.max_jerk)

    def plan(self, position: np.ndarray, velocity: np.ndarray, target: np.ndarray, scale: float = 1.0) -> float:
        """Plan the move from (position, velocity) to `target` at rest at `scale` times the limits;
        returns its duration, s. The start velocity is clipped to the scaled velocity limit (a
        drive's measured velocity carries noise; Ruckig would otherwise plan a brake profile first)."""
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"move scale must be in (0, 1], got {scale!r}")
        inp = self._input
        v_max = self.v_max * scale
        inp.max_velocity = v_max
        inp.max_acceleration = self.a_max * scale
        inp.max_jerk = self.j_max * scale
        inp.current_position = position
        inp.current_velocity = np.clip(velocity, -v_max, v_max)
        inp.current_acceleration = np.zeros(self.n)
        inp.target_position = target
        inp.target_velocity = np.zeros(self.n)
        inp.target_acceleration = np.zeros(self.n)
        try:
            result = self._ruckig.calculate(inp, self._trajectory)
        except ruckig.RuckigError as exc:
            raise MoveError(f"no move from {np.round(position, 4)} to {np.round(target, 4)}: {exc}") from None
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise MoveError(f"no move from {np.round(position, 4)} to {np.round(target, 4)}: Ruckig {result}")
        np.copyto(self.start, position)
        np.copyto(self.target, target)
        self.scale = scale
        self.duration = float(self._trajectory.duration)
        self.plans += 1
        return self.duration

    def sample(self, t: float, position: np.ndarray, velocity: np.ndarray) -> bool:
        """Write the trajectory's position and velocity at `t` s after the start (the target at rest
        from the end on); True once the move is over."""
        if t >= self.duration:
            np.copyto(position, self.target)
            velocity[:] = 0.0
            return True
        p, v, _ = self._trajectory.at_time(max(t, 0.0))
        position[:] = p
        velocity[:] = v
        return False

    def independent_min_durations(self) -> list[float]:
        """Each joint's own minimum time for the last plan (the move takes the largest)."""
        return list(self._trajectory.independent_min_durations)


def crouch_pose(
    robot: RobotDescription, joints: np.ndarray, pitch: float, drop_m: float, out: np.ndarray
) -> np.ndarray:
    """The crouch from `joints` (model order) with the torso at `pitch`: the hip `drop_m` lower, both
    ankles where they are (the feet do not slide, whether side by side or a step apart), the soles'
    pitch kept (`move_hip`)."""
    return move_hip(robot, joints, pitch, 0.0, -drop_m, out)


def squat_height_pose(robot: RobotDescription, joints: np.ndarray, pitch: float, out: np.ndarray) -> np.ndarray:
    """The move out of the walk's final double support: the hip at the squat's height above the
    ankles (the robot file's [initial_pose], their mean) and the torso upright as in the squat, the
    hip's x kept (the COM stays where the walk's final double support put it: a horizontal shift
    would rock the robot on the drives' PD, a mode they barely damp), both feet where they landed,
    the soles' pitch in the world kept (`move_hip`)."""
    dz = _ankles(robot, joints, pitch)[:, 1].mean() - _ankles(robot, robot.initial_pose_rad, 0.0)[:, 1].mean()
    return move_hip(robot, joints, pitch, 0.0, float(dz), out, pitch_to=0.0)


def hip_height(robot: RobotDescription, joints: np.ndarray, pitch: float) -> float:
    """The hip's height above the two ankle joints (their mean), torso at `pitch`, m."""
    return -float(_ankles(robot, joints, pitch)[:, 1].mean())


def _ankles(robot: RobotDescription, joints: np.ndarray, pitch: float) -> np.ndarray:
    """(x, z) of the left and right ankle joints relative to the hip, world axes, torso at `pitch`."""
    data = robot.new_data()
    q = np.zeros(robot.nq)
    q[2] = pitch
    q[3:] = joints
    pin.forwardKinematics(robot.model, data, q)
    ids = [robot.model.getJointId(robot.joint_names[i]) for i in (2, 5)]
    return np.array([data.oMi[i].translation[[0, 2]] for i in ids])


def move_hip(
    robot: RobotDescription,
    joints: np.ndarray,
    pitch: float,
    dx_m: float,
    dz_m: float,
    out: np.ndarray,
    pitch_to: float | None = None,
) -> np.ndarray:
    """The joints with the hip moved by (dx_m, dz_m) (world axes, torso at `pitch`, then at `pitch_to`,
    default the same) and both ankles where they are: in the hip's frame each ankle moves by
    (−dx_m, −dz_m). The soles' pitch in the world is kept: it is the torso's plus the leg's hip + knee
    + ankle (the chain's angles add up in the sagittal plane, docs/design.md §2), so the new ankle is
    the old sum + pitch − pitch_to minus the new hip + knee, and flat feet stay flat. Per leg, Newton
    on the ankle joint's position relative to the hip over (hip, knee), Pinocchio forward kinematics:
    a transition, not the tick. Newton starts with the knee bent at least 0.3 rad and takes steps of
    at most 0.2 rad, so a leg near straight (the trailing leg of a double support) converges on the
    bent branch, knee >= 0."""
    model, data = robot.model, robot.new_data()
    pitch_to = pitch if pitch_to is None else pitch_to
    targets = _ankles(robot, joints, pitch) - (dx_m, dz_m)
    q = np.zeros(robot.nq)
    q[2] = pitch_to
    q[3:] = joints
    np.copyto(out, joints)
    what = f"the hip moved by ({dx_m:.4f}, {dz_m:.4f}) m from {np.round(joints, 4)}"
    for leg, target in zip((0, 3), targets):
        ankle = model.getJointId(robot.joint_names[leg + 2])
        q[4 + leg] = max(q[4 + leg], 0.3)
        for _ in range(50):
            pin.computeJointJacobians(model, data, q)
            pin.forwardKinematics(model, data, q)
            err = target - data.oMi[ankle].translation[[0, 2]]
            if np.abs(err).max() < 1e-9:
                break
            jac = pin.getJointJacobian(model, data, ankle, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            step = np.linalg.solve(jac[[0, 2], 3 + leg : 5 + leg], err)
            q[3 + leg : 5 + leg] += step * min(1.0, 0.2 / max(np.abs(step).max(), 1e-12))
        else:
            raise MoveError(f"no pose with {what}: the leg cannot reach")
        if not robot.limits.position_rad[leg + 1, 0] <= q[4 + leg] <= robot.limits.position_rad[leg + 1, 1]:
            raise MoveError(f"{what} puts a knee at {q[4 + leg]:.3f} rad")
        out[leg : leg + 2] = q[3 + leg : 5 + leg]
        out[leg + 2] = joints[leg : leg + 3].sum() + pitch - pitch_to - out[leg : leg + 2].sum()
    return out
