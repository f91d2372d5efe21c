"""Budget numbers against frames worked by hand from include/linux/can/length.h."""

import pytest

from amber_hil.drivers import budget
from amber_hil.drivers.config import ChannelConfig, DriveConfig, ImuConfig


# Classic, 11-bit id, n bytes: stuffed(19 + 8n + 16) + 9 + 3 with stuffed(x) = x + (x - 1) // 4.
#   n = 0: 35 -> 35 + 8 = 43, + 12 = 55;  n = 6: 83 -> 83 + 20 = 103, + 12 = 115;
#   n = 8: 99 -> 99 + 24 = 123, + 12 = 135;  29-bit id, n = 8: 119 -> 119 + 29 = 148, + 12 = 160.
@pytest.mark.parametrize("n,ext,bits", [(0, False, 55), (6, False, 115), (8, False, 135), (8, True, 160)])
def test_classic_frame_bits(n, ext, bits):
    assert budget.frame_bits(n, extended=ext) == budget.FrameBits(bits, 0)


# FD, 11-bit id, BRS: arbitration SOF..BRS = 17 bits -> stuffed 21; nominal = 21 + CRC delimiter 1 +
# ACK/EOF 9 + intermission 3 = 34. Data phase = stuffed(22 + 8n) - 21 + CRC field - 1:
#   n = 12: stuffed(118) = 147 -> 147 - 21 + 28 - 1 = 153;  n = 0: stuffed(22) = 27 -> 33;
#   n = 8: stuffed(86) = 107 -> 113;  n = 32: stuffed(278) = 347 -> 347 - 21 + 33 - 1 = 358.
@pytest.mark.parametrize("n,data", [(0, 33), (8, 113), (12, 153), (32, 358)])
def test_fd_brs_frame_bits(n, data):
    assert budget.frame_bits(n, fd=True, brs=True) == budget.FrameBits(34, data)


def test_fd_without_brs_is_the_kernel_total():
    # canfd_frame_bits: stuffed(22 + 96) + 28 + 9 + 3 = 147 + 40 = 187
    assert budget.frame_bits(12, fd=True, brs=False) == budget.FrameBits(187, 0)
    assert budget.frame_bits(12, fd=True, brs=True).total == 187


def test_fd_times_match_notes():
    # docs/design.md §4 at 1/5 Mbit/s: 8 B ~ 56 us, 16 B ~ 72 us, 32 B ~ 105 us, 64 B ~ 169 us.
    for n, us in ((8, 56.6), (16, 72.6), (32, 105.6), (64, 169.6)):
        assert budget.frame_bits(n, fd=True, brs=True).time_s(1_000_000, 5_000_000) * 1e6 == pytest.approx(us)


def test_invalid_lengths():
    with pytest.raises(ValueError, match="allowed 0, 1, 2"):
        budget.frame_bits(10, fd=True)
    with pytest.raises(ValueError, match="allowed 0..8"):
        budget.frame_bits(9)


def drives(n, ch="can0", protocol="cia402"):
    return [DriveConfig(f"j{i}", ch, i + 1, protocol, 1, 0.0, 1.0, 1.0, 0.0, 0.0) for i in range(n)]


def test_six_classic_drives_at_1khz_hand_worked():
    c = ChannelConfig("can0", "virtual", False, 1_000_000, None)
    load = budget.channel_load(c, drives(6), ImuConfig("can0", 16), 1000.0)
    # SYNC 55 + 6 x (TPDO1 + TPDO2 + RPDO1 + RPDO2, 115 bits each) + IMU 135 = 2950 bits = 2950 us
    assert load.cycle_time_us == pytest.approx(2950.0)
    assert load.load_pct == pytest.approx(295.0)


def test_three_fd_drives_at_1khz_hand_worked():
    c = ChannelConfig("can0", "virtual", True, 1_000_000, 5_000_000)
    load = budget.channel_load(c, drives(3), ImuConfig("can0", 16), 1000.0)
    # SYNC 34 + 33/5 = 40.6; 6 PDOs x (34 + 153/5 = 64.6); IMU 34 + 113/5 = 56.6 -> 484.8 us
    assert load.cycle_time_us == pytest.approx(484.8)
    assert load.load_pct == pytest.approx(48.48)


def test_mit_motor_costs_250_bits():
    c = ChannelConfig("can2", "virtual", False, 1_000_000, None)
    load = budget.channel_load(c, drives(4, "can2", "mit"), None, 1000.0)
    assert load.cycle_time_us == pytest.approx(4 * (135 + 115))  # notes: ~250 us per motor per cycle
    assert budget.max_drives(c, 1000.0, 70.0, with_imu=False, protocol="mit") == 2
