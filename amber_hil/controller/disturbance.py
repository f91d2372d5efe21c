"""Output disturbance observer: the constant part of what the model gets wrong, in output space.

The outputs accelerate by A ū + L_f²y + d instead of eq. (8)'s A ū + L_f²y; the observer estimates d
as a first-order low-pass (time constant τ) of the one-period prediction error,

    d̂ ← d̂ + (dt / τ) · ((ẏ_k − ẏ_{k−1}) / dt − μ̂_{k−1} − d̂),    μ̂_{k−1} = A ū + L_f²y of tick k−1,

and the QP uses L_f²y + d̂ (integral action without a second integrator in the CLF). Only rows that
were predicted in the previous tick, with no contact change since, are updated; the swing foot's
only while it flies; |d̂| is capped. Why and which rows: docs/design.md §3, "The output disturbance
observer".
"""

from __future__ import annotations

import numpy as np


class OutputDisturbanceObserver:
    """d̂ per output row; `correct(Lf2)` adds it, `predict(A, ū, Lf2)` stores the next comparison."""

    def __init__(self, n_outputs: int, period_s: float, time_constant_s: float, limit: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0 s, got {period_s}")
        self.enabled = time_constant_s > 0.0
        self.gain = min(1.0, period_s / time_constant_s) if self.enabled else 0.0
        self.inv_dt = 1.0 / period_s
        self.limit = float(limit)
        self.estimate = np.zeros(n_outputs)
        self._dy_prev = np.zeros(n_outputs)
        self._predicted = np.zeros(n_outputs)
        self._valid = np.zeros(n_outputs, dtype=bool)  # the previous tick's dy and prediction are usable
        self._innovation = np.zeros(n_outputs)
        self._off = np.zeros(n_outputs, dtype=bool)

    def reset(self) -> None:
        self.estimate.fill(0.0)
        self._valid.fill(False)

    def update(self, dy: np.ndarray, rows: np.ndarray, contact_changed: bool) -> None:
        """Fold in this tick's ẏ for the `rows` (bool mask) that may learn; after the outputs are evaluated.

        A row outside `rows` drops its estimate: it restarts from zero when it comes back."""
        if not self.enabled:
            return
        e, v, off = self._innovation, self._valid, self._off
        np.logical_and(v, rows, out=v)  # active last tick (predicted) and now
        if contact_changed:
            v.fill(False)
        np.subtract(dy, self._dy_prev, out=e)
        e *= self.inv_dt
        e -= self._predicted
        e -= self.estimate
        e *= self.gain
        e += self.estimate
        np.copyto(self.estimate, e, where=v)
        np.logical_not(rows, out=off)
        np.copyto(self.estimate, 0.0, where=off)
        # |d̂| ≤ limit: two ufuncs, the values of np.clip without its Python layer
        np.maximum(self.estimate, -self.limit, out=self.estimate)
        np.minimum(self.estimate, self.limit, out=self.estimate)
        self._dy_prev[:] = dy

    def correct(self, Lf2: np.ndarray) -> None:
        """L_f²y += d̂ (in place)."""
        if self.enabled:
            Lf2 += self.estimate

    def predict(self, A: np.ndarray, ubar: np.ndarray, Lf2_model: np.ndarray, rows: np.ndarray) -> None:
        """Remember μ̂ = A ū + L_f²y (the model's, without d̂) for the next tick's comparison."""
        if not self.enabled:
            return
        np.dot(A, ubar, out=self._predicted)
        self._predicted += Lf2_model
        self._valid[:] = rows
