"""Ruckig safety filter on the drive setpoint stream (docs/design.md §3, "The setpoint filter").

A raw q_d that is one step within the velocity, acceleration and jerk limits from the filter's last
output goes out unchanged (`passed` counts those ticks); a stream that breaks a limit is re-planned
by one 6-DoF Ruckig instance (Δt = the setpoint period, unsynchronised joints) from its own previous
output, so the position setpoint never jumps whatever the QP does. The velocity setpoint q̇_d is
passed on clipped to ±max_velocity (clips counted), not replaced by Ruckig's velocity. The filter
costs torque wherever u* moves faster than the limits allow (mode "setpoints"); in mode
"feedforward" u* rides on the torque offset, which it does not touch. No allocation per tick beyond
what Ruckig's list-based binding forces.
"""

from __future__ import annotations

import math

import numpy as np
import ruckig

from amber_hil.controller.types import Setpoints
from amber_hil.schema.controller import SmoothingConfig


class SmoothingError(RuntimeError):
    """The filter was used wrongly (filter before reset)."""


class SetpointSmoother:
    """One `ruckig.Ruckig(6, period)` filtering (q_d, q̇_d) in place; a pass-through when disabled."""

    def __init__(self, config: SmoothingConfig, period: float) -> None:
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise ValueError(f"smoothing period must be a number of seconds > 0, got {period!r}")
        self.config = config
        self.enabled = config.enabled
        self.period = float(period)
        self._ruckig = ruckig.Ruckig(6, self.period)
        self._input = ruckig.InputParameter(6)
        self._output = ruckig.OutputParameter(6)
        self._input.max_velocity = list(config.max_velocity)
        self._input.max_acceleration = list(config.max_acceleration)
        self._input.max_jerk = list(config.max_jerk)
        self._input.synchronization = ruckig.Synchronization.No
        self._v_max = np.array(config.max_velocity)
        self._v_min = -self._v_max
        self._target_v = np.zeros(6)
        self._target_a = np.zeros(6)
        self._last_target_v = np.zeros(6)
        self._last_target_p = np.zeros(6)
        self._speed = np.zeros(6)
        self._a_max = np.array(config.max_acceleration)
        self._a_min = -self._a_max
        self._clipped = np.zeros(6, dtype=bool)
        # Velocity setpoints beyond max_velocity are clipped and counted per joint.
        self.velocity_clip_counts = np.zeros(6, dtype=np.int64)
        self.updates = 0
        self.failures = 0  # ticks Ruckig could not compute, rate-limited instead (see _rate_limit)
        self._prev_p = np.zeros(6)
        self._prev_v = np.zeros(6)
        self._step = np.zeros(6)
        self._dv_max = np.array(config.max_acceleration) * self.period
        self._j_max = np.array(config.max_jerk)
        # The output stream as the drives see it: last position and its backward differences.
        self._out_p = np.zeros(6)
        self._out_v = np.zeros(6)
        self._out_a = np.zeros(6)
        self._step_v = np.zeros(6)
        self._step_a = np.zeros(6)
        self._step_j = np.zeros(6)
        self._ok = np.zeros(6, dtype=bool)
        self.passed = 0  # ticks the raw q_d was within every limit and went out unchanged
        try:
            self._ruckig.validate_input(self._input, False, True)
        except ruckig.RuckigError as exc:
            raise ValueError(f"[smoothing] limits rejected by Ruckig: {str(exc).strip()}") from None
        self._primed = False

    def reset(self, q: np.ndarray, v: np.ndarray) -> None:
        """Start the filter at position setpoint `q` moving at `v` (6 each), zero acceleration.

        Reset it to the first q_d it will filter (or the joint state, if that is all there is: in
        mode "setpoints" q_d sits u*/K_p away from q and the filter then ramps over ~20 ms)."""
        self._input.current_position = q
        self._input.current_velocity = np.clip(v, self._v_min, self._v_max)
        self._input.current_acceleration = [0.0] * 6
        np.copyto(self._last_target_p, q)
        np.clip(v, self._v_min, self._v_max, out=self._last_target_v)
        np.copyto(self._out_p, q)
        np.copyto(self._out_v, self._last_target_v)
        self._out_a[:] = 0.0
        self._primed = True

    def filter(self, setpoints: Setpoints) -> Setpoints:
        """Replace setpoints.position by the filter's next position, clip setpoints.velocity to
        ±max_velocity (both unchanged when disabled). The torque offset is never touched."""
        if not self.enabled:
            return setpoints
        if not self._primed:
            raise SmoothingError("SetpointSmoother.filter called before reset(q, v)")
        self.updates += 1
        if self._within_limits(setpoints.position):
            # The raw q_d is one step the limits allow: it goes out unchanged, and Ruckig's state
            # follows the stream so a later re-plan starts where the drives are.
            self.passed += 1
            inp = self._input
            inp.current_position = setpoints.position
            # bounds by np.maximum/np.minimum: np.clip's values, without its Python layer (every tick)
            np.maximum(self._step_v, self._v_min, out=self._step_v)
            inp.current_velocity = np.minimum(self._step_v, self._v_max, out=self._step_v)
            np.maximum(self._step_a, self._a_min, out=self._step_a)
            inp.current_acceleration = np.minimum(self._step_a, self._a_max, out=self._step_a)
            self._follow_target(setpoints.position)
        else:
            self._replan(setpoints)
        self._record_output(setpoints.position)
        np.greater(np.abs(setpoints.velocity, out=self._speed), self._v_max, out=self._clipped)
        np.add(self.velocity_clip_counts, self._clipped, out=self.velocity_clip_counts)
        np.maximum(setpoints.velocity, self._v_min, out=setpoints.velocity)
        np.minimum(setpoints.velocity, self._v_max, out=setpoints.velocity)
        return setpoints

    def _within_limits(self, position: np.ndarray) -> bool:
        """Is `position` one period from the last output within the velocity, acceleration and jerk
        limits (backward differences of the output stream, as a drive sampling it sees them)?"""
        dt = self.period
        v, a, j, ok = self._step_v, self._step_a, self._step_j, self._ok
        np.subtract(position, self._out_p, out=v)
        v /= dt
        np.subtract(v, self._out_v, out=a)
        a /= dt
        np.subtract(a, self._out_a, out=j)
        j /= dt
        np.less_equal(np.abs(v, out=self._speed), self._v_max, out=ok)
        if not ok.all():
            return False
        np.less_equal(np.abs(a, out=self._speed), self._a_max, out=ok)
        if not ok.all():
            return False
        np.less_equal(np.abs(j, out=self._speed), self._j_max, out=ok)
        return bool(ok.all())

    def _record_output(self, position: np.ndarray) -> None:
        dt = self.period
        np.subtract(position, self._out_p, out=self._step_v)
        self._step_v /= dt
        np.subtract(self._step_v, self._out_v, out=self._out_a)
        self._out_a /= dt
        np.copyto(self._out_v, self._step_v)
        np.copyto(self._out_p, position)

    def _follow_target(self, position: np.ndarray) -> None:
        """Target velocity and acceleration: backward differences of the q_d stream, so the target is
        a state the stream actually passes through (clipped: Ruckig rejects targets beyond limits)."""
        dt = self.period
        np.subtract(position, self._last_target_p, out=self._target_v)
        np.divide(self._target_v, dt, out=self._target_v)
        np.maximum(self._target_v, self._v_min, out=self._target_v)
        np.minimum(self._target_v, self._v_max, out=self._target_v)
        np.subtract(self._target_v, self._last_target_v, out=self._target_a)
        np.divide(self._target_a, dt, out=self._target_a)
        np.maximum(self._target_a, self._a_min, out=self._target_a)
        np.minimum(self._target_a, self._a_max, out=self._target_a)
        np.copyto(self._last_target_p, position)
        np.copyto(self._last_target_v, self._target_v)

    def _replan(self, setpoints: Setpoints) -> None:
        """One step of the time-optimal trajectory from the filter's state to the stream's state.

        (A half-period correction a·Δt/2 on the target velocity was tried: worse in the bench,
        6.4 N·m peak in mode "feedforward", and it made Ruckig fail.)"""
        self._follow_target(setpoints.position)
        inp, out = self._input, self._output
        inp.target_position = setpoints.position
        inp.target_velocity = self._target_v
        inp.target_acceleration = self._target_a
        try:
            result = self._ruckig.update(inp, out)
        except ruckig.RuckigError:
            result = ruckig.Result.Error
        if result in (ruckig.Result.Working, ruckig.Result.Finished):
            setpoints.position[:] = out.new_position
            out.pass_to_input(inp)
        else:
            self._rate_limit(setpoints)

    def _rate_limit(self, setpoints: Setpoints) -> None:
        """One tick without Ruckig: its profile calculation can fail numerically on tiny moves with a
        large jerk limit (seen with max_jerk = 1e6 at Δt = 1 ms). The position step is then limited
        in velocity and acceleration only (not jerk) and counted in `failures`, so the loop keeps a
        bounded stream and can report how often it happened."""
        self.failures += 1
        dt = self.period
        np.copyto(self._prev_p, self._input.current_position)
        np.copyto(self._prev_v, self._input.current_velocity)
        # New velocity within ±a_max·dt of the last one and within ±v_max; position follows it.
        np.subtract(setpoints.position, self._prev_p, out=self._step)
        np.divide(self._step, dt, out=self._step)
        np.clip(self._step, self._prev_v - self._dv_max, self._prev_v + self._dv_max, out=self._step)
        np.clip(self._step, self._v_min, self._v_max, out=self._step)
        np.multiply(self._step, dt, out=setpoints.position)
        np.add(setpoints.position, self._prev_p, out=setpoints.position)
        self._input.current_position = setpoints.position
        self._input.current_velocity = self._step
        np.subtract(self._step, self._prev_v, out=self._step)
        np.divide(self._step, dt, out=self._step)
        self._input.current_acceleration = self._step
