"""An operator gait set is held, then applied or refused, once."""

import pytest

from amber_hil.loop.gait_sets import GaitSet, GaitSetStatus


def test_a_held_set_is_applied_once_and_then_final():
    g = GaitSet(7, 1.0, {"step_length": 0.05}, "STANDING")
    assert g.held and g.status is GaitSetStatus.HELD
    g.hold("standing: applied at the next tick")
    g.apply(1.001, 12.3456, False, "new controller built")
    assert g.status is GaitSetStatus.APPLIED and not g.held
    assert g.as_dict() == {
        "id": 7,
        "t_received": 1.0,
        "params": {"step_length": 0.05},
        "status": "applied",
        "mode_received": "STANDING",
        "reason": "new controller built",
        "t_applied": 1.001,
        "rebuild_ms": 12.346,
        "rebuild_overran_period": False,
    }
    with pytest.raises(RuntimeError, match="already applied; cannot become refused"):
        g.refuse("late")


def test_a_refused_set_cannot_be_applied():
    g = GaitSet(None, 0.5, {"t_ss": 1.0}, "FAULT")
    g.refuse("the loop is in FAULT")
    assert g.as_dict()["status"] == "refused" and "t_applied" not in g.as_dict()
    with pytest.raises(RuntimeError):
        g.apply(1.0, 1.0, False, "x")
