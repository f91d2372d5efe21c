"""The unified CLF-QP + LIP-MPC controller of paper eq. (22), and the CLF-QP machinery it shares with
the sequential baseline (`controller.sequential`).

Decision vector z = [ū (12) = (u 6, F_left 3, F_right 3); U (N ZMP velocities, eq. 5); δ], fixed for
the controller's lifetime. Rows: CLF (12), holonomic (11, 13), foot ZMP and friction (10, 1), box
limits, MPC ZMP and optional terminal rows (17, 18), the bridge (22); cost (14) + (21). The row
table, the bridge's ZMP sample (`[mpc] bridge_lead`, default one control period) and the failure
handling in detail: docs/design.md §3, "The unified QP's rows".

Failures: an unsolved QP is retried with ZMP slacks, then the last good ū is reused for at most
`fallback_budget` ticks, then the controller latches a fault (zero torque, status "fault") until
`reset`; torques never come from an unsolved QP. Every case is counted in `counters`. Setup happens
once in the constructor; every tick is `update` + warm `solve` on arrays filled in place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from amber_hil.controller.clf import RapidClf
from amber_hil.controller.clf_qp import ClfQp
from amber_hil.controller.config import ControllerConfig
from amber_hil.controller.disturbance import OutputDisturbanceObserver
from amber_hil.controller.gait import GaitSchedule
from amber_hil.controller.lip_mpc import LipMpc
from amber_hil.controller.outputs import (
    FORCE_SLICE,
    N_U,
    N_UBAR,
    AffineDynamics,
    SwingProfile,
    SwingTrajectory,
    WalkingOutputs,
)
from amber_hil.controller.types import ControlResult, RobotState
from amber_hil.robot.description import SIDES, RobotDescription
from amber_hil.robot.model_terms import ModelTermsPass

INF = math.inf


@dataclass
class Counters:
    """Per-controller tallies since reset (reported by tests, telemetry and the bench)."""

    ticks: int = 0
    solves: int = 0  # primary QP solved
    failures: int = 0  # primary QP not solved
    relaxations: int = 0  # solved only by the ZMP-slack problem
    fallbacks: int = 0  # ticks that reused the last good solution
    faults: int = 0  # ticks after the fallback budget ran out
    mpc_failures: int = 0  # sequential baseline: its MPC-QP not solved (previous plan reused)
    touchdowns: int = 0
    max_iterations: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class ClfQpController:
    """Shared tick of the unified and the sequential controllers (docs/design.md §3)."""

    name = "clf-qp"
    com_x_output = False
    with_mpc_block = True

    def __init__(
        self, robot: RobotDescription, config: ControllerConfig, model_pass: ModelTermsPass | None = None
    ) -> None:
        self.robot = robot
        self.config = config
        self._heel_m, self._toe_m = robot.sole.heel_m, robot.sole.toe_m
        qp = config.qp
        self.dt = config.control_period_s
        self.z0 = config.mpc.z0
        self.g = config.mpc.g
        # The model at the tick's state; the loop shares the pass with its estimators (one a tick)
        self.model_pass = ModelTermsPass(robot) if model_pass is None else model_pass
        self.terms = self.model_pass.terms
        self.dyn = AffineDynamics(robot)
        self.outputs = WalkingOutputs(robot, self.z0, self.com_x_output)
        self.clf = RapidClf(
            self.outputs.n, config.clf.epsilon, config.clf.q_position, config.clf.q_velocity, config.clf.rate_scale
        )
        self.disturbance = OutputDisturbanceObserver(
            self.outputs.n, self.dt, qp.disturbance_time_constant_s, qp.disturbance_limit
        )
        # Rows that learn a disturbance: the torso's, and the swing foot's in flight (controller.disturbance)
        self._dob_eligible = np.zeros(self.outputs.n, dtype=bool)
        self._dob_eligible[[self.outputs.row_com_z, self.outputs.row_pitch]] = True
        self._dob_rows = np.zeros(self.outputs.n, dtype=bool)
        self._Lf2_model = np.zeros(self.outputs.n)
        self.swing = SwingTrajectory(
            SwingProfile(
                config.gait.stride_height,
                qp.touchdown_depth,
                qp.swing_x_fraction,
                qp.touchdown_search_velocity,
                qp.touchdown_search_depth,
            )
        )
        self.mpc = LipMpc(config.mpc, solver=qp.solver)  # its own QP is used by the sequential baseline
        self.N = config.mpc.n
        n_block = self.N if self.with_mpc_block else 0
        terminal = bool(config.mpc.terminal_constraints) and self.with_mpc_block
        self.problem = ClfQp(robot, config, n_block, terminal, slack=False)
        self.fallback_problem = ClfQp(robot, config, n_block, terminal, slack=True)
        if n_block:
            self._constant_mpc_blocks(self.problem)
            self._constant_mpc_blocks(self.fallback_problem)
        self.counters = Counters()
        self.schedule: GaitSchedule | None = None
        # The plan's support region (eq. 18 bounds): the sole, cut to the CoP offset the ankle can
        # hold with u_max under the whole weight (30 N·m / 276 N ≈ 0.109 m < the 0.152 m toe), so
        # the LIP never plans a ZMP the torque rows will refuse.
        reach = qp.plan_torque_fraction * float(robot.limits.torque_nm.min()) / (robot.total_mass * self.g)
        self.plan_heel = min(robot.sole.heel_m, reach)
        self.plan_toe = min(robot.sole.toe_m, reach)
        self.Jh = np.zeros((6, robot.nv))
        self.drift_h = np.zeros(6)
        self.JhM = np.zeros((6, N_UBAR + 1))
        self.ubar = np.zeros(N_UBAR)
        self.ubar_good = np.zeros(N_UBAR)
        self.U = np.zeros(self.N)
        self.x0 = np.zeros(3)
        self.qdd = np.zeros(robot.nv)
        self._com_row = np.zeros(N_UBAR + 1)
        self._tmp12 = np.zeros(N_UBAR)
        self._tmp1212 = np.zeros((N_UBAR, N_UBAR))
        self._stance_force_lower = np.array([-INF, qp.min_normal_force, -INF])
        self._x0U = np.zeros(3 + self.N)
        mpc = self.mpc
        self._plan = np.block([[mpc.A_com, mpc.B_com], [mpc.A_zmp, mpc.B_zmp]])  # (x₀, U) → (X_c, X_z)
        self._plan_out = np.zeros(2 * self.N)
        self._hN = np.zeros(self.N)
        self._hI = np.zeros(self.N, dtype=np.intp)
        self._hmask = np.zeros(self.N, dtype=bool)
        self.t0 = 0.0
        self._fallback_run = 0
        self._support = [True, True]
        self._lifted = False
        self._free_side = None
        self._swing_side = None
        self._landed = False
        self._swing_started = -1
        self._impact_dv = 0.0
        self._impact_t = -INF
        self._prev_contact = np.ones(2, dtype=bool)
        self._prev_com_v = 0.0
        self.faulted = False

    # ------------------------------------------------------------------------------ lifecycle
    def reset(self, state: RobotState, t0: float | None = None) -> None:
        """Start the gait clock at t0 (default state.t) from a standing state; clear counters."""
        self.t0 = state.t if t0 is None else float(t0)
        self.model_pass.at(state.q, state.v)
        left = self.terms.sole_pose["left"][0]
        right = self.terms.sole_pose["right"][0]
        self.schedule = GaitSchedule(
            self.config.gait, left_x0=left, right_x0=right, heel=self.plan_heel, toe=self.plan_toe
        )
        self.horizon = self.schedule.new_horizon(self.N, self.config.mpc.dt)
        self.counters = Counters()
        self.x0[:] = (self.terms.com[0], self.terms.com_velocity[0], self.terms.com[0])
        self.U.fill(0.0)
        self.ubar_good.fill(0.0)
        self._have_good = False
        self.delta = 0.0
        self._fallback_run = 0
        self._lifted = False
        self._landed = False
        self._free_side = None
        self._swing_side = None
        self._swing_started = -1
        self._impact_dv = 0.0
        self._impact_t = -INF
        self._prev_contact = np.array(state.contact, dtype=bool)
        self._prev_com_v = self.terms.com_velocity[0]
        self.disturbance.reset()
        self.faulted = False

    # ------------------------------------------------------------------------------ the tick
    def step(self, state: RobotState, out: ControlResult) -> ControlResult:
        if self.schedule is None:
            raise RuntimeError(f"{self.name} controller: call reset(state) before step()")
        c = self.counters
        c.ticks += 1
        t = state.t - self.t0
        phase = self.schedule.phase(t)
        self.model_pass.at(state.q, state.v)
        swing_side = self._domain(phase, state)
        contact_changed = bool(state.contact[0] != self._prev_contact[0] or state.contact[1] != self._prev_contact[1])
        self._impact_bookkeeping(state, t)
        self.outputs.com_x_desired[:] = 0.0
        horizon = self.schedule.horizon(t, self.horizon)
        if self.config.qp.trailing_foot_unloaded:
            self._trailing_foot_bounds(horizon)
        self._planner_state(t)
        self._before_qp(horizon)
        if self.faulted:
            return self._fault(out)
        self.outputs.evaluate(self.terms, state.q, state.v, swing_side, self.swing)
        self.dyn.update(self.terms)
        self.outputs.affine(self.dyn)
        # the swing foot's rows learn only while it flies (on the ground they would learn its reaction)
        self._dob_eligible[self.outputs.row_swing] = swing_side is not None and self._lifted and not self._landed
        np.logical_and(self.outputs.active, self._dob_eligible, out=self._dob_rows)
        self.disturbance.update(self.outputs.dy, self._dob_rows, contact_changed)
        self._Lf2_model[:] = self.outputs.Lf2
        self.disturbance.correct(self.outputs.Lf2)
        self.clf.evaluate(self.outputs.y, self.outputs.dy)
        self._fill(self.problem, horizon)
        sol = self.problem.solve()
        c.max_iterations = max(c.max_iterations, sol.iterations)
        out.iterations = sol.iterations
        out.solve_time_s = sol.solve_time_s
        out.fallback = False
        if sol.solved:
            c.solves += 1
            out.status = sol.status
            out.solved = True
            self._accept(sol.x, self.problem)
        else:
            c.failures += 1
            self._fill_fallback(horizon)
            fsol = self.fallback_problem.solve()
            out.iterations += fsol.iterations
            out.solve_time_s += fsol.solve_time_s
            if fsol.solved:
                c.relaxations += 1
                out.status = f"zmp-relaxed ({sol.status})"
                out.solved = True
                self._accept(fsol.x, self.fallback_problem)
            elif self._have_good and self._fallback_run < self.config.qp.fallback_budget:
                c.fallbacks += 1
                self._fallback_run += 1
                out.status = "fallback"
                out.solved = False
                out.fallback = True
                self.ubar[:] = self.ubar_good
            else:
                return self._fault(out)
        self.disturbance.predict(self.outputs.A, self.ubar, self._Lf2_model, self._dob_rows)
        self._publish(out, horizon)
        return out

    def _fault(self, out: ControlResult) -> ControlResult:
        """No usable solution: zero torque, status "fault"; the loop's safe stop takes over."""
        self.counters.faults += 1
        self.faulted = True
        self.ubar.fill(0.0)
        out.torque.fill(0.0)
        out.contact_force.fill(0.0)
        out.acceleration.fill(0.0)
        out.status = "fault"
        out.solved = False
        out.fallback = False
        return out

    # ----------------------------------------------------------------------- domain and gait
    def _domain(self, phase, state: RobotState) -> str | None:
        """Support set for the holonomic rows and the side whose sole is an output (None: none).

        The gait clock says which feet should carry the robot; a foot is a support only while it
        is on the ground (state.contact, from the estimator or the plant):
        - SS: the swing foot follows its polynomial; while still on the ground at the start of SS
          it is lifting (its F is held at zero, so the ground releases it); back on the ground
          after lifting it has touched down and the step goes on in double support.
        - A purely rigid plastic touchdown pulls the trailing sole off the ground for any landing
          velocity with this robot's inertia (the trailing foot's normal impulse is about −0.7 to
          −1.4× the landing foot's); a real touchdown lasts milliseconds, during which the trailing
          foot's load outweighs that pull (the plant's impact_duration_s), so usually it stays or
          re-lands within a sub-step. A support foot the estimator sees in the air is held
          `hover_height` above the ground where it is (x held, flat) rather than pressed down; with
          `trailing_foot_unloaded` the plan's double support lies on the front sole alone (see
          `_trailing_foot_bounds`).
        - A foot the clock wants down that has not reached the ground yet (late landing) goes on down
          from the end of the polynomial at `touchdown_search_velocity`, to at most
          `touchdown_search_depth` below the planned ground (SwingProfile).
        """
        contact = state.contact
        support = self._support
        support[0], support[1] = bool(contact[0]), bool(contact[1])
        if phase.domain == "SS" and not phase.finished and self._swing_started != phase.step_index:
            self._swing_started = phase.step_index
            self._swing_side = phase.swing
            self._lifted = False
            self._landed = False
            pose = self.terms.sole_pose[phase.swing]
            self.swing.start(pose[0], pose[1], phase.swing_target_x, phase.duration)
        if self._swing_side is not None:
            k = SIDES.index(self._swing_side)
            if not contact[k]:
                self._lifted = True
            elif self._lifted and not self._landed:
                # Before the swing's apex (`touchdown_after_fraction` of T_SS) the polynomial lifts the
                # foot: one seen on the ground again is dragging a toe or heel, or was seen off for a
                # tick, and is still lifting (force held at zero). Taken for a landing, it ended the
                # step 0.05-0.17 s into a 2 s swing (joint friction, -2 cm step: docs/robustness.md).
                in_ss = phase.domain == "SS" and not phase.finished
                early = in_ss and phase.t_in_phase < self.config.qp.touchdown_after_fraction * phase.duration
                if early:
                    self._lifted = False
                else:
                    self._landed = True
            if not self._lifted:
                support[k] = False  # lifting: force held at zero until the ground lets go
            if not self._landed and not support[k]:
                in_ss = phase.domain == "SS" and not phase.finished
                if in_ss:
                    self.swing.evaluate(phase.t_in_phase)
                elif phase.step_index == self._swing_started:  # late: the DS after this swing began
                    self.swing.evaluate(self.swing.duration + phase.t_in_phase)
                else:
                    self.swing.evaluate(math.inf)
                self._free_side = None
                return self._swing_side
        if support[0] and support[1]:
            self._free_side = None
            return None
        if not (support[0] or support[1]):
            return self._free_side  # no foot on the ground: nothing to hold; the QP will fail safe
        side = SIDES[0] if not support[0] else SIDES[1]
        if self._free_side != side:
            self._free_side = side
            self.swing.hold(self.terms.sole_pose[side][0], self.config.qp.hover_height)
        return side

    def _trailing_foot_bounds(self, h) -> None:
        """Plan double support on the front sole only, and end each SS with the ZMP on both soles.

        Consequence of the touchdown physics in `_domain`: after a touchdown the trailing foot
        hovers, so the DS support region (eq. 18: rear heel to front toe) is really the front
        sole's, and the ZMP must already be where the two soles overlap (step 0.10 m < sole
        0.20 m) when the swing foot lands, i.e. in the last `transfer_window_s` of SS. DS0 (feet
        side by side, both loaded since the start) keeps its bounds.
        """
        g = self.config.gait
        m = g.zmp_margin
        toe, heel = self.plan_toe - m, self.plan_heel - m
        tmp, mask = self._hN, self._hmask
        # DS after a step: a = front sole's heel (front = b − toe)
        np.equal(h.support, 0, out=mask)
        np.logical_and(mask, h.phase > 0, out=mask)
        np.subtract(h.b, toe + heel, out=tmp)
        np.maximum(h.a, tmp, out=tmp)
        np.copyto(h.a, tmp, where=mask)
        # SS samples within transfer_window_s of the SS end: a = the next stance sole's heel
        np.equal(h.support, 1, out=mask)
        cycle = g.t_ss + g.t_ds
        np.subtract(h.phase, 1, out=self._hI)
        self._hI //= 2
        np.multiply(self._hI, cycle, out=tmp)
        tmp += g.t_start_ds + g.t_ss  # SS end time of each sample's phase
        tmp -= h.sample_time
        np.logical_and(mask, tmp < self.config.qp.transfer_window_s, out=mask)
        np.subtract(h.b, toe - g.step_length + heel, out=tmp)
        np.maximum(h.a, tmp, out=tmp)
        np.copyto(h.a, tmp, where=mask)
        # ... and there the ZMP goal is the middle of the overlap, so the COM arrives over it
        np.add(h.a, h.b, out=tmp)
        tmp *= 0.5
        np.copyto(h.zmp_goal, tmp, where=mask)
        # goals inside the (raised) bounds, so the terminal "rest" goal (eq. 17) stays reachable
        np.maximum(h.zmp_goal, h.a, out=h.zmp_goal)
        np.minimum(h.zmp_goal, h.b, out=h.zmp_goal)

    def _impact_bookkeeping(self, state: RobotState, t: float) -> None:
        contact, prev = state.contact, self._prev_contact
        v = self.terms.com_velocity[0]
        if (contact[0] and not prev[0]) or (contact[1] and not prev[1]):  # a foot came down
            self.counters.touchdowns += 1
            self._impact_dv = v - self._prev_com_v
            self._impact_t = t
        self._prev_contact[:] = contact
        self._prev_com_v = v

    def _planner_state(self, t: float) -> None:
        """x₀ = (x_c, ẋ_c, x_z0): measured COM; the plan's own ZMP propagated one period.

        Post-impact COM-velocity zeroing (§IV): for `impact_window_s` after a touchdown the velocity
        the planner sees has the impact's jump removed, so the COM is planned as free of impact.
        """
        self.x0[0] = self.terms.com[0]
        v = self.terms.com_velocity[0]
        qp = self.config.qp
        if qp.post_impact_com_velocity_zeroing and t - self._impact_t < qp.impact_window_s:
            v -= self._impact_dv
        self.x0[1] = v

    def _before_qp(self, horizon) -> None:
        """Hook: the sequential controller solves its MPC here."""

    # ------------------------------------------------------------------------------ QP rows
    def _fill(self, P: ClfQp, horizon) -> None:
        out, clf, dyn = self.outputs, self.clf, self.dyn
        Ad, Pd = P.Apat.dense, P.Ppat.dense
        # cost (14): μᵀμ = ūᵀAᵀAū + 2 L_f²yᵀAū + const, plus regularisation
        uu = self._tmp1212
        np.dot(out.A.T, out.A, out=uu)
        uu *= 2.0
        uu += P.reg_matrix
        Pd[:N_UBAR, :N_UBAR] = uu
        np.dot(out.Lf2, out.A, out=self._tmp12)
        np.multiply(self._tmp12, 2.0, out=P.q[:N_UBAR])
        # CLF row (12)
        np.dot(clf.LgV, out.A, out=Ad[P.r_clf, :N_UBAR])
        P.u[P.r_clf] = -clf.rate * clf.V - clf.LfV - float(clf.LgV @ out.Lf2)
        # holonomic rows (11, 13)
        Jh = self.Jh
        Jh[0:3] = self.terms.sole_jacobian["left"]
        Jh[3:6] = self.terms.sole_jacobian["right"]
        self.drift_h[0:3] = self.terms.sole_drift["left"]
        self.drift_h[3:6] = self.terms.sole_drift["right"]
        np.dot(Jh, dyn.M, out=self.JhM)
        Ad[P.r_hol, :N_UBAR] = self.JhM[:, :N_UBAR]
        rh = P.r_hol.start
        box = P.r_box.start
        stance_lower = self._stance_force_lower  # (-inf, F_min, -inf), F_min read from the config each tick
        stance_lower[1] = self.config.qp.min_normal_force
        for k, side in enumerate(SIDES):
            fs = FORCE_SLICE[side]
            hol = slice(rh + 3 * k, rh + 3 * k + 3)
            b = slice(box + fs.start, box + fs.stop)
            if self._support[k]:
                np.subtract(self.JhM[3 * k : 3 * k + 3, N_UBAR], self.drift_h[3 * k : 3 * k + 3], out=P.l[hol])
                P.u[hol] = P.l[hol]
                P.l[b] = stance_lower
                P.u[b] = INF
            else:
                P.l[hol] = -INF
                P.u[hol] = INF
                P.l[b] = 0.0
                P.u[b] = 0.0
        if P.n_mpc:
            self._fill_mpc(P, horizon)

    def _constant_mpc_blocks(self, P: ClfQp) -> None:
        """H_p (21), B_zmp (18), the terminal rows (17) and the bridge's U row never change: set once."""
        b = self.mpc.blocks
        P.Ppat.dense[P.iU, P.iU] = self.config.qp.mpc_weight * b.H
        P.Apat.dense[P.r_mpc, P.iU] = b.G
        P.Apat.dense[P.r_term, P.iU] = b.T[: P.r_term.stop - P.r_term.start]
        P.Apat.dense[P.r_bridge, P.iU] = b.bridge_row
        if P.r_mpc2.stop > P.r_mpc2.start:
            P.Apat.dense[P.r_mpc2, P.iU] = b.G

    def _fill_mpc(self, P: ClfQp, horizon) -> None:
        blocks = self.mpc.qp_blocks(self.x0, horizon)
        w = self.config.qp.mpc_weight
        Ad = P.Apat.dense
        np.multiply(blocks.f, w, out=P.q[P.iU])
        P.l[P.r_mpc] = blocks.lower
        P.u[P.r_mpc] = blocks.upper
        if P.r_term.stop > P.r_term.start:
            P.l[P.r_term] = blocks.t_rhs
            P.u[P.r_term] = blocks.t_rhs
        # bridge (22): (z₀/g)(J̇_xc q̇ − J_xc D⁻¹H + J_xc D⁻¹B̄ ū) + x_z(U) = x_c
        k = self.z0 / self.g
        np.dot(self.terms.com_jacobian[0], self.dyn.M, out=self._com_row)
        rb = P.r_bridge
        np.multiply(self._com_row[:N_UBAR], k, out=Ad[rb, :N_UBAR])
        lf2_xc = self.terms.com_drift[0] - self._com_row[N_UBAR]
        rhs = self.terms.com[0] - k * lf2_xc - blocks.bridge_const[0]
        P.l[rb] = rhs
        P.u[rb] = rhs

    def _fill_fallback(self, horizon) -> None:
        """Copy the primary's data into the slack problem (same rows first, then slack entries)."""
        P, F = self.problem, self.fallback_problem
        n, m = P.n, P.m
        F.Apat.dense[:m, :n] = P.Apat.dense
        F.Ppat.dense[:n, :n] = P.Ppat.dense
        F.q[:n] = P.q
        F.l[:m] = P.l
        F.u[:m] = P.u
        if P.n_mpc:
            F.l[F.r_mpc] = P.l[P.r_mpc]
            F.u[F.r_mpc] = INF
            F.l[F.r_mpc2] = -INF
            F.u[F.r_mpc2] = P.u[P.r_mpc]
        # keep the slack entries that the copy overwrote
        F.Apat.dense[F.r_clf, F.i_delta] = -1.0
        for k in range(2):
            zr = F.r_zmp.start + 2 * k
            F.Apat.dense[zr, F.i_sf], F.Apat.dense[zr + 1, F.i_sf] = 1.0, -1.0
        if F.i_sm is not None:
            F.Apat.dense[F.r_mpc, F.i_sm] = 1.0

    def snapshot_qp(self) -> dict[str, np.ndarray]:
        """Copies of the primary QP of this tick as the solver saw it (scaled variables z̃ = z / scale:
        ½z̃ᵀPz̃ + qᵀz̃, l ≤ Az̃ ≤ u) and its scaled solution, for records and solver benchmarks."""
        P = self.problem
        Pm, q, Am, x = P.scaled_problem()
        return {
            "P_data": Pm.data.copy(),
            "P_indices": Pm.indices.copy(),
            "P_indptr": Pm.indptr.copy(),
            "A_data": Am.data.copy(),
            "A_indices": Am.indices.copy(),
            "A_indptr": Am.indptr.copy(),
            "shape": np.array([P.m, P.n]),
            "q": q.copy(),
            "l": P.l.copy(),
            "u": P.u.copy(),
            "x": x,
            "scale": P.scale.copy(),
        }

    # --------------------------------------------------------------------------- the result
    def _accept(self, x: np.ndarray, P: ClfQp) -> None:
        self.ubar[:] = x[:N_UBAR]
        self.ubar_good[:] = self.ubar
        self._have_good = True
        self._fallback_run = 0
        if P.n_mpc:
            self.U[:] = x[P.iU]
        self.delta = float(x[P.i_delta])

    def _advance_plan_zmp(self) -> None:
        self.x0[2] += self.dt * self.U[0]

    def _publish(self, out: ControlResult, horizon) -> None:
        ub = self.ubar
        out.torque[:] = ub[:N_U]
        out.contact_force[:] = ub[N_U:]
        np.dot(self.dyn.M_bar, ub, out=self.qdd)
        self.qdd -= self.dyn.M_h
        out.acceleration[:] = self.qdd
        fz = 0.0
        mom = 0.0
        lo, hi = INF, -INF
        forces = None
        for k, side in enumerate(SIDES):
            if not self._support[k]:
                continue
            if forces is None:
                forces = ub.tolist()  # Python floats: the same values, without numpy scalar overhead
            i = FORCE_SLICE[side].start
            f_z, t_y = forces[i + 1], forces[i + 2]
            x = float(self.terms.sole_pose[side][0])
            fz += f_z
            mom += x * f_z - t_y
            lo, hi = min(lo, x - self._heel_m), max(hi, x + self._toe_m)
        out.zmp = mom / fz if fz > 1e-9 else math.nan
        out.zmp_bounds[0], out.zmp_bounds[1] = lo, hi
        out.clf_value = self.clf.V
        out.clf_relaxation = self.delta
        self._publish_plan(out)
        self._advance_plan_zmp()

    def _publish_plan(self, out: ControlResult) -> None:
        """X_c and X_z of the plan (eq. 16) from this tick's x₀ and U."""
        if out.com_plan.shape != (self.N,):
            out.com_plan = np.zeros(self.N)
            out.zmp_plan = np.zeros(self.N)
        xU = self._x0U  # (x₀, U): X_c = [A_com B_com] (x₀, U), X_z likewise, in one product
        xU[:3] = self.x0
        xU[3:] = self.U
        np.dot(self._plan, xU, out=self._plan_out)
        out.com_plan[:] = self._plan_out[: self.N]
        out.zmp_plan[:] = self._plan_out[self.N :]


class UnifiedController(ClfQpController):
    """Paper eq. (22): one QP for ū, the MPC plan U and δ, coupled by the bridge row."""

    name = "unified"
    com_x_output = False  # paper §IV: x_c is driven by the bridge, not an output
    with_mpc_block = True
