"""Model terms the controller and the plant share, as free functions over (description, data).

Notation of the paper, eq. (2): D(q) q̈ + H(q, q̇) = B u + J_hᵀ F, with F = (F_x, F_z, τ_y) per foot in
contact, the ground's reaction on the sole point under the ankle, in world-aligned axes. Positive
τ_y is a moment about +y; the ZMP of one foot is x_sole − τ_y / F_z (paper eq. 1).

Sagittal rows of a LOCAL_WORLD_ALIGNED 6-D frame quantity are [0, 2, 4]: x, z, pitch about y.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from amber_hil.robot.description import RobotDescription

SAGITTAL = np.array([0, 2, 4])
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass
class ModelTerms:
    """Scratch for one evaluation of the model at (q, v); filled in place by `compute_terms`."""

    D: np.ndarray  # (nv, nv) mass matrix, armature included
    H: np.ndarray  # (nv,) C q̇ + G
    sole_jacobian: dict[str, np.ndarray]  # side -> (3, nv)
    sole_drift: dict[str, np.ndarray]  # side -> (3,) J̇ q̇ (classical acceleration at zero q̈)
    sole_pose: dict[str, np.ndarray]  # side -> (3,) x, z, pitch of the sole frame
    com: np.ndarray  # (2,) x, z
    com_velocity: np.ndarray  # (2,)
    com_jacobian: np.ndarray  # (2, nv)
    com_drift: np.ndarray  # (2,) J̇_com q̇

    @classmethod
    def empty(cls, robot: RobotDescription) -> ModelTerms:
        nv = robot.nv
        return cls(
            D=np.zeros((nv, nv)),
            H=np.zeros(nv),
            sole_jacobian={s: np.zeros((3, nv)) for s in robot.sole_frame},
            sole_drift={s: np.zeros(3) for s in robot.sole_frame},
            sole_pose={s: np.zeros(3) for s in robot.sole_frame},
            com=np.zeros(2),
            com_velocity=np.zeros(2),
            com_jacobian=np.zeros((2, nv)),
            com_drift=np.zeros(2),
        )


def frame_pitch(data: pin.Data, frame_id: int) -> float:
    """Pitch about +y of a frame (planar robot: the rotation is about y only)."""
    R = data.oMf[frame_id].rotation
    return float(np.arctan2(R[0, 2], R[0, 0]))


def compute_terms(robot: RobotDescription, data: pin.Data, q: np.ndarray, v: np.ndarray, out: ModelTerms) -> ModelTerms:
    """Fill `out` with D, H, sole Jacobians/drifts/poses and COM terms at (q, v).

    Written for the 1 kHz tick: each Pinocchio result is converted to numpy once (a Motion's
    `.vector`, a placement's `.homogeneous`) and the sagittal rows are taken as strided views
    ([0:5:2] = rows 0, 2, 4), so no fancy-indexing copies are made. Of `data.oMf` only the sole
    frames are updated.
    """
    model = robot.model
    zero = _zeros(model.nv)
    # Kinematics at zero acceleration: classical accelerations are then the drifts J̇ q̇.
    pin.forwardKinematics(model, data, q, v, zero)
    pin.computeJointJacobians(model, data, q)
    out.D[:] = pin.crba(model, data, q)
    out.H[:] = pin.nonLinearEffects(model, data, q, v)
    for side, fid in robot.sole_frame.items():
        M = pin.updateFramePlacement(model, data, fid).homogeneous
        out.sole_jacobian[side][:] = pin.getFrameJacobian(model, data, fid, _LWA)[0:5:2]
        acc = pin.getFrameClassicalAcceleration(model, data, fid, _LWA).vector
        drift = out.sole_drift[side]
        drift[0], drift[1], drift[2] = acc[0], acc[2], acc[4]  # linear x, linear z, angular y
        pose = out.sole_pose[side]
        pose[0], pose[1] = M[0, 3], M[2, 3]
        pose[2] = math.atan2(M[0, 2], M[0, 0])  # frame_pitch, from the same rotation
    pin.centerOfMass(model, data, q, v, zero)
    c, vc, ac = data.com[0], data.vcom[0], data.acom[0]
    out.com[0], out.com[1] = c[0], c[2]
    out.com_velocity[0], out.com_velocity[1] = vc[0], vc[2]
    out.com_drift[0], out.com_drift[1] = ac[0], ac[2]
    Jcom = pin.jacobianCenterOfMass(model, data, q, False)
    out.com_jacobian[0] = Jcom[0]
    out.com_jacobian[1] = Jcom[2]
    return out


class ModelTermsPass:
    """`ModelTerms` at (q, v), with one Pinocchio evaluation per distinct pitch, joints and their rates.

    The base's x and z are prismatic joints along world axes at the root of a planar robot under
    uniform gravity, so D, H, the Jacobians and the drifts J̇q̇ do not depend on where the base is
    or how fast it translates (D and the Jacobians' base columns are constant in x, z; the Coriolis
    terms of ẋ, ż cancel; tested). The pass evaluates the model at x = z = ẋ = ż = 0 and shifts only
    the COM, its velocity and the sole poses. So the loop's state estimate (which needs the soles
    relative to the base), its contact estimate and the controller (world frame) share one
    evaluation a tick. `terms` is filled in place; its matrices are the evaluation's own arrays.
    """

    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        self.data = robot.new_data()
        self._local = ModelTerms.empty(robot)  # at x = z = ẋ = ż = 0
        local = self._local
        self.terms = ModelTerms(
            D=local.D,
            H=local.H,
            sole_jacobian=local.sole_jacobian,
            sole_drift=local.sole_drift,
            sole_pose={s: np.zeros(3) for s in robot.sole_frame},
            com=np.zeros(2),
            com_velocity=np.zeros(2),
            com_jacobian=local.com_jacobian,
            com_drift=local.com_drift,
        )
        self._q = np.zeros(robot.nq)
        self._v = np.zeros(robot.nv)
        self._evaluated = b""
        self._base_z = 0.0

    def at(self, q: np.ndarray, v: np.ndarray) -> ModelTerms:
        """The terms at (q, v); Pinocchio runs only if pitch, joints or their rates changed, bit for bit."""
        key = q[2:].tobytes() + v[2:].tobytes()
        if key != self._evaluated:
            self._q[2:] = q[2:]
            self._v[2:] = v[2:]
            compute_terms(self.robot, self.data, self._q, self._v, self._local)
            self._evaluated = key
        x, z, vx, vz = float(q[0]), float(q[1]), float(v[0]), float(v[1])
        local, out = self._local, self.terms
        for side, pose in out.sole_pose.items():
            p = local.sole_pose[side]
            pose[0], pose[1], pose[2] = p[0] + x, p[1] + z, p[2]
        out.com[0], out.com[1] = local.com[0] + x, local.com[1] + z
        out.com_velocity[0], out.com_velocity[1] = local.com_velocity[0] + vx, local.com_velocity[1] + vz
        self._base_z = z
        return out

    def frame_height(self, frame_id: int) -> float:
        """World z of a frame at the last (q, v) (placed on demand: of the frames only the soles are)."""
        return float(pin.updateFramePlacement(self.robot.model, self.data, frame_id).translation[2]) + self._base_z


_ZEROS: dict[int, np.ndarray] = {}


def _zeros(n: int) -> np.ndarray:
    """A shared read-only zero vector (Pinocchio only reads its acceleration argument)."""
    z = _ZEROS.get(n)
    if z is None:
        z = _ZEROS[n] = np.zeros(n)
        z.flags.writeable = False
    return z


def contact_jacobian(terms: ModelTerms, contacts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Stacked J_h (3k, nv) and J̇_h q̇ (3k,) of the feet in `contacts`, in that order."""
    if not contacts:
        nv = terms.D.shape[0]
        return np.zeros((0, nv)), np.zeros(0)
    J = np.vstack([terms.sole_jacobian[s] for s in contacts])
    drift = np.concatenate([terms.sole_drift[s] for s in contacts])
    return J, drift


def constrained_dynamics(
    robot: RobotDescription,
    data: pin.Data,
    q: np.ndarray,
    v: np.ndarray,
    tau: np.ndarray,
    terms: ModelTerms,
    contacts: Sequence[str],
    stabilisation: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """q̈ and contact forces F (3 per foot in `contacts`) of eq. (2) with J_h q̈ + J̇_h q̇ = −stabilisation.

    `terms` must have been computed at (q, v). `tau` are the six joint torques. `stabilisation`
    (3k,) is the Baumgarte term the plant adds to hold drift (None: exact eq. 13).
    """
    u_full = robot.actuation @ tau
    if not contacts:
        qdd = np.linalg.solve(terms.D, u_full - terms.H)
        return qdd, np.zeros(0)
    J, drift = contact_jacobian(terms, contacts)
    # Pinocchio's KKT forwardDynamics imposes J q̈ + γ = 0, so γ is the drift itself (checked in tests).
    gamma = drift if stabilisation is None else drift + stabilisation
    qdd = pin.forwardDynamics(robot.model, data, q, v, u_full, J, gamma, 0.0)
    return np.array(qdd), np.array(data.lambda_c)


def impact_map(
    robot: RobotDescription,
    data: pin.Data,
    q: np.ndarray,
    v_minus: np.ndarray,
    terms: ModelTerms,
    contacts: Sequence[str],
) -> tuple[np.ndarray, np.ndarray]:
    """Plastic impact (restitution 0) onto the feet in `contacts`: v⁺ with J_h v⁺ = 0, and the impulse."""
    J, _ = contact_jacobian(terms, contacts)
    v_plus = pin.impulseDynamics(robot.model, data, q, v_minus, J, 0.0, 0.0)
    return np.array(v_plus), np.array(data.impulse_c)
