"""The unified QP (eq. 22): a solved QP satisfies its rows, the bridge holds, the shape never changes,
failures never turn into torques, and OSQP agrees with an independent solver on recorded walk QPs."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import plant_harness  # noqa: E402  (beside this file)
import pytest
import scipy.sparse as sp

from amber_hil.config import load_robot
from amber_hil.controller import make_controller
from amber_hil.controller.config import ControllerConfig, QpParams
from amber_hil.controller.outputs import N_UBAR
from amber_hil.controller.types import RobotState
from amber_hil.robot import ModelTerms, compute_terms, constrained_dynamics

ROBOT = load_robot()
SOLE_HEEL_M, SOLE_TOE_M = ROBOT.sole.heel_m, ROBOT.sole.toe_m  # the URDF's sole
DATA = Path(__file__).with_name("data")


def config(**qp):
    base = ControllerConfig.build(ROBOT, qp=QpParams(**qp))
    return base.with_gait(n_steps=2)


def run_until(ctrl, t_end, plant=None):
    return plant_harness.run_until(ROBOT, ctrl, t_end, plant)


@pytest.fixture(scope="module", params=[0.5, 1.7], ids=["double-support", "single-support"])
def solved(request):
    ctrl = make_controller("unified", ROBOT, config())
    state, out, _ = run_until(ctrl, request.param)
    assert out.solved and out.status == "solved"
    return ctrl, state, out


def test_solution_satisfies_every_row(solved):
    ctrl, _, _ = solved
    P = ctrl.problem
    z = P.x  # unscaled solution; the dense rows are in unscaled units
    Az = P.Apat.dense @ z
    tol = 1e-4 * (1 + np.abs(P.l).clip(max=1e3))
    assert np.all(Az >= P.l - tol)
    assert np.all(Az <= P.u + 1e-4 * (1 + np.abs(P.u).clip(max=1e3)))


def test_clf_row_holds_with_the_recomputed_output_accelerations(solved):
    ctrl, _, out = solved
    clf, y = ctrl.clf, ctrl.outputs
    mu = y.A @ ctrl.ubar + y.Lf2  # ÿ of eq. (8) at the QP's ū
    vdot = clf.LfV + clf.LgV @ mu
    assert vdot <= -clf.rate * clf.V + out.clf_relaxation + 1e-6


def test_forces_satisfy_zmp_friction_normal_and_torque_limits(solved):
    ctrl, _, out = solved
    qp = ctrl.config.qp
    assert np.all(np.abs(out.torque) <= ROBOT.limits.torque_nm + 1e-6)
    for k, _side in enumerate(("left", "right")):
        fx, fz, ty = out.contact_force[3 * k : 3 * k + 3]
        if not ctrl._support[k]:
            assert abs(fx) < 1e-4 and abs(fz) < 1e-4 and abs(ty) < 1e-4  # bounded to zero (ADMM tolerance)
            continue
        assert fz >= qp.min_normal_force - 1e-6
        assert abs(fx) <= qp.friction_mu * fz + 1e-6
        cop = -ty / fz  # relative to the sole point: paper eq. (1), model_terms convention
        assert -(SOLE_HEEL_M - qp.zmp_margin) - 1e-6 <= cop <= SOLE_TOE_M - qp.zmp_margin + 1e-6


def test_holonomic_rows_mean_the_qp_forces_are_the_plants(solved):
    """u* fed to the constrained dynamics (eq. 2 + 13) gives back the QP's F and q̈: rows (11, 13) hold."""
    ctrl, state, out = solved
    contacts = [s for k, s in enumerate(("left", "right")) if ctrl._support[k]]
    data, terms = ROBOT.new_data(), ModelTerms.empty(ROBOT)
    compute_terms(ROBOT, data, state.q, state.v, terms)
    qdd, F = constrained_dynamics(ROBOT, data, state.q, state.v, out.torque, terms, contacts)
    np.testing.assert_allclose(qdd, out.acceleration, atol=2e-3)
    F_qp = np.concatenate([out.contact_force[3 * ("left", "right").index(s) :][:3] for s in contacts])
    np.testing.assert_allclose(F, F_qp, atol=0.05)
    for s in contacts:
        acc = terms.sole_jacobian[s] @ out.acceleration + terms.sole_drift[s]
        np.testing.assert_allclose(acc, 0.0, atol=1e-4)


def test_bridge_row_holds(solved):
    """(z0/g) ẍ_c − x_c = −x_z(τ) with ẍ_c from the QP's q̈ and x_z the plan's ZMP τ ahead (eq. 22)."""
    ctrl, state, out = solved
    terms = ctrl.terms
    xdd = terms.com_jacobian[0] @ out.acceleration + terms.com_drift[0]
    lead = ctrl.config.mpc.lead
    x_z = (ctrl.x0[2] - ctrl.dt * ctrl.U[0]) + lead * ctrl.U[0]  # x0 was advanced after the solve
    assert ctrl.z0 / ctrl.g * xdd - terms.com[0] == pytest.approx(-x_z, abs=1e-6)


def test_the_qp_shape_is_fixed_across_domains():
    ctrl = make_controller("unified", ROBOT, config())
    patterns = []
    calls = {"setup": 0}
    solver = ctrl.problem.solver
    original = solver.setup

    def counting_setup(*a, **k):
        calls["setup"] += 1
        return original(*a, **k)

    solver.setup = counting_setup
    for t in (0.5, 1.5):  # DS then SS
        run_until(ctrl, t)
        A, P = ctrl.problem.Apat.csc, ctrl.problem.Ppat.csc
        patterns.append((A.shape, A.indptr.copy(), A.indices.copy(), P.indptr.copy(), P.indices.copy()))
    assert calls["setup"] == 0  # set up once in the constructor, never again
    (s0, *a), (s1, *b) = patterns
    assert s0 == s1 == (ctrl.problem.m, ctrl.problem.n)
    assert ctrl.problem.n == N_UBAR + ctrl.N + 1
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_an_infeasible_qp_relaxes_then_falls_back_then_faults():
    """Force infeasibility (F_min above the robot's weight on each foot): the ZMP-slack problem cannot
    help, so the last good ū is reused for the budget, then a fault; never NaN torques."""
    ctrl = make_controller("unified", ROBOT, config(fallback_budget=3))
    state, out, plant = run_until(ctrl, 0.2)
    good = out.torque.copy()
    assert ctrl.counters.fallbacks == 0
    P, F = ctrl.problem, ctrl.fallback_problem
    box = P.r_box.start
    for prob in (P, F):
        prob.l[box + 7] = prob.l[box + 10] = 1e4  # F_z ≥ 10 kN on both feet: infeasible with friction/torques
    # 1000 N on each foot: more than the robot weighs (276 N)
    ctrl.config = replace(ctrl.config, qp=ctrl.config.qp.updated(min_normal_force=1e3))
    statuses = []
    for _ in range(5):
        ctrl.step(state, out)
        statuses.append(out.status)
        assert np.all(np.isfinite(out.torque))
    assert statuses[:3] == ["fallback"] * 3
    assert statuses[3:] == ["fault", "fault"]
    # once faulted the controller stays faulted (no more solves) until reset()
    assert ctrl.counters.failures == 4 and ctrl.counters.fallbacks == 3 and ctrl.counters.faults == 2
    assert ctrl.faulted
    np.testing.assert_array_equal(out.torque, 0.0)
    assert good.any()


def test_zmp_slack_problem_recovers_a_tight_zmp_bound():
    """ZMP rows made infeasible for the primary (zero-width support) are solved by the slack problem."""
    ctrl = make_controller("unified", ROBOT, config())
    state, out, _ = run_until(ctrl, 0.2)
    P = ctrl.problem
    r = P.r_mpc
    mid = 0.5 * (P.l[r] + P.u[r])
    P.l[r] = mid + 0.05  # l > u: the primary's MPC rows are contradictory
    P.u[r] = mid - 0.05
    sol = P.solver
    sol.update(l=P.l, u=P.u)
    ctrl._fill_fallback(ctrl.horizon)
    fs = ctrl.fallback_problem.solve()
    assert fs.solved
    assert fs.x[ctrl.fallback_problem.i_sm] >= 0.05 - 1e-4


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="solver"):
        QpParams(solver="cplex")
    with pytest.raises(ValueError, match="fallback_budget"):
        QpParams(fallback_budget=-1)
    with pytest.raises(ValueError, match="epsilon"):
        QpParams.model_validate({"epsilon": 0.1})
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("mpc", ROBOT)


def _load_recorded():
    path = DATA / "unified_walk_qps.npz"
    rec = np.load(path)
    ticks = sorted({k.split("_")[0] for k in rec.files})
    for t in ticks:
        m, n = rec[f"{t}_shape"]
        P = sp.csc_matrix((rec[f"{t}_P_data"], rec[f"{t}_P_indices"], rec[f"{t}_P_indptr"]), shape=(n, n))
        A = sp.csc_matrix((rec[f"{t}_A_data"], rec[f"{t}_A_indices"], rec[f"{t}_A_indptr"]), shape=(m, n))
        yield t, P, rec[f"{t}_q"], A, rec[f"{t}_l"], rec[f"{t}_u"], rec[f"{t}_x"]


def test_osqp_matches_clarabel_on_recorded_walk_qps(reference_qp):
    from amber_hil.controller.qp_solver import make_solver

    n_checked = 0
    for tick, P, q, A, l, u, x_walk in _load_recorded():
        x_ref, status = reference_qp(P, q, A, l, u)
        assert status == "Solved", (tick, status)
        s = make_solver("osqp", eps_abs=1e-7, eps_rel=1e-7, max_iter=20000)
        s.setup(P, q, A, l, u)
        sol = s.solve()
        assert sol.solved, (tick, sol.status)
        np.testing.assert_allclose(sol.x[:N_UBAR], x_ref[:N_UBAR], atol=1e-3, err_msg=tick)  # scaled ū
        np.testing.assert_allclose(sol.x[N_UBAR:], x_ref[N_UBAR:], atol=2e-3, err_msg=tick)
        # and the walk's own (warm, default tolerance) solution is close to the reference too
        np.testing.assert_allclose(x_walk[:6], x_ref[:6], atol=0.05, err_msg=tick)  # torques / 10 N·m
        n_checked += 1
    assert n_checked >= 6


def test_terminal_constraints_switch_adds_two_rows_and_still_solves():
    base = config()
    cfg = replace(base, mpc=base.mpc.updated(terminal_constraints=True))
    ctrl = make_controller("unified", ROBOT, cfg)
    plain = make_controller("unified", ROBOT, base)
    assert ctrl.problem.m == plain.problem.m + 2
    _, out, _ = run_until(ctrl, 0.3)
    assert out.solved
    P = ctrl.problem
    np.testing.assert_allclose(P.Apat.dense[P.r_term] @ P.x, P.l[P.r_term], atol=1e-4)


def test_daqp_backend_is_selectable_and_agrees_with_osqp():
    outs = {}
    for solver in ("osqp", "daqp"):
        ctrl = make_controller("unified", ROBOT, config(solver=solver))
        assert ctrl.problem.solver.name == solver
        _, out, _ = run_until(ctrl, 0.3)
        assert out.solved
        outs[solver] = out.torque.copy()
    np.testing.assert_allclose(outs["osqp"], outs["daqp"], atol=0.05)


def test_post_impact_velocity_zeroing_removes_the_jump_from_the_planner_state():
    ctrl = make_controller("unified", ROBOT, config(impact_window_s=0.1))
    ctrl.reset(RobotState(), 0.0)
    ctrl.terms.com_velocity[0] = 0.05
    ctrl._impact_dv, ctrl._impact_t = 0.02, 1.0
    ctrl._planner_state(1.05)
    assert ctrl.x0[1] == pytest.approx(0.03)  # inside the window: measured minus the impact's jump
    ctrl._planner_state(1.2)
    assert ctrl.x0[1] == pytest.approx(0.05)
    off = make_controller("unified", ROBOT, config(post_impact_com_velocity_zeroing=False))
    off.reset(RobotState(), 0.0)
    off.terms.com_velocity[0] = 0.05
    off._impact_dv, off._impact_t = 0.02, 1.0
    off._planner_state(1.05)
    assert off.x0[1] == pytest.approx(0.05)


def _swing_domain(ctrl, t, left_down):
    """The controller's support decision at gait time t with the estimator seeing the left (first
    swing) foot down or not and the right foot down."""
    state = RobotState(t=t, q=ROBOT.squat_configuration(), contact=np.array([left_down, True]))
    return ctrl._domain(ctrl.schedule.phase(t), state)


def test_a_swing_foot_back_on_the_ground_before_the_apex_is_still_lifting():
    """SS1 runs from 1 s to 3 s. A swing foot seen off the ground and then on it again in the first half
    of the swing (`touchdown_after_fraction` 0.5) is still being lifted: a dragging toe, or a contact
    belief that flickered (the joint friction and -2 cm step cases ended their second step 0.05-0.17 s
    into the swing that way). After the apex the same sequence is a touchdown."""
    ctrl = make_controller("unified", ROBOT, config())
    ctrl.reset(RobotState(q=ROBOT.squat_configuration()), 0.0)
    assert _swing_domain(ctrl, 1.05, True) == "left"  # lifting: the foot's force held at zero
    assert not ctrl._support[0]
    assert _swing_domain(ctrl, 1.10, False) == "left" and ctrl._lifted
    assert _swing_domain(ctrl, 1.17, True) == "left"  # back down 0.17 s in: still lifting
    assert not ctrl._landed and not ctrl._lifted and not ctrl._support[0]
    assert _swing_domain(ctrl, 1.30, False) == "left" and ctrl._lifted
    assert _swing_domain(ctrl, 2.50, True) is None  # after the apex: landed, double support
    assert ctrl._landed and ctrl._support[0] and ctrl._support[1]
    # with the fraction 0 every return to the ground is a landing (the behaviour before)
    eager = make_controller("unified", ROBOT, config(touchdown_after_fraction=0.0))
    eager.reset(RobotState(q=ROBOT.squat_configuration()), 0.0)
    _swing_domain(eager, 1.05, True)
    _swing_domain(eager, 1.10, False)
    assert _swing_domain(eager, 1.17, True) is None and eager._landed
