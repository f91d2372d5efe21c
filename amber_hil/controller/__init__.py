"""The walking controller (docs/design.md §3): unified CLF-QP + LIP-MPC (paper eq. 22) and the sequential baseline.

`make_controller(name, robot, config)` builds one by name. The import is deferred so that
`import controller.types` stays light for the loop and the drivers' tests.
"""

from __future__ import annotations

CONTROLLERS = ("unified", "sequential")


def make_controller(name: str, robot, config=None, model_pass=None):
    """A controller by name ("unified" | "sequential"): reset(state, t0), step(state, out), .counters.

    `model_pass` (robot.model_terms.ModelTermsPass) is shared with whoever else evaluates the model at
    the same state each tick (the loop's estimators); None: the controller's own.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}: choose one of {CONTROLLERS}")
    from amber_hil.controller.config import ControllerConfig

    config = ControllerConfig.build(robot) if config is None else config
    if name == "unified":
        from amber_hil.controller.unified import UnifiedController

        return UnifiedController(robot, config, model_pass)
    from amber_hil.controller.sequential import SequentialController

    return SequentialController(robot, config, model_pass)
