"""Joints (and the IMU's pitch) whose feedback frame was lost this cycle: predicted, not fed to the
estimate as they were.

A drive whose TPDO is lost still runs: it keeps tracking its last target. The master's copy of its
position then lags the joint by v·dt per lost cycle, and an estimate, contact belief and QP fed that
frozen angle see the leg stop and jump back when the next frame arrives. Until it does, each stale
joint is carried forward at its last measured velocity (constant velocity over a few milliseconds:
the drive's own loop keeps the joint near its last setpoint), and the velocity itself is kept.
A fresh frame replaces the prediction at once. Only a bounded run of lost frames is predicted: the
loop's stale budget faults a drive that stays silent.
"""

from __future__ import annotations

import numpy as np


class StaleJointPredictor:
    """Positions and velocities of the joints for this cycle: fresh ones as measured, stale ones predicted."""

    def __init__(self, n_joints: int, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0 s, got {period_s}")
        self.dt = float(period_s)
        self.position = np.zeros(n_joints)
        self.velocity = np.zeros(n_joints)
        self.predicted = np.zeros(n_joints, dtype=bool)  # this cycle's stale joints
        self.predicted_count = 0  # joint-cycles predicted so far
        self._have = False
        self._step = np.zeros(n_joints)

    def reset(self) -> None:
        self._have = False
        self.predicted.fill(False)
        self.predicted_count = 0

    def update(self, position: np.ndarray, velocity: np.ndarray, fresh: np.ndarray) -> None:
        """Take this cycle's feedback (`fresh[i]`: drive i's frame arrived in this cycle)."""
        if not self._have:
            # Nothing to predict from yet: take the feedback as it is (the loop waits for a first frame).
            self.position[:] = position
            self.velocity[:] = velocity
            self.predicted.fill(False)
            self._have = bool(fresh.all())
            return
        np.logical_not(fresh, out=self.predicted)
        np.multiply(self.velocity, self.dt, out=self._step)
        self.position += self._step  # every joint carried forward at v dt; the fresh ones then measured
        np.copyto(self.position, position, where=fresh)
        np.copyto(self.velocity, velocity, where=fresh)
        self.predicted_count += int(np.count_nonzero(self.predicted))


class StaleImuPredictor:
    """The IMU's pitch and rate for this cycle: as measured, or carried forward at the last rate.

    The torso keeps rotating while a frame is lost; the frozen pitch would lag it by rate·dt per lost
    cycle (the base estimate by that times the leg length). Python floats: two numbers, no arrays.
    """

    def __init__(self, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0 s, got {period_s}")
        self.dt = float(period_s)
        self.pitch = 0.0
        self.rate = 0.0
        self.predicted_count = 0  # cycles predicted so far
        self._have = False

    def update(self, pitch: float, rate: float, fresh: bool) -> None:
        """Take this cycle's IMU feedback (`fresh`: its frame arrived for this cycle)."""
        if fresh or not self._have:
            self.pitch, self.rate = float(pitch), float(rate)
            self._have = self._have or fresh
            return
        self.pitch += self.rate * self.dt
        self.predicted_count += 1
