"""The paper's baseline: the MPC-QP solved first, then a CLF-QP tracking its COM acceleration.

Same interface and the same CLF-QP rows as the unified controller (`controller.unified`), but:
- the LIP-MPC (eqs. 16–21) is solved on its own QpSolver (`LipMpc.solve`) from the same x₀;
- x_c IS an output of the CLF-QP (paper §IV: the unified QP is the one that drops it), with
  x_c^d = x₀'s COM position, ẋ_c^d = x₀'s COM velocity (so only the post-impact zeroing makes ẏ ≠ 0)
  and ẍ_c^d = the plan's COM acceleration now, ω²(x_c − x_z0);
- there is no U block and no bridge row in its QP: the MPC's answer is a target, not a constraint.

An unsolved MPC-QP reuses the previous plan (counted in `counters.mpc_failures`) for at most the
fallback budget; the CLF-QP's own failures follow the unified controller's ladder.
"""

from __future__ import annotations

from amber_hil.controller.config import ControllerConfig
from amber_hil.controller.unified import ClfQpController
from amber_hil.robot.description import RobotDescription
from amber_hil.robot.model_terms import ModelTermsPass


class SequentialController(ClfQpController):
    name = "sequential"
    com_x_output = True
    with_mpc_block = False

    def __init__(
        self, robot: RobotDescription, config: ControllerConfig, model_pass: ModelTermsPass | None = None
    ) -> None:
        super().__init__(robot, config, model_pass)
        self._mpc_run = 0
        self.com_acceleration_target = 0.0

    def reset(self, state, t0=None) -> None:
        super().reset(state, t0)
        self._mpc_run = 0
        self.com_acceleration_target = 0.0

    def _before_qp(self, horizon) -> None:
        sol = self.mpc.solve(self.x0, horizon)
        if sol.solved:
            self.U[:] = sol.U
            self.com_acceleration_target = sol.com_acceleration
            self._mpc_run = 0
        else:
            self.counters.mpc_failures += 1
            self._mpc_run += 1
            if self._mpc_run > self.config.qp.fallback_budget:
                self.faulted = True  # step() then reports the fault (zero torque)
        d = self.outputs.com_x_desired
        d[0] = self.x0[0]
        d[1] = self.x0[1]
        d[2] = self.com_acceleration_target
