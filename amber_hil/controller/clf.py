"""The rapidly exponentially stabilising CLF of paper §III-A/B, eqs. (9) and (12).

η = (y, ẏ) ∈ R^{2n}, η̇ = Fη + Gμ with F = [0 I; 0 0], G = [0; I]. P solves the CARE
FᵀP + PF − PGGᵀP + Q = 0 (scipy), P_ε = diag(I/ε, I) P diag(I/ε, I), V = ηᵀP_εη,
L_fV = ηᵀ(FᵀP_ε + P_εF)η, L_gV = 2ηᵀP_εG. The constraint (12) is L_fV + L_gV μ ≤ −γV + δ.

The rate γ is chosen deliberately: γ = c₃/ε with c₃ = λmin(Q)/λmax(P) — the standard RES-CLF rate
of Ames et al. (for Q = I: c₃ = 1/(1 + √3) ≈ 0.366, so γ ≈ 3.66 s⁻¹ at ε = 0.1). It is the rate
at which the optimal μ = −GᵀP_εη is guaranteed to shrink V_ε, so the row is always satisfiable with
δ = 0 when the inputs are unconstrained. (The author's MATLAB value works out to ~0.01 s⁻¹ and is
not used.) `rate_scale` multiplies it for tuning experiments.

Q = diag(q_y I, q_dy I) keeps P output-decoupled (P = kron(P₂, I)), so zeroing an inactive output's
η entries is exactly the same as removing that output: one CLF object serves every domain.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg


class RapidClf:
    """RES-CLF for n relative-degree-two outputs with convergence parameter ε."""

    def __init__(
        self, n: int, epsilon: float, q_position: float = 1.0, q_velocity: float = 1.0, rate_scale: float = 1.0
    ) -> None:
        if n < 1:
            raise ValueError(f"the CLF needs at least one output, got n = {n}")
        if not 0 < epsilon:
            raise ValueError(f"epsilon must be > 0, got {epsilon}")
        if not (q_position > 0 and q_velocity > 0):
            raise ValueError(f"Q weights must be > 0, got position {q_position}, velocity {q_velocity}")
        if not rate_scale > 0:
            raise ValueError(f"rate_scale must be > 0, got {rate_scale}")
        self.n = n
        self.epsilon = float(epsilon)
        I, Z = np.eye(n), np.zeros((n, n))
        self.F = np.block([[Z, I], [Z, Z]])
        self.G = np.vstack([Z, I])
        self.Q = np.diag(np.r_[np.full(n, q_position), np.full(n, q_velocity)])
        self.P = scipy.linalg.solve_continuous_are(self.F, self.G, self.Q, np.eye(n))
        scale = np.r_[np.full(n, 1.0 / epsilon), np.ones(n)]
        self.P_eps = scale[:, None] * self.P * scale[None, :]
        self.c3 = float(np.linalg.eigvalsh(self.Q).min() / np.linalg.eigvalsh(self.P).max())
        self.rate = rate_scale * self.c3 / self.epsilon  # γ of (12), s⁻¹
        self._FP = self.F.T @ self.P_eps + self.P_eps @ self.F
        self._PG2 = 2.0 * self.P_eps @ self.G  # (2n, n)
        self.eta = np.zeros(2 * n)
        self._tmp = np.zeros(2 * n)
        self.LgV = np.zeros(n)
        self.V = 0.0
        self.LfV = 0.0

    def care_residual(self) -> float:
        P = self.P
        R = self.F.T @ P + P @ self.F - P @ self.G @ self.G.T @ P + self.Q
        return float(np.abs(R).max())

    def evaluate(self, y: np.ndarray, dy: np.ndarray) -> None:
        """V, L_fV, L_gV at η = (y, ẏ)."""
        n = self.n
        self.eta[:n] = y
        self.eta[n:] = dy
        np.dot(self.P_eps, self.eta, out=self._tmp)
        self.V = float(self.eta @ self._tmp)
        np.dot(self._FP, self.eta, out=self._tmp)
        self.LfV = float(self.eta @ self._tmp)
        np.dot(self.eta, self._PG2, out=self.LgV)

    def optimal_mu(self) -> np.ndarray:
        """μ = −GᵀP_εη: the min-norm-style feedback that makes V̇ ≤ −γV hold (used by tests)."""
        return -(self.G.T @ self.P_eps @ self.eta) / self.epsilon
