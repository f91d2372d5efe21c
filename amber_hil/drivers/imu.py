"""The IMU node's frame: torso pitch and pitch rate, sent by the IMU on its TPDO1 (0x180 + node id)
after every SYNC, like a CiA 402 drive's feedback.

Payload, 8 bytes, little-endian (CANopen byte order): int32 pitch in µrad, int32 pitch rate in µrad/s.
8 bytes so the same frame fits a classic bus; ±2147 rad and ±2147 rad/s with 1 µrad resolution is
far beyond what a torso does. Pitch follows the model's sign (about +y, positive leans forward).
"""

from __future__ import annotations

import struct

import can

from amber_hil.drivers.cia402 import TPDO1_BASE, saturate

IMU_LEN = 8
_IMU = struct.Struct("<ii")
MICRO = 1e6


def imu_cob_id(node_id: int) -> int:
    return TPDO1_BASE + node_id


def pack_imu(buf: bytearray, pitch_rad: float, pitch_rate_rad_s: float) -> bytearray:
    """Device side: fill an 8-byte buffer (rounded to the nearest µrad, saturated to int32)."""
    _IMU.pack_into(buf, 0, saturate(round(pitch_rad * MICRO), "i"), saturate(round(pitch_rate_rad_s * MICRO), "i"))
    return buf


def unpack_imu(data: bytes | bytearray) -> tuple[float, float]:
    """Master side: (pitch rad, pitch rate rad/s)."""
    p, r = _IMU.unpack(data)
    return p / MICRO, r / MICRO


class ImuFrames:
    """The IMU's preallocated frame (device side), and its COB-ID for the master."""

    def __init__(self, node_id: int, fd: bool, brs: bool | None = None) -> None:
        brs = fd if brs is None else brs and fd
        self.node_id = node_id
        self.cob_id = imu_cob_id(node_id)
        self._buf = bytearray(IMU_LEN)
        self.message = can.Message(
            arbitration_id=self.cob_id, data=self._buf, is_extended_id=False, is_fd=fd, bitrate_switch=brs
        )

    def encode(self, pitch_rad: float, pitch_rate_rad_s: float) -> can.Message:
        pack_imu(self._buf, pitch_rad, pitch_rate_rad_s)
        return self.message
