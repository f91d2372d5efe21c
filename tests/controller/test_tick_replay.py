"""Speed work leaves every tick as it was: recorded walk states replayed through the unified and the
sequential controllers give the recorded torques, contact forces, accelerations, plan and CLF values
to 1e-6 (tick_replay.py made the fixture from the controller before the speed changes, which had no
disturbance observer: it is switched off here; tests/controller/test_disturbance.py covers it)."""

import numpy as np
import pytest
import tick_replay  # noqa: E402  (beside this file)

from amber_hil.config import load_robot
from amber_hil.controller.config import ControllerConfig, QpParams

ROBOT = load_robot()


@pytest.fixture(scope="module")
def recorded():
    return dict(np.load(tick_replay.FIXTURE))


def test_fixture_crosses_lift_off_and_touchdown(recorded):
    contact = recorded["contact"]
    assert not recorded["fell"]
    assert contact[1].all() and contact[-1].all()  # double support after the first tick and at the end
    assert not contact.all(axis=1).all()  # a foot was in the air in between
    assert recorded["unified_counters"][-1] >= 1  # at least one touchdown seen


@pytest.mark.parametrize("name", tick_replay.CONTROLLERS)
def test_replayed_ticks_equal_the_recorded_ones(recorded, name):
    qp = QpParams().updated(disturbance_time_constant_s=0.0)
    config = ControllerConfig.build(ROBOT, qp=qp).with_gait(n_steps=1)
    got = tick_replay.replay(ROBOT, config, name, recorded["t"], recorded["q"], recorded["v"], recorded["contact"])
    np.testing.assert_array_equal(got["solved"], recorded[f"{name}_solved"])
    np.testing.assert_array_equal(got["counters"], recorded[f"{name}_counters"])
    for key in ("torque", "contact_force", "acceleration", "plan_ends", *tick_replay.SCALARS):
        np.testing.assert_allclose(got[key], recorded[f"{name}_{key}"], rtol=0, atol=1e-6, err_msg=f"{name} {key}")
