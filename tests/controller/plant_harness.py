"""A controller on the plant's dynamics for a fraction of a walk (the controller tests' closed loop)."""

from amber_hil.controller.types import ControlResult, RobotState
from amber_hil.robot import RobotDescription
from amber_hil.sim_plant.physics import MujocoPlant
from amber_hil.sim_plant.profile import load_plant_file


def run_until(robot: RobotDescription, ctrl, t_end: float, plant: MujocoPlant | None = None):
    """Closed loop from the squat up to t_end at 1 kHz on the ideal plant (the controller's own model),
    torques applied directly; returns (state, result, plant)."""
    plant = plant or MujocoPlant(robot, load_plant_file("ideal"))
    plant.reset(robot.squat_configuration())
    state, out = RobotState(), ControlResult()

    def read():
        state.t, state.q[:], state.v[:], state.contact[:] = plant.t, plant.q, plant.v, plant.contact

    read()
    ctrl.reset(state, 0.0)
    while True:
        read()
        ctrl.step(state, out)
        if state.t >= t_end - 1e-9:
            return state, out, plant
        plant.step(out.torque, 1e-3)
        assert not plant.fallen, plant.fall
