"""The bridge of eq. (22) studied: how much the unified QP's plan differs from the MPC solved alone.

A variant is a setting of the bridge (its ZMP sample τ, `[mpc] bridge_lead`) and of the MPC cost's
scale against the CLF cost (`[controller] mpc_weight`), written as robot-file changes of a campaign
case (campaign.cases.RobotChange), so the same variant walks in-process here and over CAN in the
campaign's lockstep runner. `coupling(variant, steps)` walks the in-process loop (closed_loop) on
the realistic plant and, every tick the unified QP solved, solves the LIP-MPC alone (eq. 20) from
the same x₀ and horizon: the gap between the two plans is the coupling, what the robot's side of
(22) changed in the plan. Measures and results: docs/paper.md, "The bridge, studied".
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from amber_hil.campaign.cases import Case, RobotChange

DEFAULT_LEADS_MS = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)


@dataclass(frozen=True)
class Variant:
    lead_ms: float
    mpc_weight: float = 1.0

    @property
    def key(self) -> str:
        return f"lead{self.lead_ms:g}ms" + ("" if self.mpc_weight == 1.0 else f"_w{self.mpc_weight:g}")

    @property
    def name(self) -> str:
        return f"τ = {self.lead_ms:g} ms" + ("" if self.mpc_weight == 1.0 else f", mpc_weight {self.mpc_weight:g}")

    def case(self, base: Case | None = None) -> Case:
        """`base` (default the nominal realistic plant) walked with this bridge."""
        from dataclasses import replace

        base = base or Case("nominal", "nominal (realistic plant)", "nominal")
        changes = (
            RobotChange("mpc", "bridge_lead", self.lead_ms * 1e-3),
            RobotChange("controller", "mpc_weight", self.mpc_weight),
        )
        return replace(base, key=f"{base.key}_{self.key}", name=f"{base.name}, {self.name}", robot=changes)


def parse_variants(text: str) -> list[Variant]:
    """'1,2,100:1e4' -> τ = 1 ms, 2 ms, and 100 ms with mpc_weight 1e4 (a ValueError names a bad item)."""
    out = []
    for item in (p.strip() for p in text.split(",")):
        if not item:
            continue
        lead, _, weight = item.partition(":")
        try:
            v = Variant(float(lead), float(weight) if weight else 1.0)
        except ValueError:
            raise ValueError(f"bridge variant {item!r}: LEAD_MS or LEAD_MS:MPC_WEIGHT (numbers) expected") from None
        if not (0.0 < v.lead_ms <= 1000.0 and 0.0 < v.mpc_weight <= 1e6):
            raise ValueError(f"bridge variant {item!r}: τ must be in (0, 1000] ms and mpc_weight in (0, 1e6]")
        out.append(v)
    if not out:
        raise ValueError("no bridge variant given")
    return out


class StandaloneGap:
    """The observer of closed_loop.walk: the unified plan minus the MPC solved alone, per solved tick.

    After `step` the controller has advanced its plan's ZMP by one period (x₀'s x_z += dt·U₀); the
    plan it published was made from x₀ before that, so the standalone MPC starts from that x₀.
    """

    def __init__(self, capacity: int) -> None:
        self.first = np.zeros(capacity)  # x_z,1 unified − standalone (the first sample, t + ΔT), m
        self.worst = np.zeros(capacity)  # max_k |X_z,k unified − standalone| over the horizon, m
        self.u0 = np.zeros(capacity)  # U₀ unified − standalone, m/s
        self.n = 0
        self.standalone_failures = 0
        self._x0 = np.zeros(3)

    def __call__(self, ctrl, result) -> None:
        if not result.solved or not len(result.zmp_plan) or self.n >= len(self.first):
            return
        np.copyto(self._x0, ctrl.x0)
        self._x0[2] -= ctrl.dt * ctrl.U[0]
        sol = ctrl.mpc.solve(self._x0, ctrl.horizon)
        if not sol.solved:
            self.standalone_failures += 1
            return
        d = result.zmp_plan - sol.X_z
        self.first[self.n] = d[0]
        self.worst[self.n] = np.abs(d).max()
        self.u0[self.n] = ctrl.U[0] - sol.U[0]
        self.n += 1

    def measures(self) -> dict[str, float]:
        n = self.n
        if not n:
            return {"coupling_ticks": 0, "standalone_failures": self.standalone_failures}
        first, worst, u0 = np.abs(self.first[:n]), self.worst[:n], np.abs(self.u0[:n])
        return {
            "coupling_ticks": n,
            "standalone_failures": self.standalone_failures,
            "coupling_first_median_mm": float(np.median(first) * 1e3),
            "coupling_first_p95_mm": float(np.percentile(first, 95) * 1e3),
            "coupling_plan_median_mm": float(np.median(worst) * 1e3),
            "coupling_plan_p95_mm": float(np.percentile(worst, 95) * 1e3),
            "coupling_plan_max_mm": float(worst.max() * 1e3),
            "coupling_u0_median_mm_s": float(np.median(u0) * 1e3),
        }


def coupling(variant: Variant, steps: int, plant: str = "realistic") -> dict[str, float]:
    """Walk `steps` in-process with the variant's bridge; the coupling measures and how the walk went."""
    from amber_hil.campaign.runner import robot_table, write_plant
    from amber_hil.closed_loop import walk
    from amber_hil.config import load_app_config

    case = variant.case()
    with tempfile.TemporaryDirectory(prefix="amber-hil-bridge-") as tmp:
        path = Path(tmp) / "robot.toml"
        write_plant(robot_table(case), path)
        app = load_app_config(path, check_budget=False)
    config = app.controller_config()
    g = app.file.gait
    ticks = int(math.ceil((g.t_start_ds + steps * (g.t_ss + g.t_ds) + 1.0) / config.control_period_s)) + 10
    gap = StandaloneGap(ticks)
    t0 = time.perf_counter()
    r = walk("unified", steps=steps, config=config, plant=plant, robot=app.robot, observe=gap)
    c = r.counters
    return {
        **gap.measures(),
        "inproc_steps": r.steps_landed,
        "inproc_fell": int(r.fell),
        "inproc_end_s": float(r.fall_time_s if r.fell and r.fall_time_s is not None else r.duration_s),
        "inproc_qp_failures": int(c.get("failures", 0)),
        "inproc_fallbacks": int(c.get("fallbacks", 0)),
        "inproc_faulted": int(r.faulted),
        "inproc_wall_s": round(time.perf_counter() - t0, 1),
    }
