"""The `amber/<robot>/state` message: a fixed, packed little-endian record (numpy structured dtype).

Compact (STATE_DTYPE.itemsize bytes, no names on the wire) so 100 Hz costs nothing; the first field
is a layout version so a reader can refuse a layout it does not know. Layout in docs/ops.md.
"""

from __future__ import annotations

import numpy as np

STATE_VERSION = 1

STATE_DTYPE = np.dtype(
    [
        ("version", "u1"),  # STATE_VERSION
        ("estop", "u1"),  # 1 once an e-stop has been taken by the loop (latched)
        ("mode", "<i2"),  # loop mode code (the loop's enum)
        ("tick", "<u8"),
        ("t", "<f8"),  # simulated / control time, s
        ("steps_completed", "<u4"),
        ("overruns", "<u4"),
        ("base", "<f4", (3,)),  # x m, z m, pitch rad
        ("base_velocity", "<f4", (3,)),
        ("q", "<f4", (6,)),  # joint angles, rad, model order
        ("torque", "<f4", (6,)),  # commanded joint torques, N*m
        ("zmp_margin", "<f4"),  # distance of the ZMP to the nearest support bound, m
        ("clf_v", "<f4"),
        ("cycle_us", "<f4"),  # last cycle time
        ("qp_status", "<i2"),
    ],
    align=False,
)


class StateFormatError(ValueError):
    """A state payload of the wrong size or version."""


def new_state() -> np.ndarray:
    """A 0-d state record for the loop to fill in place (`msg["t"] = ...`, `msg["q"][:] = ...`)."""
    msg = np.zeros((), dtype=STATE_DTYPE)
    msg["version"] = STATE_VERSION
    return msg


def decode_state(payload: bytes) -> dict:
    if len(payload) != STATE_DTYPE.itemsize:
        raise StateFormatError(f"state payload is {len(payload)} bytes, expected {STATE_DTYPE.itemsize}")
    rec = np.frombuffer(payload, dtype=STATE_DTYPE)[0]
    if int(rec["version"]) != STATE_VERSION:
        raise StateFormatError(f"state layout version {int(rec['version'])}, this reader knows {STATE_VERSION}")
    out = {}
    for name in STATE_DTYPE.names:
        value = rec[name]
        out[name] = value.tolist() if isinstance(value, np.ndarray) else value.item()
    return out
