"""The simulated AMBER 3's physics: MuJoCo stepping the robot as built, asking its torque source every step.

`MujocoPlant(robot, plant)` compiles the model `mjcf.build_mjcf` generates from the URDF and the plant
file, starts it where the plant file says (on the floor in the squat, or hanging in the lab's support,
`support.SupportRig`), and advances it in whole physics steps. Before every step the torque source
(the emulated drives, `TorqueSource`) is asked for the six joint torques at the current state; after
it the step's sensors go to `events.EventMonitor` (touchdown, lift-off, heel/toe rotation, slip, fall).
Nothing ends the simulation: a fallen robot lies where it fell. MuJoCo does the contact, friction,
joint stops and joint friction; this module adds only what it does not: the support, pushes, the
event names and the plant's reports. States are in the model order of the robot description
(q = x, z, pitch, then the six joints), which is MuJoCo's qpos order here (checked at build).

The step allocates nothing that outlives it (no arrays; docs/plant.md gives the measurement).
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import mujoco
import numpy as np

from amber_hil.robot.description import N_BASE, SIDES, RobotDescription
from amber_hil.schema.plant import PlantFile
from amber_hil.sim_plant.events import EventLog, EventMonitor, Fall, PlantEvent
from amber_hil.sim_plant.mjcf import build_mjcf, sensor_layout
from amber_hil.sim_plant.support import SupportRig


class TorqueSource(Protocol):
    """Joint torques before every physics step (the emulated drives, `sim_plant.drives.DriveBank`)."""

    def joint_torque(self, t: float, q: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
        """Write the six joint torques (N·m, model order) into `out` for the state (t, q, v).

        q, v: the generalised position and velocity (nq = nv = 9, model order: x, z, pitch, then the
        joints, so the joint angles are q[3:]), read-only, valid during the call only.
        """
        ...


class PlantError(ValueError):
    """The plant cannot do what was asked (a duration that is not whole steps, a bad state)."""


class MujocoPlant:
    """AMBER 3 as built, on MuJoCo (see the module docstring)."""

    def __init__(self, robot: RobotDescription, plant: PlantFile | None = None) -> None:
        self.robot = robot
        self.plant = plant if plant is not None else PlantFile()
        self.mjcf = build_mjcf(robot, self.plant)
        self.model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)  # kinematics of other states (start pose, clearance)
        m, d = self.model, self.data
        names = tuple(m.joint(i).name for i in range(m.njnt))
        expected = tuple(robot.model.names[1:])
        if names != expected or m.nq != robot.nq or m.nv != robot.nv:
            raise PlantError(f"the MuJoCo model's joints {names} are not the robot's model order {expected}")
        self.timestep_s = float(m.opt.timestep)
        self.total_mass = float(sum(m.body_mass))
        self.weight_n = self.total_mass * float(-m.opt.gravity[2])
        # Views on MuJoCo's own buffers, taken once (an attribute access makes a new array object).
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._sensordata, self._qfrc = d.sensordata, d.qfrc_applied
        self._xfrc_torso = d.xfrc_applied[m.body(robot.model.frames[robot.torso_frame].name).id]
        self._layout = sensor_layout(m)
        g = self.plant.ground
        level, step = g.level_m, g.step
        if step is None or step.height_m == 0.0:
            self.ground_height = lambda x: level
        else:
            sx, sh = step.x_m, step.height_m
            self.ground_height = lambda x: level + sh if x >= sx else level
        self.log = EventLog()
        self.monitor = EventMonitor(self._layout, self.plant.events, self.plant.falls, self.ground_height, self.log)
        self.support = SupportRig(self.plant.start.support, self.weight_n, self.log)
        self._pushes = sorted(self.plant.push, key=lambda p: p.time_s)
        self._foot_geoms = {m.geom(f"{s}_{e}_contact").id: i for i, s in enumerate(SIDES) for e in ("heel", "toe")}
        self._sole_sites = [m.site(robot.model.frames[robot.sole_frame[s]].name).id for s in SIDES]
        self._contact_force = np.zeros(6)
        self._wrench = np.zeros(6)
        self._run_duration, self._run_steps = math.nan, 0
        self.reset()

    # ----------------------------------------------------------------------------------- state
    def start_configuration(self) -> np.ndarray:
        """q of the plant file's start: the robot file's squat on the floor, or the support's hanging pose."""
        start = self.plant.start
        if start.mode == "ground":
            q = self.robot.squat_configuration()
            q[1] += self.plant.ground.level_m
            return q
        s = start.support
        q = np.zeros(self.robot.nq)
        pose = {"hip": s.hip_deg, "knee": s.knee_deg, "ankle": s.ankle_deg}
        q[N_BASE:] = [math.radians(pose[name.split("_", 1)[1]]) for name in self.robot.joint_names]
        d = self._scratch
        d.qpos[:] = q
        mujoco.mj_kinematics(self.model, d)
        r = self.plant.contact.sphere_radius_m
        lowest = min(float(d.geom_xpos[g][2]) - r for g in self._foot_geoms)
        sole_x = float(d.site_xpos[self._sole_sites[0]][0])
        q[0] = -sole_x
        q[1] = self.plant.ground.level_m + s.clearance_m - lowest
        return q

    def reset(self, q: np.ndarray | None = None, v: np.ndarray | None = None) -> None:
        """Start again at time 0: the plant file's start (q None), or at (q, v) on the floor, unsupported.

        Clears time, events and the fall; pushes start over.
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        given = q is not None
        q = self.start_configuration() if q is None else np.asarray(q, dtype=float)
        if q.shape != (m.nq,):
            raise PlantError(f"q must have shape ({m.nq},), got {q.shape}")
        d.qpos[:] = q
        if v is not None:
            v = np.asarray(v, dtype=float)
            if v.shape != (m.nv,):
                raise PlantError(f"v must have shape ({m.nv},), got {v.shape}")
            d.qvel[:] = v
        self._steps = 0
        self._t = 0.0
        self._next_push = 0
        self._active_pushes: list[tuple[int, float]] = []  # (step at which it ends, force N), soonest first
        self.push_log: list[tuple[float, float]] = []
        self.log.clear()
        if not given and self.plant.start.mode == "support":
            self.support.engage(float(q[0]), float(q[1]), float(q[2]))
        else:
            self.support.release_now()
        mujoco.mj_forward(m, d)
        self.monitor.reset(self._sensordata.tolist())

    @property
    def t(self) -> float:
        return self._t

    @property
    def q(self) -> np.ndarray:
        """Generalised position, model order (MuJoCo's own buffer: copy to keep)."""
        return self._qpos

    @property
    def v(self) -> np.ndarray:
        return self._qvel

    @property
    def torso_pitch(self) -> float:
        return float(self._qpos[2])

    @property
    def torso_pitch_rate(self) -> float:
        return float(self._qvel[2])

    @property
    def contact(self) -> np.ndarray:
        """(left, right): the foot is loaded (events: touchdown / lift-off thresholds)."""
        return np.array(self.monitor.loaded, dtype=bool)

    @property
    def events(self) -> list[PlantEvent]:
        return self.log.events

    @property
    def counters(self) -> dict[str, int]:
        return self.log.counters

    @property
    def fall(self) -> Fall | None:
        return self.monitor.fall

    @property
    def fallen(self) -> bool:
        return self.monitor.fall is not None

    @property
    def sole_sites(self) -> tuple[int, ...]:
        """MuJoCo site ids of the sole points (left, right): `data.site_xpos[id]` is where each is."""
        return tuple(self._sole_sites)

    def cop(self, side: str) -> float:
        """World x of `side`'s centre of pressure at the last step (nan when the foot is not loaded)."""
        return self.monitor.cop_x[SIDES.index(side)]

    @property
    def contact_force(self) -> np.ndarray:
        """Per foot (Fx, Fz, τy) of the floor on the foot, world axes, τy about its sole point; left, right.

        Summed over the foot's contacts of the last step (computed when asked: not on the hot path).
        """
        m, d = self.model, self.data
        out, w = self._contact_force, self._wrench
        out[:] = 0.0
        for k in range(d.ncon):
            c = d.contact[k]
            side = self._foot_geoms.get(int(c.geom1), self._foot_geoms.get(int(c.geom2)))
            if side is None:
                continue
            mujoco.mj_contactForce(m, d, k, w)
            f = np.asarray(c.frame).reshape(3, 3).T @ w[:3]  # contact frame → world; on geom2 from geom1
            if int(c.geom2) not in self._foot_geoms:
                f = -f
            r = np.asarray(c.pos) - d.site_xpos[self._sole_sites[side]]
            out[3 * side] += f[0]
            out[3 * side + 1] += f[2]
            out[3 * side + 2] += r[2] * f[0] - r[0] * f[2]
        return out

    def ground_clearance(self) -> float:
        """Lowest point of either sole above the floor under it (negative: penetration), at the current state."""
        d = self._scratch
        d.qpos[:] = self._qpos
        mujoco.mj_kinematics(self.model, d)
        r = self.plant.contact.sphere_radius_m
        return min(
            float(d.geom_xpos[g][2]) - r - self.ground_height(float(d.geom_xpos[g][0])) for g in self._foot_geoms
        )

    @property
    def cop_margin_min_m(self) -> float | None:
        """Least CoP margin measured before a fall (EventMonitor); None: no foot was loaded yet."""
        m = self.monitor.cop_margin_min_m
        return None if math.isinf(m) else m

    def describe(self) -> dict[str, Any]:
        """The plant this is and the disturbances it runs with (for a run's summary)."""
        p = self.plant
        return {
            "plant": p.name,
            "timestep_s": self.timestep_s,
            "total_mass_kg": self.total_mass,
            "ground_friction": p.ground.friction,
            "mass_scale": p.mass_scale,
            "inertia_scale": p.inertia_scale,
            "ground_step": None if p.ground.step is None else p.ground.step.model_dump(),
            "start": p.start.mode,
            "support_phases": [{"t": t, "phase": ph, "detail": det} for t, ph, det in self.support.phase_log],
            "pushes": [x.model_dump() for x in p.push],
            "pushes_applied": [{"t": t, "impulse_ns": i} for t, i in self.push_log],
        }

    # -------------------------------------------------------------------------------- stepping
    def substeps(self, duration_s: float) -> int:
        n = round(duration_s / self.timestep_s)
        if n < 0 or abs(n * self.timestep_s - duration_s) > 1e-9 * max(1.0, duration_s):
            raise PlantError(
                f"duration {duration_s!r} s is not a whole number of the plant's "
                f"{self.timestep_s * 1e3:g} ms physics steps ([physics] timestep_s)"
            )
        return n

    def step(self, tau: np.ndarray, duration_s: float) -> list[PlantEvent]:
        """Hold joint torques `tau` (6, N·m, model order) for `duration_s` (whole physics steps)."""
        self._ctrl[:] = tau
        return self._run(duration_s, None)

    def advance(self, duration_s: float, source: TorqueSource) -> list[PlantEvent]:
        """Advance `duration_s`, asking `source` for the joint torques before every physics step."""
        return self._run(duration_s, source)

    def _run(self, duration_s: float, source: TorqueSource | None) -> list[PlantEvent]:
        if duration_s != self._run_duration:  # one control period, every call: validate it once
            self._run_steps = self.substeps(duration_s)
            self._run_duration = duration_s
        m, d = self.model, self.data
        qpos, qvel, ctrl, sensors = self._qpos, self._qvel, self._ctrl, self._sensordata
        support, monitor, log = self.support, self.monitor, self.log
        first = len(log.events)
        h = self.timestep_s
        for _ in range(self._run_steps):
            t = self._t
            if source is not None:
                source.joint_torque(t, qpos, qvel, ctrl)
            if support.holding:
                support.apply(t, qpos[0], qpos[1], qpos[2], qvel[0], qvel[1], qvel[2], self._qfrc)
                if not support.holding:
                    self._qfrc[:3] = 0.0
            if self._active_pushes or self._next_push < len(self._pushes):
                self._pushing(t)
            mujoco.mj_step(m, d)
            monitor.update(t, sensors.tolist())  # the sensors describe the state at t, before the step
            self._steps += 1
            self._t = self._steps * h  # exact multiples of h: no accumulated round-off
        return log.events[first:]

    def _pushing(self, t: float) -> None:
        """Start the pushes that are due, end those that are over: the torso COM's horizontal force is their sum."""
        h = self.timestep_s
        active = self._active_pushes
        if active and active[0][0] <= self._steps:
            active[:] = [p for p in active if p[0] > self._steps]
        while self._next_push < len(self._pushes) and self._pushes[self._next_push].time_s <= t + 0.5 * h:
            p = self._pushes[self._next_push]
            self._next_push += 1
            steps = max(1, round(p.duration_s / h))
            active.append((self._steps + steps, p.impulse_ns / (steps * h)))
            active.sort()
            self.push_log.append((t, p.impulse_ns))
            self.log.add(t, "push", "", f"{p.impulse_ns:+.3f} N*s on the torso COM over {steps * h * 1e3:g} ms")
        self._xfrc_torso[0] = sum(force for _, force in active)
