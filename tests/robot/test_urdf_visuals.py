"""The URDF's <visual> geometry has AMBER 3's link dimensions and changes nothing the dynamics read."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from amber_hil.config import load_robot
from amber_hil.robot.description import DEFAULT_ROBOT_FILE

URDF = DEFAULT_ROBOT_FILE.parent / "amber3.urdf"
LEG = 0.4064  # thigh and shank, hip to knee and knee to ankle (the joint origins)


def _visuals() -> dict[str, ET.Element]:
    root = ET.parse(URDF).getroot()
    return {link.get("name"): link.find("visual") for link in root.iter("link") if link.find("visual") is not None}


def _origin(visual: ET.Element) -> list[float]:
    return [float(v) for v in visual.find("origin").get("xyz").split()]


def test_leg_segments_span_joint_to_joint():
    visuals = _visuals()
    for side in ("left", "right"):
        for part in ("thigh", "shank"):
            v = visuals[f"{side}_{part}"]
            cylinder = v.find("geometry/cylinder")
            assert float(cylinder.get("length")) == pytest.approx(LEG)
            assert _origin(v)[2] == pytest.approx(-LEG / 2)  # from this joint down to the next


def test_the_foot_runs_from_heel_to_toe_and_from_sole_to_ankle():
    for side in ("left", "right"):
        v = _visuals()[f"{side}_foot"]
        size = [float(x) for x in v.find("geometry/box").get("size").split()]
        x, _, z = _origin(v)
        assert x - size[0] / 2 == pytest.approx(-0.0508) and x + size[0] / 2 == pytest.approx(0.1524)
        assert z - size[2] / 2 == pytest.approx(-0.0508) and z + size[2] / 2 == pytest.approx(0.0)


def test_visuals_leave_the_model_as_it_was():
    robot = load_robot()
    assert robot.model.nq == 9 and robot.total_mass == pytest.approx(28.181, abs=1e-6)
    root = ET.parse(URDF).getroot()
    assert all(link.find("collision") is None for link in root.iter("link"))  # nothing for a simulator to collide
    assert {v.find("material").get("name") for v in _visuals().values()} == {"torso_grey", "left_blue", "right_orange"}
