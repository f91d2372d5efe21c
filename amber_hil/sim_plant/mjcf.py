"""The MuJoCo model of the simulated AMBER 3, generated at load time from the URDF and the plant file.

Nothing here is a second copy of the robot: the kinematic tree, the masses, COMs and inertias, the
sole's heel and toe points, the joint limits and the armature are read from the Pinocchio model the
robot description built from the URDF (`RobotDescription.model`); the plant file
(`schema.plant.PlantFile`) says where the robot *as built* differs from it (scales, offsets,
friction, armature error), and adds what the URDF does not hold: the floor, the contact softness,
collision shapes for a fall, mechanical stops. docs/plant.md explains every choice.

`build_mjcf(robot, plant) -> str` is the MJCF text; its named sensors fill `sensordata`, which
the plant reads once per step (one list of floats: `sensor_layout` gives the offsets).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from amber_hil.robot.description import N_BASE, SIDES, RobotDescription
from amber_hil.schema.plant import Joint, Link, PlantFile

# Collision groups: robot geoms touch only the floor (the two legs swing side by side in reality,
# through each other in this planar model), the floor touches only the robot.
_ROBOT_CONTYPE, _ROBOT_CONAFFINITY = 2, 0
_FLOOR_CONTYPE, _FLOOR_CONAFFINITY = 0, 2
_EDGES = ("heel", "toe")


class ModelBuildError(ValueError):
    """The URDF/plant file pair cannot make a MuJoCo model; the message says what does not fit."""


@dataclass(frozen=True)
class SensorLayout:
    """Offsets into `sensordata` of the quantities the plant's monitor reads every step."""

    touch: tuple[int, int, int, int]  # normal force at left heel, left toe, right heel, right toe
    edge_pos: tuple[int, int, int, int]  # (x, y, z) of those four contact points
    edge_vel: tuple[int, int, int, int]  # their world linear velocity (x, y, z)
    knee_pos: tuple[int, int]  # (x, y, z) of the left and right knee
    hip_pos: int  # (x, y, z) of the hip point
    imu_pos: int  # (x, y, z) of the IMU point (torso COM)
    pitch: int  # torso pitch (jointpos of base_pitch)
    size: int


def _f(*values: float) -> str:
    return " ".join(repr(float(v)) for v in values)


def _check_planar(model: pin.Model) -> None:
    base = [model.joints[i].shortname() for i in (1, 2, 3)]
    if base != ["JointModelPX", "JointModelPZ", "JointModelRY"]:
        raise ModelBuildError(f"the plant needs a planar base PX -> PZ -> RY (q = x, z, pitch, ...), got {base}")
    for j in range(1, model.njoints):
        placement = model.jointPlacements[j]
        if not np.allclose(placement.rotation, np.eye(3)) or abs(placement.translation[1]) > 1e-12:
            raise ModelBuildError(
                f"joint {model.names[j]!r}: a planar model has no rotated or out-of-plane joint placements"
            )
        if j > N_BASE and model.joints[j].shortname() != "JointModelRY":
            raise ModelBuildError(
                f"joint {model.names[j]!r} must be revolute about y, got {model.joints[j].shortname()}"
            )
    for j in (1, 2):
        if model.inertias[j].mass != 0.0:
            raise ModelBuildError("the planar base's x and z links must be massless (the torso carries the mass)")


def _link_names(model: pin.Model) -> dict[int, str]:
    """URDF link name of the body each joint moves (the BODY frame right after the joint's frame)."""
    names = {}
    for frame in model.frames:
        if frame.type == pin.FrameType.BODY and model.frames[frame.parentFrame].type == pin.FrameType.JOINT:
            names[frame.parentJoint] = frame.name
    return names


def _fixed_frames(model: pin.Model) -> dict[int, list[pin.Frame]]:
    """Frames mounted by fixed joints on each joint's body (sole, toe, heel, IMU): become sites."""
    out: dict[int, list[pin.Frame]] = {}
    for frame in model.frames:
        if frame.type == pin.FrameType.BODY and model.frames[frame.parentFrame].type == pin.FrameType.FIXED_JOINT:
            out.setdefault(frame.parentJoint, []).append(frame)
    return out


def _inertial(body: ET.Element, inertia: pin.Inertia, link, mass_scale: float, inertia_scale: float) -> None:
    mass = inertia.mass * link.mass_scale * mass_scale
    rot = np.asarray(inertia.inertia) * link.mass_scale * link.inertia_scale * mass_scale * inertia_scale
    com = np.asarray(inertia.lever) + np.array([link.com_offset_m[0], 0.0, link.com_offset_m[1]])
    ET.SubElement(
        body,
        "inertial",
        pos=_f(*com),
        mass=repr(float(mass)),
        fullinertia=_f(rot[0, 0], rot[1, 1], rot[2, 2], rot[0, 1], rot[0, 2], rot[1, 2]),
    )


def build_mjcf(robot: RobotDescription, plant: PlantFile) -> str:
    """The MJCF of `robot` as `plant` describes it built (see the module docstring)."""
    model = robot.model
    _check_planar(model)
    links = _link_names(model)
    mounted = _fixed_frames(model)
    unknown_links = sorted(set(plant.links) - set(links.values()))
    if unknown_links:
        raise ModelBuildError(
            f"plant file [links]: unknown link(s) {unknown_links}; the URDF's links are {sorted(links.values())}"
        )
    unknown_joints = sorted(set(plant.joints) - set(robot.joint_names))
    if unknown_joints:
        raise ModelBuildError(
            f"plant file [joints]: unknown joint(s) {unknown_joints}; the actuated joints are {list(robot.joint_names)}"
        )
    c = plant.contact
    root = ET.Element("mujoco", model=f"{robot.name} as built ({plant.name})")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true", inertiafromgeom="false")
    ph = plant.physics
    ET.SubElement(
        root,
        "option",
        timestep=repr(ph.timestep_s),
        integrator=ph.integrator,
        cone=c.cone,
        impratio=repr(c.impratio),
        iterations=str(ph.solver_iterations),
        tolerance=repr(ph.solver_tolerance),
        gravity=_f(*model.gravity.linear),
    )
    default = ET.SubElement(root, "default")
    # One friction and softness for every pair (MuJoCo mixes the two geoms' values; equal values mix to themselves).
    ET.SubElement(
        default,
        "geom",
        friction=_f(plant.ground.friction, 0.0, 0.0),
        condim="3",
        solref=_f(c.timeconst_s, c.dampratio),
        solimp=_f(*c.solimp),
        contype=str(_ROBOT_CONTYPE),
        conaffinity=str(_ROBOT_CONAFFINITY),
    )
    world = ET.SubElement(root, "worldbody")
    _floor(world, plant)

    parent_body: dict[int, ET.Element] = {0: world}
    torso = ET.SubElement(world, "body", name=links[N_BASE], pos="0 0 0")
    ET.SubElement(torso, "joint", name=model.names[1], type="slide", axis="1 0 0", limited="false")
    ET.SubElement(torso, "joint", name=model.names[2], type="slide", axis="0 0 1", limited="false")
    ET.SubElement(torso, "joint", name=model.names[3], type="hinge", axis="0 1 0", limited="false")
    parent_body[N_BASE] = torso
    mass_scale, inertia_scale = plant.mass_scale, plant.inertia_scale
    default_link = Link()
    for j in range(N_BASE, model.njoints):
        name = links[j]
        body = (
            torso
            if j == N_BASE
            else ET.SubElement(
                parent_body[model.parents[j]], "body", name=name, pos=_f(*model.jointPlacements[j].translation)
            )
        )
        parent_body[j] = body
        _inertial(body, model.inertias[j], plant.links.get(name, default_link), mass_scale, inertia_scale)
        if j > N_BASE:
            _actuated_joint(body, robot, j, plant)
        children = [k for k in range(j + 1, model.njoints) if model.parents[k] == j]
        if j == N_BASE:
            top = 2.0 * np.asarray(model.inertias[j].lever)  # a torso symmetric about its COM
            ET.SubElement(
                body,
                "geom",
                name=f"{name}_capsule",
                type="capsule",
                fromto=_f(0, 0, 0, *top),
                size=repr(plant.collision.torso_radius_m),
            )
        for k in children:
            if k > N_BASE and j > N_BASE:
                ET.SubElement(
                    body,
                    "geom",
                    name=f"{name}_capsule",
                    type="capsule",
                    fromto=_f(0, 0, 0, *model.jointPlacements[k].translation),
                    size=repr(plant.collision.limb_radius_m),
                )
        for frame in mounted.get(j, []):
            ET.SubElement(body, "site", name=frame.name, pos=_f(*frame.placement.translation), size="0.005")
        if j in (model.frames[robot.sole_frame[s]].parentJoint for s in SIDES):
            _foot_contacts(body, robot, j, plant)
        if model.names[j].endswith("_knee"):
            ET.SubElement(body, "site", name=f"{model.names[j]}_point", pos="0 0 0", size="0.005")
    ET.SubElement(torso, "site", name="hip_point", pos="0 0 0", size="0.005")
    actuators = ET.SubElement(root, "actuator")
    for name in robot.joint_names:
        ET.SubElement(actuators, "motor", name=name, joint=name, gear="1")
    _sensors(root, robot)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def _floor(world: ET.Element, plant: PlantFile) -> None:
    g = plant.ground
    level = g.level_m
    kw = {"contype": str(_FLOOR_CONTYPE), "conaffinity": str(_FLOOR_CONAFFINITY)}
    step = g.step
    if step is None or step.height_m == 0.0:
        ET.SubElement(world, "geom", name="floor", type="plane", size="0 0 1", pos=_f(0, 0, level), **kw)
        return
    # The plane is the lower of the two levels; a long thick box is the higher one (a ledge at x).
    half_len, thickness = 100.0, 1.0
    low, high = (level, level + step.height_m) if step.height_m > 0 else (level + step.height_m, level)
    ET.SubElement(world, "geom", name="floor", type="plane", size="0 0 1", pos=_f(0, 0, low), **kw)
    x0 = step.x_m + half_len if step.height_m > 0 else step.x_m - half_len
    ET.SubElement(
        world,
        "geom",
        name="ledge",
        type="box",
        pos=_f(x0, 0, high - 0.5 * thickness),
        size=_f(half_len, 1.0, 0.5 * thickness),
        **kw,
    )


def _actuated_joint(body: ET.Element, robot: RobotDescription, j: int, plant: PlantFile) -> None:
    model = robot.model
    name = model.names[j]
    spec = plant.joints.get(name, Joint())
    v = model.idx_vs[j]
    lo, hi = float(model.lowerPositionLimit[model.idx_qs[j]]), float(model.upperPositionLimit[model.idx_qs[j]])
    m = spec.hard_stop_margin_rad
    ET.SubElement(
        body,
        "joint",
        name=name,
        type="hinge",
        axis="0 1 0",
        limited="true",
        range=_f(lo - m, hi + m),
        armature=repr(float(model.armature[v]) * spec.armature_scale),
        damping=repr(spec.viscous_nms_per_rad),
        frictionloss=repr(spec.coulomb_nm),
    )


def _foot_contacts(body: ET.Element, robot: RobotDescription, j: int, plant: PlantFile) -> None:
    """A sphere at the heel and one at the toe, their lowest points on the URDF's heel and toe points.

    With the sole flat both touch; the foot can rest on either alone and roll about it (docs/plant.md:
    why spheres rather than a box sole). A touch sensor's site encloses each sphere.
    """
    model = robot.model
    r = plant.contact.sphere_radius_m
    side = next(s for s in SIDES if model.frames[robot.sole_frame[s]].parentJoint == j)
    for edge in _EDGES:
        fid = (robot.heel_frame if edge == "heel" else robot.toe_frame)[side]
        p = np.asarray(model.frames[fid].placement.translation)
        centre = p + np.array([0.0, 0.0, r])
        ET.SubElement(body, "geom", name=f"{side}_{edge}_contact", type="sphere", size=repr(r), pos=_f(*centre))
        ET.SubElement(body, "site", name=f"{side}_{edge}_touch", type="sphere", size=repr(2.0 * r), pos=_f(*centre))


def _edge_sites(robot: RobotDescription) -> list[str]:
    model = robot.model
    return [model.frames[(robot.heel_frame if e == "heel" else robot.toe_frame)[s]].name for s in SIDES for e in _EDGES]


def _sensors(root: ET.Element, robot: RobotDescription) -> None:
    """Named sensors (`sensor_layout` finds them): what the plant's monitor reads after every step."""
    sensors = ET.SubElement(root, "sensor")
    names = [(s, e) for s in SIDES for e in _EDGES]
    edges = [(s, e, site) for (s, e), site in zip(names, _edge_sites(robot), strict=True)]
    for s, e, _ in edges:
        ET.SubElement(sensors, "touch", name=f"{s}_{e}_force", site=f"{s}_{e}_touch")
    for s, e, site in edges:
        ET.SubElement(sensors, "framepos", name=f"{s}_{e}_pos", objtype="site", objname=site)
    for s, e, site in edges:
        ET.SubElement(sensors, "framelinvel", name=f"{s}_{e}_vel", objtype="site", objname=site)
    for s in SIDES:
        ET.SubElement(sensors, "framepos", name=f"{s}_knee_pos", objtype="site", objname=f"{s}_knee_point")
    ET.SubElement(sensors, "framepos", name="hip_pos", objtype="site", objname="hip_point")
    ET.SubElement(sensors, "framepos", name="imu_pos", objtype="site", objname=robot.model.frames[robot.imu_frame].name)
    ET.SubElement(sensors, "jointpos", name="pitch", joint=robot.model.names[N_BASE])


def sensor_layout(model) -> SensorLayout:
    """Where each named sensor of `build_mjcf` sits in `sensordata` of the compiled `mujoco.MjModel`."""

    def adr(name: str) -> int:
        return int(model.sensor(name).adr[0])

    edges = [f"{s}_{e}" for s in SIDES for e in _EDGES]
    return SensorLayout(
        touch=tuple(adr(f"{n}_force") for n in edges),
        edge_pos=tuple(adr(f"{n}_pos") for n in edges),
        edge_vel=tuple(adr(f"{n}_vel") for n in edges),
        knee_pos=tuple(adr(f"{s}_knee_pos") for s in SIDES),
        hip_pos=adr("hip_pos"),
        imu_pos=adr("imu_pos"),
        pitch=adr("pitch"),
        size=int(model.nsensordata),
    )
