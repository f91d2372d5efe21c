"""CiA 402 (CANopen drive profile) in cyclic synchronous position mode: PDOs, SYNC, NMT, heartbeat,
EMCY, the controlword/statusword state machine as data, and the one place where wire units are
scaled to joint units.

Both sides of the wire live here so the master (`drivers.actuator_bus`) and the emulated drive
(`sim_plant`) cannot disagree: the master encodes RPDOs and decodes TPDOs, the device decodes RPDOs
and encodes TPDOs, with the same `PdoLayout`. The mapping is documented in docs/drives.md, "PDO mapping";
the master writes it to each drive over SDO at start (`drivers.drive_setup`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import Enum, IntEnum

import can

# ---------------------------------------------------------------------------------------------
# Communication objects (CiA 301 predefined connection set; docs/design.md §4)
# ---------------------------------------------------------------------------------------------
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
RPDO2_BASE = 0x300
SDO_TX_BASE = 0x580  # server -> client (the drive answers)
SDO_RX_BASE = 0x600  # client -> server (the master asks)
HEARTBEAT_BASE = 0x700
NODE_ID_MIN, NODE_ID_MAX = 1, 127


class NmtCommand(IntEnum):
    """NMT command specifiers (CiA 301 §7.2.8.3.1)."""

    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """Heartbeat state byte (CiA 301 §7.2.8.3.2)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


_NMT = struct.Struct("<BB")
_EMCY = struct.Struct("<HB5s")


def encode_nmt(command: int, node_id: int = 0) -> bytes:
    """NMT frame payload: [command, node] (node 0 addresses every node)."""
    return _NMT.pack(int(command), node_id)


def decode_nmt(data: bytes | bytearray) -> tuple[int, int]:
    """(command, node) of an NMT payload; raises ValueError on a wrong length (device side)."""
    if len(data) != 2:
        raise ValueError(f"NMT frame has {len(data)} bytes, expected 2")
    return _NMT.unpack(data)


def encode_heartbeat(state: int) -> bytes:
    """Heartbeat payload (COB-ID 0x700 + node): the NMT state byte."""
    return bytes((int(state),))


def encode_emcy(error_code: int, error_register: int, vendor: bytes = b"") -> bytes:
    """EMCY payload (COB-ID 0x080 + node): error code 0x603F u16, error register 0x1001 u8, 5 vendor bytes."""
    if len(vendor) > 5:
        raise ValueError(f"EMCY vendor field is 5 bytes, got {len(vendor)}")
    return _EMCY.pack(error_code, error_register, vendor.ljust(5, b"\0"))


def decode_emcy(data: bytes | bytearray) -> tuple[int, int, bytes]:
    """(error code, error register, vendor bytes) of an 8-byte EMCY payload."""
    if len(data) != 8:
        raise ValueError(f"EMCY frame has {len(data)} bytes, expected 8")
    return _EMCY.unpack(data)


# Error codes this stack emits (CiA 402 Annex / CiA 301 table 21 generic groups).
EMCY_NO_ERROR = 0x0000
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_COMMUNICATION_TIMEOUT = 0x8130  # life guard / heartbeat / RPDO timeout
EMCY_OVER_CURRENT = 0x2310
EMCY_GENERIC = 0x1000


# ---------------------------------------------------------------------------------------------
# PDO mapping
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PdoField:
    """One mapped object: its name on the wire, CiA 402 object index, struct code."""

    name: str
    index: int
    code: str  # struct format char, little-endian on CANopen

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.code)

    @property
    def signed(self) -> bool:
        return self.code.islower()


CONTROLWORD = PdoField("controlword", 0x6040, "H")
TARGET_POSITION = PdoField("target_position", 0x607A, "i")
VELOCITY_OFFSET = PdoField("velocity_offset", 0x60B1, "i")
TORQUE_OFFSET = PdoField("torque_offset", 0x60B2, "h")
STATUSWORD = PdoField("statusword", 0x6041, "H")
POSITION_ACTUAL = PdoField("position_actual", 0x6064, "i")
VELOCITY_ACTUAL = PdoField("velocity_actual", 0x606C, "i")
TORQUE_ACTUAL = PdoField("torque_actual", 0x6077, "h")


@dataclass(frozen=True)
class PdoFrame:
    """One PDO: COB-ID base (+ node id) and the objects mapped into it, in byte order."""

    name: str
    cob_base: int
    fields: tuple[PdoField, ...]

    @property
    def struct(self) -> struct.Struct:
        return struct.Struct("<" + "".join(f.code for f in self.fields))

    @property
    def size(self) -> int:
        return self.struct.size

    def cob_id(self, node_id: int) -> int:
        return self.cob_base + node_id


@dataclass(frozen=True)
class PdoLayout:
    """The fixed mapping for one bus type. `tpdo` drive → master, `rpdo` master → drive."""

    fd: bool
    tpdo: tuple[PdoFrame, ...]
    rpdo: tuple[PdoFrame, ...]


# CAN FD: one 12-byte PDO each way (12 is a legal FD length; no padding needed).
FD_LAYOUT = PdoLayout(
    fd=True,
    tpdo=(PdoFrame("TPDO1", TPDO1_BASE, (STATUSWORD, POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL)),),
    rpdo=(PdoFrame("RPDO1", RPDO1_BASE, (CONTROLWORD, TARGET_POSITION, VELOCITY_OFFSET, TORQUE_OFFSET)),),
)
# Classic CAN: the same objects split 6 + 6 bytes over PDO1/PDO2 each way. The frames are sent with
# DLC 6, not padded to 8: padding would add 16 stuffed bits per frame for nothing (see budget.py).
CLASSIC_LAYOUT = PdoLayout(
    fd=False,
    tpdo=(
        PdoFrame("TPDO1", TPDO1_BASE, (STATUSWORD, POSITION_ACTUAL)),
        PdoFrame("TPDO2", TPDO2_BASE, (VELOCITY_ACTUAL, TORQUE_ACTUAL)),
    ),
    rpdo=(
        PdoFrame("RPDO1", RPDO1_BASE, (CONTROLWORD, TARGET_POSITION)),
        PdoFrame("RPDO2", RPDO2_BASE, (VELOCITY_OFFSET, TORQUE_OFFSET)),
    ),
)


def layout_for(fd: bool) -> PdoLayout:
    return FD_LAYOUT if fd else CLASSIC_LAYOUT


_I32 = (-(1 << 31), (1 << 31) - 1)
_I16 = (-(1 << 15), (1 << 15) - 1)
_LIMITS = {"H": (0, 0xFFFF), "h": _I16, "i": _I32}


def saturate(value: int, code: str) -> int:
    """Clamp an integer to the range of a wire type, so a huge setpoint saturates instead of raising."""
    lo, hi = _LIMITS[code]
    return lo if value < lo else hi if value > hi else value


@dataclass
class PdoValues:
    """The four raw (wire-unit) objects of one direction; mutable, filled in place."""

    word: int = 0  # controlword (RPDO) or statusword (TPDO)
    position: int = 0  # counts
    velocity: int = 0  # counts/s
    torque: int = 0  # per mille of rated torque


class _PdoCodec:
    """Packs/unpacks one direction's `PdoValues` into the frames of a layout, into preallocated buffers."""

    __slots__ = ("frames", "structs", "ids", "sizes", "buffers", "messages", "_slots")

    def __init__(self, frames: tuple[PdoFrame, ...], node_id: int, fd: bool, brs: bool) -> None:
        self.frames = frames
        self.structs = tuple(f.struct for f in frames)
        self.ids = tuple(f.cob_id(node_id) for f in frames)
        self.sizes = tuple(f.size for f in frames)
        self.buffers = tuple(bytearray(f.size) for f in frames)
        self.messages = tuple(
            can.Message(arbitration_id=i, data=b, is_extended_id=False, is_fd=fd, bitrate_switch=brs)
            for i, b in zip(self.ids, self.buffers)
        )
        # Each field's slot in PdoValues: "word" for control/status words, else by quantity.
        self._slots = tuple(tuple(_slot(fld) for fld in f.fields) for f in frames)

    def pack(self, values: PdoValues) -> tuple[can.Message, ...]:
        for st, buf, slots in zip(self.structs, self.buffers, self._slots):
            st.pack_into(buf, 0, *(getattr(values, s) for s in slots))
        return self.messages

    def unpack(self, part: int, data: bytes | bytearray, out: PdoValues) -> None:
        for s, v in zip(self._slots[part], self.structs[part].unpack(data)):
            setattr(out, s, v)


def _slot(fld: PdoField) -> str:
    if fld in (CONTROLWORD, STATUSWORD):
        return "word"
    if fld in (TARGET_POSITION, POSITION_ACTUAL):
        return "position"
    if fld in (VELOCITY_OFFSET, VELOCITY_ACTUAL):
        return "velocity"
    return "torque"


class Cia402Frames:
    """PDO framing of one drive (node id + layout), for either side of the wire.

    Master: `rpdo_messages(values)` → the RPDO message(s) to send (preallocated, refilled);
    `tpdo_part(arbitration_id)` / `decode_tpdo(part, data, out)`.
    Device: `tpdo_messages(values)`; `rpdo_part(arbitration_id)` / `decode_rpdo(part, data, out)`.
    A part index names which of the (one or two) PDOs a frame is; `expected_len(part)` its DLC.
    """

    def __init__(self, node_id: int, fd: bool, brs: bool | None = None) -> None:
        """`brs`: bit-rate switch on FD frames (default: on for FD, as with dbitrate > bitrate)."""
        brs = fd if brs is None else brs and fd
        if not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
            raise ValueError(f"node id {node_id} outside {NODE_ID_MIN}..{NODE_ID_MAX}")
        self.node_id = node_id
        self.layout = layout_for(fd)
        self._tx_master = _PdoCodec(self.layout.rpdo, node_id, fd, brs)
        self._tx_device = _PdoCodec(self.layout.tpdo, node_id, fd, brs)
        self.tpdo_ids = self._tx_device.ids
        self.rpdo_ids = self._tx_master.ids
        self.tpdo_sizes = self._tx_device.sizes
        self.rpdo_sizes = self._tx_master.sizes
        self.n_tpdo = len(self.tpdo_ids)
        self.n_rpdo = len(self.rpdo_ids)

    def tpdo_part_of(self, fld: PdoField) -> int:
        """Which TPDO part carries an object (-1: none)."""
        for part, frame in enumerate(self.layout.tpdo):
            if fld in frame.fields:
                return part
        return -1

    # master side
    def rpdo_messages(self, values: PdoValues) -> tuple[can.Message, ...]:
        return self._tx_master.pack(values)

    def decode_tpdo(self, part: int, data: bytes | bytearray, out: PdoValues) -> None:
        self._tx_device.unpack(part, data, out)

    # device side
    def tpdo_messages(self, values: PdoValues) -> tuple[can.Message, ...]:
        return self._tx_device.pack(values)

    def decode_rpdo(self, part: int, data: bytes | bytearray, out: PdoValues) -> None:
        self._tx_master.unpack(part, data, out)


# ---------------------------------------------------------------------------------------------
# Unit scaling: the one place counts, counts/s and per mille become rad, rad/s and N·m.
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Cia402Scaling:
    """Joint side (SI, model sign) ↔ drive side (wire integers).

    joint_rad = direction · counts / counts_per_rad + offset_rad
    joint_rad_s = direction · counts_per_s / counts_per_rad
    joint_nm = direction · per_mille · rated_torque_nm / 1000   (0x6077/0x60B2 are per mille of 0x6076)
    Integers are rounded to nearest and saturated to the object's width.
    """

    direction: int
    offset_rad: float
    counts_per_rad: float
    rated_torque_nm: float

    @classmethod
    def from_drive(cls, drive) -> Cia402Scaling:
        """From any object with direction, offset_rad, counts_per_rad, rated_torque_nm (a DriveConfig)."""
        return cls(drive.direction, drive.offset_rad, drive.counts_per_rad, drive.rated_torque_nm)

    def position_to_counts(self, rad: float) -> int:
        return saturate(round((rad - self.offset_rad) * self.direction * self.counts_per_rad), "i")

    def counts_to_position(self, counts: int) -> float:
        return self.direction * counts / self.counts_per_rad + self.offset_rad

    def velocity_to_counts(self, rad_s: float) -> int:
        return saturate(round(rad_s * self.direction * self.counts_per_rad), "i")

    def counts_to_velocity(self, counts_s: int) -> float:
        return self.direction * counts_s / self.counts_per_rad

    def torque_to_permille(self, nm: float) -> int:
        return saturate(round(nm * self.direction * 1000.0 / self.rated_torque_nm), "h")

    def permille_to_torque(self, permille: int) -> float:
        return self.direction * permille * self.rated_torque_nm / 1000.0


# ---------------------------------------------------------------------------------------------
# The CiA 402 power drive state machine (IEC 61800-7-201 §4.3 / CiA 402-2 fig. "state machine")
# ---------------------------------------------------------------------------------------------
class State(IntEnum):
    UNKNOWN = -1  # no statusword yet, or a bit pattern no state has
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


class Command(Enum):
    """Device-control commands carried by controlword bits 0–3 and 7 (a plain Enum: never equal to an Event)."""

    SHUTDOWN = 1
    SWITCH_ON = 2  # also "disable operation" (same bits, 0x07)
    ENABLE_OPERATION = 3
    DISABLE_VOLTAGE = 4
    QUICK_STOP = 5
    FAULT_RESET = 6


class Event(Enum):
    """Internal events of the drive that fire transitions without a command."""

    POWER_ON = 1  # 0: start → not ready to switch on
    INIT_DONE = 2  # 1: self-test / initialisation finished
    QUICK_STOP_DONE = 3  # 12: quick-stop ramp finished (option codes 1–4)
    FAULT = 4  # 13: a fault was detected
    FAULT_REACTION_DONE = 5  # 14: fault reaction finished


# The controlword to send for each command (docs/design.md §4). Disable operation = switch on = 0x07.
COMMAND_CONTROLWORD = {
    Command.SHUTDOWN: 0x0006,
    Command.SWITCH_ON: 0x0007,
    Command.ENABLE_OPERATION: 0x000F,
    Command.DISABLE_VOLTAGE: 0x0000,
    Command.QUICK_STOP: 0x0002,
    Command.FAULT_RESET: 0x0080,
}
CW_FAULT_RESET_BIT = 0x0080

# Statusword (mask, value) per state, CiA 402 table "state coding"; checked in this order.
STATUSWORD_PATTERNS = (
    (State.NOT_READY_TO_SWITCH_ON, 0x4F, 0x00),
    (State.SWITCH_ON_DISABLED, 0x4F, 0x40),
    (State.READY_TO_SWITCH_ON, 0x6F, 0x21),
    (State.SWITCHED_ON, 0x6F, 0x23),
    (State.OPERATION_ENABLED, 0x6F, 0x27),
    (State.QUICK_STOP_ACTIVE, 0x6F, 0x07),
    (State.FAULT_REACTION_ACTIVE, 0x4F, 0x0F),
    (State.FAULT, 0x4F, 0x08),
)
SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_FOLLOWING_ERROR = 0x2000
_STATE_VALUE = {s: v for s, _, v in STATUSWORD_PATTERNS}
_POWERED = (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)


@dataclass(frozen=True)
class Transition:
    """One row of the state machine: `number` is the transition's number in CiA 402."""

    number: int
    source: State | None  # None: the start (before power-on)
    target: State
    trigger: Command | Event


S, C, E = State, Command, Event
TRANSITIONS: tuple[Transition, ...] = (
    Transition(0, None, S.NOT_READY_TO_SWITCH_ON, E.POWER_ON),
    Transition(1, S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, E.INIT_DONE),
    Transition(2, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(3, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, C.SWITCH_ON),
    # "Switch on + enable operation" (0x0F) from ready to switch on: 3 now, 4 on the next evaluation.
    Transition(3, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, C.ENABLE_OPERATION),
    Transition(4, S.SWITCHED_ON, S.OPERATION_ENABLED, C.ENABLE_OPERATION),
    Transition(5, S.OPERATION_ENABLED, S.SWITCHED_ON, C.SWITCH_ON),  # disable operation
    Transition(6, S.SWITCHED_ON, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, C.QUICK_STOP),
    Transition(8, S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(9, S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, C.QUICK_STOP),
    Transition(11, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, C.QUICK_STOP),
    Transition(12, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, E.QUICK_STOP_DONE),
    Transition(12, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    *(
        Transition(13, src, S.FAULT_REACTION_ACTIVE, E.FAULT)
        for src in (
            S.NOT_READY_TO_SWITCH_ON,
            S.SWITCH_ON_DISABLED,
            S.READY_TO_SWITCH_ON,
            S.SWITCHED_ON,
            S.OPERATION_ENABLED,
            S.QUICK_STOP_ACTIVE,
        )
    ),
    Transition(14, S.FAULT_REACTION_ACTIVE, S.FAULT, E.FAULT_REACTION_DONE),
    Transition(15, S.FAULT, S.SWITCH_ON_DISABLED, C.FAULT_RESET),
    Transition(16, S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, C.ENABLE_OPERATION),
)
del S, C, E

_TABLE: dict[tuple[State | None, Command | Event], Transition] = {(t.source, t.trigger): t for t in TRANSITIONS}


def decode_command(controlword: int, previous: int) -> Command | None:
    """The command a controlword carries (CiA 402 "device control commands"), given the previous one.

    Fault reset acts on the rising edge of bit 7 only; while bit 7 stays set nothing else is obeyed.
    """
    if controlword & CW_FAULT_RESET_BIT:
        return Command.FAULT_RESET if not previous & CW_FAULT_RESET_BIT else None
    if controlword & 0x02 == 0:  # enable voltage clear
        return Command.DISABLE_VOLTAGE
    if controlword & 0x04 == 0:  # quick stop (active low)
        return Command.QUICK_STOP
    if controlword & 0x01 == 0:
        return Command.SHUTDOWN
    return Command.ENABLE_OPERATION if controlword & 0x08 else Command.SWITCH_ON


def step(
    state: State | None, trigger: Command | Event | None, quick_stop_option: int = 2
) -> tuple[State | None, Transition | None]:
    """Next state for one trigger. A trigger with no row for `state` leaves the state unchanged.

    `quick_stop_option` is object 0x605A: codes 1–4 end quick stop in switch on disabled
    (transition 12 on QUICK_STOP_DONE), codes 5–8 stay in quick stop active and allow transition 16.
    """
    if trigger is None:
        return state, None
    t = _TABLE.get((state, trigger))
    if t is None:
        return state, None
    if t.number == 16 and not 5 <= quick_stop_option <= 8:
        return state, None
    if t.number == 12 and trigger is Event.QUICK_STOP_DONE and not 1 <= quick_stop_option <= 4:
        return state, None
    return t.target, t


def encode_statusword(state: State, extra: int = 0) -> int:
    """Statusword of a state: its coded bits, voltage-enabled in the powered states, remote, + `extra`."""
    word = _STATE_VALUE[state] | SW_REMOTE | extra
    if state in _POWERED:
        word |= SW_VOLTAGE_ENABLED
    return word & 0xFFFF


def decode_statusword(statusword: int) -> State:
    for state, mask, value in STATUSWORD_PATTERNS:
        if statusword & mask == value:
            return state
    return State.UNKNOWN


# For each (state, goal): the command to send now to move toward the goal (breadth-first over the
# command rows of TRANSITIONS, computed once). The master's side of the same table.
GOALS = (State.OPERATION_ENABLED, State.SWITCH_ON_DISABLED, State.QUICK_STOP_ACTIVE, State.READY_TO_SWITCH_ON)


def _plan() -> dict[tuple[State, State], Command]:
    plan: dict[tuple[State, State], Command] = {}
    commands = [t for t in TRANSITIONS if isinstance(t.trigger, Command) and t.number != 16]
    for goal in GOALS:
        frontier = [goal]
        seen = {goal}
        while frontier:
            nxt = []
            for tgt in frontier:
                for t in commands:
                    if t.target == tgt and t.source not in seen:
                        seen.add(t.source)
                        plan[(t.source, goal)] = t.trigger
                        nxt.append(t.source)
            frontier = nxt
    return plan


_PLAN = _plan()

# What to hold once the goal is reached (repeating the command that got there keeps it there).
_HOLD = {
    State.OPERATION_ENABLED: Command.ENABLE_OPERATION,
    State.SWITCH_ON_DISABLED: Command.DISABLE_VOLTAGE,
    State.QUICK_STOP_ACTIVE: Command.QUICK_STOP,
    State.READY_TO_SWITCH_ON: Command.SHUTDOWN,
}


def controlword_toward(state: State, goal: State, previous: int, allow_fault_reset: bool) -> int:
    """The controlword the master sends this cycle to move a drive from `state` toward `goal`.

    From FAULT it alternates 0x00 / 0x80 to make the rising edge of fault reset, only when
    `allow_fault_reset` (a fault is never cleared without the operator asking). Quick stop as a goal
    from a state that cannot enter quick stop active (not enabled) means disable: quick-stop command.
    """
    if goal not in _HOLD:
        raise ValueError(f"goal {goal!r} is not one of {', '.join(g.name for g in GOALS)}")
    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        if allow_fault_reset and state is State.FAULT and not previous & CW_FAULT_RESET_BIT:
            return COMMAND_CONTROLWORD[Command.FAULT_RESET]
        return COMMAND_CONTROLWORD[Command.DISABLE_VOLTAGE]
    if state == goal or state in (State.UNKNOWN, State.NOT_READY_TO_SWITCH_ON):
        return COMMAND_CONTROLWORD[_HOLD[goal]] if state == goal else COMMAND_CONTROLWORD[Command.DISABLE_VOLTAGE]
    if goal is State.QUICK_STOP_ACTIVE and state is not State.OPERATION_ENABLED:
        return COMMAND_CONTROLWORD[Command.QUICK_STOP]
    command = _PLAN.get((state, goal))
    if command is None:
        return COMMAND_CONTROLWORD[_HOLD[goal]]
    return COMMAND_CONTROLWORD[command]


class Cia402StateMachine:
    """Device-side state machine: feed controlwords and events, read the statusword.

    Used by the emulated drive; `transitions` records the numbers taken (for tests and logs).
    """

    def __init__(self, quick_stop_option: int = 2) -> None:
        self.quick_stop_option = quick_stop_option
        self.state: State = State.NOT_READY_TO_SWITCH_ON
        self.previous_controlword = 0
        self.last_transition: Transition | None = None

    def event(self, event: Event) -> State:
        new, t = step(self.state, event, self.quick_stop_option)
        if t is not None:
            self.state, self.last_transition = new, t
        return self.state

    def controlword(self, controlword: int) -> State:
        command = decode_command(controlword, self.previous_controlword)
        self.previous_controlword = controlword
        new, t = step(self.state, command, self.quick_stop_option)
        if t is not None:
            self.state, self.last_transition = new, t
        return self.state

    def statusword(self, extra: int = 0) -> int:
        return encode_statusword(self.state, extra)
