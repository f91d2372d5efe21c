"""Hybrid rigid-body dynamics of the simulated AMBER 3: flat-foot contacts, impacts, honest unilaterality.

This is the plant's physics, usable in-process without CAN (the closed-loop walk of the controller
runs it directly). docs/design.md §5; the contact model is the paper's eq. (2) with the holonomic
constraints (11, 13) of every foot in contact, plus a Baumgarte drift term.

Public API
----------
``PlantConfig(...)`` (`amber_hil.schema.plant`)
    Frozen, validated configuration: the robot file's ``[plant]`` table.
``HybridPlant(robot, config=PlantConfig())``
    ``.reset(q, v=None, contact=None)``     state and contact set (default: soles within 1 mm of the
                                          ground and flat are in contact); clears events and fall.
    ``.step(tau, duration_s) -> list[PlantEvent]``
                                          joint torques (6, model order) held for whole sub-steps.
    ``.advance(duration_s, source) -> list[PlantEvent]``
                                          same, with ``source.joint_torque(t, q, v, out)`` asked for
                                          the torques at every sub-step (the emulated drives' loop).
    ``.t, .q, .v`` (copies are the caller's business: arrays are the plant's own, read-only by contract),
    ``.contact`` bool[2] (left, right), ``.contact_force`` (6,) (Fx, Fz, τy) left then right of the
    last sub-step, ``.cop(side)`` world x of a contact foot's CoP (nan in the air),
    ``.fallen``, ``.fall`` (`Fall(reason, t)` or None), ``.events`` (list of `PlantEvent`),
    ``.counters`` (event kind → count, and ``"<kind>_substeps"`` → sub-steps spent in violation),
    ``.last_impact`` (`Impact`: v⁻, v⁺, impulse of the latest touchdown or push),
    ``.robot`` (the plant's own, possibly mass-scaled, description), ``.ground_height(x)``,
    ``.torso_pitch``, ``.torso_pitch_rate``, ``.push_log`` (pushes applied: t, impulse).

Physics, and what happens after a violation
-------------------------------------------
- Integration: symplectic (semi-implicit) Euler at ``substep_s``: v ← v + h q̈(q, v), then q ← q + h v
  (every joint of the planar model is prismatic or revolute, so q + h v is exact on the manifold).
- A foot in contact is 3 planar constraints on its sole point (x, z, pitch), anchored where it
  touched down: J q̈ + J̇ q̇ = −(k_d J q̇ + k_p e), e = sole pose − anchor (Baumgarte).
- Lift-off: a contact whose normal force F_z would be below ``liftoff_force_n`` is released (the most
  negative first) and the sub-step re-solved without it: F_z ≥ 0 therefore holds for every force
  the plant applies. A nearly unloaded contact — F_z below ``unloaded_weight_fraction`` of the
  robot's weight (default 1 %) — whose force is outside the friction cone or whose CoP is outside
  the sole is released too (a lift-off whose event gives the reason): with almost no load a foot
  cannot hold friction and simply unloads (F_z goes to 0 continuously at a lift-off, F_x need not).
- Touchdown: a swing foot whose sole, toe or heel reaches the ground moving down, with the sole pitch
  within ``touchdown_pitch_tol_rad`` of the (flat) ground and toe and heel over the same ground
  height, becomes a contact through the plastic impact map (restitution 0), jointly with the feet
  already in contact. A real impact is not instantaneous: it lasts ``impact_duration_s`` = T, and over
  T each stance foot keeps carrying its pre-impact contact force F. So a foot's *net* impulse is
  Λ + F·T (Λ the rigid map's impulse; F = 0 for the landing foot). A stance foot stays in contact
  only if its net impulse is compressive, inside the friction cone and has its CoP inside the sole;
  otherwise it lifts off and the impact is re-solved without it (as does a landing foot whose net
  impulse would pull, or a nearly unloaded one outside cone/sole; a loaded landing foot outside them
  is a slip/tip). No net pulling impulse is ever applied. The touchdown event reports v_z and the
  net impulses; `Impact.net_impulse` holds them. Default T = 5 ms: a rubber-soled foot on a hard
  floor is a spring of order 10⁵–10⁶ N/m per sole; with the landing's effective mass (a few to
  ~20 kg in this chain: Λ_z / |v_z|) the contact's half-period π√(m/k) is ≈ 5–40 ms, and 5 ms is
  its short end, i.e. the least stance load credited. With it a swing-only landing of the
  squat keeps the stance foot up to ≈ 0.035 m/s, a 0.5 m/s landing still lifts it (tests).
  The velocity jump is Λ alone; F·T is the continuous contact force the integrator applies and
  checks over the following sub-steps. A pushed robot's contacts go through the same rule.
- Any other ground penetration by a foot (landing on the heel/toe edge, a sole not flat enough,
  a toe against the riser of a ground step) is a *tip* — the foot would rotate about its edge, which
  this flat-foot model does not represent.
- Every sub-step (and every impact's net impulse) checks the friction cone |F_x| ≤ μ F_z (*slip*) and
  the CoP inside [heel, toe] of that sole, a·F_z ≤ −τ_y ≤ b·F_z (*tip*). A violation is an event
  (recorded at its onset, its duration counted in sub-steps). Then ``slip_action``/``tip_action``
  decides: ``"fall"`` (default) ends the run, reason ``"slip"``/``"tip"`` — this plant does not model
  sliding or foot rotation, so continuing would apply forces no ground could; ``"continue"`` keeps
  the rigid contact (for debugging a controller), the forces it needed being reported and counted.
- Impact window: for T after an impact each foot in it is judged by its cumulative impulse
  C = Λ + F_pre·T + ∫(F − F_pre) dt instead of its instantaneous force (a landing foot's
  continuous force may pull for a moment while the impact still presses it); C must stay
  compressive, in the cone and the sole, else the foot lifts off. At the window's end C is the
  whole impulse the ground gave over it, so no net pull is applied over any impact.
- Fall: hip height above the ground under it outside ``torso_height_range_m``, torso pitch outside
  ``torso_pitch_range_rad``, or a knee or the hip below the ground end the run (reason, time).
- After a fall (reported once: reason, time; no more events) the plant goes on simulating a simple
  honest fall, so the IMU and encoders show it as on the robot: the joints lock where they are
  (as held), and the robot is one rigid body pivoting on a sole edge on the ground — the front-most
  toe to fall forward, the rear-most heel to fall backward. At the fall, the pivot is a plastic
  impact: ω = L_P / I_P (angular momentum about P kept; the direction whose ω the momentum keeps,
  else the one gravity's moment about the edge turns it to; neither: it rests on its soles, e.g. a
  collapse absorbed by the flat soles). Then I_P θ̈ = m g (x_com − x_P) (semi-implicit Euler), until
  a knee, the hip or the torso's IMU point reaches the ground: it lies still there. Back onto the
  flat sole, or another sole edge touching, is a new pivot impact. Not modelled: limp joints
  folding further, bouncing, sliding.

Disturbances (each reported as an event of kind ``"push"`` or listed in the plant's `describe()`):
``pushes`` (time, horizontal impulse in N·s on the torso COM; ``duration_s`` 0 → a velocity jump
D⁻¹ J_pᵀ p projected onto the contacts by the same plastic impact map, > 0 → a constant force
p/duration over that window), ``mass_scale``/``inertia_scale`` (the plant builds its own scaled
model; the controller's model is untouched), and a ground step (x ≥ ``ground_step_x_m`` → ground at
``ground_step_height_m``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pinocchio as pin

from amber_hil.robot.description import SIDES, RobotDescription
from amber_hil.robot.model_terms import ModelTerms, impact_map
from amber_hil.schema.plant import PlantConfig, Push  # noqa: F401 (Push: the plant's disturbance type)

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
EVENT_KINDS = ("touchdown", "liftoff", "slip", "tip", "fall", "push")
# Numerical slack on the unilateral checks: forces come from a linear solve (~1e-10 relative).
_FORCE_TOL_N = 1e-6
# A stance sole's toe/heel may sit this far below its anchor height (Baumgarte transients).
_EDGE_TOL_M = 1e-3
_NO_FORCE = [0.0, 0.0, 0.0]


@dataclass(frozen=True)
class PlantEvent:
    """Something the plant did or detected: kind in `EVENT_KINDS`, side "left"/"right" or "" (body)."""

    t: float
    kind: str
    side: str
    detail: str


@dataclass(frozen=True)
class Fall:
    reason: str
    t: float


@dataclass(frozen=True)
class Impact:
    """One plastic impact at configuration q: D (v⁺ − v⁻) = J_hᵀ Λ (+ J_pᵀ p for a push), J_h v⁺ = 0.

    `sides` are the feet in contact after it; Λ has 3 entries (Fx, Fz, τy impulses) per side.
    `net_impulse` is what the ground gives each of those feet over the impact's duration T:
    Λ plus T times the foot's pre-impact contact force (zero for a landing foot).
    """

    t: float
    cause: str  # "touchdown" or "push"
    sides: tuple[str, ...]
    q: np.ndarray
    v_minus: np.ndarray
    v_plus: np.ndarray
    impulse: np.ndarray
    net_impulse: np.ndarray


@dataclass
class _FallMotion:
    """The fallen robot, joints locked, rotating by `theta` about `pivot` (x, z) (see `_start_fall_motion`)."""

    pivot: np.ndarray
    sign: float  # +1 forward (pitch increasing), -1 backward, 0 at rest
    inertia: float  # about the pivot, kg·m²
    mg: float
    omega: float
    theta: float
    hip0: np.ndarray  # hip point − pivot at theta = 0
    pitch0: float
    com0: np.ndarray
    points0: np.ndarray  # (k, 2) body points, then other sole edges, − pivot
    n_bodies: int = 0


class TorqueSource(Protocol):
    """Joint torques at every sub-step (the emulated drives' own loop, sim_plant.drives)."""

    def joint_torque(self, t: float, q: np.ndarray, v: np.ndarray, out: np.ndarray) -> None: ...


def scaled_robot(robot: RobotDescription, mass_scale: float, inertia_scale: float) -> RobotDescription:
    """A copy of `robot` whose link masses and rotational inertias are scaled (model mismatch)."""
    if mass_scale == 1.0 and inertia_scale == 1.0:
        return robot
    model = robot.model.copy()
    for i in range(1, model.njoints):
        inertia = model.inertias[i]
        model.inertias[i] = pin.Inertia(inertia.mass * mass_scale, inertia.lever, inertia.inertia * inertia_scale)
    return dataclasses.replace(robot, model=model, total_mass=float(sum(x.mass for x in model.inertias)))


def _reach_from_hip(model: pin.Model, joint: int, offset: np.ndarray) -> float:
    """Upper bound on the distance from the hip point (x, z) = (q_x, q_z) to a point `offset` on `joint`.

    The planar base is PX → PZ → RY at the origin (q = x, z, pitch, ...), so the RY joint's origin is
    the hip point; every joint from there to `joint` is revolute, so the distance is at most the sum
    of the link offsets (triangle inequality). Raises if the model is not built that way.
    """
    base = [model.joints[i].shortname() for i in (1, 2, 3)]
    if base != ["JointModelPX", "JointModelPZ", "JointModelRY"] or any(
        np.any(model.jointPlacements[i].translation != 0.0) for i in (1, 2, 3)
    ):
        raise ValueError(f"the plant needs a planar base PX -> PZ -> RY at the origin (q = x, z, pitch, ...), got {base}")
    reach = float(np.linalg.norm(offset))
    while joint > 3:
        if not model.joints[joint].shortname().startswith("JointModelR"):
            raise ValueError(f"joint {model.names[joint]!r} between the hip and a leg point must be revolute")
        reach += float(np.linalg.norm(model.jointPlacements[joint].translation))
        joint = model.parents[joint]
    if joint != 3:
        raise ValueError("the legs must hang from the base's pitch joint")
    return reach


class HybridPlant:
    """AMBER 3 with rigid flat-foot contacts; see the module docstring for the model and the API."""

    def __init__(self, robot: RobotDescription, config: PlantConfig | None = None) -> None:
        self.config = config or PlantConfig()
        self.robot = scaled_robot(robot, self.config.mass_scale, self.config.inertia_scale)
        self._toe_m, self._heel_m = self.robot.sole.toe_m, self.robot.sole.heel_m  # the URDF's sole
        self._model = self.robot.model
        self._data = self._model.createData()
        self._terms = ModelTerms.empty(self.robot)  # only sole Jacobians are filled: for impact_map
        nv = self._model.nv
        self._h = float(self.config.substep_s)
        # Below this normal force a foot cannot hold friction or a CoP: it unloads (lift-off), it
        # does not end the run (issue: a foot's Fz goes to 0 continuously at lift-off, Fx need not).
        self._unloaded_n = self.config.unloaded_weight_fraction * self.robot.total_mass * float(-self._model.gravity.linear[2])
        self._impulse_tol = _FORCE_TOL_N * self.config.impact_duration_s
        self._window_credit = np.zeros(6)  # per foot: Λ + F_pre·T + ∫(F − F_pre) dt since the impact
        self._window_preload = np.zeros(6)  # per foot: F_pre (0 for a landing foot)
        self._has_step = math.isfinite(self.config.ground_step_x_m) and self.config.ground_step_height_m != 0.0
        self._sole = [self.robot.sole_frame[s] for s in SIDES]
        self._toe = [self.robot.toe_frame[s] for s in SIDES]
        self._heel = [self.robot.heel_frame[s] for s in SIDES]
        self._knee_joint = [self._model.getJointId(f"{s}_knee") for s in SIDES]
        self._torso = self.robot.torso_frame
        self._imu = self.robot.imu_frame
        # The knees and the hip can only touch the ground once the hip point is within their reach
        # of it: below that height they are checked exactly, above it the check cannot fail.
        self._ground_max = max(0.0, self.config.ground_step_height_m) if self._has_step else 0.0
        self._knee_reach = max(_reach_from_hip(self._model, jid, np.zeros(3)) for jid in self._knee_joint)
        torso = self._model.frames[self._torso]
        self._torso_reach = _reach_from_hip(self._model, torso.parentJoint, torso.placement.translation)
        # Generalised forces: the torque source writes the six joint torques straight into rows 3:9.
        self._tau_full = np.zeros(nv)
        self._tau = self._tau_full[3:]
        self._tau_push = np.zeros(nv)  # plus the force of a push being applied over a window
        self._kd_v = np.zeros(nv)
        self._dv = np.zeros(nv)
        # Both feet stacked (left rows 0:3, right 3:6); per-side views are contiguous slices, so a
        # single-support solve uses the side's rows as they are and double support the whole stack.
        self._J_all = np.zeros((6, nv))
        self._gamma_all = np.zeros(6)
        self._J = [self._J_all[0:3], self._J_all[3:6]]
        self._gamma = [self._gamma_all[0:3], self._gamma_all[3:6]]
        # (left, right) in contact → the stacked rows of that support (no slicing per sub-step).
        self._support_rows = {
            (True, True): (self._J_all, self._gamma_all),
            (True, False): (self._J[0], self._gamma[0]),
            (False, True): (self._J[1], self._gamma[1]),
        }
        self._pose_list = [0.0] * 6  # sole poses (x, z, pitch), left then right, as Python floats
        self._anchor = [0.0] * 6  # (x, z, pitch) where each contact is held, left then right
        self._force = np.zeros(6)
        self._violating = {"slip": [False, False], "tip": [False, False]}
        self._pushes = sorted(self.config.pushes, key=lambda p: p.time_s)
        self._windowed_pushes = [p for p in self._pushes if p.duration_s > 0]
        self._run_duration, self._run_substeps = math.nan, 0
        self.reset(robot.squat_configuration())

    # ----------------------------------------------------------------------------------- state
    def reset(self, q: np.ndarray, v: np.ndarray | None = None, contact: tuple[bool, bool] | None = None) -> None:
        """Set the state; clear time, events, counters and the fall. Contacts are anchored where they are."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self._model.nq,):
            raise ValueError(f"q must have shape ({self._model.nq},), got {q.shape}")
        self._q = q.copy()
        self._v = np.zeros(self._model.nv) if v is None else np.asarray(v, dtype=float).copy()
        if self._v.shape != (self._model.nv,):
            raise ValueError(f"v must have shape ({self._model.nv},), got {self._v.shape}")
        self._t = 0.0
        self._steps = 0
        self._fall: Fall | None = None
        self._falling: _FallMotion | None = None
        self._window_end = -math.inf
        self.events: list[PlantEvent] = []
        self.counters: dict[str, int] = {k: 0 for k in EVENT_KINDS}
        self.counters.update({"slip_substeps": 0, "tip_substeps": 0})
        self.push_log: list[tuple[float, float]] = []
        self._next_push = 0
        self.last_impact: Impact | None = None
        self._force[:] = 0.0
        for flags in self._violating.values():
            flags[:] = [False, False]
        self._kinematics()
        p = self._pose_list
        if contact is None:
            contact = tuple(
                abs(p[3 * i + 1] - self.ground_height(p[3 * i])) < 1e-3
                and abs(p[3 * i + 2]) < self.config.touchdown_pitch_tol_rad
                for i in range(2)
            )
        self._contact = [bool(c) for c in contact]
        for i in range(2):
            if self._contact[i]:
                self._set_anchor(i)

    @property
    def t(self) -> float:
        return self._t

    @property
    def q(self) -> np.ndarray:
        return self._q

    @property
    def v(self) -> np.ndarray:
        return self._v

    @property
    def contact(self) -> np.ndarray:
        return np.array(self._contact, dtype=bool)

    @property
    def contact_force(self) -> np.ndarray:
        return self._force

    @property
    def fallen(self) -> bool:
        return self._fall is not None

    @property
    def fall(self) -> Fall | None:
        return self._fall

    @property
    def torso_pitch(self) -> float:
        return float(self._q[2])

    @property
    def torso_pitch_rate(self) -> float:
        return float(self._v[2])

    def cop(self, side: str) -> float:
        """World x of the centre of pressure of `side`'s sole (nan when not pressing on the ground)."""
        i = SIDES.index(side)
        fz = self._force[3 * i + 1]
        if not self._contact[i] or fz <= 0.0:
            return math.nan
        return float(self._pose_list[3 * i] - self._force[3 * i + 2] / fz)

    def sole_pose(self, side: str) -> np.ndarray:
        """(x, z, pitch) of the sole point, at the current state."""
        i = SIDES.index(side)
        return np.array(self._pose_list[3 * i : 3 * i + 3])

    def ground_height(self, x: float) -> float:
        return self.config.ground_step_height_m if x >= self.config.ground_step_x_m else 0.0

    def describe(self) -> dict[str, Any]:
        """The disturbances and settings this plant runs with (for a run's summary)."""
        c = self.config
        return {
            "substep_s": c.substep_s,
            "friction_mu": c.friction_mu,
            "mass_scale": c.mass_scale,
            "inertia_scale": c.inertia_scale,
            "ground_step": None
            if not math.isfinite(c.ground_step_x_m)
            else {"x_m": c.ground_step_x_m, "height_m": c.ground_step_height_m},
            "pushes": [p.model_dump() for p in c.pushes],
            "pushes_applied": [{"t": t, "impulse_ns": p} for t, p in self.push_log],
        }

    # -------------------------------------------------------------------------------- stepping
    def step(self, tau: np.ndarray, duration_s: float) -> list[PlantEvent]:
        """Hold joint torques `tau` (6, N·m, model order) for `duration_s` (a whole number of sub-steps)."""
        self._tau[:] = tau
        return self._run(duration_s, None)

    def advance(self, duration_s: float, source: TorqueSource) -> list[PlantEvent]:
        """Advance `duration_s`, asking `source` for the joint torques at the start of every sub-step."""
        return self._run(duration_s, source)

    def substeps(self, duration_s: float) -> int:
        n = round(duration_s / self._h)
        if n < 0 or abs(n * self._h - duration_s) > 1e-9 * max(1.0, duration_s):
            raise ValueError(
                f"duration {duration_s!r} s is not a whole number of plant sub-steps of {self._h} s"
            )
        return n

    def _run(self, duration_s: float, source: TorqueSource | None) -> list[PlantEvent]:
        if duration_s != self._run_duration:  # one control period, every call: validate it once
            self._run_substeps = self.substeps(duration_s)
            self._run_duration = duration_s
        first = len(self.events)
        for _ in range(self._run_substeps):
            if self._fall is not None:
                self._fall_substep()
                continue
            if source is not None:
                source.joint_torque(self._t, self._q, self._v, self._tau)
            self._substep()
        return self.events[first:]

    # --------------------------------------------------------------------------------- physics
    def _kinematics(self) -> None:
        """Forward kinematics at (q, q̇, q̈ = k_d q̇), joint Jacobians, the sole poses.

        The acceleration argument is not a guess of q̈: it makes each sole's classical acceleration
        J (k_d q̇) + J̇ q̇, i.e. the drift and the Baumgarte damping term of the contact constraint in
        one pass (read by `_contact_rows`). Only the sole frames' placements are updated here; other
        frames are placed where they are read (`_ground_checks`).
        """
        m, d = self._model, self._data
        np.multiply(self._v, self.config.baumgarte_kd, out=self._kd_v)
        pin.forwardKinematics(m, d, self._q, self._v, self._kd_v)
        pin.computeJointJacobians(m, d)
        p = self._pose_list
        for k, fid in ((0, self._sole[0]), (3, self._sole[1])):
            r = pin.updateFramePlacement(m, d, fid).homogeneous.tolist()
            p[k], p[k + 1], p[k + 2] = r[0][3], r[2][3], math.atan2(r[0][2], r[0][0])

    def _contact_rows(self, i: int) -> None:
        """Side `i`'s constraint rows (x, z, pitch) and γ with J q̈ = −γ (Pinocchio's KKT convention).

        Baumgarte (eq. 13 plus drift stabilisation): J q̈ + J̇ q̇ = −(k_d J q̇ + k_p e), e = pose − anchor,
        so γ = J̇ q̇ + k_d J q̇ + k_p e; the first two are the sole's classical acceleration at q̈ = k_d q̇.
        """
        m, d = self._model, self._data
        fid = self._sole[i]
        self._J[i][:] = pin.getFrameJacobian(m, d, fid, _LWA)[0::2]  # rows x, z, pitch (0, 2, 4)
        ax, _, az, _, wy, _ = pin.getFrameClassicalAcceleration(m, d, fid, _LWA).vector.tolist()
        kp = self.config.baumgarte_kp
        p, a, k = self._pose_list, self._anchor, 3 * i
        self._gamma[i][:] = (ax + kp * (p[k] - a[k]), az + kp * (p[k + 1] - a[k + 1]), wy + kp * (p[k + 2] - a[k + 2]))

    def _set_anchor(self, i: int) -> None:
        x = self._pose_list[3 * i]
        self._anchor[3 * i : 3 * i + 3] = [x, self.ground_height(x), 0.0]

    def _event(self, kind: str, side: str, detail: str) -> None:
        self.events.append(PlantEvent(self._t, kind, side, detail))
        self.counters[kind] += 1

    def _end(self, reason: str, side: str = "") -> None:
        self._fall = Fall(reason, self._t)
        self._event("fall", side, reason)
        self._start_fall_motion()

    # ------------------------------------------------------------------------- after a fall
    def _start_fall_motion(self) -> None:
        """Lock the joints and pin the robot on the ground edge its momentum turns it about (a plastic impact).

        Candidate pivots are the toes and heels on (or within 5 mm of) the ground: rotating forward
        (pitch up) needs the front-most of them as pivot, backward the rear-most. About a pivot P
        the locked robot's rotation rate is ω = L_P / I_P (angular momentum about P is conserved by
        an impulse through P; locking the joints is internal), I_P = sᵀ D s, L_P = sᵀ D q̇ with s the
        generalised velocity of a unit rotation about P. The direction that keeps its ω is taken
        (the larger kinetic energy if both do); with neither, gravity's moment about each edge
        decides; with none either, the locked robot rests on its soles.
        """
        m, d, q = self._model, self._data, self._q
        pin.forwardKinematics(m, d, q)
        pin.updateFramePlacements(m, d)
        edges = [d.oMf[f].translation[[0, 2]] for f in self._toe + self._heel]
        low = min(e[1] - self.ground_height(e[0]) for e in edges)
        near = [e for e in edges if e[1] - self.ground_height(e[0]) <= max(low, 0.0) + 5e-3]
        front = max(near, key=lambda e: e[0])
        rear = min(near, key=lambda e: e[0])
        D = pin.crba(m, d, q)
        com = pin.centerOfMass(m, d, q)[[0, 2]]
        mg = self.robot.total_mass * float(-m.gravity.linear[2])
        hip = q[:2]
        choices = []
        for pivot, sign in ((front, 1.0), (rear, -1.0)):
            s = np.zeros(m.nv)
            s[0], s[1], s[2] = hip[1] - pivot[1], -(hip[0] - pivot[0]), 1.0
            inertia = float(s @ D @ s)
            omega = float(s @ D @ self._v) / inertia
            choices.append((pivot, sign, inertia, omega, mg * (com[0] - pivot[0])))
        moving = [c for c in choices if c[1] * c[3] > 1e-9]
        if moving:
            pivot, sign, inertia, omega, _ = max(moving, key=lambda c: c[2] * c[3] ** 2)
        else:
            tipping = [c for c in choices if c[1] * c[4] > 0.0]
            if not tipping:
                self._falling = _FallMotion(pivot=front, sign=0.0, inertia=1.0, mg=mg, omega=0.0, theta=0.0,
                                            hip0=hip - front, pitch0=float(q[2]), com0=com - front, points0=np.zeros((0, 2)))
                self._v[:] = 0.0
                return
            pivot, sign, inertia, _, _ = tipping[0]
            omega = 0.0
        # Points that end the fall when they reach the ground: knees, hip, torso (IMU), the other edges.
        bodies = [d.oMi[j].translation[[0, 2]] for j in self._knee_joint]
        bodies += [d.oMf[self._torso].translation[[0, 2]], d.oMf[self._imu].translation[[0, 2]]]
        others = [e for e in edges if e is not pivot]
        self._falling = _FallMotion(
            pivot=pivot.copy(), sign=sign, inertia=inertia, mg=mg, omega=omega, theta=0.0, hip0=hip - pivot,
            pitch0=float(q[2]), com0=com - pivot, points0=np.array([p - pivot for p in bodies + others]),
            n_bodies=len(bodies),
        )
        self._set_fall_state()

    def _set_fall_state(self) -> None:
        f = self._falling
        c, s = math.cos(f.theta), math.sin(f.theta)
        dx, dz = f.hip0
        rx, rz = dx * c + dz * s, -dx * s + dz * c
        q, v = self._q, self._v
        q[0], q[1], q[2] = f.pivot[0] + rx, f.pivot[1] + rz, f.pitch0 + f.theta
        v[:] = 0.0
        v[0], v[1], v[2] = f.omega * rz, -f.omega * rx, f.omega

    def _fall_substep(self) -> None:
        """One sub-step of the locked robot rotating about its pivot under gravity (I_P θ̈ = m g (x_com − x_P))."""
        f = self._falling
        h = self._h
        self._t = (self._steps + 1) * h
        self._steps += 1
        if f.sign == 0.0:
            return
        c, s = math.cos(f.theta), math.sin(f.theta)
        alpha = f.mg * (f.com0[0] * c + f.com0[1] * s) / f.inertia
        f.omega += h * alpha
        f.theta += h * f.omega
        if f.sign * f.theta < 0.0:  # back onto the flat sole: a new impact on its edges
            f.theta = 0.0
            self._set_fall_state()
            self._start_fall_motion()
            return
        c, s = math.cos(f.theta), math.sin(f.theta)
        pts = f.points0
        x = f.pivot[0] + pts[:, 0] * c + pts[:, 1] * s
        z = f.pivot[1] - pts[:, 0] * s + pts[:, 1] * c
        below = [k for k in range(len(x)) if z[k] < self.ground_height(float(x[k]))]
        if not below:
            self._set_fall_state()
            return
        if min(below) < f.n_bodies:  # a knee, the hip or the torso is on the ground: it lies there
            f.omega = 0.0
            f.sign = 0.0
            self._set_fall_state()
            return
        self._set_fall_state()  # another sole edge touched: pivot again
        self._start_fall_motion()

    def _substep(self) -> None:
        self._kinematics()
        if self._next_push < len(self._pushes):
            self._apply_instant_pushes()
        if self._ground_checks():
            return
        qdd = self._solve()
        if qdd is None:
            return
        h, dv = self._h, self._dv
        np.multiply(qdd, h, out=dv)
        self._v += dv
        np.multiply(self._v, h, out=dv)
        self._q += dv
        self._t = (self._steps + 1) * h  # no accumulated round-off: t is exact multiples of h
        self._steps += 1

    def _generalised_force(self) -> np.ndarray:
        """Joint torques (rows 3:9), plus any push being applied over a window (a force on the torso COM)."""
        if not self._windowed_pushes:
            return self._tau_full
        f = self._tau_push
        f[:] = self._tau_full
        for p in self._windowed_pushes:
            if p.time_s <= self._t < p.time_s + p.duration_s:
                Jp = pin.getFrameJacobian(self._model, self._data, self._imu, _LWA)
                f += Jp[0] * (p.impulse_ns / p.duration_s)
        return f

    def _apply_instant_pushes(self) -> None:
        while self._next_push < len(self._pushes) and self._pushes[self._next_push].time_s <= self._t + 0.5 * self._h:
            p = self._pushes[self._next_push]
            self._next_push += 1
            self.push_log.append((self._t, p.impulse_ns))
            self._event("push", "", f"{p.impulse_ns:+.3f} N*s on the torso over {p.duration_s} s")
            if p.duration_s > 0:
                continue
            # Velocity jump of an impulse through the torso-COM Jacobian, then the contacts absorb
            # what they must (the same plastic projection as a touchdown).
            Jp = pin.getFrameJacobian(self._model, self._data, self._imu, _LWA)
            pin.crba(self._model, self._data, self._q)
            D = self._data.M
            v_before = self._v.copy()
            self._v += np.linalg.solve(D, Jp[0] * p.impulse_ns)
            self._impact([i for i in range(2) if self._contact[i]], (), "push", v_before)
            self._kinematics()

    def _impact(self, sides: list[int], landing: tuple[int, ...], why: str, v_before: np.ndarray | None = None) -> bool:
        """Plastic impact onto `sides` (`landing` of them just touched down). False if it ended the run.

        The impact lasts `impact_duration_s` = T, not zero: over T every stance foot keeps carrying its
        pre-impact contact force F, so the ground gives it the net impulse Λ + F·T (Λ: the rigid impact
        map's impulse). A foot stays in contact only if that net impulse is one the ground can give:
        compressive, inside the friction cone, its CoP inside the sole. A stance foot that fails any of
        these lifts off; so does any foot whose net impulse would pull, or whose net normal impulse is
        below the unloaded threshold times T while friction or CoP fail (nothing to hold friction
        with). The impact is then re-solved without it. A loaded landing foot outside the cone or the
        sole is a slip/tip. The velocity jump is Λ alone: F·T is the continuous contact force, which
        the integrator applies (and checks) over the following sub-steps.
        """
        T = self.config.impact_duration_s
        preload = {i: [0.0, 0.0, 0.0] if i in landing else (self._force[3 * i : 3 * i + 3] * T).tolist() for i in sides}
        unloaded = self._unloaded_n * T
        while sides:
            for i in sides:
                self._contact_rows(i)
                self._terms.sole_jacobian[SIDES[i]][:] = self._J[i]
            names = [SIDES[i] for i in sides]
            v_plus, impulse = impact_map(self.robot, self._data, self._q, self._v, self._terms, names)
            net = impulse.copy()
            release: tuple[float, int, str] | None = None
            for k, i in enumerate(sides):
                net[3 * k : 3 * k + 3] += preload[i]
                why_bad = self._inadmissible(net[3 * k : 3 * k + 3], self._impulse_tol)
                if why_bad is None:
                    continue
                nz = float(net[3 * k + 1])
                if i not in landing or why_bad == "pull" or nz < unloaded:
                    lam = impulse[3 * k : 3 * k + 3]
                    detail = (
                        f"{why} net impulse (Λ + F·T, T {T * 1e3:.1f} ms) inadmissible ({why_bad}): "
                        f"Fz {nz:+.4f} (Λz {lam[1]:+.4f}, F·T {preload[i][1]:+.4f}), Fx {float(net[3 * k]):+.4f}, "
                        f"τy {float(net[3 * k + 2]):+.4f} N·s"
                    )
                    if release is None or nz < release[0]:
                        release = (nz, i, detail)
            if release is not None:
                _, i, detail = release
                sides = [s for s in sides if s != i]
                if self._contact[i]:
                    self._contact[i] = False
                    self._event("liftoff", SIDES[i], detail)
                continue
            self.last_impact = Impact(
                self._t, why, tuple(names), self._q.copy(),
                self._v.copy() if v_before is None else v_before, v_plus.copy(), impulse.copy(), net,
            )
            self._v[:] = v_plus
            for k, i in enumerate(sides):
                if not self._unilateral(i, net[3 * k : 3 * k + 3], f"{why} net impulse", tol=self._impulse_tol):
                    return False
            # The impact window: until it ends, each of these feet is judged by its cumulative
            # impulse (see `_window_check`), which starts at the net impulse just admitted.
            self._window_end = self._t + T - 0.5 * self._h
            self._window_credit[:] = 0.0
            self._window_preload[:] = 0.0
            for k, i in enumerate(sides):
                self._window_credit[3 * i : 3 * i + 3] = net[3 * k : 3 * k + 3]
                self._window_preload[3 * i : 3 * i + 3] = preload[i]
            self._window_preload /= T
            return True
        return True

    def _inadmissible(self, f: np.ndarray, tol: float) -> str | None:
        """Why a foot's force (or impulse) is not one a ground can give, or None: pull, friction, toe, heel."""
        fx, fz, ty = f.tolist()
        if fz < -tol:
            return "pull"
        if abs(fx) > self.config.friction_mu * fz + tol:
            return "friction"
        if -ty > self._toe_m * fz + tol:
            return "CoP past the toe"
        if ty > self._heel_m * fz + tol:
            return "CoP past the heel"
        return None

    def _ground_checks(self) -> bool:
        """Falls, edge contacts and touchdowns at the current kinematics. True when the run ended."""
        m, d = self._model, self._data
        x, z, pitch = self._q[:3].tolist()
        lo, hi = self.config.torso_height_range_m
        height = z - self.ground_height(x)
        if not lo <= height <= hi:
            self._end(f"torso height {height:.3f} m outside [{lo}, {hi}]")
            return True
        lo, hi = self.config.torso_pitch_range_rad
        if not lo <= pitch <= hi:
            self._end(f"torso pitch {pitch:.3f} rad outside [{lo}, {hi}]")
            return True
        if z - self._knee_reach <= self._ground_max:
            for i, jid in enumerate(self._knee_joint):
                p = d.oMi[jid].translation
                if p[2] < self.ground_height(p[0]):
                    self._end("knee touched the ground", SIDES[i])
                    return True
        if z - self._torso_reach <= self._ground_max:
            hip = pin.updateFramePlacement(m, d, self._torso).translation
            if hip[2] < self.ground_height(hip[0]):
                self._end("hip touched the ground")
                return True
        landing = []
        for i in range(2):
            if self._contact[i] and not self._has_step:
                continue  # a flat stance foot on flat ground is where its constraint holds it
            toe = pin.updateFramePlacement(m, d, self._toe[i]).translation
            heel = pin.updateFramePlacement(m, d, self._heel[i]).translation
            if self._contact[i]:
                # A flat stance foot is at its ground height; only a ground step can cut into it.
                if toe[2] < self.ground_height(toe[0]) - _EDGE_TOL_M or heel[2] < self.ground_height(heel[0]) - _EDGE_TOL_M:
                    self._event("tip", SIDES[i], "a ground step edge cuts into the stance sole")
                    self._end("tip: stance sole over a ground step edge", SIDES[i])
                    return True
                continue
            sole = self._pose_list[3 * i : 3 * i + 3]
            g_toe, g_heel, g_sole = self.ground_height(toe[0]), self.ground_height(heel[0]), self.ground_height(sole[0])
            if toe[2] > g_toe and heel[2] > g_heel and sole[1] > g_sole:
                continue
            vz = pin.getFrameVelocity(m, d, self._sole[i], _LWA).linear[2]
            flat = abs(sole[2]) <= self.config.touchdown_pitch_tol_rad and g_toe == g_heel
            if flat and vz < 0.0:
                landing.append(i)
            elif not flat:
                what = "not flat" if g_toe == g_heel else "over a ground step edge"
                self._event("tip", SIDES[i], f"foot edge hit the ground, sole pitch {sole[2]:.3f} rad, {what}")
                self._end("tip: landed on a foot edge", SIDES[i])
                return True
        if landing:
            first = len(self.events)
            vz = {}
            for i in landing:
                self._contact[i] = True
                self._set_anchor(i)
                vz[i] = pin.getFrameVelocity(m, d, self._sole[i], _LWA).linear[2]
            ok = self._impact([i for i in range(2) if self._contact[i]], tuple(landing), "touchdown")
            impact = self.last_impact
            net = ""
            if impact is not None and impact.t == self._t and impact.cause == "touchdown":
                net = "; net impulses (Fx, Fz, τy) N·s: " + ", ".join(
                    f"{s} ({impact.net_impulse[3 * k]:+.4f}, {impact.net_impulse[3 * k + 1]:+.4f}, {impact.net_impulse[3 * k + 2]:+.4f})"
                    for k, s in enumerate(impact.sides)
                )
            for n, i in enumerate(landing):
                self.events.insert(first + n, PlantEvent(
                    self._t, "touchdown", SIDES[i], f"sole x {self._pose_list[3 * i]:.4f} m, v_z {vz[i]:+.4f} m/s{net}"))
                self.counters["touchdown"] += 1
            self._kinematics()
            if not ok:
                return True
        return False

    def _solve(self) -> np.ndarray | None:
        """q̈ of eq. (2) with the current contacts, releasing pulling feet; None if a violation ended the run.

        Pinocchio's KKT solve (M, h and the Cholesky of M inside one call) on the stacked rows of the
        support; its multipliers are the contact forces, checked as Python floats (two feet × three
        inequalities: cheaper than numpy on arrays this small).
        """
        tau = self._generalised_force()
        m, d = self._model, self._data
        cfg = self.config
        mu, tol = cfg.friction_mu, _FORCE_TOL_N
        contact = self._contact
        for i in (0, 1):
            if contact[i]:
                self._contact_rows(i)
        while True:
            left, right = contact
            if not (left or right):
                self._force[:] = 0.0
                return pin.aba(m, d, self._q, self._v, tau)
            Jc, gamma = self._support_rows[(left, right)]
            qdd = pin.forwardDynamics(m, d, self._q, self._v, tau, Jc, gamma, 0.0)
            lam = d.lambda_c.tolist()
            f = lam if left and right else (lam + _NO_FORCE if left else _NO_FORCE + lam)
            if self._t < self._window_end:
                side = self._window_check(f)
                if side < 0:
                    ok0 = ok1 = True
                    break
                continue
            worst, side = cfg.liftoff_force_n, -1
            if left and f[1] < worst:
                worst, side = f[1], 0
            if right and f[4] < worst:
                worst, side = f[4], 1
            if side >= 0:
                contact[side] = False
                self._event("liftoff", SIDES[side], f"normal force would be {worst:.2f} N")
                continue
            # Friction cone and CoP in the sole, with the solve's slack; a nearly unloaded foot that
            # fails them unloads (lift-off) and the support is re-solved.
            ok0 = not left or (abs(f[0]) <= mu * f[1] + tol and -f[2] <= self._toe_m * f[1] + tol and f[2] <= self._heel_m * f[1] + tol)
            ok1 = not right or (abs(f[3]) <= mu * f[4] + tol and -f[5] <= self._toe_m * f[4] + tol and f[5] <= self._heel_m * f[4] + tol)
            if ok0 and ok1:
                break
            side = 0 if not ok0 and f[1] < self._unloaded_n else (1 if not ok1 and f[4] < self._unloaded_n else -1)
            if side < 0:
                break
            fx, fz, _ = f[3 * side : 3 * side + 3]
            why = self._inadmissible(np.array(f[3 * side : 3 * side + 3]), tol)
            contact[side] = False
            self._event("liftoff", SIDES[side], f"nearly unloaded: Fz {fz:.3f} N < {self._unloaded_n:.2f} N and {why} (|Fx| {abs(fx):.3f} N)")
        self._force[:] = f
        slipping, tipping = self._violating["slip"], self._violating["tip"]
        for i, ok in ((0, ok0), (1, ok1)):
            if ok or not contact[i]:
                slipping[i] = tipping[i] = False
            elif not self._unilateral(i, self._force[3 * i : 3 * i + 3], "contact force", per_substep=True):
                return None
        return qdd

    def _window_check(self, f: list[float]) -> int:
        """Inside an impact's window: release the first foot whose cumulative impulse is inadmissible.

        The impact lasts T; its admission assumed each stance foot keeps its pre-impact force F_pre
        over T. Over the window the ground's impulse on foot k so far plus what remains of that
        assumption is C_k = Λ_k + F_pre·T + ∫(F_k − F_pre) dt (this sub-step included): C_k must stay
        compressive, in the cone and the sole. At the window's end C_k is the whole impulse the ground
        gave over it (Λ + ∫F dt); a landing foot's continuous force may pull for a moment while the
        impact still presses it. Returns the side released (its event logged) or -1; when -1, the
        credits are advanced by this sub-step.
        """
        h = self._h
        c = (self._window_credit + (np.array(f) - self._window_preload) * h)
        for i in (0, 1):
            if not self._contact[i]:
                continue
            why = self._inadmissible(c[3 * i : 3 * i + 3], self._impulse_tol)
            if why is not None:
                self._contact[i] = False
                self._event("liftoff", SIDES[i], f"impact window: cumulative impulse inadmissible ({why}): "
                            f"Fz {c[3 * i + 1]:+.4f}, Fx {c[3 * i]:+.4f}, τy {c[3 * i + 2]:+.4f} N·s")
                return i
        self._window_credit[:] = c
        return -1

    def _unilateral(self, i: int, f: np.ndarray, what: str, per_substep: bool = False, tol: float = _FORCE_TOL_N) -> bool:
        """Friction cone and CoP-in-sole of one foot's force (or impulse, with its `tol`). False if the run ended."""
        fx, fz, ty = float(f[0]), float(f[1]), float(f[2])
        checks = (
            ("slip", abs(fx) > self.config.friction_mu * fz + tol, f"{what}: |Fx| {abs(fx):.4g} > mu*Fz {self.config.friction_mu * fz:.4g}"),
            ("tip", -ty > self._toe_m * fz + tol, f"{what}: CoP past the toe ({-ty / fz if fz > 0 else math.inf:+.4f} m > {self._toe_m})"),
            ("tip", ty > self._heel_m * fz + tol, f"{what}: CoP past the heel ({-ty / fz if fz > 0 else -math.inf:+.4f} m < {-self._heel_m})"),
        )
        tipping = False
        slipping = False
        for kind, bad, detail in checks:
            if not bad:
                continue
            if kind == "slip":
                slipping = True
            else:
                tipping = True
            if not (per_substep and self._violating[kind][i]):
                self._event(kind, SIDES[i], detail)
            if per_substep:
                self.counters[f"{kind}_substeps"] += 1
            action = self.config.slip_action if kind == "slip" else self.config.tip_action
            if action == "fall":
                self._end(f"{kind}: {detail}", SIDES[i])
                return False
        if per_substep:
            self._violating["slip"][i] = slipping
            self._violating["tip"][i] = tipping
        return True
