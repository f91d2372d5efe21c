"""What the simulated robot's feet and body did, as events: touchdown, lift-off, heel/toe rotation, slip, fall.

None of these ends a run: the physics goes on (docs/plant.md, "Events and falls"). After every physics
step `EventMonitor.update` reads the step's sensors (one list of floats, `mjcf.sensor_layout`):
- a foot's load is the sum of its heel and toe contact normal forces; above `load_on_n` an unloaded
  foot has touched down, below `load_off_n` a loaded one has lifted off (hysteresis: a soft contact
  chatters around any single threshold);
- with the same two thresholds per contact point, a loaded foot stands flat (heel and toe), on its heel
  only (rotating about it: a heel strike, or rolling back) or on its toe only (toe-off); each change
  is an event;
- a loaded contact point moving along the floor faster than `slip_speed_m_s` is slipping (the onset is
  an event, the steps spent slipping are counted);
- a fall is the robot on the ground: the hip, a knee or the torso's IMU point below its height above
  the floor under it, or the torso pitched beyond the limit ([falls]). It is reported once, with its
  time and reason; the robot then lies where it fell.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from amber_hil.robot.description import SIDES
from amber_hil.schema.plant import Events, Falls
from amber_hil.sim_plant.mjcf import SensorLayout

EVENT_KINDS = ("touchdown", "liftoff", "heel_rotation", "toe_rotation", "flat", "slip", "fall", "push", "support")
# The log keeps this many events (a long run of a chattering foot must not grow memory without bound);
# the counters count every one.
MAX_LOGGED_EVENTS = 20_000
_SUPPORT_NAMES = ("none", "heel", "toe", "flat")  # index: heel_on + 2 * toe_on


@dataclass(frozen=True)
class PlantEvent:
    """Something the plant did or detected: kind in `EVENT_KINDS`, side "left"/"right" or "" (body)."""

    t: float
    kind: str
    side: str
    detail: str


@dataclass(frozen=True)
class Fall:
    t: float
    reason: str


class EventLog:
    """The plant's events in time order, with a count per kind (and the steps spent slipping)."""

    def __init__(self) -> None:
        self.events: list[PlantEvent] = []
        self.counters: dict[str, int] = {}
        self.clear()

    def clear(self) -> None:
        self.events.clear()
        self.counters.clear()
        self.counters.update({k: 0 for k in EVENT_KINDS})
        self.counters["slip_steps"] = 0
        self.counters["events_not_logged"] = 0

    def add(self, t: float, kind: str, side: str, detail: str) -> None:
        self.counters[kind] += 1
        if len(self.events) < MAX_LOGGED_EVENTS:
            self.events.append(PlantEvent(t, kind, side, detail))
        else:
            self.counters["events_not_logged"] += 1


class EventMonitor:
    """Contact states and the fall check, updated from each step's sensor values (see the module docstring)."""

    def __init__(
        self, layout: SensorLayout, events: Events, falls: Falls, ground_height: Callable[[float], float], log: EventLog
    ) -> None:
        self._on, self._off, self._slip = events.load_on_n, events.load_off_n, events.slip_speed_m_s
        self._falls = falls
        self._ground = ground_height
        self._log = log
        L = layout
        # Per foot: (heel force, toe force, heel x, heel z, toe x, heel vx, toe vx) offsets.
        self._foot = tuple(
            (
                L.touch[2 * i],
                L.touch[2 * i + 1],
                L.edge_pos[2 * i],
                L.edge_pos[2 * i] + 2,
                L.edge_pos[2 * i + 1],
                L.edge_vel[2 * i],
                L.edge_vel[2 * i + 1],
            )
            for i in range(2)
        )
        self._knees = tuple(L.knee_pos)
        self._hip, self._imu, self._pitch = L.hip_pos, L.imu_pos, L.pitch
        self.loaded = [False, False]
        self.force = [0.0, 0.0]  # each foot's normal force at the last step, N
        self.cop_x = [math.nan, math.nan]  # world x of each loaded foot's centre of pressure
        self._point_on = [False, False, False, False]  # left heel, left toe, right heel, right toe
        self._support = [0, 0]  # index into _SUPPORT_NAMES
        self._slipping = [False, False, False, False]
        self.fall: Fall | None = None
        # Least distance of the measured centre of pressure (both feet's loaded contact points) to the
        # nearer edge of their hull, before any fall; 0: the robot stood on one edge (rolling). inf:
        # no foot was loaded yet (hanging in the support).
        self.cop_margin_min_m = math.inf
        # Set by the plant process: the margin counts only while the drives hold the robot (all in
        # operation enabled); a quick-stopped robot going down is not the controller's margin.
        self.cop_tracking = True

    def reset(self, values: list[float]) -> None:
        """Take the contact state at a (re)start as it is, without events."""
        self.fall = None
        for i in range(2):
            fh, ft = values[self._foot[i][0]], values[self._foot[i][1]]
            heel, toe = fh >= self._on, ft >= self._on
            self._point_on[2 * i], self._point_on[2 * i + 1] = heel, toe
            self._support[i] = heel + 2 * toe
            self.loaded[i] = fh + ft >= self._on
            self.force[i] = fh + ft
            self._slipping[2 * i] = self._slipping[2 * i + 1] = False
            self.cop_x[i] = self._cop(values, i) if self.loaded[i] else math.nan

    def _cop(self, s: list[float], i: int) -> float:
        ih, it, ihx, _, itx, _, _ = self._foot[i]
        f = s[ih] + s[it]
        return (s[ih] * s[ihx] + s[it] * s[itx]) / f if f > 0.0 else math.nan

    def update(self, t: float, s: list[float]) -> None:
        """One physics step's sensor values `s` (the state at time `t`)."""
        on, off = self._on, self._off
        point_on, log = self._point_on, self._log
        for i in (0, 1):
            ih, it, ihx, ihz, itx, ihv, itv = self._foot[i]
            fh, ft = s[ih], s[it]
            f = fh + ft
            self.force[i] = f
            k = 2 * i
            heel = fh >= on or (point_on[k] and fh >= off)
            toe = ft >= on or (point_on[k + 1] and ft >= off)
            point_on[k], point_on[k + 1] = heel, toe
            was = self.loaded[i]
            loaded = f >= on or (was and f >= off)
            self.loaded[i] = loaded
            support = heel + 2 * toe
            side = SIDES[i]
            if loaded and not was:
                log.add(
                    t,
                    "touchdown",
                    side,
                    f"on {_SUPPORT_NAMES[support] if support else 'both edges lightly'}, "
                    f"sole x {0.5 * (s[ihx] + s[itx]):.4f} m, heel z {s[ihz]:+.4f} m, Fz {f:.1f} N",
                )
            elif was and not loaded:
                log.add(t, "liftoff", side, f"Fz {f:.2f} N")
            if loaded and support != self._support[i] and support and (was or self._support[i]):
                kind = ("heel_rotation", "toe_rotation", "flat")[support - 1]
                log.add(t, kind, side, f"{_SUPPORT_NAMES[self._support[i]]} -> {_SUPPORT_NAMES[support]}")
            self._support[i] = support if loaded else 0
            self.cop_x[i] = (fh * s[ihx] + ft * s[itx]) / f if loaded and f > 0.0 else math.nan
            slip = self._slip
            heel_slip = heel and (s[ihv] > slip or s[ihv] < -slip)
            toe_slip = toe and (s[itv] > slip or s[itv] < -slip)
            if heel_slip or toe_slip:
                self._slipped(t, side, k, heel_slip, toe_slip, s[ihv], s[itv], fh, ft)
            self._slipping[k], self._slipping[k + 1] = heel_slip, toe_slip
        if self.fall is None:
            if self.cop_tracking:
                self._cop_margin(s)
            self._check_fall(t, s)

    def _cop_margin(self, s: list[float]) -> None:
        """The support's CoP margin now (one pass over the four points, no allocation)."""
        point_on = self._point_on
        force = moment = 0.0
        lo, hi = math.inf, -math.inf
        for i in (0, 1):
            ih, it, ihx, _, itx, _, _ = self._foot[i]
            if point_on[2 * i]:
                f, x = s[ih], s[ihx]
                force, moment = force + f, moment + f * x
                lo, hi = min(lo, x), max(hi, x)
            if point_on[2 * i + 1]:
                f, x = s[it], s[itx]
                force, moment = force + f, moment + f * x
                lo, hi = min(lo, x), max(hi, x)
        if force > 0.0:
            cop = moment / force
            margin = max(0.0, min(cop - lo, hi - cop))  # >= 0 but for rounding: a convex combination
            if margin < self.cop_margin_min_m:
                self.cop_margin_min_m = margin

    def _slipped(
        self, t: float, side: str, k: int, heel: bool, toe: bool, vh: float, vt: float, fh: float, ft: float
    ) -> None:
        """Count the slipping contact points of one foot; log the onset of each."""
        log = self._log
        for j, slipping, v, f, name in ((k, heel, vh, fh, "heel"), (k + 1, toe, vt, ft, "toe")):
            if slipping:
                log.counters["slip_steps"] += 1
                if not self._slipping[j]:
                    log.add(t, "slip", side, f"{name} sliding at {v:+.3f} m/s, Fz {f:.1f} N")

    def _check_fall(self, t: float, s: list[float]) -> None:
        fl, ground = self._falls, self._ground
        h, m = self._hip, self._imu
        why = ""
        hip_h = s[h + 2] - ground(s[h])
        if hip_h < fl.hip_height_m:
            why = f"hip {hip_h:.3f} m above the floor (< {fl.hip_height_m})"
        elif s[m + 2] - ground(s[m]) < fl.torso_height_m:
            why = f"torso (IMU point) {s[m + 2] - ground(s[m]):.3f} m above the floor (< {fl.torso_height_m})"
        elif abs(s[self._pitch]) > fl.pitch_rad:
            why = f"torso pitch {s[self._pitch]:+.3f} rad (|pitch| > {fl.pitch_rad})"
        else:
            for side, k in zip(SIDES, self._knees, strict=True):
                knee_h = s[k + 2] - ground(s[k])
                if knee_h < fl.knee_height_m:
                    why = f"{side} knee {knee_h:.3f} m above the floor (< {fl.knee_height_m})"
                    break
        if why:
            self.fall = Fall(t, why)
            self._log.add(t, "fall", "", why)
