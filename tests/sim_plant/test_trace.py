"""The plant's trace: the ZMP of two feet's forces, rows kept across blocks, the file read back."""

from __future__ import annotations

import numpy as np
import pytest

from amber_hil.config import load_robot
from amber_hil.sim_plant import trace as trace_mod
from amber_hil.sim_plant.physics import MujocoPlant
from amber_hil.sim_plant.profile import load_plant_file
from amber_hil.sim_plant.trace import PlantTrace, load_trace, zmp_from_forces


def test_zmp_of_one_foot_is_its_centre_of_pressure_and_of_two_the_force_weighted_mean():
    # left foot: Fz 100 N at its sole point 0.2 m, moment -5 N*m -> CoP 0.25 m; right unloaded
    grf = np.array([[0.0, 100.0, -5.0, 0.0, 0.0, 0.0], [0.0, 100.0, -5.0, 0.0, 300.0, 0.0]])
    sole_x = np.array([[0.2, 0.0], [0.2, 0.0]])
    zmp = zmp_from_forces(grf, sole_x)
    assert zmp[0] == pytest.approx(0.25)
    assert zmp[1] == pytest.approx((100 * 0.25 + 300 * 0.0) / 400)
    assert np.isnan(zmp_from_forces(np.zeros((1, 6)), sole_x[:1])[0])  # no load, no ZMP


def test_a_trace_keeps_every_row_across_blocks_and_reads_back(tmp_path, monkeypatch):
    monkeypatch.setattr(trace_mod, "BLOCK_ROWS", 7)  # force several blocks on a short run
    robot = load_robot()
    plant = MujocoPlant(robot, load_plant_file("ideal"))
    plant.reset(robot.squat_configuration())
    tr = PlantTrace()
    for _ in range(20):
        plant.step(np.zeros(6), 1e-3)
        tr.record(plant)
    path = tr.save(tmp_path / "trace.npz")
    back = load_trace(path)
    assert back["t"].shape == (20,) and np.all(np.diff(back["t"]) > 0)
    assert back["t"][-1] == pytest.approx(0.02)
    # standing in the squat: both feet carry the robot's weight, the ZMP lies between the soles
    fz = back["grf"][-1, [1, 4]]
    assert fz.sum() == pytest.approx(plant.weight_n, rel=0.1)
    assert back["loaded"][-1].all()
    lo, hi = back["sole_x"][-1].min() - 0.1, back["sole_x"][-1].max() + 0.2
    assert lo < back["zmp"][-1] < hi
    assert back["com"][-1, 1] > 0.3  # COM height of the squat, m


def test_a_file_that_is_not_a_trace_is_named(tmp_path):
    path = tmp_path / "x.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(ValueError, match="not a plant trace"):
        load_trace(path)
