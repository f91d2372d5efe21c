"""The object dictionary of the stack's CiA 402 joint drive: its EDS file, the objects the master
configures, and what it writes to each drive at start, derived from the robot file.

Both ends use this module: the master's SDO set-up (`drivers.drive_setup`) writes and reads back the
steps of `setup_steps`, and the emulated drive (`sim_plant`) serves the same objects from the same
EDS. The PDO mapping written is the one the codecs implement (`cia402.layout_for`), so what the
master configures and what it decodes cannot drift apart. Objects and their meaning: docs/drives.md.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from fractions import Fraction
from pathlib import Path

from amber_hil.drivers import cia402
from amber_hil.drivers.config import CanConfig, DriveConfig

EDS_DIR = Path(__file__).with_name("eds")
CIA402_EDS = EDS_DIR / "amber_cia402_drive.eds"

# CiA 301 communication objects
DEVICE_TYPE = 0x1000
PRODUCER_HEARTBEAT = 0x1017
RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
N_PDO = 2  # the drive has two PDOs each way (NrOfRXPDO = NrOfTXPDO = 2 in the EDS)
PDO_COB_ID, PDO_TRANSMISSION, PDO_INHIBIT, PDO_EVENT_TIMER = 1, 2, 3, 5
COB_INVALID = 0x8000_0000  # COB-ID bit 31: the PDO does not exist (CiA 301 §7.5.2.35)
SYNC_EVERY_CYCLE = 1  # transmission type 1: TPDO sent after every SYNC, RPDO acts at the next SYNC
# CiA 402 device objects
MODES_OF_OPERATION, MODES_DISPLAY = 0x6060, 0x6061
MAX_TORQUE, MOTOR_RATED_TORQUE = 0x6072, 0x6076
ENCODER_RESOLUTION, GEAR_RATIO = 0x608F, 0x6091
POSITION_GAINS = 0x60FB  # position control parameter set: sub 1 K_p, sub 2 K_d (REAL32, joint side)
SUPPORTED_MODES = 0x6502
CIA402_PROFILE = 402  # low 16 bits of the device type
CSP = 8

MODE_NAMES = {
    1: "profile position",
    3: "profile velocity",
    4: "profile torque",
    6: "homing",
    7: "interpolated position",
    8: "cyclic synchronous position",
    9: "cyclic synchronous velocity",
    10: "cyclic synchronous torque",
}


def supported_modes_word(modes: Sequence[int]) -> int:
    """0x6502: bit (mode - 1) set for each supported mode of operation 1..10 (CiA 402-2)."""
    return sum(1 << (m - 1) for m in set(modes))


def mapping_entry(field: cia402.PdoField) -> int:
    """A PDO mapping entry: object index (16 bits), sub-index 0 (8 bits), length in bits (8 bits)."""
    return (field.index << 16) | (field.size * 8)


def float32(x: float) -> float:
    """The value a REAL32 object holds after `x` is written to it."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def counts_per_rad(increments_per_rev: int, motor_revs: int, gear_motor: int, gear_shaft: int) -> float:
    """Joint-side encoder resolution from 0x608F (increments / motor revolutions) and 0x6091 (motor / shaft)."""
    return increments_per_rev / motor_revs * gear_motor / gear_shaft / (2 * math.pi)


def gear_fraction(ratio: float) -> Fraction:
    """A gear ratio as 0x6091's two integers (motor revolutions : shaft revolutions)."""
    return Fraction(ratio).limit_denominator(1000)


# Objects that are plain variables (named without a sub-index); the rest are records.
_VARIABLES = (
    DEVICE_TYPE,
    PRODUCER_HEARTBEAT,
    MODES_OF_OPERATION,
    MODES_DISPLAY,
    MAX_TORQUE,
    MOTOR_RATED_TORQUE,
    SUPPORTED_MODES,
)


class Check(Enum):
    """How a read-back value is compared with the robot file's."""

    EQUAL = 1  # the value itself
    PROFILE = 2  # the device type's low 16 bits (the device profile number)
    MODE_SUPPORTED = 3  # the bit of mode `value` in 0x6502
    RESOLUTION = 4  # 0x608F and 0x6091 together give `value` counts per joint radian (relative 1e-6)


@dataclass(frozen=True)
class SetupStep:
    """One object of a drive's set-up: written (`write`), then read back and compared (`verify`);
    a read-only check has write False. `value` is what the robot file asks for; `source` says where in
    the robot file it comes from (for the refusal message)."""

    index: int
    sub: int
    value: int | float
    what: str
    source: str
    write: bool = True
    verify: bool = True
    check: Check = Check.EQUAL

    @property
    def name(self) -> str:
        return f"0x{self.index:04X}" if self.index in _VARIABLES else f"0x{self.index:04X}:{self.sub:02X}"


@dataclass(frozen=True)
class DriveParameters:
    """What the robot file says one CiA 402 drive must be configured to."""

    joint: str
    node_id: int
    fd: bool
    kp: float
    kd: float
    max_torque_permille: int
    rated_torque_nm: float
    counts_per_rad: float
    heartbeat_ms: int
    rpdo_timeout_ms: int


def drive_parameters(can_config: CanConfig, torque_limit_nm: Sequence[float]) -> tuple[DriveParameters, ...]:
    """One `DriveParameters` per CiA 402 drive (model order; MIT motors take their gains per command)."""
    out = []
    for d, limit in zip(can_config.drives, torque_limit_nm, strict=True):
        if d.protocol != "cia402":
            continue
        out.append(_parameters(d, can_config, float(limit)))
    return tuple(out)


def _parameters(d: DriveConfig, can_config: CanConfig, limit: float) -> DriveParameters:
    permille = round(limit * 1000.0 / d.rated_torque_nm)
    return DriveParameters(
        d.joint,
        d.node_id,
        can_config.channel(d.channel).fd,
        d.kp,
        d.kd,
        min(max(permille, 0), 0xFFFF),
        d.rated_torque_nm,
        d.counts_per_rad,
        can_config.heartbeat_ms,
        can_config.rpdo_timeout_ms,
    )


def setup_steps(p: DriveParameters) -> tuple[SetupStep, ...]:
    """The set-up of one drive in the order it is sent (CiA 301 §7.5.2.35-38 for the PDOs: disable the
    PDO, clear its mapping, write the entries, set their number, enable the PDO). Pre-operational only."""
    drives = "[[drives]] " + p.joint
    steps: list[SetupStep] = [
        SetupStep(
            DEVICE_TYPE,
            0,
            CIA402_PROFILE,
            "device type (profile)",
            "a CiA 402 drive (402)",
            write=False,
            check=Check.PROFILE,
        ),
        SetupStep(SUPPORTED_MODES, 0, CSP, "supported drive modes", "", write=False, check=Check.MODE_SUPPORTED),
        SetupStep(
            MOTOR_RATED_TORQUE,
            0,
            round(p.rated_torque_nm * 1000.0),
            "motor rated torque (mN*m)",
            f"{drives} rated_torque_nm = {p.rated_torque_nm}",
            write=False,
        ),
        SetupStep(
            ENCODER_RESOLUTION,
            1,
            p.counts_per_rad,
            "encoder resolution x gear ratio 0x6091 (counts/rad)",
            f"{drives} counts_per_rad = {p.counts_per_rad}",
            write=False,
            check=Check.RESOLUTION,
        ),
        SetupStep(MODES_OF_OPERATION, 0, CSP, "modes of operation", "", verify=False),
        SetupStep(MODES_DISPLAY, 0, CSP, "modes of operation display", "", write=False),
        SetupStep(POSITION_GAINS, 1, float32(p.kp), "position loop Kp", f"{drives} kp = {p.kp}"),
        SetupStep(POSITION_GAINS, 2, float32(p.kd), "position loop Kd", f"{drives} kd = {p.kd}"),
        SetupStep(
            MAX_TORQUE,
            0,
            p.max_torque_permille,
            "max torque (per mille of rated)",
            f"[limits] torque_nm / rated_torque_nm = {p.max_torque_permille}",
        ),
        SetupStep(
            PRODUCER_HEARTBEAT,
            0,
            p.heartbeat_ms,
            "producer heartbeat time (ms)",
            f"[can] heartbeat_ms = {p.heartbeat_ms}",
        ),
    ]
    layout = cia402.layout_for(p.fd)
    for comm, mapping, frames, rx in (
        (RPDO_COMM, RPDO_MAP, layout.rpdo, True),
        (TPDO_COMM, TPDO_MAP, layout.tpdo, False),
    ):
        kind = "RPDO" if rx else "TPDO"
        for k in range(N_PDO):
            frame = frames[k] if k < len(frames) else None
            c, m = comm + k, mapping + k
            src = f"the {'FD' if p.fd else 'classic'} PDO layout (docs/drives.md, PDO mapping)"
            cob = (0x200 if rx else 0x180) + 0x100 * k + p.node_id  # CiA 301 predefined connection set
            if frame is None:
                steps.append(
                    SetupStep(c, PDO_COB_ID, cob | COB_INVALID, f"{kind}{k + 1} COB-ID (unused: disabled)", src)
                )
                continue
            cob = frame.cob_id(p.node_id)
            steps.append(
                SetupStep(c, PDO_COB_ID, cob | COB_INVALID, f"{kind}{k + 1} COB-ID (disabled)", src, verify=False)
            )
            steps.append(SetupStep(c, PDO_TRANSMISSION, SYNC_EVERY_CYCLE, f"{kind}{k + 1} transmission type", src))
            if rx:
                steps.append(
                    SetupStep(
                        c,
                        PDO_EVENT_TIMER,
                        p.rpdo_timeout_ms,
                        f"{kind}{k + 1} event timer (RPDO deadline, ms)",
                        f"[can] rpdo_timeout_ms = {p.rpdo_timeout_ms}",
                    )
                )
            steps.append(SetupStep(m, 0, 0, f"{kind}{k + 1} mapping cleared", src, verify=False))
            for j, fld in enumerate(frame.fields, start=1):
                steps.append(
                    SetupStep(
                        m, j, mapping_entry(fld), f"{kind}{k + 1} mapping entry {j} ({fld.name} 0x{fld.index:04X})", src
                    )
                )
            steps.append(SetupStep(m, 0, len(frame.fields), f"{kind}{k + 1} number of mapped objects", src))
            steps.append(SetupStep(c, PDO_COB_ID, cob, f"{kind}{k + 1} COB-ID", src))
    return tuple(steps)
