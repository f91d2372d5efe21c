"""OSQP vs DAQP on the same sequences of QPs, solved as the controller solves them.

Per backend (`controller.qp_solver`, the controller's settings): `setup` once, then per QP `update`
+ `solve` timed together (the cost a tick pays); iterations, unsolved counts, and the agreement of
each solved x with clarabel (an independent interior-point solver). Sources: ``walk`` (the unified
controller's QPs recorded in an in-process walk, or an npz given with ``--solvers-record PATH``),
``mpc`` (the LIP-MPC alone) and ``synthetic`` (QPs shaped like eq. 22). Sizes and details:
docs/performance.md, "What `bench solvers` and `bench setpoints` run".
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from amber_hil.bench import main, percentiles_us

NAME = "solvers"
DESCRIPTION = "OSQP vs DAQP: update+solve time, iterations, failures and clarabel agreement on recorded QPs"
BACKENDS = ("osqp", "daqp")


def add_arguments(group) -> None:
    group.add_argument(
        "--solvers-sources",
        default="walk,mpc,synthetic",
        help="comma-separated QP sources: walk, mpc, synthetic (default all)",
    )
    group.add_argument("--solvers-steps", type=int, default=2, help="steps of the recorded walk (default 2)")
    group.add_argument(
        "--solvers-ticks", type=int, default=4000, help="at most this many QPs per source (default 4000)"
    )
    group.add_argument("--solvers-record", metavar="PATH", help="npz of QPs recorded by closed_loop.walk")
    group.add_argument(
        "--solvers-reference-every", type=int, default=1, help="check every k-th QP against clarabel (default 1: all)"
    )


# ---------------------------------------------------------------------------------------- sources
def _qps_from_npz(path: Path, limit: int) -> list[dict]:
    data = np.load(path)
    ticks = sorted({int(k.split("_", 1)[0][4:]) for k in data.files if k.startswith("tick")})[:limit]
    out = []
    for k in ticks:

        def g(name, k=k):
            return data[f"tick{k}_{name}"]

        m, n = (int(v) for v in g("shape"))
        out.append(
            dict(
                P=(g("P_data"), g("P_indices"), g("P_indptr"), (n, n)),
                A=(g("A_data"), g("A_indices"), g("A_indptr"), (m, n)),
                q=g("q"),
                l=g("l"),
                u=g("u"),
            )
        )
    return out


def _walk_qps(steps: int, limit: int, record: str | None) -> tuple[list[dict], dict]:
    if record:
        return _qps_from_npz(Path(record), limit), {}
    from amber_hil.closed_loop import walk

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "qps.npz"
        r = walk("unified", steps=steps, settle_s=0.0, record_qp_ticks=tuple(range(limit)), record_qp_path=path)
        qps = _qps_from_npz(path, limit)
    return qps, {
        "walk_fell_count": int(r.fell),
        "walk_touchdowns_count": r.touchdowns,
        "walk_simulated_s": float(r.duration_s),
    }


# The LIP-MPC alone (no whole-body QP): capture weight and bridge sample of the LIP tests.
LIP_ONLY_MPC = {"w_capture": 1e4, "bridge_lead": None}


def _mpc_qps(limit: int) -> list[dict]:
    from amber_hil.config import load_robot
    from amber_hil.controller.gait import GaitParams, GaitSchedule
    from amber_hil.controller.lip_mpc import LipMpc, MpcParams, lip_discrete, squat_com_height

    robot = load_robot()
    mpc = LipMpc(MpcParams(z0=squat_com_height(robot), **LIP_ONLY_MPC))
    g = GaitSchedule(GaitParams(n_steps=4), heel=robot.sole.heel_m, toe=robot.sole.toe_m, zmp_x0=0.03)
    h = g.new_horizon(mpc.n, mpc.params.dt)
    tick = 0.001
    Ad, Bd = lip_discrete(mpc.omega, tick, "zoh")
    x = np.array([0.03, 0.0, 0.03])
    P = mpc._P
    A = mpc._A
    out = []
    for i in range(limit):
        t = i * tick
        if i == limit // 2:
            x[1] += 0.2  # a push, so the ZMP bounds become active in part of the sequence
        g.horizon(t, h)
        sol = mpc.solve(x, h)
        b = mpc.blocks
        out.append(
            dict(
                P=(P.data.copy(), P.indices, P.indptr, P.shape),
                A=(A.data.copy(), A.indices, A.indptr, A.shape),
                q=b.f.copy(),
                l=b.lower.copy(),
                u=b.upper.copy(),
            )
        )
        if sol.solved:
            x = Ad @ x + Bd * sol.U[0]
    return out


def _synthetic_qps(limit: int, seed: int = 0) -> list[dict]:
    """43 × 55 QPs shaped like eq. 22, values drifting over ticks; feasible by construction."""
    import scipy.sparse as sp

    from amber_hil.config import load_robot
    from amber_hil.controller.lip_mpc import LipMpc, MpcParams, squat_com_height

    rng = np.random.default_rng(seed)
    n_u, N = 12, 30
    n = n_u + N + 1
    mpc = LipMpc(MpcParams(z0=squat_com_height(load_robot()), **LIP_ONLY_MPC))
    J0 = rng.normal(size=(6, n_u))
    J1 = rng.normal(size=(6, n_u)) * 0.1
    Hc0 = rng.normal(size=(n_u, n_u))
    C0 = rng.normal(size=(1 + 4 + 4 + 2, n_u))  # CLF, ZMP (2 feet × 2), friction (2 × 2), F_z ≥ F_min
    q_noise = rng.normal(size=n_u) * 0.1
    z_f0 = np.concatenate([rng.normal(size=n_u) * 0.5, np.full(N, 0.01), [0.0]])
    z_dir = rng.normal(size=n) * 0.05
    z_dir[-1] = 0.0
    bridge0 = rng.normal(size=n_u) * 0.01 + 0.1
    margin_l = np.abs(rng.normal(size=55)) * 0.2
    margin_u = np.abs(rng.normal(size=55)) * 0.2
    out = []
    for k in range(limit):
        s = np.sin(2 * np.pi * k / 1000.0)
        Aclf = Hc0 + 0.05 * s * np.eye(n_u)
        Hc = Aclf.T @ Aclf + 1e-3 * np.eye(n_u)  # ūᵀAᵀAū + regularisation (eq. 14)
        P = np.zeros((n, n))
        P[:n_u, :n_u] = Hc
        P[n_u : n_u + N, n_u : n_u + N] = mpc.blocks.H
        P[-1, -1] = 10.0  # p δ²
        q = np.zeros(n)
        q[:n_u] = q_noise + 5.0 * np.cos(2 * np.pi * k / 700.0)
        q[n_u : n_u + N] = np.linspace(-1, 1, N) * 0.5 * s
        rows = np.zeros((55, n))
        rows[0:11, :n_u] = C0 + 0.02 * s
        rows[0, -1] = -1.0  # CLF row relaxed by δ (eq. 12)
        rows[11:17, :n_u] = np.eye(6, n_u)  # torque bounds
        rows[17:23, :n_u] = J0 + s * J1  # holonomic equalities (eq. 13)
        rows[23, :n_u] = bridge0  # bridge (eq. 22): COM accel row ...
        rows[23, n_u] = mpc.params.dt  # ... + the first predicted ZMP
        rows[24:54, n_u : n_u + N] = mpc.B_zmp  # MPC ZMP rows (eq. 18)
        rows[54, -1] = 1.0  # δ ≥ 0
        z_f = z_f0 + s * z_dir  # a feasible point, drifting
        Az = rows @ z_f
        l = Az - margin_l
        u = Az + margin_u
        l[11:17], u[11:17] = -30.0, 30.0
        l[17:24] = u[17:24] = Az[17:24]  # holonomic + bridge: equalities
        l[0] = -np.inf
        l[54], u[54] = 0.0, np.inf
        Ps = sp.csc_matrix(P)
        As = sp.csc_matrix(rows)
        out.append(
            dict(
                P=(Ps.data, Ps.indices, Ps.indptr, Ps.shape),
                A=(As.data, As.indices, As.indptr, As.shape),
                q=q,
                l=l,
                u=u,
            )
        )
    # one pattern for the whole sequence (values only change, like the controller's QP)
    base_P, base_A = out[0]["P"], out[0]["A"]
    for qp in out:
        assert np.array_equal(qp["P"][1], base_P[1]) and np.array_equal(qp["A"][1], base_A[1])
    return out


# -------------------------------------------------------------------------------------- measuring
def _csc(t):
    import scipy.sparse as sp

    return sp.csc_matrix(t[:3], shape=t[3])


def _reference(qps: list[dict], every: int) -> dict[int, np.ndarray]:
    import clarabel
    import scipy.sparse as sp

    ref = {}
    for i in range(0, len(qps), every):
        qp = qps[i]
        P, A = _csc(qp["P"]), _csc(qp["A"])
        l, u = np.asarray(qp["l"], float), np.asarray(qp["u"], float)
        eq = l == u
        hi = ~eq & (u < 1e20)
        lo = ~eq & (l > -1e20)
        Ac = sp.vstack([A[eq], A[hi], -A[lo]], format="csc")
        b = np.concatenate([u[eq], u[hi], -l[lo]])
        cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(hi.sum() + lo.sum()))]
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-9
        sol = clarabel.DefaultSolver(sp.triu(P, format="csc"), np.asarray(qp["q"], float), Ac, b, cones, st).solve()
        if str(sol.status) == "Solved":
            ref[i] = np.array(sol.x)
    return ref


def _run_backend(name: str, qps: list[dict], ref: dict[int, np.ndarray]) -> dict[str, float]:
    from amber_hil.controller.qp_solver import make_solver

    solver = make_solver(name)
    P, A = _csc(qps[0]["P"]), _csc(qps[0]["A"])
    solver.setup(P, qps[0]["q"], A, qps[0]["l"], qps[0]["u"])
    times, iters, errs, rel = [], [], [], []
    unsolved = 0
    for i, qp in enumerate(qps):
        P.data[:] = qp["P"][0]
        A.data[:] = qp["A"][0]
        t0 = time.perf_counter()
        solver.update(P=P, q=qp["q"], A=A, l=qp["l"], u=qp["u"])
        sol = solver.solve()
        times.append(time.perf_counter() - t0)
        iters.append(sol.iterations)
        if not sol.solved:
            unsolved += 1
            continue
        if i in ref:
            e = float(np.abs(sol.x - ref[i]).max())
            errs.append(e)
            rel.append(e / (1.0 + float(np.abs(ref[i]).max())))
    out = percentiles_us(times, f"{name}_update_solve")
    it = np.array(iters)
    out[f"{name}_iterations_p50"] = float(np.percentile(it, 50))
    out[f"{name}_iterations_p99"] = float(np.percentile(it, 99))
    out[f"{name}_iterations_max"] = int(it.max())
    out[f"{name}_unsolved_count"] = unsolved
    out[f"{name}_over_1ms_count"] = int(np.sum(np.array(times) > 1e-3))
    if errs:
        out[f"{name}_vs_clarabel_abs_max"] = max(errs)
        out[f"{name}_vs_clarabel_rel_p99"] = float(np.percentile(rel, 99))
    return out


def run(args: argparse.Namespace) -> dict:
    quick = bool(getattr(args, "quick", False))
    sources = [s.strip() for s in getattr(args, "solvers_sources", "walk,mpc,synthetic").split(",") if s.strip()]
    unknown = sorted(set(sources) - {"walk", "mpc", "synthetic"})
    if unknown:
        raise ValueError(f"--solvers-sources: unknown source(s) {unknown}; choose from walk, mpc, synthetic")
    limit = 300 if quick else int(getattr(args, "solvers_ticks", 4000))
    every = max(1, int(getattr(args, "solvers_reference_every", 1)))
    result: dict[str, float] = {}
    for src in sources:
        t0 = time.perf_counter()
        if src == "walk":
            qps, extra = _walk_qps(
                1 if quick else int(getattr(args, "solvers_steps", 2)), limit, getattr(args, "solvers_record", None)
            )
            result.update(extra)
        elif src == "mpc":
            qps = _mpc_qps(limit)
        else:
            qps = _synthetic_qps(limit)
        print(
            f"  {src}: {len(qps)} QPs ({qps[0]['P'][3][0]} vars × {qps[0]['A'][3][0]} rows) in "
            f"{time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
            flush=True,
        )
        ref = _reference(qps, every)
        result[f"{src}_qp_count"] = len(qps)
        result[f"{src}_reference_count"] = len(ref)
        for name in BACKENDS:
            for key, value in _run_backend(name, qps, ref).items():
                result[f"{src}_{key}"] = value
    return result


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
