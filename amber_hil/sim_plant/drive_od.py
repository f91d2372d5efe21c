"""The object dictionary of one emulated CiA 402 drive, served over SDO like the real drive's.

The objects are those of the drive's EDS (`drivers/eds/amber_cia402_drive.eds`), with the factory
values of the plant's description (`schema.plant_drives`) where the drive as built differs from the
EDS defaults. canopen's own `SdoServer` frames the SDO protocol on this store; the store applies the
firmware's rules (CiA 301 §7.5.2.35-38 for PDO parameters, CiA 402 for the drive objects):
PDO parameters change only in pre-operational and only while the PDO is disabled, mapping entries
only while the mapping count is 0, a mapping is checked when its count is written; an unsupported
mode of operation is refused; a gain above the firmware's range is clamped (and reads back clamped).
What the drive runs on is read from here by `sim_plant.drives` (gains, mode, PDOs, heartbeat, deadline).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import canopen
from canopen.objectdictionary import ObjectDictionary, ODVariable
from canopen.sdo import SdoAbortedError, SdoServer

from amber_hil.drivers import cia402
from amber_hil.drivers import drive_objects as obj
from amber_hil.schema.plant_drives import PlantDrives, ResolvedDrive

# SDO abort codes (CiA 301 §7.2.4.3.17)
ABORT_READ_ONLY = 0x06010002
ABORT_WRITE_ONLY = 0x06010001
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_LENGTH = 0x06070010
ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_DEVICE_STATE = 0x08000022
ABORT_UNKNOWN_COMMAND = 0x05040001
# The abort frame for a request with no transfer to name (index 0, sub 0).
ABORT_FRAME_UNKNOWN_COMMAND = bytes((0x80, 0, 0, 0)) + ABORT_UNKNOWN_COMMAND.to_bytes(4, "little")
MAX_MAPPED = 8
# What the emulated firmware's PDO engine can map, by direction (the four objects of each codec side).
RPDO_OBJECTS = {
    f.index: f for f in (cia402.CONTROLWORD, cia402.TARGET_POSITION, cia402.VELOCITY_OFFSET, cia402.TORQUE_OFFSET)
}
TPDO_OBJECTS = {
    f.index: f for f in (cia402.STATUSWORD, cia402.POSITION_ACTUAL, cia402.VELOCITY_ACTUAL, cia402.TORQUE_ACTUAL)
}
RPDO_TRANSMISSION = (*range(0, 241), 254, 255)  # 0-240 synchronous (act at the next SYNC), 254/255 at once
TPDO_TRANSMISSION = tuple(range(1, 241))  # every n-th SYNC; this firmware has no event-driven TPDOs


@cache
def _eds(node_id: int) -> ObjectDictionary:
    return canopen.import_od(str(obj.CIA402_EDS), node_id)


@dataclass(frozen=True)
class PdoConfig:
    """One enabled PDO as configured: COB-ID, transmission type, event timer (ms), mapped objects."""

    cob_id: int
    transmission: int
    event_timer_ms: int
    fields: tuple[cia402.PdoField, ...]


class DriveObjects:
    """Object store of one drive: `get_data` / `set_data` are what canopen's SdoServer calls.

    `nmt_state()` tells the store the node's NMT state (PDO parameters are writable in pre-operational
    only); `live(index)` returns the current value of a process object (statusword, actuals) or None;
    `on_write(index, sub)` is told after every accepted write.
    """

    def __init__(
        self,
        node_id: int,
        fd: bool,
        bank: PlantDrives,
        drive: ResolvedDrive,
        nmt_state: Callable[[], int],
        live: Callable[[int], int | None],
        on_write: Callable[[int, int], None],
    ) -> None:
        self.node_id = node_id
        self.fd = fd
        self.object_dictionary = _eds(node_id)
        self.drive = drive
        self._nmt_state, self._live, self._on_write = nmt_state, live, on_write
        gear = obj.gear_fraction(bank.gear_ratio)
        self._factory: dict[tuple[int, int], int | float] = {}
        for entry in self.object_dictionary.values():
            for var in [entry] if isinstance(entry, ODVariable) else entry.values():
                if var.default is not None:
                    self._factory[(var.index, var.subindex)] = var.default
        self._factory.update(
            {
                (obj.PRODUCER_HEARTBEAT, 0): bank.heartbeat_ms,
                (obj.MOTOR_RATED_TORQUE, 0): round(bank.rated_torque_nm * 1000.0),
                (obj.ENCODER_RESOLUTION, 1): bank.encoder_counts_per_rev,
                (obj.ENCODER_RESOLUTION, 2): 1,
                (obj.GEAR_RATIO, 1): gear.numerator,
                (obj.GEAR_RATIO, 2): gear.denominator,
                (obj.MAX_TORQUE, 0): min(round(bank.peak_torque_nm * 1000.0 / bank.rated_torque_nm), 0xFFFF),
                (obj.POSITION_GAINS, 1): drive.factory_kp,
                (obj.POSITION_GAINS, 2): drive.factory_kd,
                (obj.SUPPORTED_MODES, 0): obj.supported_modes_word(drive.supported_modes),
                (0x605A, 0): bank.quick_stop_option,
                **{(obj.RPDO_COMM + k, obj.PDO_EVENT_TIMER): bank.rpdo_timeout_ms for k in range(obj.N_PDO)},
            }
        )
        self.values = dict(self._factory)
        self.sdo = SdoServer(0x600 + node_id, 0x580 + node_id, self)
        self.writes = 0  # accepted SDO writes since power-on
        self.aborts = 0  # refused SDO requests (answered with an abort)

    def on_sdo_request(self, cob: int, data: bytes | bytearray, t: float) -> None:
        """One SDO request (8 bytes) to the server. canopen's server answers protocol errors with an
        abort, except a segment with no transfer started: its own abort then fails (it has no index to
        name) and raises. The drive answers that one itself, as CiA 301 says: abort 0x05040001
        ("command specifier not valid or unknown") on index 0, sub 0. Nothing escapes to the plant."""
        try:
            self.sdo.on_request(cob, data, t)
        except Exception:  # noqa: BLE001 (a frame from the bus must never stop the plant)
            self.aborts += 1
            self.sdo.network.send_message(self.sdo.tx_cobid, ABORT_FRAME_UNKNOWN_COMMAND)

    # ------------------------------------------------------------------ NMT resets
    def reset_node(self) -> None:
        """Reset node: every object back to its factory value (CiA 301 §7.2.8.3.1.3)."""
        self.values = dict(self._factory)

    def reset_communication(self) -> None:
        """Reset communication: the communication profile area 0x1000-0x1FFF back to factory."""
        self.values.update({k: v for k, v in self._factory.items() if k[0] < 0x2000})

    # ------------------------------------------------------------------ what the drive runs on
    def get(self, index: int, sub: int = 0) -> int | float:
        return self.values[(index, sub)]

    def pdos(self, rx: bool) -> tuple[PdoConfig, ...]:
        """The enabled RPDOs (rx) or TPDOs, in PDO order."""
        comm, mapping = (obj.RPDO_COMM, obj.RPDO_MAP) if rx else (obj.TPDO_COMM, obj.TPDO_MAP)
        known = RPDO_OBJECTS if rx else TPDO_OBJECTS
        out = []
        for k in range(obj.N_PDO):
            cob = self.values[(comm + k, obj.PDO_COB_ID)]
            n = self.values[(mapping + k, 0)]
            if cob & obj.COB_INVALID or n == 0:
                continue
            fields = tuple(known[self.values[(mapping + k, j)] >> 16] for j in range(1, n + 1))
            out.append(
                PdoConfig(
                    cob & 0x7FF,
                    self.values[(comm + k, obj.PDO_TRANSMISSION)],
                    self.values[(comm + k, obj.PDO_EVENT_TIMER)],
                    fields,
                )
            )
        return tuple(out)

    # ------------------------------------------------------------------ the SDO server's side
    def find(self, index: int, sub: int) -> ODVariable:
        if index not in self.object_dictionary:
            raise SdoAbortedError(0x06020000)  # object does not exist
        entry = self.object_dictionary[index]
        if isinstance(entry, ODVariable):
            return entry
        if sub not in entry:
            raise SdoAbortedError(0x06090011)  # sub-index does not exist
        return entry[sub]

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        var = self.find(index, subindex)
        if check_readable and not var.readable:
            raise SdoAbortedError(ABORT_WRITE_ONLY)
        value = self._live(index)
        if value is None:
            value = self.values.get((index, subindex), 0)
        return var.encode_raw(value)

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        try:
            var = self.find(index, subindex)
            if check_writable and not var.writable:
                raise SdoAbortedError(ABORT_READ_ONLY)
            if 8 * len(data) != len(var):
                raise SdoAbortedError(ABORT_LENGTH)
            value = self._accept(index, subindex, var.decode_raw(data))
        except SdoAbortedError:
            self.aborts += 1
            raise
        self.values[(index, subindex)] = value
        self.writes += 1
        self._on_write(index, subindex)

    def _accept(self, index: int, sub: int, value):
        """The value the firmware stores for this write (maybe clamped), or an abort."""
        if index == obj.MODES_OF_OPERATION:
            if value not in self.drive.supported_modes:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.values[(obj.MODES_DISPLAY, 0)] = value  # the drive switches mode at once
            return value
        if index == obj.POSITION_GAINS:
            if not math.isfinite(value):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if value < 0:
                raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
            return obj.float32(min(value, self.drive.kp_max if sub == 1 else self.drive.kd_max))
        comm_rx = obj.RPDO_COMM <= index < obj.RPDO_COMM + obj.N_PDO
        comm_tx = obj.TPDO_COMM <= index < obj.TPDO_COMM + obj.N_PDO
        map_rx = obj.RPDO_MAP <= index < obj.RPDO_MAP + obj.N_PDO
        map_tx = obj.TPDO_MAP <= index < obj.TPDO_MAP + obj.N_PDO
        if comm_rx or comm_tx or map_rx or map_tx:
            if self._nmt_state() != cia402.NmtState.PRE_OPERATIONAL:
                raise SdoAbortedError(ABORT_DEVICE_STATE)
        if comm_rx or comm_tx:
            if sub == obj.PDO_COB_ID:
                old = self.values[(index, sub)]
                if (value & 0x1FFF_FFFF) > 0x7FF:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)  # 11-bit identifiers only
                if not old & obj.COB_INVALID and not value & obj.COB_INVALID and value != old:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)  # CiA 301: disable the PDO before changing its id
            elif sub == obj.PDO_TRANSMISSION and value not in (RPDO_TRANSMISSION if comm_rx else TPDO_TRANSMISSION):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            return value
        if map_rx or map_tx:
            comm = (obj.RPDO_COMM if map_rx else obj.TPDO_COMM) + index - (obj.RPDO_MAP if map_rx else obj.TPDO_MAP)
            if not self.values[(comm, obj.PDO_COB_ID)] & obj.COB_INVALID:
                raise SdoAbortedError(ABORT_DEVICE_STATE)  # the PDO must be disabled to change its mapping
            if sub >= 1:
                if self.values[(index, 0)] != 0:
                    raise SdoAbortedError(ABORT_DEVICE_STATE)  # entries change only while the count is 0
                return value
            self._check_mapping(index, value, RPDO_OBJECTS if map_rx else TPDO_OBJECTS)
        return value

    def _check_mapping(self, index: int, n: int, known: dict[int, cia402.PdoField]) -> None:
        if n > MAX_MAPPED:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        bits = 0
        for j in range(1, n + 1):
            entry = self.values[(index, j)]
            fld = known.get(entry >> 16)
            if fld is None or (entry >> 8) & 0xFF != 0 or entry & 0xFF != fld.size * 8:
                raise SdoAbortedError(ABORT_NOT_MAPPABLE)
            bits += entry & 0xFF
        if bits > (64 * 8 if self.fd else 64):
            raise SdoAbortedError(ABORT_PDO_LENGTH)
