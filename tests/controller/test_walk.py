"""In-process walks: 30 steps with TABLE I parameters on the plant's MuJoCo physics (the ideal
profile: the controller's own model, torques applied directly), unified and sequential, no fall,
loaded soles flat, torques within limits, the QP solved every tick (no relaxation, no fallback)."""

import pytest

from amber_hil.closed_loop import walk

STEPS = 30
TILT_RAD = 0.05  # about 3 degrees


@pytest.mark.slow
@pytest.mark.parametrize("name", ["unified", "sequential"])
def test_walks_30_steps_table_i(name):
    r = walk(name, steps=STEPS, seed=0)
    print(r.summary())
    assert not r.fell, r.fall_reason
    assert not r.faulted
    assert r.steps_landed == STEPS
    assert r.touchdowns >= STEPS
    c = r.counters
    assert c["failures"] == 0 and c["relaxations"] == 0 and c["fallbacks"] == 0 and c["faults"] == 0
    assert c["mpc_failures"] == 0
    assert c["solves"] == r.ticks
    # No slip, and no sole that carries the robot tipped over one of its edges: a foot lands on its heel
    # and peels off on its toe (the plant's heel/toe rotation events), but while it carries at least
    # half of the weight it stays within TILT_RAD of flat.
    assert r.plant_counters["slip"] == 0
    assert r.max_loaded_sole_tilt_rad < TILT_RAD, r.max_loaded_sole_tilt_rad
    assert r.max_abs_torque_nm <= r.torque_limit_nm + 1e-6
    # TABLE I: 30 steps of 0.10 m; the walk stops with the feet 0.10 m apart, the last stance at 3.0 m
    assert r.final_x_m == pytest.approx(3.0, abs=0.15)
