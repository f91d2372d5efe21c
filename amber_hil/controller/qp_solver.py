"""One small QP interface with two backends: OSQP (sparse ADMM) and DAQP (dense dual active set).

    minimise ½ xᵀ P x + qᵀ x   subject to   l ≤ A x ≤ u      (rows with l == u are equalities)

The unified QP (paper eq. 22) and the MPC-QP (eq. 20) are set up once; every tick only the values
change (`update`) and the backend re-solves warm (`solve`). The sparsity pattern of P and A is fixed
at `setup` (csc with explicit structural entries, `.data` refilled in place); P is passed full and
symmetric. `update` also takes P or A as a dense array of the full shape: only its entries on the
setup pattern are read (the caller then needs no csc copy of a matrix it keeps dense). A row with
l > u makes `solve` report `solved=False` without calling the backend (both solvers would return a
stale point marked solved, docs/design.md §8); whenever `solved` is False, `x` is NaN.
`QpSolution.x` is a view into solver-owned storage, overwritten by the next `solve`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

INFINITY = 1e30  # both solvers' "no bound" value; ±inf from callers is clipped to it


class QpShapeError(ValueError):
    """update() got data whose shape or sparsity pattern differs from setup()."""


@dataclass
class QpSolution:
    x: np.ndarray
    status: str
    solved: bool
    iterations: int
    solve_time_s: float


class QpSolver(Protocol):
    name: str
    n: int
    m: int
    # True when a diagonal scaling of the variables does not change the problem the backend solves
    # (DAQP's least-distance form); callers that scale for the backend's tolerances may then skip it.
    scale_invariant: bool

    def setup(self, P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, l: np.ndarray, u: np.ndarray) -> None: ...

    def update(
        self,
        *,
        P: sp.csc_matrix | np.ndarray | None = None,
        q: np.ndarray | None = None,
        A: sp.csc_matrix | np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
    ) -> None: ...

    def solve(self) -> QpSolution: ...


def _check_csc(name: str, M, shape: tuple[int, int]) -> None:
    if not sp.issparse(M) or M.format != "csc":
        raise QpShapeError(f"{name} must be a scipy.sparse csc_matrix, got {type(M).__name__}")
    if M.shape != shape:
        raise QpShapeError(f"{name} has shape {M.shape}, expected {shape}")
    if not M.has_canonical_format:
        raise QpShapeError(
            f"{name} must be canonical (sorted indices, no duplicates): call "
            f"{name}.sum_duplicates() before setup and keep that pattern"
        )


class _Base:
    """Shared bookkeeping: shapes, pattern checks, bounds storage, the l ≤ u guard."""

    name = "base"
    scale_invariant = False

    def __init__(self) -> None:
        self.n = 0
        self.m = 0
        self._is_setup = False

    # -- setup helpers -------------------------------------------------------------------------
    def _setup_common(self, P, q, A, l, u) -> None:
        q = np.asarray(q, dtype=float)
        if q.ndim != 1:
            raise QpShapeError(f"q must be 1-D, got shape {q.shape}")
        n = q.shape[0]
        if not sp.issparse(A):
            raise QpShapeError(f"A must be a scipy.sparse csc_matrix, got {type(A).__name__}")
        m = A.shape[0]
        _check_csc("P", P, (n, n))
        _check_csc("A", A, (m, n))
        PT = P.T.tocsc()
        PT.sort_indices()
        if not (np.array_equal(PT.indptr, P.indptr) and np.array_equal(PT.indices, P.indices)):
            raise QpShapeError(
                "P must be the FULL symmetric Hessian (both triangles, symmetric pattern); "
                "it is not (an upper-triangular P is the usual mistake)"
            )
        scale = max(1.0, float(np.abs(P.data).max())) if P.nnz else 1.0
        if P.nnz and np.abs(PT.data - P.data).max() > 1e-9 * scale:
            raise QpShapeError("P must be symmetric: P - Pᵀ is not ~0")
        self.n, self.m = n, m
        self._P_indptr, self._P_indices = P.indptr.copy(), P.indices.copy()
        self._A_indptr, self._A_indices = A.indptr.copy(), A.indices.copy()
        self._P_src = (P.indptr, P.indices)
        self._A_src = (A.indptr, A.indices)
        # row-major positions of the csc entries in a dense matrix, for dense updates
        self._P_flat = (P.indices * n + np.repeat(np.arange(n), np.diff(P.indptr))).astype(np.intp)
        self._A_flat = (A.indices * n + np.repeat(np.arange(n), np.diff(A.indptr))).astype(np.intp)
        self._q = q.copy()
        self._l = np.empty(m)
        self._u = np.empty(m)
        self._bad = np.empty(m, dtype=bool)
        self._x = np.full(n, np.nan)
        self._store_bounds(l, u)

    def _store_bounds(self, l, u) -> None:
        # np.maximum/np.minimum rather than np.clip: the same values, without np.clip's Python layer
        if l is not None:
            self._clip_vec("l", l, self._l)
        if u is not None:
            self._clip_vec("u", u, self._u)

    def _clip_vec(self, name: str, src, dst: np.ndarray) -> None:
        """dst = src clipped to ±INFINITY (copied while clipping: two ufunc calls)."""
        if not (isinstance(src, np.ndarray) and src.dtype == np.float64):
            src = np.asarray(src, dtype=float)
        if src.shape != dst.shape:
            raise QpShapeError(f"{name} has shape {src.shape}, expected {dst.shape}")
        np.maximum(src, -INFINITY, out=dst)
        np.minimum(dst, INFINITY, out=dst)

    def _copy_vec(self, name: str, src, dst: np.ndarray) -> None:
        src = np.asarray(src, dtype=float)
        if src.shape != dst.shape:
            raise QpShapeError(f"{name} has shape {src.shape}, expected {dst.shape}")
        np.copyto(dst, src)

    def _check_dense(self, name: str, M, shape: tuple[int, int]) -> bool:
        """True if M is a dense update (a float64 array of `shape`); False for a csc one."""
        if not isinstance(M, np.ndarray):
            return False
        if M.shape != shape or M.dtype != np.float64:
            raise QpShapeError(
                f"{name} must be a csc_matrix with the setup() pattern or a dense float64 array of "
                f"shape {shape}, got a {M.dtype} array of shape {M.shape}"
            )
        return True

    def _check_pattern(self, name: str, M, indptr, indices, src, shape) -> None:
        if getattr(M, "indptr", None) is src[0] and getattr(M, "indices", None) is src[1] and M.shape == shape:
            return  # the caller refilled the same matrix's .data in place (every tick): pattern unchanged
        if not sp.issparse(M) or M.format != "csc" or M.shape != shape:
            raise QpShapeError(
                f"{name} must be a csc_matrix of shape {shape} with the setup() pattern, "
                f"got {type(M).__name__} {getattr(M, 'shape', None)}"
            )
        if M.indptr is src[0] and M.indices is src[1]:
            return  # the caller refilled the same matrix's .data in place: pattern unchanged
        if not (np.array_equal(M.indptr, indptr) and np.array_equal(M.indices, indices)):
            raise QpShapeError(
                f"{name}'s sparsity pattern differs from setup() ({M.nnz} entries vs "
                f"{indices.size}): keep explicit structural entries, change values only"
            )

    def _require_setup(self) -> None:
        if not self._is_setup:
            raise RuntimeError(f"{self.name} solver: call setup() before update() or solve()")

    def _inconsistent_bounds(self) -> bool:
        np.greater(self._l, self._u, out=self._bad)
        return bool(self._bad.any())

    def _fail(self, status: str, iterations: int, t0: float) -> QpSolution:
        self._x.fill(np.nan)
        return QpSolution(self._x, status, False, iterations, time.perf_counter() - t0)


class OsqpSolver(_Base):
    """OSQP 1.1 behind QpSolver. Warm-started ADMM; settings chosen for a 1 kHz tick.

    max_iter bounds the tail (docs/design.md §8: up to 475 iterations, ~1 ms p99 on the 43×55 QP); a hit
    is reported as unsolved, never as solved. time_limit (s) is off by default because a wall-clock
    stop makes results depend on machine load (tests and lockstep runs must be deterministic); the
    realtime loop should pass one below its period. check_termination=10 checks the residuals
    every 10 iterations (cheaper than every one, and finer than OSQP's default 25).
    """

    name = "osqp"
    DEFAULTS = dict(
        verbose=False,
        eps_abs=1e-5,
        eps_rel=1e-5,
        polishing=False,
        warm_starting=True,
        adaptive_rho=True,
        max_iter=1000,
        time_limit=1e10,
        check_termination=10,
    )

    def __init__(self, **settings) -> None:
        super().__init__()
        self.settings = {**self.DEFAULTS, **settings}
        self._prob: osqp.OSQP | None = None

    def setup(self, P, q, A, l, u) -> None:
        self._setup_common(P, q, A, l, u)
        rows = P.indices
        cols = np.repeat(np.arange(self.n), np.diff(P.indptr))
        self._p_upper = np.flatnonzero(rows <= cols)  # csc data positions of triu(P), in triu's order
        self._p_upper_flat = self._P_flat[self._p_upper]  # ... and their row-major positions
        P_upper = sp.triu(P, format="csc")
        P_upper.sort_indices()
        self._px = np.empty(self._p_upper.size)
        np.take(P.data, self._p_upper, out=self._px)
        if not np.array_equal(P_upper.data, self._px):
            raise QpShapeError("P's upper-triangle extraction disagrees with scipy.triu: P pattern is not canonical")
        self._ax = np.array(A.data, dtype=float)
        self._prob = osqp.OSQP()
        if self._inconsistent_bounds():
            raise QpShapeError(f"setup bounds have l > u on rows {np.flatnonzero(self._bad).tolist()}")
        self._prob.setup(P_upper, self._q, A, self._l, self._u, **self.settings)
        self._y_good = np.zeros(self.m)
        self._x_good = np.zeros(self.n)
        self._have_good = False
        self._reseed = False
        self._is_setup = True

    def update(self, *, P=None, q=None, A=None, l=None, u=None) -> None:
        self._require_setup()
        if P is not None:
            if self._check_dense("P", P, (self.n, self.n)):
                np.take(P, self._p_upper_flat, out=self._px)
            else:
                self._check_pattern("P", P, self._P_indptr, self._P_indices, self._P_src, (self.n, self.n))
                np.take(P.data, self._p_upper, out=self._px)
        if A is not None:
            if self._check_dense("A", A, (self.m, self.n)):
                np.take(A, self._A_flat, out=self._ax)
            else:
                self._check_pattern("A", A, self._A_indptr, self._A_indices, self._A_src, (self.m, self.n))
                np.copyto(self._ax, A.data)
        if q is not None:
            self._copy_vec("q", q, self._q)
        self._store_bounds(l, u)
        if P is not None or A is not None:
            self._prob.update(Px=self._px if P is not None else None, Ax=self._ax if A is not None else None)
        if q is not None:
            self._prob.update(q=self._q)
        # Bounds always go together: OSQP rejects (and then silently ignores) an l above the old u.
        if (l is not None or u is not None) and not self._inconsistent_bounds():
            self._prob.update(l=self._l, u=self._u)

    def solve(self) -> QpSolution:
        self._require_setup()
        t0 = time.perf_counter()
        if self._inconsistent_bounds():
            return self._fail("primal infeasible (l > u)", 0, t0)
        if self._reseed:
            # After a failure ADMM's iterates are far off; restart from the last good primal-dual pair.
            self._prob.warm_start(x=self._x_good, y=self._y_good)
            self._reseed = False
        res = self._prob.solve(raise_error=False)
        info = res.info
        if info.status_val != osqp.SolverStatus.OSQP_SOLVED or not np.all(np.isfinite(res.x)):
            self._reseed = self._have_good
            return self._fail(info.status, int(info.iter), t0)
        np.copyto(self._x, res.x)
        np.copyto(self._x_good, res.x)
        np.copyto(self._y_good, res.y)
        self._have_good = True
        return QpSolution(self._x, info.status, True, int(info.iter), time.perf_counter() - t0)


class DaqpSolver(_Base):
    """DAQP 0.11 behind QpSolver: dense H and A, kept in the daqp.Model's workspace across solves.

    DAQP factors H = RᵀR and solves the least-distance problem in w = R x; `update` hands it only
    what changed (H when P is given, A when A is given), and it refactors then. Factoring here
    instead, block by block (the plan's constant 30×30 block once), was measured no faster in
    Python than DAQP's own factorisation of the whole 43×43 H (docs/performance.md, "One model
    evaluation a tick").
    DAQP solves a positive semidefinite H; an indefinite one makes its update fail, and `solve`
    then reports "nonconvex" without calling it (its solve would return NaN marked optimal).

    The model keeps the previous active set when `sense` is not passed to update (a warm start).
    Equalities use sense flag 5. After a failed solve the active set is reset to the equalities
    only (a cold start), as a bad active set would otherwise seed the next tick. A returned
    "optimal" point is also checked against l ≤ A x ≤ u (one dense mat-vec) so a solver slip can
    never be reported as solved.
    """

    name = "daqp"
    scale_invariant = True  # its least-distance form absorbs a diagonal scaling S: (A S)(R S)⁻¹ = A R⁻¹
    EXIT = {
        2: "solved (soft)",
        1: "solved",
        -1: "primal infeasible",
        -2: "cycling",
        -3: "unbounded",
        -4: "iteration limit",
        -5: "nonconvex",
        -6: "overdetermined initial active set",
    }
    DEFAULTS = dict(iter_limit=1000, primal_tol=1e-6, time_limit=0.0)
    SENSE_EQUALITY = 5
    SENSE_INEQUALITY = 0

    def __init__(self, check_tol: float = 1e-5, **settings) -> None:
        super().__init__()
        self.settings = {**self.DEFAULTS, **settings}
        self.check_tol = check_tol
        self._model: daqp.Model | None = None

    def setup(self, P, q, A, l, u) -> None:
        self._setup_common(P, q, A, l, u)
        n, m = self.n, self.m
        self._H = np.zeros((n, n))
        self._A = np.zeros((m, n))
        np.put(self._H, self._P_flat, P.data)
        np.put(self._A, self._A_flat, A.data)
        # the setup pattern as 0/1 masks: a dense update is read on the pattern only
        self._p_mask = np.zeros((n, n))
        self._a_mask = np.zeros((m, n))
        np.put(self._p_mask, self._P_flat, 1.0)
        np.put(self._a_mask, self._A_flat, 1.0)
        self._eq = np.empty(m, dtype=bool)
        self._eq_key = b""
        self._sense = np.zeros(m, dtype=np.int32)
        self._ax = np.empty(m)
        self._viol = np.empty(m)
        self._viol2 = np.empty(m)
        if self._inconsistent_bounds():
            raise QpShapeError(f"setup bounds have l > u on rows {np.flatnonzero(self._bad).tolist()}")
        self._refresh_sense()
        self._model = daqp.Model()
        self._model.settings = self.settings
        flag, _ = self._model.setup(self._H, self._q, self._A, self._u, self._l, self._sense)
        # An indefinite P (setup's values may be placeholders, e.g. the unified QP's ū block before
        # its first tick) is reported by solve until an update makes it definite.
        self._not_definite = flag == -5
        if flag < 0 and not self._not_definite:
            raise QpShapeError(f"daqp setup failed: {self.EXIT.get(flag, flag)}")
        self._cold = False
        self._is_setup = True

    def _refresh_sense(self) -> bool:
        """Equality flags from l == u; returns True if the set of equality rows changed."""
        np.equal(self._l, self._u, out=self._eq)
        key = self._eq.tobytes()  # a cheap exact comparison with the last set
        if key == self._eq_key:
            return False
        self._eq_key = key
        np.multiply(self._eq, self.SENSE_EQUALITY - self.SENSE_INEQUALITY, out=self._sense)
        self._sense += self.SENSE_INEQUALITY
        return True

    def update(self, *, P=None, q=None, A=None, l=None, u=None) -> None:
        self._require_setup()
        if P is not None:
            if self._check_dense("P", P, (self.n, self.n)):
                np.multiply(P, self._p_mask, out=self._H)
            else:
                self._check_pattern("P", P, self._P_indptr, self._P_indices, self._P_src, (self.n, self.n))
                np.put(self._H, self._P_flat, P.data)
        if A is not None:
            if self._check_dense("A", A, (self.m, self.n)):
                np.multiply(A, self._a_mask, out=self._A)
            else:
                self._check_pattern("A", A, self._A_indptr, self._A_indices, self._A_src, (self.m, self.n))
                np.put(self._A, self._A_flat, A.data)
        if q is not None:
            self._copy_vec("q", q, self._q)
        self._store_bounds(l, u)
        bounds = l is not None or u is not None
        sense = None
        if bounds and self._refresh_sense():
            sense = self._sense  # equality set changed: the old active set is no longer valid
        if self._cold:
            self._refresh_sense()
            sense = self._sense
            self._cold = False
        flag = self._model.update(
            H=self._H if P is not None else None,
            f=self._q if q is not None else None,
            A=self._A if A is not None else None,
            bupper=self._u if bounds else None,
            blower=self._l if bounds else None,
            sense=sense,
        )
        if P is not None:
            self._not_definite = flag == -5

    def solve(self) -> QpSolution:
        self._require_setup()
        t0 = time.perf_counter()
        if self._not_definite:
            return self._fail("nonconvex (P is not positive semidefinite)", 0, t0)
        if self._inconsistent_bounds():
            return self._fail("primal infeasible (l > u)", 0, t0)
        x, _, flag, info = self._model.solve()
        iters = int(info["iterations"])
        if flag != 1:
            self._cold = True
            return self._fail(self.EXIT.get(flag, f"daqp exit {flag}"), iters, t0)
        np.dot(self._A, x, out=self._ax)
        worst = 0.0
        if self.m:
            np.subtract(self._l, self._ax, out=self._viol)
            np.subtract(self._ax, self._u, out=self._viol2)
            np.maximum(self._viol, self._viol2, out=self._viol)
            worst = float(np.maximum.reduce(self._viol))
        if not math.isfinite(worst) or worst > self.check_tol:
            self._cold = True
            return self._fail(f"solution violates l <= A x <= u by {worst:.2e}", iters, t0)
        np.copyto(self._x, x)
        return QpSolution(self._x, "solved", True, iters, time.perf_counter() - t0)


_BACKENDS = {"osqp": OsqpSolver, "daqp": DaqpSolver}


def make_solver(name: str = "osqp", **settings) -> QpSolver:
    """A QP solver by name ("osqp" default, "daqp"); settings go to the backend (unknown → ValueError)."""
    try:
        cls = _BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown QP solver {name!r}: choose one of {sorted(_BACKENDS)}") from None
    if cls is DaqpSolver:
        allowed = set(daqp.Model().settings) | {"check_tol"}
    else:
        allowed = None  # OSQP validates its own settings at setup (unknown name → ValueError)
    if allowed is not None:
        unknown = set(settings) - allowed
        if unknown:
            raise ValueError(f"unknown daqp setting(s) {sorted(unknown)}: allowed {sorted(allowed)}")
    return cls(**settings)
