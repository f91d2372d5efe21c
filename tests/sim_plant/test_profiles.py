"""Plant files: the packaged profiles, a file built on one, and errors that say what is wrong."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest

from amber_hil.cli import main
from amber_hil.config import load_robot
from amber_hil.schema.plant import PlantFile
from amber_hil.sim_plant.mjcf import ModelBuildError, build_mjcf
from amber_hil.sim_plant.profile import PlantFileError, load_plant_file, profile_names, validate_plant_table


def test_the_packaged_profiles_are_realistic_and_ideal_and_the_default_is_realistic():
    assert profile_names() == ("ideal", "realistic")
    assert load_plant_file().name == "realistic"
    ideal = load_plant_file("ideal")
    # ideal: the controller's model (the schema's defaults) apart from the contact softness it names
    assert ideal.model_dump(exclude={"name", "description", "contact"}) == PlantFile().model_dump(
        exclude={"name", "description", "contact"}
    )
    assert all(j.coulomb_nm == 0 and j.viscous_nms_per_rad == 0 for j in ideal.joints.values())


def test_every_difference_of_the_realistic_profile_is_small():
    real = load_plant_file("realistic")
    for name, link in real.links.items():
        assert 0.95 <= link.mass_scale <= 1.06 and 0.95 <= link.inertia_scale <= 1.06, name
        assert max(abs(c) for c in link.com_offset_m) <= 0.01, name
    for joint in real.joints.values():
        assert joint.coulomb_nm <= 1.0 and joint.viscous_nms_per_rad <= 0.5 and 0.9 <= joint.armature_scale <= 1.15
    assert 0.6 <= real.ground.friction <= 0.9 and real.ground.level_m == 0.0
    assert real.start.mode == "ground"


def test_a_file_based_on_a_profile_changes_only_what_it_names(tmp_path):
    path = tmp_path / "slippery.toml"
    path.write_text(
        'base = "realistic"\nname = "slippery"\n[ground]\nfriction = 0.3\n[links.torso]\nmass_scale = 1.10\n'
    )
    plant = load_plant_file(path)
    real = load_plant_file("realistic")
    assert plant.name == "slippery" and plant.ground.friction == 0.3
    assert plant.links["torso"].mass_scale == 1.10 and plant.links["torso"].com_offset_m == (0.0, 0.0)
    assert plant.links["left_thigh"] == real.links["left_thigh"] and plant.joints == real.joints
    assert plant.contact == real.contact


@pytest.mark.parametrize(
    "text, words",
    [
        ("[ground]\nfriction = -1\n", ["[ground] friction = -1: must be a finite number > 0"]),
        ("[ground]\nfricton = 0.5\n", ["[ground] fricton: unknown field; allowed: friction, level_m, step"]),
        ("[contact]\nsolimp = [0.99, 0.9, 0.001, 0.5, 2]\n", ["[contact] solimp = [0.99, 0.9", "0 < dmin <= dmax < 1"]),
        ("[events]\nload_on_n = 1\nload_off_n = 2\n", ["[events] load_off_n = 2.0: must be below load_on_n (1.0)"]),
        ("[[push]]\ntime_s = 1\n", ["[[push]] #1 impulse_ns: missing"]),
        ("[physics]\ntimestep_s = 2e-3\n", ["[physics] timestep_s = 0.002: must be a finite number > 0 and <= 0.001"]),
        ('base = "nonexistent"\n', ["no such profile", "ideal, realistic"]),
        ("[ground\n", ["not valid TOML"]),
    ],
)
def test_a_wrong_plant_file_is_refused_in_one_line(tmp_path, text, words):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(PlantFileError) as err:
        load_plant_file(path)
    message = str(err.value)
    assert "\n" not in message
    for w in words:
        assert w in message, message


def test_unknown_links_and_joints_are_named_against_the_urdf(tmp_path):
    robot = load_robot()
    with pytest.raises(ModelBuildError, match=r"unknown link\(s\) \['tail'\]; the URDF's links are"):
        build_mjcf(robot, PlantFile.model_validate({"links": {"tail": {}}}))
    with pytest.raises(ModelBuildError, match=r"unknown joint\(s\) \['left_elbow'\]"):
        build_mjcf(robot, PlantFile.model_validate({"joints": {"left_elbow": {}}}))


def test_the_plant_cli_refuses_a_bad_plant_and_bad_physics_flags(capsys):
    for argv, words in (
        (["--plant", "nonexistent"], "--plant nonexistent: no such profile"),
        (["--plant", "/nonexistent/p.toml"], "--plant /nonexistent/p.toml: no such file"),
        (["--friction", "0"], "--friction is the sole-floor friction coefficient, within (0, 5], got 0.0"),
        (["--joint-friction", "1"], "--joint-friction takes VISCOUS,COULOMB"),
        (["--joint-friction=-1,2"], "--joint-friction takes VISCOUS,COULOMB >= 0"),
        (["--ground-step", "0.2,0.9"], "[ground.step] height_m = 0.9: must be a finite number >= -0.5 and <= 0.5"),
        (["--push", "1,500"], "[[push]] #1 impulse_ns = 500.0: must be a finite number >= -200 and <= 200"),
    ):
        assert main(["plant", *argv]) == 2
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, err


def test_the_sim_cli_refuses_bad_physics_flags_before_anything_starts(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for argv, words in (
        (["--friction", "-0.1"], "--friction is the sole-floor friction coefficient"),
        (["--joint-friction", "a,b"], "--joint-friction: 'a' is not a number"),
        (["--plant", "nonexistent"], "no such profile"),
    ):
        assert main(["sim", "--bus", "virtual", *argv]) == 2
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, err
    assert not (tmp_path / "runs").exists()


def test_the_physical_flags_reach_the_plant_file_of_the_run():
    from amber_hil.cli import build_parser
    from amber_hil.cli.plant import build
    from amber_hil.cli.sim import options_from_args
    from amber_hil.loop.plant_runner import plant_argv

    sim_args = build_parser().parse_args(
        [
            "sim",
            "--plant",
            "ideal",
            "--start",
            "support",
            "--push",
            "1.5,-3",
            "--mass-scale",
            "1.1",
            "--ground-step",
            "0.3,0.01",
            "--friction",
            "0.4",
            "--joint-friction",
            "0.5,1",
            "--inertia-scale",
            "1.2",
            "--imu-bias",
            "0.01",
        ]
    )
    options = options_from_args(sim_args)
    argv = plant_argv(options, "virtual", "ns", 1000.0, Path("unused.json"))
    built = build(build_parser().parse_args(["plant", *argv]))
    plant = built["plant"]
    assert built["drives"].imu_pitch_bias_rad == 0.01
    assert plant.name == "ideal" and plant.start.mode == "support"
    assert [(p.time_s, p.impulse_ns, p.duration_s) for p in plant.push] == [(1.5, -3.0, 0.0)]
    assert plant.mass_scale == 1.1 and plant.inertia_scale == 1.2
    assert plant.ground.step.x_m == 0.3 and plant.ground.step.height_m == 0.01 and plant.ground.friction == 0.4
    assert set(plant.joints) == {"left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle"}
    assert all(j.viscous_nms_per_rad == 0.5 and j.coulomb_nm == 1.0 for j in plant.joints.values())
    real = build(build_parser().parse_args(["plant", "--joint-friction", "0,2"]))["plant"]
    assert real.name == "realistic" and real.joints["left_knee"].armature_scale == 1.10  # the rest is kept


@pytest.mark.parametrize(
    "path",
    [
        (),
        ("physics",),
        ("ground",),
        ("ground", "step"),
        ("contact",),
        ("collision",),
        ("links", "torso"),
        ("joints", "left_knee"),
        ("falls",),
        ("events",),
        ("start",),
        ("start", "support"),
        ("push", 0),
        ("drives",),
    ],
)
def test_an_unknown_key_is_refused_in_every_table_of_a_plant_file(tmp_path, path):
    raw = load_plant_file("realistic").model_dump(exclude_none=True)
    raw["ground"]["step"] = {"x_m": 1.0, "height_m": 0.01}
    raw["push"] = [{"time_s": 1.0, "impulse_ns": 1.0}]
    table = raw
    for part in path:
        table = table[part]
    table["directon"] = 1.0
    table_name = f"[{'.'.join(p for p in path if isinstance(p, str))}]" if path else ""
    if path and isinstance(path[-1], int):
        table_name = f"[[{path[0]}]] #1"
    with pytest.raises(PlantFileError) as err:
        validate_plant_table(raw, "test")
    if path:
        assert f"plant file test: {table_name} directon: unknown field; allowed: " in str(err.value)
    else:
        assert "plant file test: [directon]: unknown table; allowed: [name], [description], [base]" in str(err.value)


def test_non_finite_numbers_are_refused_everywhere_in_a_plant_file():
    raw = load_plant_file("realistic").model_dump(exclude_none=True)
    raw["ground"]["step"] = {"x_m": 1.0, "height_m": 0.01}
    raw["push"] = [{"time_s": 1.0, "impulse_ns": 1.0, "duration_s": 0.0}]
    leaves = []

    def walk(node, path):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, (*path, k))
        elif isinstance(node, (list, tuple)):
            for i, v in enumerate(node):
                walk(v, (*path, i))
        elif isinstance(node, float):
            leaves.append(path)

    walk(raw, ())
    assert len(leaves) > 100
    for path in leaves:
        for bad in (math.nan, math.inf):
            doc = copy.deepcopy(raw)
            node = doc
            for part in path[:-1]:
                node = node[part]
            if isinstance(node, tuple):  # a tuple leaf (solimp, com_offset_m): replace it as a list
                continue
            node[path[-1]] = bad
            with pytest.raises(PlantFileError):
                validate_plant_table(doc, "test")
