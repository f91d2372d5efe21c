"""Recorded controller ticks: the inputs of a short in-process walk and what the controller made of
them, so a change that is meant to be a pure speed-up can be checked to leave every tick as it was.

The inputs are the plant's exact states of a 1-step unified walk (MuJoCo plant, ideal profile, 1 kHz),
every `STRIDE`-th tick kept (a replay need not be closed loop: the controller is a function of the state
sequence it is given, and thinning the sequence keeps the file small while it still crosses double
support, lift-off, the swing, the touchdown and the final double support). Each of the unified and the
sequential controllers is replayed from a fresh reset over those states and its outputs are stored.

Regenerate (only when the controller's behaviour is meant to change, and say so in the commit):

    .venv/bin/python tests/controller/tick_replay.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FIXTURE = Path(__file__).with_name("data") / "controller_ticks.npz"
STRIDE = 10
CONTROLLERS = ("unified", "sequential")
SCALARS = ("zmp", "clf_value", "clf_relaxation")


def replay(robot, config, name: str, t, q, v, contact) -> dict[str, np.ndarray]:
    """Outputs of a fresh `name` controller stepped through the given states, one row per tick."""
    from amber_hil.controller import make_controller
    from amber_hil.controller.types import ControlResult, RobotState

    ctrl = make_controller(name, robot, config)
    state, out = RobotState(), ControlResult()
    n = len(t)
    rec = {
        "torque": np.zeros((n, 6)),
        "contact_force": np.zeros((n, 6)),
        "acceleration": np.zeros((n, robot.nv)),
        "plan_ends": np.zeros((n, 3)),  # com_plan[-1], zmp_plan[0], zmp_plan[-1]
        "solved": np.zeros(n, dtype=bool),
        **{s: np.zeros(n) for s in SCALARS},
    }
    for k in range(n):
        state.t, state.q[:], state.v[:], state.contact[:] = t[k], q[k], v[k], contact[k]
        if k == 0:
            ctrl.reset(state, 0.0)
        ctrl.step(state, out)
        rec["torque"][k] = out.torque
        rec["contact_force"][k] = out.contact_force
        rec["acceleration"][k] = out.acceleration
        rec["plan_ends"][k] = out.com_plan[-1], out.zmp_plan[0], out.zmp_plan[-1]
        rec["solved"][k] = out.solved
        for s in SCALARS:
            rec[s][k] = getattr(out, s)
    c = ctrl.counters
    rec["counters"] = np.array([c.ticks, c.solves, c.failures, c.relaxations, c.fallbacks, c.faults, c.touchdowns])
    return rec


def record() -> None:
    from amber_hil.bench.controller import record_states

    robot, config, states, fell = record_states(1)
    states = states[::STRIDE]
    t = np.array([s.t for s in states])
    q = np.array([s.q for s in states])
    v = np.array([s.v for s in states])
    contact = np.array([s.contact for s in states])
    data = {"t": t, "q": q, "v": v, "contact": contact, "fell": np.array(fell)}
    for name in CONTROLLERS:
        for key, value in replay(robot, config, name, t, q, v, contact).items():
            data[f"{name}_{key}"] = value
    np.savez_compressed(FIXTURE, **data)
    print(f"{FIXTURE}: {len(t)} ticks, {FIXTURE.stat().st_size / 1e3:.0f} kB, walk fell: {fell}")


if __name__ == "__main__":
    record()
