"""Ruckig safety filter on the drive setpoint stream (DESIGN section 3, last paragraph).

Each tick the raw (q_d, q̇_d) of `controller.setpoints` (with the backward difference of q̇_d as
target acceleration) becomes the target of one 6-DoF Ruckig instance (Δt = the setpoint period) whose current state is its own previous output; the first step
of the time-optimal trajectory to that target, within the velocity, acceleration and jerk limits, is
what the drives get. So the setpoints never jump, whatever the QP does, at the price of the torque
the drive then produces (its PD law acts on the filtered q_d): `amber_hil.bench.setpoints` measures
that price.

Synchronization is off: each joint moves toward its own target in its own minimum time, so a jump on
one joint does not slow the others down (a filter, not a coordinated point-to-point move).
Ruckig's Python binding takes and returns lists: the inputs and outputs are reused objects and the
results are copied into the caller's arrays, which is as allocation-free as the binding allows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import ruckig

from controller.types import Setpoints

_CONFIG_KEYS = ("enabled", "max_velocity", "max_acceleration", "max_jerk")
_LIMIT_UNITS = {"max_velocity": "rad/s", "max_acceleration": "rad/s^2", "max_jerk": "rad/s^3"}


class SmoothingConfigError(ValueError):
    """A [smoothing] field is wrong; the message names it and what is allowed."""


class SmoothingError(RuntimeError):
    """The filter was used wrongly (filter before reset)."""


def _limit(name: str, value: Any, n: int) -> tuple[float, ...]:
    """A limit is one positive number (all joints) or a list of `n` positive numbers (model order)."""
    values = value if isinstance(value, (list, tuple)) else [value]
    ok = (len(values) in (1, n)) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0 for x in values
    )
    if not ok:
        raise SmoothingConfigError(
            f"[smoothing] {name} must be a finite number > 0 {_LIMIT_UNITS[name]} or a list of {n} of them "
            f"(one per joint, model order), got {value!r}"
        )
    return tuple(float(x) for x in values) * (n if len(values) == 1 else 1)


@dataclass(frozen=True)
class SmoothingConfig:
    """Limits of the filter per joint (model order). Defaults suit a 30:1 joint at 1 kHz (see README)."""

    enabled: bool = True
    max_velocity: tuple[float, ...] = (6.0,) * 6
    max_acceleration: tuple[float, ...] = (500.0,) * 6
    max_jerk: tuple[float, ...] = (1.0e5,) * 6

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise SmoothingConfigError(f"[smoothing] enabled must be true or false, got {self.enabled!r}")
        for name in ("max_velocity", "max_acceleration", "max_jerk"):
            object.__setattr__(self, name, _limit(name, getattr(self, name), 6))

    @classmethod
    def from_toml(cls, table: Mapping[str, Any] | None) -> "SmoothingConfig":
        """Build from the `[smoothing]` table (None or {} gives the defaults)."""
        table = {} if table is None else table
        if not isinstance(table, Mapping):
            raise SmoothingConfigError(f"[smoothing] must be a table, got {type(table).__name__}")
        unknown = sorted(set(table) - set(_CONFIG_KEYS))
        if unknown:
            raise SmoothingConfigError(
                f"[smoothing] unknown field(s) {', '.join(unknown)}; allowed: {', '.join(_CONFIG_KEYS)}"
            )
        return cls(**table)


class SetpointSmoother:
    """One `ruckig.Ruckig(6, period)` filtering (q_d, q̇_d) in place; a pass-through when disabled."""

    def __init__(self, config: SmoothingConfig, period: float) -> None:
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise SmoothingConfigError(f"smoothing period must be a number of seconds > 0, got {period!r}")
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
        self._a_max = np.array(config.max_acceleration)
        self._a_min = -self._a_max
        self._clipped = np.zeros(6, dtype=bool)
        # Target velocities beyond max_velocity are invalid for Ruckig: they are clipped and counted.
        self.velocity_clip_counts = np.zeros(6, dtype=np.int64)
        self.updates = 0
        self.failures = 0  # ticks Ruckig could not compute, rate-limited instead (see _rate_limit)
        self._prev_p = np.zeros(6)
        self._prev_v = np.zeros(6)
        self._step = np.zeros(6)
        self._dv_max = np.array(config.max_acceleration) * self.period
        self._dv_min = -self._dv_max
        self._dp_max = self._v_max * self.period
        self._dp_min = -self._dp_max
        try:
            self._ruckig.validate_input(self._input, False, True)
        except ruckig.RuckigError as exc:
            raise SmoothingConfigError(f"[smoothing] limits rejected by Ruckig: {str(exc).strip()}") from None
        self._primed = False

    def reset(self, q: np.ndarray, v: np.ndarray) -> None:
        """Start the filter at joint position `q` and velocity `v` (6 each), zero acceleration."""
        self._input.current_position = q
        self._input.current_velocity = v
        self._input.current_acceleration = [0.0] * 6
        np.clip(v, self._v_min, self._v_max, out=self._last_target_v)
        self._primed = True

    def filter(self, setpoints: Setpoints) -> Setpoints:
        """Replace setpoints.position/velocity by the filter's next state (unchanged when disabled)."""
        if not self.enabled:
            return setpoints
        if not self._primed:
            raise SmoothingError("SetpointSmoother.filter called before reset(q, v)")
        np.clip(setpoints.velocity, self._v_min, self._v_max, out=self._target_v)
        np.not_equal(self._target_v, setpoints.velocity, out=self._clipped)
        np.add(self.velocity_clip_counts, self._clipped, out=self.velocity_clip_counts)
        # Target acceleration from the target velocity stream (backward difference, clipped): with a
        # zero target acceleration the filter lags a curving stream several times more (bench).
        np.subtract(self._target_v, self._last_target_v, out=self._target_a)
        np.divide(self._target_a, self.period, out=self._target_a)
        np.clip(self._target_a, self._a_min, self._a_max, out=self._target_a)
        np.copyto(self._last_target_v, self._target_v)
        inp, out = self._input, self._output
        inp.target_position = setpoints.position
        inp.target_velocity = self._target_v
        inp.target_acceleration = self._target_a
        self.updates += 1
        try:
            result = self._ruckig.update(inp, out)
        except ruckig.RuckigError:
            result = ruckig.Result.Error
        if result in (ruckig.Result.Working, ruckig.Result.Finished):
            setpoints.position[:] = out.new_position
            setpoints.velocity[:] = out.new_velocity
            out.pass_to_input(inp)
        else:
            self._rate_limit(setpoints)
        return setpoints

    def _rate_limit(self, setpoints: Setpoints) -> None:
        """One tick without Ruckig: its profile calculation can fail numerically on tiny moves with a
        large jerk limit (seen with max_jerk = 1e6 at Δt = 1 ms). The step is then limited in velocity
        and acceleration only (not jerk) and counted in `failures`, so the loop keeps a bounded
        stream and can report how often it happened."""
        self.failures += 1
        dt = self.period
        np.copyto(self._prev_p, self._input.current_position)
        np.copyto(self._prev_v, self._input.current_velocity)
        # v_new within ±a_max·dt of the last velocity and ±v_max; p_new within ±v_max·dt of the last.
        np.subtract(self._target_v, self._prev_v, out=self._step)
        np.clip(self._step, self._dv_min, self._dv_max, out=self._step)
        np.add(self._prev_v, self._step, out=setpoints.velocity)
        np.divide(self._step, dt, out=self._step)
        self._input.current_acceleration = self._step
        np.subtract(setpoints.position, self._prev_p, out=self._step)
        np.clip(self._step, self._dp_min, self._dp_max, out=self._step)
        np.add(self._prev_p, self._step, out=setpoints.position)
        self._input.current_position = setpoints.position
        self._input.current_velocity = setpoints.velocity
