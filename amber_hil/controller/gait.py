"""The gait clock: alternating single/double support from the squat, and the MPC's three-domain horizon.

Timeline (t in s since the walk's start, paper TABLE I defaults): DS0 (feet side by side) → SS1 →
DS1 → … → SSn → DSn, the final DS that never ends. Every new stance foot lands `step_length` ahead of
the previous one; the walk stops with the feet `step_length` apart; n_steps = 0 stands in DS0.
Horizon (paper §III-D.2): sample k covers t + (k+1)·ΔT and takes the support of the phase in force
then, which gives the paper's three domains N1 + N2 + N3 = N at every t. ZMP bounds (eq. 18) in world
x: SS = stance sole, DS = rear heel to front toe, shrunk by `zmp_margin`. ZMP goal (eq. 19): the
stance sole's centre in SS, a continuous ramp between sole centres in DS. In detail (and how L_step
relates to the paper's eq. 18 text): docs/design.md §3, "The gait clock".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from amber_hil.robot.description import SIDES
from amber_hil.schema.controller import GaitParams

DS = 0
SS = 1
DOMAIN_NAMES = ("DS", "SS")
_BOUNDARY_EPS = 1e-9  # a sample within 1 ns of a phase boundary belongs to the later phase


@dataclass(frozen=True)
class GaitPhase:
    """The phase in force at one instant. Foot x are WORLD x of the sole points at the phase start."""

    domain: str  # "DS" | "SS"
    index: int  # position in the phase table (0 = DS0)
    step_index: int  # 0 in DS0, k in SS k and the DS k that follows it
    t_start: float
    t_in_phase: float
    duration: float  # inf for the final DS
    stance: tuple[str, ...]  # sides on the ground
    swing: str | None  # side in the air (SS) or None
    left_x: float
    right_x: float
    swing_start_x: float | None  # swing sole x at lift-off (SS)
    swing_target_x: float | None  # swing sole x at touchdown (SS)
    finished: bool  # True in the final DS: the walk is over, stand

    @property
    def progress(self) -> float:
        """t_in_phase / duration in [0, 1] (0 for the never-ending final DS)."""
        if not np.isfinite(self.duration):
            return 0.0
        return min(max(self.t_in_phase / self.duration, 0.0), 1.0)

    def foot_x(self, side: str) -> float:
        return self.left_x if side == "left" else self.right_x


class Horizon:
    """The MPC horizon at one instant, preallocated and refilled by GaitSchedule.horizon (eq. 18).

    `domain` (N,) is 1, 2 or 3 (the paper's three domains), `support` (N,) DS=0 / SS=1, `a`, `b`
    (N,) the ZMP bounds and `zmp_goal` (N,) the ZMP goal, world x, for sample k at t + (k+1)·dt.
    Iterating gives (domain, a, b, zmp_goal).
    """

    def __init__(self, n: int, dt: float) -> None:
        self.n = n
        self.dt = dt
        self.t = 0.0
        self.lengths = np.zeros(3, dtype=np.int64)  # N1, N2, N3
        self.domain = np.zeros(n, dtype=np.int8)
        self.support = np.zeros(n, dtype=np.int8)
        self.phase = np.zeros(n, dtype=np.intp)  # phase-table index per sample
        self.sample_time = np.zeros(n)
        self.a = np.zeros(n)
        self.b = np.zeros(n)
        self.zmp_goal = np.zeros(n)
        self._steps = dt * np.arange(1, n + 1)
        self._tmp = np.zeros(n)
        self._dphase = np.zeros(n, dtype=np.intp)

    def __iter__(self):
        return iter((self.domain, self.a, self.b, self.zmp_goal))


class GaitSchedule:
    """The phase table of one walk, built once; phase(t) and horizon(t) look it up."""

    def __init__(
        self,
        params: GaitParams,
        *,
        heel: float,
        toe: float,
        left_x0: float = 0.0,
        right_x0: float = 0.0,
        zmp_x0: float | None = None,
    ) -> None:
        """`heel`, `toe`: the sole's edges behind and ahead of its sole point, m (`robot.sole`)."""
        if not 2 * params.zmp_margin < heel + toe:
            raise ValueError(
                f"[gait] zmp_margin {params.zmp_margin} m leaves no single-support region on a {heel + toe} m sole"
            )
        self.params = params
        self.heel, self.toe = heel, toe
        p = params
        m = p.zmp_margin
        centre = (toe - heel) / 2.0  # centre of a sole's support interval, relative to its sole point
        other = {"left": "right", "right": "left"}
        feet = {"left": float(left_x0), "right": float(right_x0)}
        first_stance = other[p.first_swing]

        rows: list[dict[str, Any]] = []
        t = 0.0
        final = p.n_steps == 0
        start_goal = feet[first_stance] + centre if zmp_x0 is None else float(zmp_x0)
        rows.append(
            self._ds_row(
                0,
                0,
                t,
                np.inf if final else p.t_start_ds,
                feet,
                start_goal,
                feet[first_stance] + centre if not final else (feet["left"] + feet["right"]) / 2 + centre,
                p.t_start_ds,
                final,
                m,
            )
        )
        t += p.t_start_ds
        for k in range(1, p.n_steps + 1):
            swing = p.first_swing if k % 2 == 1 else other[p.first_swing]
            stance = other[swing]
            target = feet[stance] + p.step_length
            xs = feet[stance]
            rows.append(
                dict(
                    domain=SS,
                    step=k,
                    t_start=t,
                    duration=p.t_ss,
                    stance=(stance,),
                    swing=swing,
                    left_x=feet["left"],
                    right_x=feet["right"],
                    swing_start_x=feet[swing],
                    swing_target_x=target,
                    a=xs - heel + m,
                    b=xs + toe - m,
                    goal0=xs + centre,
                    goal1=xs + centre,
                    ramp=p.t_ss,
                    finished=False,
                )
            )
            t += p.t_ss
            feet[swing] = target
            final = k == p.n_steps
            rear_centre = xs + centre
            goal1 = (feet["left"] + feet["right"]) / 2 + centre if final else target + centre
            rows.append(
                self._ds_row(len(rows), k, t, np.inf if final else p.t_ds, feet, rear_centre, goal1, p.t_ds, final, m)
            )
            if not final:
                t += p.t_ds
        self._rows = rows
        self.n_phases = len(rows)
        self.t_end = rows[-1]["t_start"]  # the final DS starts here
        self._starts = np.array([r["t_start"] for r in rows])
        self._support = np.array([r["domain"] for r in rows], dtype=np.int8)
        self._a = np.array([r["a"] for r in rows])
        self._b = np.array([r["b"] for r in rows])
        self._goal0 = np.array([r["goal0"] for r in rows])
        self._dgoal = np.array([r["goal1"] - r["goal0"] for r in rows])
        self._ramp = np.array([r["ramp"] for r in rows])

    def _ds_row(self, index, step, t, duration, feet, goal0, goal1, ramp, final, m) -> dict[str, Any]:
        rear, front = min(feet.values()), max(feet.values())
        return dict(
            domain=DS,
            step=step,
            t_start=t,
            duration=duration,
            stance=SIDES,
            swing=None,
            left_x=feet["left"],
            right_x=feet["right"],
            swing_start_x=None,
            swing_target_x=None,
            a=rear - self.heel + m,
            b=front + self.toe - m,
            goal0=goal0,
            goal1=goal1,
            ramp=ramp,
            finished=final,
        )

    def _index(self, t: float) -> int:
        if not t >= 0.0:
            raise ValueError(f"gait time must be >= 0 s (time since the walk's start), got {t!r}")
        return int(self._starts.searchsorted(t + _BOUNDARY_EPS, side="right")) - 1

    def phase(self, t: float) -> GaitPhase:
        """The phase in force at time t (s since the walk's start)."""
        i = self._index(t)
        r = self._rows[i]
        return GaitPhase(
            DOMAIN_NAMES[r["domain"]],
            i,
            r["step"],
            r["t_start"],
            t - r["t_start"],
            r["duration"],
            r["stance"],
            r["swing"],
            r["left_x"],
            r["right_x"],
            r["swing_start_x"],
            r["swing_target_x"],
            r["finished"],
        )

    def zmp_bounds(self, t: float) -> tuple[float, float]:
        """The instantaneous ZMP interval [a, b], world x, at time t."""
        i = self._index(t)
        return float(self._a[i]), float(self._b[i])

    def zmp_goal(self, t: float) -> float:
        i = self._index(t)
        s = min(max((t - self._starts[i]) / self._ramp[i], 0.0), 1.0)
        return float(self._goal0[i] + s * self._dgoal[i])

    def new_horizon(self, n: int, dt: float) -> Horizon:
        if not (isinstance(n, int) and n > 0) or not dt > 0:
            raise ValueError(f"horizon needs n (int > 0) samples of dt > 0 s, got n={n!r}, dt={dt!r}")
        return Horizon(n, dt)

    def horizon(self, t: float, out: Horizon) -> Horizon:
        """Fill `out` (from new_horizon) with the horizon at time t: the three domains, a, b, goal."""
        # ndarray methods and ufuncs rather than the np.* wrappers, take(mode="clip") (the indices are
        # valid; "raise" buffers `out`): the same values at about half the cost per tick
        i0 = self._index(t)
        np.add(out._steps, t + _BOUNDARY_EPS, out=out.sample_time)
        out.t = t
        out.phase[:] = self._starts.searchsorted(out.sample_time, side="right")
        out.phase -= 1
        np.subtract(out.sample_time, _BOUNDARY_EPS, out=out.sample_time)
        phase, tmp = out.phase, out._tmp
        self._support.take(phase, out=out.support, mode="clip")
        self._a.take(phase, out=out.a, mode="clip")
        self._b.take(phase, out=out.b, mode="clip")
        # goal = goal0 + clip((t_k − start)/ramp, 0, 1)·Δgoal, per sample
        self._starts.take(phase, out=tmp, mode="clip")
        np.subtract(out.sample_time, tmp, out=tmp)
        self._ramp.take(phase, out=out.zmp_goal, mode="clip")
        np.divide(tmp, out.zmp_goal, out=tmp)
        np.maximum(tmp, 0.0, out=tmp)
        np.minimum(tmp, 1.0, out=tmp)
        self._dgoal.take(phase, out=out.zmp_goal, mode="clip")
        np.multiply(tmp, out.zmp_goal, out=tmp)
        self._goal0.take(phase, out=out.zmp_goal, mode="clip")
        np.add(out.zmp_goal, tmp, out=out.zmp_goal)
        # the three domains: current phase, next phase, the rest
        np.subtract(phase, i0, out=out._dphase)
        np.maximum(out._dphase, 0, out=out._dphase)
        np.minimum(out._dphase, 2, out=out._dphase)
        np.add(out._dphase, 1, out=out.domain, casting="unsafe")
        n1 = int(out._dphase.searchsorted(1))  # phases are sorted: domain 1 is a prefix, then 2
        n2 = int(out._dphase.searchsorted(2)) - n1
        out.lengths[0] = n1
        out.lengths[1] = n2
        out.lengths[2] = out.n - out.lengths[0] - out.lengths[1]
        return out
