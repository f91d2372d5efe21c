"""Which feet are on the ground, from what the loop measures: joint torques and kinematics.

AMBER 3 has no foot force sensors, so the loop estimates the contact the controller's support set
follows. Ground forces F = (F_left, F_right) are the least-squares solution of the equation of
motion (paper eq. 2) with the drives' measured torques and the QP's last predicted q̈; they also give
the telemetry's measured ZMP. The touchdown's load solves it with q̈ = 0 (`static_force`).
Kinematics decide most transitions (a sole's lowest point `height` and its vertical velocity
`rising`, both relative to the other sole): a foot lifts off when it separates from a settled other
sole or is unloaded and `lift_m` up, touches down when back within `touch_m` of the ground, at rest
near it or loaded above `on_n` and stopped, and is never in contact above `max_height_m`.
The rules in full: docs/design.md §6, "The contact estimate".
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg.lapack

from amber_hil.robot.description import SIDES, RobotDescription
from amber_hil.robot.model_terms import ModelTermsPass


class ContactEstimator:
    def __init__(
        self,
        robot: RobotDescription,
        on_n: float = 40.0,
        off_n: float = 15.0,
        max_height_m: float = 0.02,
        lift_m: float = 0.002,
        touch_m: float = 2.0e-5,
        separation_mps: float = 0.008,
        settle_s: float = 0.03,
        landing_s: float = 0.1,
        period_s: float = 1.0e-3,
        rest_band_m: float = 1.0e-3,
        rest_mps: float = 0.005,
        roll_radps: float = 0.05,
        separation_band_m: float = 1.0e-3,
        loaded_landing_mps: float = 0.02,
        model_pass: ModelTermsPass | None = None,
    ) -> None:
        self.robot = robot
        # The model at the estimated state: the loop's pass, shared with the controller (one a tick)
        self.model_pass = ModelTermsPass(robot) if model_pass is None else model_pass
        self.on_n, self.off_n, self.max_height, self.lift_m = on_n, off_n, max_height_m, lift_m
        # touch_m: a few encoder counts of leg kinematics (1 count ≈ 2.6e-5 rad); the swing foot
        # lands at ≈ 0.02 m/s, so the landing is seen at most ~1 ms early.
        self.touch_m = touch_m
        # separation_mps: the trailing foot left at ≈ 0.017 m/s after a touchdown with the plant's
        # instantaneous impact map; two planted soles differ by µm/s.
        self.separation_mps = separation_mps
        # settle_s: a landing foot goes on sinking into the compliant floor and sole pads for about
        # the contact's time constant (the realistic plant: ~20 ms; 2 ms after its touchdown the soles
        # still moved apart at > 8 mm/s), so the soles-apart rule waits this long after a landing.
        self.settle_ticks = max(1, math.ceil(settle_s / period_s - 1e-9))
        # landing_s: for this long after a landing the soles-apart rule measures the rising (trailing)
        # foot against the other sole's sole point or heel, not its toe (below: the ledge's edge).
        self.landing_ticks = max(self.settle_ticks, math.ceil(landing_s / period_s - 1e-9))
        # rest_band_m, rest_mps: a sole that stopped this close to the ground is on it. The floor and
        # the sole pads are compliant: the stance sole, the height reference, sinks 0.1-0.4 mm under
        # load while a foot that just landed carries little yet (measured on the realistic plant with
        # 10 % less mass: a landed foot estimated 0.35-0.45 mm up for 100 ms), and encoder
        # quantisation adds ~0.1 mm; touch_m alone would miss those landings. A hovering foot is 2 mm up.
        self.rest_band_m, self.rest_mps = rest_band_m, rest_mps
        # roll_radps: a sole pitching faster than this is rolling (a heel landing settling flat, a toe
        # peel-off); its sole point then moves against the other sole although both are on the ground.
        self.roll_radps = roll_radps
        # separation_band_m: ... and only once its lowest point is this far above the other sole's:
        # a foot sinking 0.1-0.4 mm into the compliant floor moves the other one "up" by as much.
        self.separation_band_m = separation_band_m
        # loaded_landing_mps: a load seen by the torques lands a foot only once it has (nearly)
        # stopped descending: a swing foot braking before its landing looks up to ~26 N loaded
        # (its leg's inertia, absent from the quasi-static estimate) while still moving down at
        # ~0.04 m/s; a foot held by the ground stops within a few ms.
        self.loaded_landing_mps = loaded_landing_mps
        self.sole_roll_rate = np.zeros(2)  # sole pitch rate, rad/s
        self.edges = tuple((robot.toe_frame[s], robot.heel_frame[s]) for s in SIDES)
        nv = robot.nv
        self._JT = np.zeros((nv, 6))  # [J_Lᵀ J_Rᵀ]
        self._rhs = np.zeros(nv)
        self._JT_f = np.zeros((nv, 6), order="F")
        self._rhs_f = np.zeros((nv, 1), order="F")
        self._btau = np.zeros(nv)
        self.force = np.zeros(6)  # (Fx, Fz, τy) left, right, world axes at the sole points
        self.static_force = np.zeros(6)  # the same, from the quasi-static equation (q̈ = 0)
        self._legs_f = np.zeros((6, 6), order="F")
        self._legs_rhs = np.zeros((6, 1), order="F")
        self.contact = np.ones(2, dtype=bool)
        self.sole_height = np.zeros(2)  # sole points, world z (estimated base)
        self.low_height = np.zeros(2)  # lowest of sole point, toe, heel, world z (estimated base)
        self.heel_height = np.zeros(2)  # lower of sole point and heel: the soles-apart rule's reference
        self.sole_rate = np.zeros(2)  # sole points' vertical velocity, world (estimated base velocity)
        self.sole_x = np.zeros(2)
        self._was = np.ones(2, dtype=bool)
        self._both_down = self.settle_ticks  # updates in a row with both soles believed down
        # How far each sole stood above the other's lowest point when both last came down: a foot
        # on a higher floor (a step up) is that much "above" the other without leaving it, so the
        # soles-apart rule counts only what it rises beyond that.
        self._landed_above = np.zeros(2)

    def reset(self, contact: tuple[bool, bool] = (True, True)) -> None:
        """Start from the belief `contact` (left, right), as if it had held for a while."""
        self.contact[:] = contact
        self.force[:] = 0.0
        self._both_down = self.settle_ticks if all(contact) else 0
        self._landed_above[:] = 0.0  # standing: both on one floor

    def legs_normal_force(self) -> float:
        """The feet's total normal force from the joint rows alone of the last update's equation of
        motion, N. The base rows always put the whole weight on the feet (the model knows no
        harness), so `force` says "standing" for a robot hanging in the lab's support; the joint rows
        see only what the legs carry: a dangling leg's drives hold its own links (≈ 0), a standing
        robot's carry its weight. Each foot's wrench reaches only its own leg's three joints: a
        square system, solved in place (LAPACK dgesv); called only while standing before a walk."""
        self._legs_f[:] = self._JT[3:]
        self._legs_rhs[:, 0] = self._rhs[3:]
        _, _, x, info = scipy.linalg.lapack.dgesv(self._legs_f, self._legs_rhs, overwrite_a=1, overwrite_b=1)
        if info != 0:  # a straight leg (singular): no estimate
            return 0.0
        return float(x[1, 0] + x[4, 0])

    def update(self, q: np.ndarray, v: np.ndarray, torque: np.ndarray, qdd: np.ndarray | None) -> np.ndarray:
        model = self.model_pass
        terms = model.at(q, v)
        for i, side in enumerate(SIDES):
            J = terms.sole_jacobian[side]  # sagittal rows x, z, pitch
            self._JT[:, 3 * i : 3 * i + 3] = J.T
            pose = terms.sole_pose[side]
            self.sole_x[i], self.sole_height[i] = pose[0], pose[1]
            toe, heel = self.edges[i]
            z_toe = model.frame_height(toe)
            z_heel = model.frame_height(heel)
            self.low_height[i] = min(pose[1], z_toe, z_heel)
            self.heel_height[i] = min(pose[1], z_heel)
            self.sole_rate[i] = J[1] @ v
            self.sole_roll_rate[i] = J[2] @ v
        h = terms.H
        rhs = self._rhs
        self._btau[3:] = torque
        # Touchdown's load: the quasi-static forces (h − Bτ alone). The QP's q̈ assumes its own
        # support set, so with it a foot the QP believes swinging is "explained" unloaded even when
        # the ground holds it (a foot landing early on a higher floor: ≈ 0 N against 73-124 N; with
        # q̈ = 0 it reads 47-130 N). What q̈ = 0 leaves out, the swinging leg's own inertia, is
        # what `loaded_landing_mps` guards against.
        rhs[:] = h
        rhs -= self._btau
        self._solve(rhs, self.static_force)
        if qdd is not None:
            rhs += terms.D @ qdd
            self._solve(rhs, self.force)
        else:
            self.force[:] = self.static_force
        was = self._was
        was[:] = self.contact
        for i in (0, 1):
            fz = self.force[3 * i + 1]
            fz_static = self.static_force[3 * i + 1]
            other = 1 - i
            ref, ref_rate = (self.sole_height[other], self.sole_rate[other]) if was[other] else (0.0, 0.0)
            height = self.low_height[i] - ref
            rising = self.sole_rate[i] - ref_rate
            if height > self.max_height:
                self.contact[i] = False
            elif was[i]:
                # Lift-off needs the foot unloaded AND off the ground: an unloaded foot that is still
                # down (the controller is releasing it) stays a contact. Off the ground means its lowest
                # point, as for a touchdown: a foot pitched on its toe or heel is still on the ground
                # (with the sole point 2 mm up and the toe down, the sole-point test saw a lift and the
                # touchdown test a landing in the next tick; docs/robustness.md, joint friction).
                self.contact[i] = not (fz < self.off_n and height > self.lift_m)
            else:
                # Touchdown: back at the ground (kinematics see the landing the tick it happens;
                # the torques only once the controller has reacted to it) or loaded, and not leaving.
                stopped_near = height < self.rest_band_m and abs(rising) < self.rest_mps
                loaded = fz_static > self.on_n and rising > -self.loaded_landing_mps
                self.contact[i] = rising < self.separation_mps and (height < self.touch_m or stopped_near or loaded)
        rolling = max(abs(self.sole_roll_rate[0]), abs(self.sole_roll_rate[1])) > self.roll_radps
        if self._both_down >= self.settle_ticks and self.contact[0] and self.contact[1] and not rolling:
            # Two flat soles on the ground do not move apart: the one rising relative to the other
            # has left it (the trailing foot after a touchdown impulse, a swing foot lifting). Not
            # right after a landing: then the landing foot is the one still moving.
            rising = self.sole_rate[0] - self.sole_rate[1]
            riser = 0 if rising > 0 else 1
            # Right after a landing: the rising foot's lowest point against the other (landed) sole's
            # sole point or heel, not its toe. A foot landing on its heel stands on its heel, but one
            # whose toe is over a ledge's edge tips toe-down past the ground (the -2 cm step: 10.7 mrad,
            # toe 2.2 mm below the ground 54 ms after the landing) and made the loaded trailing foot
            # look 2.2 mm up (docs/robustness.md, "Stepping down"). Later in the double support the
            # lowest point, as before: that is when a swing foot lifts.
            other = 1 - riser
            ref = self.heel_height[other] if self._both_down < self.landing_ticks else self.low_height[other]
            above = self.low_height[riser] - ref - self._landed_above[riser]
            if abs(rising) > self.separation_mps and above > self.separation_band_m:
                self.contact[riser] = False
        both = self.contact[0] and self.contact[1]
        if both and self._both_down == 0:
            self._landed_above[0] = max(0.0, self.low_height[0] - self.low_height[1])
            self._landed_above[1] = max(0.0, self.low_height[1] - self.low_height[0])
        self._both_down = self._both_down + 1 if both else 0
        return self.contact

    def _solve(self, rhs: np.ndarray, out: np.ndarray) -> None:
        # Least squares by LAPACK's QR (dgels) on preallocated Fortran copies: the solution
        # np.linalg.lstsq (SVD) gives for this full-rank 9×6 system, at a fraction of its overhead.
        self._JT_f[:] = self._JT
        self._rhs_f[:, 0] = rhs
        _, x, info = scipy.linalg.lapack.dgels(self._JT_f, self._rhs_f, overwrite_a=1, overwrite_b=1)
        if info == 0:
            out[:] = x[:6, 0]
        else:  # rank-deficient (never seen on AMBER 3's legs): the minimum-norm solution
            out[:] = np.linalg.lstsq(self._JT, rhs, rcond=None)[0]

    def zmp(self) -> float:
        """ZMP of the estimated forces (world x), NaN when no foot carries load."""
        fz = self.force[1] + self.force[4]
        if fz <= self.off_n:
            return float("nan")
        # Per foot: x_sole·Fz − τy about the sole point; summed over the feet (DS: tuning-facts formula).
        m = (self.sole_x[0] * self.force[1] - self.force[2]) + (self.sole_x[1] * self.force[4] - self.force[5])
        return float(m / fz)
