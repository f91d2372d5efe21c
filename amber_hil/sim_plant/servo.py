"""The servo electronics of the emulated drives: what turns a drive's set-point into joint torque.

Per drive, on the drive's own clock (docs/drives.md "The drive model"):
- the encoder is read every position-loop period T (``position_loop_hz``; 0: once per physics
  step): the joint angle at the tick, linearly interpolated between the physics states around it,
  quantised to whole increments of the drive's own encoder (``encoder_counts_per_rev`` x gear);
- velocity is the difference of successive counts over T, through a first-order low-pass
  (``velocity_filter_hz``; 0: the raw difference) — or the exact velocity for the ideal drive;
- the position loop (gains from the drive's 0x60FB, i.e. what the master wrote) gives a torque
  demand, clamped to min(peak torque, 0x6072);
- the closed current loop is a first-order lag of ``current_time_constant_s`` from the demand to the
  current (exact exponential between ticks); the current at the start of a physics step is the
  torque of that step (held by the physics, zero-order hold).
Torque actual (0x6077) is that current plus the current sensor's noise, drawn at SYNC by the caller.
Plain Python floats over six drives: cheaper here than numpy on 6-vectors (docs/drives.md, cost).
"""

from __future__ import annotations

import math

from amber_hil.schema.plant_drives import PlantDrives


class ServoBank:
    """`n` drives' encoders, velocity filters, position loops and current loops (joint side, SI)."""

    def __init__(self, settings: PlantDrives, counts_per_rad: list[float], offsets: list[float]) -> None:
        n = len(counts_per_rad)
        self.n = n
        hz = settings.position_loop_hz
        self.period = None if not hz else 1.0 / hz  # None: a tick at every physics step
        self.tau = settings.current_time_constant_s
        self.exact_velocity = settings.velocity_source == "plant"
        fc = settings.velocity_filter_hz
        self._w = None if not fc else 2 * math.pi * fc  # filter corner, rad/s; None: no filter
        self._alpha = None if self._w is None or self.period is None else 1.0 - math.exp(-self._w * self.period)
        self.cpr = list(counts_per_rad)
        self.off = list(offsets)
        # the command each drive runs on (set by sim_plant.drives when a state, set-point or gain changes)
        self.on = [False] * n
        self.qd = [0.0] * n
        self.vd = [0.0] * n
        self.toff = [0.0] * n
        self.kp = [0.0] * n
        self.kd = [0.0] * n
        self.lo = [0.0] * n  # torque demand clamp, N*m (lo < 0 < hi)
        self.hi = [0.0] * n
        # state
        self.counts = [0] * n  # encoder counts at the last tick
        self.velocity = [0.0] * n  # the drive's velocity estimate at the last tick, rad/s
        self.demand = [0.0] * n  # position-loop output at the last tick, N*m
        self.current = [0.0] * n  # current (as joint torque) at `self.t`, N*m
        self.saturated = [False] * n  # the last demand was clamped
        self.t = math.nan  # time of the last physics call
        self._tick = 0  # index of the next loop tick (tick k at k * period)
        self._q = [0.0] * n
        self.ticks = 0
        self.saturated_ticks = [0] * n
        # The ideal drive (a tick at every physics step, exact velocity, no lag) has its own short loop:
        # the same law, a third of the work per step.
        self._ideal = self.period is None and self.tau <= 0.0 and self.exact_velocity

    def reset(self, t: float, q: list[float], v: list[float]) -> None:
        """Power on at time t with the joints at q, v: encoders read, filters settled, no current."""
        for i in range(self.n):
            self.counts[i] = round((q[i] - self.off[i]) * self.cpr[i])
            self.velocity[i] = v[i]
            self.current[i] = self.demand[i] = 0.0
        self._q = list(q)
        self.t = t
        self._tick = 0 if self.period is None else math.floor(t / self.period + 1e-9) + 1

    def position(self, i: int) -> float:
        """Drive i's encoder reading at its last tick, joint rad."""
        return self.counts[i] / self.cpr[i] + self.off[i]

    def advance(self, t: float, q: list[float], v: list[float], out: list[float]) -> None:
        """Run every drive's loop ticks up to time t (state q, v at t); `out` gets the current at t."""
        if math.isnan(self.t):
            self.reset(t, q, v)
        if self._ideal:
            self._advance_ideal(t, q, v, out)
            return
        t0 = self.t
        dt = t - t0
        period = self.period
        if period is None:
            ticks = (t,) if dt > 0 or self.ticks == 0 else ()
            self._tick += len(ticks)
        else:
            k0 = self._tick
            k1 = math.floor(t / period + 1e-9)
            ticks = tuple(k * period for k in range(k0, k1 + 1))
            self._tick = max(k0, k1 + 1)
        self.ticks += len(ticks)
        tau = self.tau
        exact = self.exact_velocity
        h = period if period is not None else dt  # the time between two encoder reads
        alpha = self._alpha
        if alpha is None and self._w is not None:
            alpha = 1.0 - math.exp(-self._w * h)
        # Per tick, the same for every drive: where it lies between the two physics states, and how
        # much of the current's distance to the previous demand is left since the previous tick.
        plan = []
        t_cur = t0
        for tk in ticks:
            plan.append(((tk - t0) / dt if dt > 0 else 1.0, math.exp(-(tk - t_cur) / tau) if tau > 0 else 0.0))
            t_cur = tk
        tail = math.exp(-(t - t_cur) / tau) if tau > 0 and t > t_cur else 1.0
        q_prev = self._q
        kp_, kd_, qd_, vd_, toff_, lo_, hi_ = self.kp, self.kd, self.qd, self.vd, self.toff, self.lo, self.hi
        saturated, sat_ticks = self.saturated, self.saturated_ticks
        for i in range(self.n):
            cpr, off = self.cpr[i], self.off[i]
            counts, vel, dem, cur = self.counts[i], self.velocity[i], self.demand[i], self.current[i]
            qa, dq = q_prev[i], q[i] - q_prev[i]
            on = self.on[i]
            if on:
                kp, kd, qd, vd, toff, lo, hi = kp_[i], kd_[i], qd_[i], vd_[i], toff_[i], lo_[i], hi_[i]
            for frac, decay in plan:
                cur = dem + (cur - dem) * decay  # the current relaxes toward the previous tick's demand
                c = round((qa + dq * frac - off) * cpr)
                if exact:
                    vel = v[i]
                elif h > 0:
                    raw = (c - counts) / (cpr * h)
                    vel = raw if alpha is None else vel + alpha * (raw - vel)
                counts = c
                if on:
                    x = kp * (qd - (c / cpr + off)) + kd * (vd - vel) + toff
                    if x > hi or x < lo:
                        x = hi if x > hi else lo
                        saturated[i] = True
                        sat_ticks[i] += 1
                    else:
                        saturated[i] = False
                    dem = x
                else:
                    dem = 0.0
                    saturated[i] = False
                if tau <= 0.0:
                    cur = dem
            if tau > 0.0:
                cur = dem + (cur - dem) * tail
            self.counts[i], self.velocity[i], self.demand[i], self.current[i] = counts, vel, dem, cur
            out[i] = cur
        self._q = list(q)
        self.t = t

    def _advance_ideal(self, t: float, q: list[float], v: list[float], out: list[float]) -> None:
        """One tick at t per drive: the law on the quantised encoder and the exact velocity, no lag."""
        counts, sat, sat_ticks = self.counts, self.saturated, self.saturated_ticks
        for i, (cpr, off, on, kp, kd, qd, vd, toff, lo, hi) in enumerate(
            zip(
                self.cpr,
                self.off,
                self.on,
                self.kp,
                self.kd,
                self.qd,
                self.vd,
                self.toff,
                self.lo,
                self.hi,
                strict=True,
            )
        ):
            c = round((q[i] - off) * cpr)
            counts[i] = c
            if on:
                x = kp * (qd - (c / cpr + off)) + kd * (vd - v[i]) + toff
                if x > hi or x < lo:
                    x = hi if x > hi else lo
                    sat[i] = True
                    sat_ticks[i] += 1
                else:
                    sat[i] = False
            else:
                x = 0.0
                sat[i] = False
            out[i] = x
        self.velocity[:] = v
        self.demand[:] = out
        self.current[:] = out
        self.ticks += 1
        self._q = list(q)
        self.t = t
