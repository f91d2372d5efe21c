"""The plant file: the simulated AMBER 3 *as built*, apart from what the controller believes.

A plant file (`sim_plant/profiles/*.toml`, or any file given with `--plant FILE`) describes the robot
the simulation is: per-link mass, inertia and COM errors, joint friction and armature error, the
ground, the feet's contact softness, how a fall is recognised, where the robot starts, pushes and the
emulated drives' settings ([drives], sim_plant.drives' table). Every default here is the controller's
model itself (scale 1, offset 0, no joint friction), so a file lists only where its robot differs;
docs/plant.md gives each number of the packaged profiles and where it comes from. Link and joint
names are the URDF's (checked when the MuJoCo model is built, where the URDF is read).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, model_validator

from amber_hil.schema.errors import raise_problems
from amber_hil.schema.plant_drives import PlantDrives
from amber_hil.schema.section import Section

Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]


class Physics(Section):
    """The integration of the equations of motion (MuJoCo's <option>)."""

    timestep_s: float = Field(0.5e-3, gt=0.0, le=1.0e-3)
    """MuJoCo step; every control period must be a whole number of them."""
    integrator: Literal["implicitfast", "Euler", "implicit"] = "implicitfast"
    """implicitfast treats joint damping implicitly (stable with stiff drive gains); RK4 is refused: the
    drives' torque is asked for once per step."""
    solver_iterations: int = Field(50, ge=1, le=1000)
    solver_tolerance: float = Field(1.0e-8, gt=0.0, lt=1.0e-2)


class GroundStep(Section):
    """The ground is `height_m` higher (or lower) for world x >= `x_m`: a ledge across the path."""

    x_m: float
    height_m: float = Field(ge=-0.5, le=0.5)


class Ground(Section):
    friction: Positive = 1.0
    """Sliding (Coulomb) friction coefficient between sole and floor."""
    level_m: float = Field(0.0, ge=-1.0, le=1.0)
    """Height of the floor under the start position (the controller assumes 0)."""
    step: GroundStep | None = None


class Contact(Section):
    """The feet's contact with the floor: a sphere at the heel and one at the toe of each sole."""

    sphere_radius_m: float = Field(0.005, gt=0.0, le=0.05)
    """Radius of the heel and toe contact spheres; their lowest points are the URDF's heel and toe."""
    timeconst_s: float = Field(5.0e-3, gt=0.0, le=0.1)
    """MuJoCo solref[0]: time constant of the contact's mass-normalised spring-damper (>= 2 steps)."""
    dampratio: float = Field(1.0, gt=0.0, le=10.0)
    """MuJoCo solref[1]: damping ratio of that spring-damper (1: critical, no bounce)."""
    solimp: tuple[float, float, float, float, float] = (0.9, 0.95, 0.001, 0.5, 2.0)
    """MuJoCo solimp (dmin, dmax, width m, midpoint, power): impedance vs penetration."""
    cone: Literal["elliptic", "pyramidal"] = "elliptic"
    impratio: float = Field(10.0, ge=1.0, le=1000.0)
    """Friction-to-normal impedance ratio: > 1 makes static friction stiff (a loaded sole does not creep)."""

    @model_validator(mode="after")
    def _check(self) -> Contact:
        dmin, dmax, width, mid, power = self.solimp
        if not (0.0 < dmin <= dmax < 1.0 and width > 0.0 and 0.0 < mid < 1.0 and power >= 1.0):
            raise_problems(
                "Contact",
                [
                    (
                        ("solimp",),
                        self.solimp,
                        "must be (dmin, dmax, width, midpoint, power) "
                        "with 0 < dmin <= dmax < 1, width > 0, 0 < midpoint < 1, power >= 1",
                    )
                ],
            )
        return self


class Collision(Section):
    """Shapes that meet the floor in a fall (the soles' spheres are in [contact])."""

    limb_radius_m: float = Field(0.03, gt=0.0, le=0.1)
    """Capsules along thighs and shanks (hip to knee, knee to ankle)."""
    torso_radius_m: float = Field(0.06, gt=0.0, le=0.2)
    """Capsule from the hip up to twice the torso's COM height."""


class Link(Section):
    """One URDF link as built: its mass, inertia about its COM and COM position against the URDF's."""

    mass_scale: float = Field(1.0, gt=0.0, le=5.0)
    """Factor on the mass and, with it, on the inertia about the COM (the same shape, heavier)."""
    inertia_scale: float = Field(1.0, gt=0.0, le=5.0)
    """Further factor on the inertia about the COM alone (mass placed further out or closer in)."""
    com_offset_m: tuple[float, float] = (0.0, 0.0)
    """COM shift (x, z) in the link's own frame, m."""

    @model_validator(mode="after")
    def _check(self) -> Link:
        if any(abs(c) > 0.1 for c in self.com_offset_m):
            raise_problems("Link", [(("com_offset_m",), self.com_offset_m, "must be within ±0.1 m per axis")])
        return self


class Joint(Section):
    """One actuated joint as built: friction in its transmission and its reflected inertia."""

    viscous_nms_per_rad: NonNegative = 0.0
    """Viscous friction torque per joint speed, N·m·s/rad (MuJoCo joint damping)."""
    coulomb_nm: NonNegative = 0.0
    """Dry (Coulomb) friction torque, N·m (MuJoCo frictionloss)."""
    armature_scale: float = Field(1.0, gt=0.0, le=5.0)
    """Factor on the URDF-side reflected motor inertia (the robot description's armature)."""
    hard_stop_margin_rad: float = Field(0.1, ge=0.0, le=1.0)
    """The mechanical stop lies this far beyond the joint's [limits] (the drives fault before it)."""


class Falls(Section):
    """The robot is on the ground (a fall) when one of these holds; heights above the floor under the point."""

    hip_height_m: float = Field(0.35, gt=0.0)
    knee_height_m: float = Field(0.06, gt=0.0)
    torso_height_m: float = Field(0.35, gt=0.0)
    """Height of the torso's IMU point (its COM)."""
    pitch_rad: float = Field(1.0, gt=0.0, le=math.pi)
    """|torso pitch| beyond this."""


class Events(Section):
    """How the plant names what its feet do (events in its log; they never end a run)."""

    load_on_n: Positive = 5.0
    """A foot's normal force above this is a touchdown (when it was unloaded)."""
    load_off_n: NonNegative = 1.0
    """... and below this a lift-off; a contact point below it does not count for heel/toe support."""
    slip_speed_m_s: Positive = 0.01
    """A loaded contact point sliding faster than this is a slip."""

    @model_validator(mode="after")
    def _check(self) -> Events:
        if not self.load_off_n < self.load_on_n:
            raise_problems(
                "Events", [(("load_off_n",), self.load_off_n, f"must be below load_on_n ({self.load_on_n})")]
            )
        return self


class Support(Section):
    """The lab's support (boom/gantry harness at the hip) holding the robot above the floor, then lowering it."""

    hip_deg: float = -5.0
    knee_deg: float = 10.0
    ankle_deg: float = -5.0
    """The pose it hangs in (both legs), joint angles as in the robot file's [initial_pose]."""
    clearance_m: float = Field(0.03, gt=0.0, le=0.5)
    """Lowest sole point above the floor while hanging."""
    lower_at_s: NonNegative = 0.5
    """When the support starts lowering (simulated s)."""
    lower_speed_m_s: float = Field(0.05, gt=0.0, le=1.0)
    release_load_fraction: float = Field(0.05, gt=0.0, lt=1.0)
    """The feet carry the weight when the rope holds less than this fraction of it ..."""
    release_hold_s: float = Field(0.1, ge=0.0, le=10.0)
    """... for this long; then the support lets go."""
    rope_stiffness_n_m: Positive = 2.0e4
    rope_damping_ns_m: NonNegative = 1.0e3
    """The harness rope: pulls the hip up towards its anchor, never pushes (tension only)."""
    guide_stiffness_n_m: Positive = 2.0e4
    guide_damping_ns_m: NonNegative = 1.0e3
    """The boom's horizontal guide: holds the hip's x while the support holds the robot."""
    pitch_stiffness_nm_rad: Positive = 2.0e3
    pitch_damping_nms_rad: NonNegative = 1.0e2
    """The harness keeps the torso upright while it holds the robot."""


class Start(Section):
    mode: Literal["ground", "support"] = "ground"
    """ground: in the robot file's squat, soles flat on the floor; support: hanging in [start.support]."""
    support: Support = Support()


class Push(Section):
    """A horizontal push on the torso's COM."""

    time_s: NonNegative
    impulse_ns: float = Field(ge=-200.0, le=200.0)
    """N·s, + forward."""
    duration_s: float = Field(0.0, ge=0.0, le=1.0)
    """0: one physics step (an impact)."""


class PlantFile(Section):
    """A whole plant file. `base` names a packaged profile whose tables this file's tables update."""

    name: str = "custom"
    description: str = ""
    base: str | None = None
    physics: Physics = Physics()
    ground: Ground = Ground()
    contact: Contact = Contact()
    collision: Collision = Collision()
    mass_scale: float = Field(1.0, gt=0.0, le=5.0)
    """Factor on every link's mass (and inertia), on top of [links] (the --mass-scale disturbance)."""
    inertia_scale: float = Field(1.0, gt=0.0, le=5.0)
    """Factor on every link's inertia about its COM, on top of [links] and mass_scale."""
    links: dict[str, Link] = {}
    joints: dict[str, Joint] = {}
    falls: Falls = Falls()
    events: Events = Events()
    start: Start = Start()
    push: tuple[Push, ...] = ()
    drives: PlantDrives = PlantDrives()
    """The emulated drives and IMU (schema.plant_drives; sim_plant.drives owns this table, docs/drives.md)."""
