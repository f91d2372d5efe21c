"""The lockstep "served" frame: the simulated robot says it has answered a SYNC, and how much it sent.

Only the plant in lockstep sends it (docs/design.md §5, "Lockstep and lost frames"); a real robot
never does, and the master then waits for its feedback until the deadline as before. After it has
sent every answer to its k-th SYNC on a channel (TPDOs, IMU, heartbeats, EMCYs), the plant sends one
served frame there: COB-ID 0x7E8 (in the range CiA 301 restricts, 0x780-0x7FF, so no CANopen
node's frame; each channel's id map claims it, so no MIT motor can take it), 6 bytes little-endian:
uint32 k (SYNCs answered since the plant started) and uint16 the frames it sent on the channel for
that SYNC. A channel's frames arrive in order, so once the master has the served frame of its k-th
SYNC, whatever did not arrive before it was lost: the master closes the cycle at once instead of
waiting for a frame that will never come. The frame is the simulator's, not a disturbance target:
frame loss never drops it.
"""

from __future__ import annotations

import struct

import can

SERVED_ID = 0x7E8
SERVED_LEN = 6
_SERVED = struct.Struct("<IH")


def pack_served(buf: bytearray, cycle: int, sent: int) -> bytearray:
    """Plant side: fill a 6-byte buffer (cycle modulo 2**32, sent saturated to uint16)."""
    _SERVED.pack_into(buf, 0, cycle & 0xFFFFFFFF, min(sent, 0xFFFF))
    return buf


def unpack_served(data: bytes | bytearray) -> tuple[int, int]:
    """Master side: (cycle, frames sent for it)."""
    return _SERVED.unpack(data)


def served_message(fd: bool = False) -> can.Message:
    """A preallocated served frame (the plant refills its data each cycle)."""
    return can.Message(arbitration_id=SERVED_ID, data=bytearray(SERVED_LEN), is_extended_id=False, is_fd=fd)
