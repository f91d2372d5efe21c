"""CiA 402 codec: PDO round trips (both layouts, both sides), scaling, NMT/EMCY/heartbeat, state machine."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from amber_hil.drivers import cia402
from amber_hil.drivers.cia402 import Command, Event, State

i32 = st.integers(-(1 << 31), (1 << 31) - 1)
i16 = st.integers(-(1 << 15), (1 << 15) - 1)
u16 = st.integers(0, 0xFFFF)
node = st.integers(1, 127)


@given(node=node, fd=st.booleans(), word=u16, pos=i32, vel=i32, tq=i16)
def test_rpdo_round_trip_master_to_device(node, fd, word, pos, vel, tq):
    master, device = cia402.Cia402Frames(node, fd), cia402.Cia402Frames(node, fd)
    msgs = master.rpdo_messages(cia402.PdoValues(word, pos, vel, tq))
    assert len(msgs) == (1 if fd else 2)
    out = cia402.PdoValues()
    for m in msgs:
        part = device.rpdo_ids.index(m.arbitration_id)
        assert len(m.data) == device.rpdo_sizes[part]
        device.decode_rpdo(part, bytes(m.data), out)
    assert (out.word, out.position, out.velocity, out.torque) == (word, pos, vel, tq)


@given(node=node, fd=st.booleans(), word=u16, pos=i32, vel=i32, tq=i16)
def test_tpdo_round_trip_device_to_master(node, fd, word, pos, vel, tq):
    frames = cia402.Cia402Frames(node, fd)
    out = cia402.PdoValues()
    for m in frames.tpdo_messages(cia402.PdoValues(word, pos, vel, tq)):
        assert m.is_fd == fd and not m.is_extended_id
        frames.decode_tpdo(frames.tpdo_ids.index(m.arbitration_id), bytes(m.data), out)
    assert (out.word, out.position, out.velocity, out.torque) == (word, pos, vel, tq)


def test_layout_ids_and_bytes_are_the_documented_ones():
    fd = cia402.Cia402Frames(5, True)
    assert fd.tpdo_ids == (0x185,) and fd.rpdo_ids == (0x205,) and fd.tpdo_sizes == (12,)
    cc = cia402.Cia402Frames(5, False)
    assert cc.tpdo_ids == (0x185, 0x285) and cc.rpdo_ids == (0x205, 0x305) and cc.rpdo_sizes == (6, 6)
    (m,) = fd.rpdo_messages(cia402.PdoValues(0x000F, 0x01020304, -2, -1000))
    assert bytes(m.data) == bytes.fromhex("0f0004030201feffffff18fc")


scalings = st.builds(
    cia402.Cia402Scaling,
    direction=st.sampled_from((1, -1)),
    offset_rad=st.floats(-3, 3),
    counts_per_rad=st.floats(100, 1e6),
    rated_torque_nm=st.floats(1, 100),
)


@given(s=scalings, rad=st.floats(-20, 20), rad_s=st.floats(-50, 50), nm=st.floats(-1, 1))
def test_scaling_round_trip_within_one_quantum(s, rad, rad_s, nm):
    nm *= s.rated_torque_nm
    assert abs(s.counts_to_position(s.position_to_counts(rad)) - rad) <= 0.5 / s.counts_per_rad + 1e-12
    assert abs(s.counts_to_velocity(s.velocity_to_counts(rad_s)) - rad_s) <= 0.5 / s.counts_per_rad + 1e-12
    assert abs(s.permille_to_torque(s.torque_to_permille(nm)) - nm) <= 0.5e-3 * s.rated_torque_nm + 1e-12


def test_scaling_direction_offset_and_saturation():
    s = cia402.Cia402Scaling(direction=-1, offset_rad=0.5, counts_per_rad=1000.0, rated_torque_nm=30.0)
    assert s.position_to_counts(1.5) == -1000
    assert s.counts_to_position(-1000) == pytest.approx(1.5)
    assert s.torque_to_permille(3.0) == -100
    assert s.torque_to_permille(1e9) == -(1 << 15)  # saturates instead of overflowing struct
    assert s.velocity_to_counts(-1e12) == (1 << 31) - 1


def test_nmt_heartbeat_emcy():
    assert cia402.encode_nmt(cia402.NmtCommand.START, 0) == b"\x01\x00"
    assert cia402.decode_nmt(b"\x81\x07") == (0x81, 7)
    with pytest.raises(ValueError):
        cia402.decode_nmt(b"\x01")
    assert cia402.encode_heartbeat(cia402.NmtState.OPERATIONAL) == b"\x05"
    data = cia402.encode_emcy(0x8611, 0x81, b"\x01\x02")
    assert len(data) == 8 and cia402.decode_emcy(data) == (0x8611, 0x81, b"\x01\x02\x00\x00\x00")


# ---- state machine ---------------------------------------------------------------------------
EXPECTED = {
    # number: [(source, trigger, target), ...]  — CiA 402 / IEC 61800-7-201 power drive state machine
    0: [(None, Event.POWER_ON, State.NOT_READY_TO_SWITCH_ON)],
    1: [(State.NOT_READY_TO_SWITCH_ON, Event.INIT_DONE, State.SWITCH_ON_DISABLED)],
    2: [(State.SWITCH_ON_DISABLED, Command.SHUTDOWN, State.READY_TO_SWITCH_ON)],
    3: [
        (State.READY_TO_SWITCH_ON, Command.SWITCH_ON, State.SWITCHED_ON),
        (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION, State.SWITCHED_ON),
    ],
    4: [(State.SWITCHED_ON, Command.ENABLE_OPERATION, State.OPERATION_ENABLED)],
    5: [(State.OPERATION_ENABLED, Command.SWITCH_ON, State.SWITCHED_ON)],
    6: [(State.SWITCHED_ON, Command.SHUTDOWN, State.READY_TO_SWITCH_ON)],
    7: [
        (State.READY_TO_SWITCH_ON, Command.QUICK_STOP, State.SWITCH_ON_DISABLED),
        (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED),
    ],
    8: [(State.OPERATION_ENABLED, Command.SHUTDOWN, State.READY_TO_SWITCH_ON)],
    9: [(State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED)],
    10: [
        (State.SWITCHED_ON, Command.DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED),
        (State.SWITCHED_ON, Command.QUICK_STOP, State.SWITCH_ON_DISABLED),
    ],
    11: [(State.OPERATION_ENABLED, Command.QUICK_STOP, State.QUICK_STOP_ACTIVE)],
    12: [
        (State.QUICK_STOP_ACTIVE, Event.QUICK_STOP_DONE, State.SWITCH_ON_DISABLED),
        (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED),
    ],
    13: [
        (s, Event.FAULT, State.FAULT_REACTION_ACTIVE)
        for s in (
            State.NOT_READY_TO_SWITCH_ON,
            State.SWITCH_ON_DISABLED,
            State.READY_TO_SWITCH_ON,
            State.SWITCHED_ON,
            State.OPERATION_ENABLED,
            State.QUICK_STOP_ACTIVE,
        )
    ],
    14: [(State.FAULT_REACTION_ACTIVE, Event.FAULT_REACTION_DONE, State.FAULT)],
    15: [(State.FAULT, Command.FAULT_RESET, State.SWITCH_ON_DISABLED)],
    16: [(State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION, State.OPERATION_ENABLED)],
}


def test_transition_table_is_exactly_cia402():
    got: dict[int, set] = {}
    for t in cia402.TRANSITIONS:
        got.setdefault(t.number, set()).add((t.source, t.trigger, t.target))
    assert got == {k: set(v) for k, v in EXPECTED.items()}
    assert sorted(got) == list(range(17))


@pytest.mark.parametrize("number", range(17))
def test_step_takes_every_transition(number):
    for src, trig, tgt in EXPECTED[number]:
        option = 6 if number == 16 else 2
        new, t = cia402.step(src, trig, quick_stop_option=option)
        assert (new, t.number) == (tgt, number)


def test_quick_stop_option_code_gates_12_and_16():
    assert cia402.step(State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION, 2) == (State.QUICK_STOP_ACTIVE, None)
    assert cia402.step(State.QUICK_STOP_ACTIVE, Event.QUICK_STOP_DONE, 6) == (State.QUICK_STOP_ACTIVE, None)
    # Disable voltage always leaves quick stop (12), whatever the option code.
    assert cia402.step(State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE, 6)[0] is State.SWITCH_ON_DISABLED


def test_invalid_command_in_a_state_changes_nothing():
    assert cia402.step(State.SWITCH_ON_DISABLED, Command.ENABLE_OPERATION) == (State.SWITCH_ON_DISABLED, None)
    assert cia402.step(State.FAULT, Command.ENABLE_OPERATION) == (State.FAULT, None)


@pytest.mark.parametrize(
    "cw,prev,cmd",
    [
        (0x06, 0, Command.SHUTDOWN),
        (0x07, 0, Command.SWITCH_ON),
        (0x0F, 0, Command.ENABLE_OPERATION),
        (0x00, 0, Command.DISABLE_VOLTAGE),
        (0x02, 0, Command.QUICK_STOP),
        (0x0B, 0, Command.QUICK_STOP),
        (0x80, 0x00, Command.FAULT_RESET),
        (0x80, 0x80, None),
        (0x8F, 0x0F, Command.FAULT_RESET),
        (0x0D, 0, Command.DISABLE_VOLTAGE),
    ],
)
def test_decode_command(cw, prev, cmd):
    assert cia402.decode_command(cw, prev) is cmd


@pytest.mark.parametrize("state", [s for s in State if s is not State.UNKNOWN])
@given(extra=st.sampled_from((0, cia402.SW_WARNING, cia402.SW_TARGET_REACHED | cia402.SW_FOLLOWING_ERROR)))
def test_statusword_round_trip(state, extra):
    assert cia402.decode_statusword(cia402.encode_statusword(state, extra)) is state


def test_statusword_masks_of_notes():
    assert cia402.decode_statusword(0x0237) is State.OPERATION_ENABLED  # 0x6F -> 0x27 (+ voltage, remote)
    assert cia402.decode_statusword(0x0250) is State.SWITCH_ON_DISABLED
    assert cia402.decode_statusword(0x0218) is State.FAULT
    assert cia402.decode_statusword(0x0001) is State.UNKNOWN  # no state codes bits 0..6 = 0000001


def _drive_to(goal, sm, allow_reset=False, max_cycles=10):
    """Master and device loop: the master picks controlwords from the statusword only."""
    cw = 0
    for _ in range(max_cycles):
        state = cia402.decode_statusword(sm.statusword())
        if state is goal:
            return state
        cw = cia402.controlword_toward(state, goal, cw, allow_reset)
        sm.controlword(cw)
    return cia402.decode_statusword(sm.statusword())


def test_master_enables_a_device_through_the_table():
    sm = cia402.Cia402StateMachine()
    sm.event(Event.INIT_DONE)
    seen = []
    cw = 0
    while sm.state is not State.OPERATION_ENABLED and len(seen) < 5:
        cw = cia402.controlword_toward(sm.state, State.OPERATION_ENABLED, cw, False)
        seen.append(cw)
        sm.controlword(cw)
    assert seen == [0x06, 0x07, 0x0F]


def test_quick_stop_then_fault_and_reset_on_rising_edge():
    sm = cia402.Cia402StateMachine()
    sm.event(Event.INIT_DONE)
    assert _drive_to(State.OPERATION_ENABLED, sm) is State.OPERATION_ENABLED
    assert _drive_to(State.QUICK_STOP_ACTIVE, sm) is State.QUICK_STOP_ACTIVE
    assert sm.last_transition.number == 11
    sm.event(Event.QUICK_STOP_DONE)
    assert sm.state is State.SWITCH_ON_DISABLED
    assert _drive_to(State.OPERATION_ENABLED, sm) is State.OPERATION_ENABLED
    sm.event(Event.FAULT)
    sm.event(Event.FAULT_REACTION_DONE)
    assert sm.state is State.FAULT
    # Without the operator's reset the master never clears a fault.
    assert _drive_to(State.OPERATION_ENABLED, sm, allow_reset=False) is State.FAULT
    # Holding 0x80 does nothing: only the edge resets.
    sm.controlword(0x80)
    assert sm.state is State.SWITCH_ON_DISABLED
    sm.event(Event.FAULT)
    sm.event(Event.FAULT_REACTION_DONE)
    sm.controlword(0x80)
    assert sm.state is State.FAULT
    assert _drive_to(State.OPERATION_ENABLED, sm, allow_reset=True) is State.OPERATION_ENABLED


def test_quick_stop_goal_from_disabled_states_never_enables():
    for state in (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON):
        cw = cia402.controlword_toward(state, State.QUICK_STOP_ACTIVE, 0, False)
        assert cia402.decode_command(cw, 0) is Command.QUICK_STOP
        new, _ = cia402.step(state, Command.QUICK_STOP)
        assert new in (State.SWITCH_ON_DISABLED,)
