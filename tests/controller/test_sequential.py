"""The sequential baseline: MPC-QP first, its COM acceleration a target of a CLF-QP with x_c an output."""

import numpy as np
import plant_harness  # noqa: E402  (beside this file)
import pytest

from amber_hil.config import load_robot
from amber_hil.controller import CONTROLLERS, make_controller
from amber_hil.controller.config import ControllerConfig
from amber_hil.controller.outputs import N_UBAR
from amber_hil.controller.sequential import SequentialController
from amber_hil.controller.unified import UnifiedController

ROBOT = load_robot()


def run_until(ctrl, t_end, plant=None):
    return plant_harness.run_until(ROBOT, ctrl, t_end, plant)


def config():
    return ControllerConfig.build(ROBOT).with_gait(n_steps=2)


def test_controllers_are_selected_by_name():
    assert CONTROLLERS == ("unified", "sequential")
    assert isinstance(make_controller("unified", ROBOT, config()), UnifiedController)
    assert isinstance(make_controller("sequential", ROBOT, config()), SequentialController)


def test_sequential_qp_has_no_plan_block_and_x_com_is_an_output():
    ctrl = make_controller("sequential", ROBOT, config())
    assert ctrl.problem.n == N_UBAR + 1  # ū and δ only: the plan is solved by its own QP
    assert ctrl.problem.r_bridge is None
    assert ctrl.outputs.com_x_output and ctrl.outputs.n == 6
    uni = make_controller("unified", ROBOT, config())
    assert not uni.outputs.com_x_output and uni.outputs.n == 5


@pytest.mark.parametrize("t_end", [0.5, 1.7])
def test_clf_qp_tracks_the_plans_com_acceleration(t_end):
    ctrl = make_controller("sequential", ROBOT, config())
    state, out, _ = run_until(ctrl, t_end)
    assert out.solved
    sol = ctrl.mpc.solution
    assert sol.solved
    assert ctrl.outputs.com_x_desired[2] == pytest.approx(sol.com_acceleration)
    # the CLF row (12) with x_c among the outputs
    y, clf = ctrl.outputs, ctrl.clf
    mu = y.A @ ctrl.ubar + y.Lf2
    assert clf.LfV + clf.LgV @ mu <= -clf.rate * clf.V + out.clf_relaxation + 1e-6
    # the achieved COM acceleration is close to the plan's (an output, so not exact)
    t = ctrl.terms
    xdd = t.com_jacobian[0] @ out.acceleration + t.com_drift[0]
    assert xdd == pytest.approx(sol.com_acceleration, abs=0.05)
    P = ctrl.problem
    Az = P.Apat.dense @ P.x
    assert np.all(Az >= P.l - 1e-4 * (1 + np.abs(P.l).clip(max=1e3)))
    assert np.all(Az <= P.u + 1e-4 * (1 + np.abs(P.u).clip(max=1e3)))
