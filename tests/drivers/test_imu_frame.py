from hypothesis import given
from hypothesis import strategies as st

from amber_hil.drivers import imu


@given(node=st.integers(1, 127), pitch=st.floats(-3.2, 3.2), rate=st.floats(-100, 100))
def test_imu_round_trip(node, pitch, rate):
    frames = imu.ImuFrames(node, fd=True)
    msg = frames.encode(pitch, rate)
    assert msg.arbitration_id == 0x180 + node and len(msg.data) == 8
    p, r = imu.unpack_imu(bytes(msg.data))
    assert abs(p - pitch) <= 0.5e-6 + 1e-12 and abs(r - rate) <= 0.5e-6 + 1e-12


def test_imu_saturates():
    buf = imu.pack_imu(bytearray(8), 1e6, -1e6)
    assert imu.unpack_imu(buf) == ((2**31 - 1) / 1e6, -(2**31) / 1e6)
