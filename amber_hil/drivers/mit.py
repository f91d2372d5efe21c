"""The MIT "mini cheetah" actuator protocol (docs/design.md §4), both sides of the wire.

Command (master → motor, COB-ID = motor id, 8 bytes, big-endian bit fields):
    [p15..8][p7..0][v11..4][v3..0|kp11..8][kp7..0][kd11..4][kd3..0|t11..8][t7..0]
Reply (motor → master, COB-ID = the master id configured in the firmware, 6 bytes):
    [id][p15..8][p7..0][v11..4][v3..0|t11..8][t7..0]
The motor answers every frame it receives (commands and special frames), so there is no SYNC.
Quantisation follows the firmware exactly: values are clamped to the per-motor range, then
`float_to_uint` truncates toward zero (not rounding). Python computes in float64 where the firmware
uses float32; the two agree except within ~1e-7 of a quantisation step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can

COMMAND_LEN = 8
REPLY_LEN = 6
P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12

ENTER_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFC,))
EXIT_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFD,))
SET_ZERO = bytes((0xFF,) * 7 + (0xFE,))  # only obeyed while the motor is out of motor mode
SPECIAL = {ENTER_MOTOR_MODE: "enter", EXIT_MOTOR_MODE: "exit", SET_ZERO: "zero"}


@dataclass(frozen=True)
class MitRanges:
    """Per-motor firmware ranges (motor side, SI). Defaults: the mini cheetah firmware's."""

    p_min: float = -12.5
    p_max: float = 12.5
    v_min: float = -65.0
    v_max: float = 65.0
    kp_min: float = 0.0
    kp_max: float = 500.0
    kd_min: float = 0.0
    kd_max: float = 5.0
    t_min: float = -18.0
    t_max: float = 18.0

    def __post_init__(self) -> None:
        for name in ("p", "v", "kp", "kd", "t"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"MIT range {name}_min={lo}, {name}_max={hi}: need finite {name}_min < {name}_max")


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Firmware's float_to_uint after its clamp: int((x − lo)·(2^bits − 1)/(hi − lo)), truncating."""
    if x != x:  # NaN: fminf/fmaxf in the firmware return a bound; take lo deterministically
        x = lo
    x = lo if x < lo else hi if x > hi else x
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command(buf: bytearray, p: float, v: float, kp: float, kd: float, t: float, r: MitRanges) -> bytearray:
    """Fill an 8-byte buffer with a command (motor-side values)."""
    pi = float_to_uint(p, r.p_min, r.p_max, P_BITS)
    vi = float_to_uint(v, r.v_min, r.v_max, V_BITS)
    kpi = float_to_uint(kp, r.kp_min, r.kp_max, KP_BITS)
    kdi = float_to_uint(kd, r.kd_min, r.kd_max, KD_BITS)
    ti = float_to_uint(t, r.t_min, r.t_max, T_BITS)
    buf[0] = pi >> 8
    buf[1] = pi & 0xFF
    buf[2] = vi >> 4
    buf[3] = ((vi & 0xF) << 4) | (kpi >> 8)
    buf[4] = kpi & 0xFF
    buf[5] = kdi >> 4
    buf[6] = ((kdi & 0xF) << 4) | (ti >> 8)
    buf[7] = ti & 0xFF
    return buf


def unpack_command_ints(data: bytes | bytearray) -> tuple[int, int, int, int, int]:
    """(p, v, kp, kd, t) as the unsigned integers on the wire."""
    return (
        (data[0] << 8) | data[1],
        (data[2] << 4) | (data[3] >> 4),
        ((data[3] & 0xF) << 8) | data[4],
        (data[5] << 4) | (data[6] >> 4),
        ((data[6] & 0xF) << 8) | data[7],
    )


def unpack_command(data: bytes | bytearray, r: MitRanges) -> tuple[float, float, float, float, float]:
    """Device side: (p, v, kp, kd, t) of a command frame. Special frames are not commands: check first."""
    pi, vi, kpi, kdi, ti = unpack_command_ints(data)
    return (
        uint_to_float(pi, r.p_min, r.p_max, P_BITS),
        uint_to_float(vi, r.v_min, r.v_max, V_BITS),
        uint_to_float(kpi, r.kp_min, r.kp_max, KP_BITS),
        uint_to_float(kdi, r.kd_min, r.kd_max, KD_BITS),
        uint_to_float(ti, r.t_min, r.t_max, T_BITS),
    )


def special_frame(data: bytes | bytearray) -> str | None:
    """'enter', 'exit', 'zero' for the special frames, else None."""
    if len(data) != COMMAND_LEN or data[0] != 0xFF:
        return None
    return SPECIAL.get(bytes(data))


def pack_reply(buf: bytearray, motor_id: int, p: float, v: float, t: float, r: MitRanges) -> bytearray:
    """Device side: fill a 6-byte reply buffer."""
    pi = float_to_uint(p, r.p_min, r.p_max, P_BITS)
    vi = float_to_uint(v, r.v_min, r.v_max, V_BITS)
    ti = float_to_uint(t, r.t_min, r.t_max, T_BITS)
    buf[0] = motor_id & 0xFF
    buf[1] = pi >> 8
    buf[2] = pi & 0xFF
    buf[3] = vi >> 4
    buf[4] = ((vi & 0xF) << 4) | (ti >> 8)
    buf[5] = ti & 0xFF
    return buf


def unpack_reply_ints(data: bytes | bytearray) -> tuple[int, int, int, int]:
    return data[0], (data[1] << 8) | data[2], (data[3] << 4) | (data[4] >> 4), ((data[4] & 0xF) << 8) | data[5]


def unpack_reply(data: bytes | bytearray, r: MitRanges) -> tuple[int, float, float, float]:
    """Master side: (motor id, p, v, t) of a reply."""
    mid, pi, vi, ti = unpack_reply_ints(data)
    return (
        mid,
        uint_to_float(pi, r.p_min, r.p_max, P_BITS),
        uint_to_float(vi, r.v_min, r.v_max, V_BITS),
        uint_to_float(ti, r.t_min, r.t_max, T_BITS),
    )


@dataclass(frozen=True)
class MitScaling:
    """Joint side (SI, model sign) ↔ motor side (SI, the firmware's sign and zero).

    joint = direction · motor + offset_rad (position); joint = direction · motor (velocity, torque).
    The firmware already reports output-side values, so there is no gear ratio here.
    """

    direction: int
    offset_rad: float
    ranges: MitRanges

    @classmethod
    def from_drive(cls, drive) -> MitScaling:
        """From any object with direction, offset_rad, mit_ranges (a DriveConfig)."""
        return cls(drive.direction, drive.offset_rad, drive.mit_ranges)

    def position_to_motor(self, rad: float) -> float:
        return (rad - self.offset_rad) * self.direction

    def motor_to_position(self, p: float) -> float:
        return self.direction * p + self.offset_rad

    def velocity_to_motor(self, rad_s: float) -> float:
        return rad_s * self.direction

    def motor_to_velocity(self, v: float) -> float:
        return self.direction * v

    torque_to_motor = velocity_to_motor
    motor_to_torque = motor_to_velocity


class MitFrames:
    """Framing of one MIT motor for either side: preallocated command / reply messages."""

    def __init__(self, motor_id: int, reply_id: int, fd: bool = False) -> None:
        self.motor_id = motor_id
        self.reply_id = reply_id
        self._cmd = bytearray(COMMAND_LEN)
        self._reply = bytearray(REPLY_LEN)
        self.command_message = can.Message(
            arbitration_id=motor_id, data=self._cmd, is_extended_id=False, is_fd=fd, bitrate_switch=fd
        )
        self.reply_message = can.Message(
            arbitration_id=reply_id, data=self._reply, is_extended_id=False, is_fd=fd, bitrate_switch=fd
        )

    def command(self, p: float, v: float, kp: float, kd: float, t: float, r: MitRanges) -> can.Message:
        pack_command(self._cmd, p, v, kp, kd, t, r)
        return self.command_message

    def special(self, frame: bytes) -> can.Message:
        self._cmd[:] = frame
        return self.command_message

    def reply(self, p: float, v: float, t: float, r: MitRanges) -> can.Message:
        pack_reply(self._reply, self.motor_id, p, v, t, r)
        return self.reply_message
