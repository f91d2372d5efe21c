"""Mode machine: the table allows the walk's path, FAULT from anywhere, and records every reason."""

import pytest

from amber_hil.loop.modes import TRANSITIONS, Mode, ModeMachine, TransitionError


def test_the_walk_path_is_allowed_and_logged_with_reasons(caplog):
    m = ModeMachine()
    path = [Mode.ENABLING, Mode.STANDING, Mode.WALKING, Mode.STANDING, Mode.STOPPING, Mode.DISABLED]
    with caplog.at_level("INFO", logger="amber_hil.loop.modes"):
        for i, target in enumerate(path):
            m.to(target, f"reason {i}", t=0.1 * i)
    assert m.mode is Mode.DISABLED and m.terminal
    assert [h.target for h in m.history] == path
    assert [h.reason for h in m.history] == [f"reason {i}" for i in range(len(path))]
    assert m.history[2].source is Mode.STANDING
    assert "STANDING -> WALKING: reason 2" in caplog.text


@pytest.mark.parametrize("start", [m for m in Mode if m is not Mode.FAULT])
def test_fault_is_reachable_from_every_mode(start):
    m = ModeMachine()
    m.mode = start
    assert m.fault("drive left_knee EMCY 0x8130", t=1.5)
    assert m.mode is Mode.FAULT and m.history[-1].source is start


def test_second_fault_keeps_the_first_reason():
    m = ModeMachine()
    m.fault("first", 0.0)
    assert m.fault("second", 0.1) is False
    assert len(m.history) == 1 and m.history[0].reason == "first"


@pytest.mark.parametrize(
    "source, target",
    [
        (Mode.INIT, Mode.WALKING),
        (Mode.DISABLED, Mode.STANDING),
        (Mode.FAULT, Mode.DISABLED),
        (Mode.WALKING, Mode.ENABLING),
    ],
)
def test_transitions_outside_the_table_are_refused_and_change_nothing(source, target):
    m = ModeMachine()
    m.mode = source
    with pytest.raises(TransitionError):
        m.to(target, "no", 0.0)
    assert m.mode is source and m.history == []


def test_every_mode_has_a_table_row_and_only_commanding_modes_drive():
    assert set(TRANSITIONS) == set(Mode)
    m = ModeMachine()
    seen = {}
    for mode in Mode:
        m.mode = mode
        seen[mode] = m.commanding
    assert {k for k, v in seen.items() if v} == {Mode.STANDING, Mode.WALKING}
