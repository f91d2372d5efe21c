"""MIT mini-cheetah codec: bit layout, the firmware's truncating float_to_uint, range edges, special frames."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from amber_hil.drivers import mit

R = mit.MitRanges()
finite = dict(allow_nan=False, allow_infinity=False)


@given(
    x=st.floats(-100, 100, **finite),
    bits=st.sampled_from((12, 16)),
    lo=st.floats(-50, 0, **finite),
    span=st.floats(0.5, 100, **finite),
)
def test_float_to_uint_truncates_like_the_firmware(x, bits, lo, span):
    hi = lo + span
    u = mit.float_to_uint(x, lo, hi, bits)
    xc = min(max(x, lo), hi)
    assert u == math.floor((xc - lo) * ((1 << bits) - 1) / (hi - lo))  # truncation, never rounding up
    assert 0 <= u <= (1 << bits) - 1
    # Decoding gives the bottom of the quantum the value fell in.
    q = (hi - lo) / ((1 << bits) - 1)
    back = mit.uint_to_float(u, lo, hi, bits)
    assert back <= xc + 1e-9 and xc - back < q + 1e-9


def test_range_edges_and_clamping():
    assert mit.float_to_uint(R.p_min, R.p_min, R.p_max, 16) == 0
    assert mit.float_to_uint(R.p_max, R.p_min, R.p_max, 16) == 0xFFFF
    assert mit.float_to_uint(1e9, R.v_min, R.v_max, 12) == 0xFFF
    assert mit.float_to_uint(-1e9, R.v_min, R.v_max, 12) == 0
    assert mit.float_to_uint(float("nan"), R.t_min, R.t_max, 12) == 0
    # Zero is not representable on a symmetric range: it truncates to just below the middle.
    assert mit.float_to_uint(0.0, -12.5, 12.5, 16) == 32767
    assert mit.uint_to_float(32767, -12.5, 12.5, 16) < 0.0


def test_documented_bit_layout():
    buf = mit.pack_command(bytearray(8), R.p_max, R.v_min, R.kp_max, R.kd_min, R.t_max, R)
    # p = 0xFFFF, v = 0x000, kp = 0xFFF, kd = 0x000, t = 0xFFF
    assert bytes(buf) == bytes((0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0x00, 0x0F, 0xFF))
    assert mit.unpack_command_ints(buf) == (0xFFFF, 0x000, 0xFFF, 0x000, 0xFFF)
    rep = mit.pack_reply(bytearray(6), 7, R.p_min, R.v_max, R.t_min, R)
    assert bytes(rep) == bytes((7, 0x00, 0x00, 0xFF, 0xF0, 0x00))


ranges = st.builds(
    mit.MitRanges,
    p_min=st.floats(-50, -1, **finite),
    p_max=st.floats(1, 50, **finite),
    v_min=st.floats(-100, -1, **finite),
    v_max=st.floats(1, 100, **finite),
    kp_max=st.floats(1, 1000, **finite),
    kd_max=st.floats(0.1, 20, **finite),
    t_min=st.floats(-100, -1, **finite),
    t_max=st.floats(1, 100, **finite),
)
unit = st.floats(0, 1, **finite)


@given(r=ranges, a=unit, b=unit, c=unit, d=unit, e=unit)
def test_command_round_trip_within_one_quantum(r, a, b, c, d, e):
    vals = (
        r.p_min + a * (r.p_max - r.p_min),
        r.v_min + b * (r.v_max - r.v_min),
        r.kp_min + c * (r.kp_max - r.kp_min),
        r.kd_min + d * (r.kd_max - r.kd_min),
        r.t_min + e * (r.t_max - r.t_min),
    )
    frames = mit.MitFrames(3, 0)
    msg = frames.command(*vals, r)
    assert msg.arbitration_id == 3 and len(msg.data) == 8
    got = mit.unpack_command(bytes(msg.data), r)
    spans = (
        (r.p_max - r.p_min, 16),
        (r.v_max - r.v_min, 12),
        (r.kp_max - r.kp_min, 12),
        (r.kd_max - r.kd_min, 12),
        (r.t_max - r.t_min, 12),
    )
    for want, have, (span, bits) in zip(vals, got, spans):
        q = span / ((1 << bits) - 1)
        assert -1e-9 <= want - have < q + 1e-9


@given(r=ranges, mid=st.integers(1, 127), a=unit, b=unit, c=unit)
def test_reply_round_trip_device_to_master(r, mid, a, b, c):
    vals = (r.p_min + a * (r.p_max - r.p_min), r.v_min + b * (r.v_max - r.v_min), r.t_min + c * (r.t_max - r.t_min))
    frames = mit.MitFrames(mid, 0)
    msg = frames.reply(*vals, r)
    assert msg.arbitration_id == 0 and len(msg.data) == 6
    got_id, *got = mit.unpack_reply(bytes(msg.data), r)
    assert got_id == mid
    for want, have, (span, bits) in zip(
        vals, got, ((r.p_max - r.p_min, 16), (r.v_max - r.v_min, 12), (r.t_max - r.t_min, 12))
    ):
        assert -1e-9 <= want - have < span / ((1 << bits) - 1) + 1e-9


def test_special_frames():
    f = mit.MitFrames(2, 0)
    assert mit.special_frame(f.special(mit.ENTER_MOTOR_MODE).data) == "enter"
    assert mit.special_frame(f.special(mit.EXIT_MOTOR_MODE).data) == "exit"
    assert mit.special_frame(f.special(mit.SET_ZERO).data) == "zero"
    assert mit.special_frame(b"\xff" * 7 + b"\xfb") is None
    assert mit.special_frame(b"\xff" * 6) is None


def test_scaling_direction_and_offset():
    s = mit.MitScaling(-1, 0.25, R)
    assert s.position_to_motor(1.25) == -1.0 and s.motor_to_position(-1.0) == 1.25
    assert s.torque_to_motor(2.0) == -2.0 and s.motor_to_velocity(3.0) == -3.0


def test_bad_ranges_refused():
    with pytest.raises(ValueError, match="p_min < p_max"):
        mit.MitRanges(p_min=1.0, p_max=1.0)
