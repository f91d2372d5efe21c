"""The lab's support: the boom/gantry harness that holds AMBER 3 above the floor and lowers it onto its feet.

A robot starts like this in the lab: hanging in its harness at the hip, feet a few cm off the floor,
in a pose the plant file names ([start.support]). The harness is
- a rope at the hip point: tension T = k (z_anchor − z) + c (ż_anchor − ż), never negative (a rope
  pulls, it does not push); the anchor is set so that the robot hangs at the named height;
- the boom's guide, holding the hip's x, and the harness's hold on the torso's pitch (spring-dampers),
both only while the support holds the robot.
Phases (each one an event of kind "support"): `hanging` from t = 0; `lowering` from `lower_at_s`, the
anchor going down at `lower_speed_m_s`; `released` once the rope has carried less than
`release_load_fraction` of the robot's weight for `release_hold_s` (the feet carry it), from when on
no force is applied. A limp robot therefore sinks with the rope until it rests on the floor, and is
released there. Forces are generalised forces on the planar base (x, z, pitch): exactly a force at
the hip point and a torque on the torso.
"""

from __future__ import annotations

from amber_hil.schema.plant import Support
from amber_hil.sim_plant.events import EventLog

PHASES = ("hanging", "lowering", "released")


class SupportRig:
    """The harness of one run; `apply` is called before every physics step until `released`."""

    def __init__(self, spec: Support, weight_n: float, log: EventLog) -> None:
        self.spec = spec
        self.weight_n = weight_n
        self._log = log
        self.phase = "released"
        self.phase_log: list[tuple[float, str, str]] = []
        self.tension_n = 0.0
        self._x0 = self._z_anchor0 = self._pitch0 = 0.0
        self._slack_since: float | None = None

    @property
    def holding(self) -> bool:
        return self.phase != "released"

    def engage(self, x: float, z: float, pitch: float) -> None:
        """Hang the robot with its hip at (x, z), torso at `pitch`: the anchor sits one rope stretch above."""
        s = self.spec
        self._x0, self._pitch0 = x, pitch
        self._z_anchor0 = z + self.weight_n / s.rope_stiffness_n_m
        self._slack_since = None
        self.phase_log.clear()
        self._enter(
            0.0, "hanging", f"hip at z {z:.3f} m, lowering from t = {s.lower_at_s:g} s at {s.lower_speed_m_s:g} m/s"
        )

    def release_now(self) -> None:
        self.phase = "released"
        self.tension_n = 0.0

    def _enter(self, t: float, phase: str, detail: str) -> None:
        self.phase = phase
        self.phase_log.append((t, phase, detail))
        self._log.add(t, "support", "", f"{phase}: {detail}")

    def apply(self, t: float, x: float, z: float, pitch: float, vx: float, vz: float, wy: float, out) -> None:
        """Write the support's generalised force on (x, z, pitch) into out[0:3] for the state at time `t`."""
        s = self.spec
        lowering = t >= s.lower_at_s
        if lowering and self.phase == "hanging":
            self._enter(t, "lowering", f"rope {self.tension_n:.1f} N")
        drop = s.lower_speed_m_s * (t - s.lower_at_s) if lowering else 0.0
        anchor_v = -s.lower_speed_m_s if lowering else 0.0
        tension = s.rope_stiffness_n_m * (self._z_anchor0 - drop - z) + s.rope_damping_ns_m * (anchor_v - vz)
        if tension < 0.0:
            tension = 0.0
        self.tension_n = tension
        if lowering and tension < s.release_load_fraction * self.weight_n:
            if self._slack_since is None:
                self._slack_since = t
            elif t - self._slack_since >= s.release_hold_s:
                self._enter(
                    t,
                    "released",
                    f"rope below {s.release_load_fraction:.0%} of the weight for "
                    f"{s.release_hold_s:g} s, hip at z {z:.3f} m",
                )
                out[0] = out[1] = out[2] = 0.0
                self.tension_n = 0.0
                return
        else:
            self._slack_since = None
        out[0] = s.guide_stiffness_n_m * (self._x0 - x) - s.guide_damping_ns_m * vx
        out[1] = tension
        out[2] = s.pitch_stiffness_nm_rad * (self._pitch0 - pitch) - s.pitch_damping_nms_rad * wy
