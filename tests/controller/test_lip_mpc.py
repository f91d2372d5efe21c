"""controller.lip_mpc: eq. 16 prediction matrices, exact ZOH vs the paper's Euler, the MPC-QP's
blocks (eq. 17–21) and bridge (eq. 22), and receding-horizon walks of the LIP on the gait schedule."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from amber_hil.config import load_robot
from amber_hil.controller.gait import GaitParams, GaitSchedule
from amber_hil.controller.lip_mpc import LipMpc, lip_discrete, squat_com_height
from amber_hil.controller.lip_mpc import MpcParams as _MpcParams

ROBOT = load_robot()
Z0 = squat_com_height(ROBOT)
SOLE = ROBOT.sole


def MpcParams(**kw):  # noqa: N802 (the LIP alone: capture weight 1e4, bridge at the first sample)
    return _MpcParams(**{"w_capture": 1e4, "bridge_lead": None, **kw})


SQUAT_COM_X = None


def squat_com_x() -> float:
    import pinocchio as pin

    data = ROBOT.new_data()
    pin.centerOfMass(ROBOT.model, data, ROBOT.squat_configuration())
    return float(data.com[0][0])


def test_squat_com_height_is_computed_from_the_model():
    assert Z0 == pytest.approx(0.657, abs=0.002)
    assert MpcParams(z0=Z0).omega == pytest.approx(np.sqrt(9.81 / Z0))


@pytest.mark.parametrize("method", ["zoh", "euler"])
def test_prediction_matrices_equal_step_by_step_simulation(method):
    mpc = LipMpc(MpcParams(z0=Z0, discretisation=method))
    rng = np.random.default_rng(0)
    for _ in range(5):
        x0 = rng.normal(size=3) * 0.05
        U = rng.normal(size=mpc.n) * 0.1
        x = x0.copy()
        for k in range(mpc.n):
            x = mpc.Ad @ x + mpc.Bd * U[k]
            assert mpc.A_com[k] @ x0 + mpc.B_com[k] @ U == pytest.approx(x[0], rel=1e-12, abs=1e-12)
            assert mpc.A_comv[k] @ x0 + mpc.B_comv[k] @ U == pytest.approx(x[1], rel=1e-12, abs=1e-12)
            assert mpc.A_zmp[k] @ x0 + mpc.B_zmp[k] @ U == pytest.approx(x[2], rel=1e-12, abs=1e-12)
    assert np.allclose(np.triu(mpc.B_com, 1), 0.0) and np.allclose(np.triu(mpc.B_zmp, 1), 0.0)
    np.testing.assert_allclose(mpc.B_zmp, mpc.params.dt * np.tril(np.ones((mpc.n, mpc.n))), atol=1e-15)


def test_zoh_is_the_exact_continuous_lip_solution():
    p = MpcParams(z0=Z0)
    w2 = p.omega**2
    Ac = np.array([[0.0, 1.0, 0.0], [w2, 0.0, -w2], [0.0, 0.0, 0.0]])
    Bc = np.array([0.0, 0.0, 1.0])
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = Ac, Bc
    E = scipy.linalg.expm(M * p.dt)  # [[A_d, B_d], [0, 1]] of the ZOH system
    Ad, Bd = lip_discrete(p.omega, p.dt, "zoh")
    np.testing.assert_allclose(Ad, E[:3, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(Bd, E[:3, 3], rtol=0, atol=1e-9)
    # the whole horizon against continuous propagation with expm per sample
    mpc = LipMpc(p)
    rng = np.random.default_rng(1)
    x0 = np.array([0.03, 0.05, 0.04])
    U = rng.normal(size=p.n) * 0.01
    x = x0.copy()
    for k in range(p.n):
        x = E[:3, :3] @ x + E[:3, 3] * U[k]
        scale = max(1.0, abs(x).max())
        assert abs(mpc.A_com[k] @ x0 + mpc.B_com[k] @ U - x[0]) < 1e-9 * scale
        assert abs(mpc.A_comv[k] @ x0 + mpc.B_comv[k] @ U - x[1]) < 1e-9 * scale


def test_euler_is_eq5_and_visibly_coarser_than_zoh():
    p = MpcParams(z0=Z0)
    Ad, Bd = lip_discrete(p.omega, p.dt, "euler")
    w2T = p.omega**2 * p.dt
    np.testing.assert_array_equal(Ad, [[1, p.dt, 0], [w2T, 1, -w2T], [0, 0, 1]])
    np.testing.assert_array_equal(Bd, [0, 0, p.dt])
    ez, ee = LipMpc(p), LipMpc(MpcParams(z0=Z0, discretisation="euler"))
    x0 = np.array([0.02, 0.0, 0.0])  # COM 2 cm ahead of the ZMP, at rest
    one_step_err = abs(ee.A_com[0] @ x0 - ez.A_com[0] @ x0)
    assert one_step_err > 1e-3  # > 1 mm after one 0.1 s sample: why ZOH is the default
    # over the 3 s horizon Euler's divergence rate (1 + ωΔT per sample) falls far short of e^{ωΔT}
    assert ee.A_com[-1] @ x0 < 0.3 * (ez.A_com[-1] @ x0)
    assert ee.unstable_gain == pytest.approx((1 + p.omega * p.dt) ** p.n)
    assert ez.unstable_gain == pytest.approx(np.exp(p.omega * p.dt * p.n))


def blocks_cost(mpc, x0, goal, U):
    p = mpc.params
    Xz = mpc.A_zmp @ x0 + mpc.B_zmp @ U
    xi_scaled = mpc.a_xi @ x0 + mpc.c_xi @ U - goal[-1] / mpc.unstable_gain
    return p.w_input * U @ U + p.w_zmp * np.sum((Xz - goal) ** 2) + p.w_capture * xi_scaled**2


def test_qp_blocks_encode_eq19_cost_bounds_terminal_rows_and_bridge():
    p = MpcParams(z0=Z0)
    mpc = LipMpc(p)
    g = GaitSchedule(GaitParams(n_steps=3), heel=SOLE.heel_m, toe=SOLE.toe_m)
    h = g.new_horizon(p.n, p.dt)
    g.horizon(1.37, h)
    x0 = np.array([0.04, 0.02, 0.045])
    b = mpc.qp_blocks(x0, h)
    rng = np.random.default_rng(2)
    U1, U2 = rng.normal(size=(2, p.n)) * 0.05
    # ½UᵀHU + fᵀU equals eq. 19's cost (+ capture term) up to a constant
    q1 = 0.5 * U1 @ b.H @ U1 + b.f @ U1
    q2 = 0.5 * U2 @ b.H @ U2 + b.f @ U2
    assert q1 - q2 == pytest.approx(
        blocks_cost(mpc, x0, h.zmp_goal, U1) - blocks_cost(mpc, x0, h.zmp_goal, U2), rel=1e-9
    )
    np.testing.assert_allclose(b.H, b.H.T)
    assert np.linalg.eigvalsh(b.H).min() >= 2 * p.w_input * (1 - 1e-9)
    # zmp rows ⇔ a ≤ X_z ≤ b
    Xz = mpc.A_zmp @ x0 + mpc.B_zmp @ U1
    np.testing.assert_allclose(b.G @ U1 - b.lower, Xz - h.a, atol=1e-12)
    np.testing.assert_allclose(b.upper - b.G @ U1, h.b - Xz, atol=1e-12)
    # terminal rows ⇔ x_c,N = goal and ẋ_c,N = 0
    xcN = mpc.A_com[-1] @ x0 + mpc.B_com[-1] @ U1
    vcN = mpc.A_comv[-1] @ x0 + mpc.B_comv[-1] @ U1
    res = b.T @ U1 - b.t_rhs
    w = mpc.omega
    lam = mpc.unstable_gain
    np.testing.assert_allclose(
        res, [((xcN - h.zmp_goal[-1]) + vcN / w) / lam, (xcN - h.zmp_goal[-1]) - vcN / w], atol=1e-12
    )
    # bridge: the first predicted ZMP sample
    assert b.bridge_row @ U1 + b.bridge_const[0] == pytest.approx(Xz[0], abs=1e-14)


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError, match="discretisation"):
        MpcParams(z0=Z0, discretisation="rk4")
    with pytest.raises(ValueError, match="z0 is unset"):
        LipMpc(MpcParams(dt=0.1))
    with pytest.raises(ValueError, match="horizon"):
        _MpcParams.model_validate({"horizon": 3, "z0": Z0})
    with pytest.raises(ValueError, match="bridge_lead"):
        MpcParams(z0=Z0, bridge_lead=0.5)
    with pytest.raises(ValueError, match="w_input"):
        MpcParams(z0=Z0, w_input=0.0)
    assert _MpcParams.model_validate({"terminal_constraints": True, "z0": Z0}).terminal_constraints
    mpc = LipMpc(MpcParams(z0=Z0))
    g = GaitSchedule(GaitParams(), heel=SOLE.heel_m, toe=SOLE.toe_m)
    with pytest.raises(ValueError, match="new_horizon"):
        mpc.qp_blocks(np.zeros(3), g.new_horizon(20, 0.1))
    with pytest.raises(ValueError, match="finite"):
        mpc.qp_blocks(np.array([0.0, np.nan, 0.0]), g.new_horizon(30, 0.1))


def lip_walk(n_steps=6, tick=0.01, push=None, solver="osqp", **mpc_kw):
    """Receding-horizon MPC on the exact LIP: apply U_0 over each tick, replan. Returns a record."""
    x_com0 = squat_com_x()
    g = GaitSchedule(GaitParams(n_steps=n_steps), heel=SOLE.heel_m, toe=SOLE.toe_m, zmp_x0=x_com0)
    mpc = LipMpc(MpcParams(z0=Z0, **mpc_kw), solver=solver)
    h = g.new_horizon(mpc.n, mpc.params.dt)
    Ad, Bd = lip_discrete(mpc.omega, tick, "zoh")
    x = np.array([x_com0, 0.0, x_com0])
    rec = dict(unsolved=0, plan_violation=0.0, zmp_violation=0.0, bound_active=0, max_dcm_gap=0.0, max_capture_gap=0.0)
    T = g.t_end + 4.0
    for i in range(int(round(T / tick))):
        t = i * tick
        if push is not None and abs(t - push[0]) < tick / 2:
            x[1] += push[1]
        g.horizon(t, h)
        sol = mpc.solve(x, h)
        if not sol.solved:
            rec["unsolved"] += 1
            break
        rec["plan_violation"] = max(rec["plan_violation"], float(np.max(h.a - sol.X_z)), float(np.max(sol.X_z - h.b)))
        rec["max_capture_gap"] = max(rec["max_capture_gap"], abs(sol.capture_gap))
        rec["bound_active"] += int(np.any(np.minimum(sol.X_z - h.a, h.b - sol.X_z) < 1e-4))
        a, b = g.zmp_bounds(t)
        rec["zmp_violation"] = max(rec["zmp_violation"], a - x[2], x[2] - b)
        rec["max_dcm_gap"] = max(rec["max_dcm_gap"], abs(x[0] + x[1] / mpc.omega - x[2]))
        x = Ad @ x + Bd * sol.U[0]
        if not np.all(np.abs(x) < 100):
            break
    rec["final"] = x
    rec["final_goal"] = g.zmp_goal(T)
    return rec


@pytest.mark.parametrize("method", ["zoh", "euler"])
def test_mpc_alone_with_terminal_constraints_walks_with_zmp_in_bounds(method):
    r = lip_walk(terminal_constraints=True, discretisation=method)
    assert r["unsolved"] == 0
    assert r["plan_violation"] < 1e-4  # every plan's ZMP inside the horizon's bounds (solver tol)
    assert r["zmp_violation"] <= 1e-4  # and the ZMP the LIP actually followed
    xc, vc, xz = r["final"]
    assert xc == pytest.approx(r["final_goal"], abs=2e-3) and abs(vc) < 1e-3  # stopped over the goal


def test_default_capture_cost_without_terminal_constraints_walks_and_stops():
    r = lip_walk()
    assert r["unsolved"] == 0 and r["plan_violation"] < 1e-4 and r["zmp_violation"] <= 1e-4
    xc, vc, _ = r["final"]
    assert xc == pytest.approx(r["final_goal"], abs=2e-3) and abs(vc) < 1e-3


def test_push_makes_zmp_bounds_active_and_the_plan_keeps_them():
    r = lip_walk(push=(5.0, 0.2))  # mid-SS 2: +0.2 m/s on the COM (DCM jumps 5 cm)
    assert r["bound_active"] > 0  # the bounds were really exercised
    assert r["unsolved"] == 0 and r["plan_violation"] < 1e-4 and r["zmp_violation"] <= 1e-4
    xc, vc, _ = r["final"]
    assert xc == pytest.approx(r["final_goal"], abs=2e-3) and abs(vc) < 1e-3
    assert r["max_capture_gap"] < 5e-3


def test_a_push_beyond_the_capture_region_is_reported_by_the_capture_gap():
    # +0.3 m/s mid-SS: the DCM leaves what the stance sole can capture; the QP still "solves" (the
    # capture term is soft) but capture_gap says the plan is not capturable, so callers can fault.
    r = lip_walk(n_steps=3, push=(5.0, 0.3))
    assert r["max_capture_gap"] > 0.01
    assert r["max_dcm_gap"] > 1.0


def test_without_capture_cost_or_terminal_constraints_the_lip_runs_away():
    # the unstable mode (module docstring): eq. 19's cost alone does not stop ξ from diverging
    r = lip_walk(n_steps=2, w_capture=0.0)
    assert r["max_dcm_gap"] > 1.0 or r["unsolved"] > 0


def test_a_weak_capture_weight_is_not_enough():
    r = lip_walk(n_steps=6, w_capture=10.0)
    assert r["max_dcm_gap"] > 1.0 or r["unsolved"] > 0


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
@pytest.mark.parametrize("terminal", [False, True])
def test_warm_started_repeated_solves_match_clarabel(solver, terminal, reference_qp):
    p = MpcParams(z0=Z0, terminal_constraints=terminal)
    settings = dict(eps_abs=1e-7, eps_rel=1e-7, max_iter=10000) if solver == "osqp" else {}
    mpc = LipMpc(p, solver=solver, **settings)
    g = GaitSchedule(GaitParams(n_steps=3), heel=SOLE.heel_m, toe=SOLE.toe_m, zmp_x0=0.03)
    h = g.new_horizon(p.n, p.dt)
    x = np.array([0.03, 0.0, 0.03])
    Ad, Bd = lip_discrete(mpc.omega, 0.001, "zoh")
    iters = []
    for i in range(400):
        t = i * 0.001
        g.horizon(t, h)
        if i == 200:
            x[1] += 0.1  # a push mid-way so bounds may bind and the warm start is tested on a change
        sol = mpc.solve(x, h)
        assert sol.solved, sol.qp.status
        iters.append(sol.qp.iterations)
        if i % 50 == 0 or i == 200:
            b = mpc.blocks
            rows = [b.G] + ([b.T] if terminal else [])
            lo = np.concatenate([b.lower] + ([b.t_rhs] if terminal else []))
            hi = np.concatenate([b.upper] + ([b.t_rhs] if terminal else []))
            U_ref, status = reference_qp(sp.csc_matrix(b.H), b.f, sp.csc_matrix(np.vstack(rows)), lo, hi)
            assert status == "Solved"
            np.testing.assert_allclose(sol.U, U_ref, atol=5e-5)
            np.testing.assert_allclose(sol.X_z, mpc.A_zmp @ x + mpc.B_zmp @ U_ref, atol=5e-5)
        assert sol.zmp_bridge == pytest.approx(sol.X_z[0])
        assert sol.com_acceleration == pytest.approx(mpc.omega**2 * (x[0] - sol.X_z[0]))
        x = Ad @ x + Bd * sol.U[0]
        assert mpc.predict_zmp(0.001) == pytest.approx(x[2], abs=1e-12)
    # warm starts: re-solving a barely changed problem costs no more than the first, cold solve
    assert np.median(iters[1:]) <= iters[0]
