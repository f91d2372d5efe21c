"""The drives' SDO set-up at start: write, then read back, what the robot file says, per CiA 402 drive.

One step of the drive lifecycle, in pre-operational, before NMT start (docs/drives.md): NMT enter
pre-operational, then per drive the steps of `drive_objects.setup_steps` (device type, CSP support,
rated torque, encoder resolution; mode of operation 8 checked through its display; the position-loop
gains; max torque; heartbeat; the PDO communication and mapping parameters and the RPDO deadline).
Every value is read back; any difference, SDO abort or missing answer refuses the start with a
`DriveSetupError` naming the drive, the object and both values. Nothing here frames an SDO by hand:
canopen's SDO client talks to each node through the object dictionary of the drive's EDS.

canopen reads the bus through its own python-can Notifier thread; the set-up lends it the loop's
own bus instances and stops the notifier before returning (the loop then owns the bus again).
Frames that are not this set-up's SDO traffic are handed to `on_frame` (the actuator bus's handler).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import can
import canopen
from canopen.objectdictionary import ODVariable

from amber_hil.drivers import cia402
from amber_hil.drivers.config import CanConfig
from amber_hil.drivers.drive_objects import (
    CIA402_EDS,
    COB_INVALID,
    ENCODER_RESOLUTION,
    GEAR_RATIO,
    MODE_NAMES,
    MODES_DISPLAY,
    MODES_OF_OPERATION,
    N_PDO,
    PDO_COB_ID,
    RPDO_COMM,
    RPDO_MAP,
    TPDO_COMM,
    TPDO_MAP,
    Check,
    DriveParameters,
    SetupStep,
    counts_per_rad,
    setup_steps,
)

SDO_TIMEOUT_S = 1.0  # per request, canopen retries once: a drive answers in < 1 ms, a loaded simulated one in ~1 s
_NOTIFIER_CYCLE_S = 0.02  # how long stopping canopen's notifier may wait for its last recv


class DriveSetupError(RuntimeError):
    """The drives do not hold what the robot file says; one line naming each drive, object and both values."""


@dataclass
class DriveSetupReport:
    """What the set-up did: per joint the objects written and read, and how long it took."""

    wall_s: float = 0.0
    transfers: int = 0
    drives: dict[str, dict] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"wall_s": self.wall_s, "sdo_transfers": self.transfers, "drives": self.drives}

    def line(self) -> str:
        return (
            f"{len(self.drives)} drive(s) configured over SDO in {self.wall_s * 1e3:.0f} ms "
            f"({self.transfers} transfers, every value read back)"
        )


class _Forward(can.Listener):
    """Hands every frame that is not this set-up's SDO traffic to the bus owner's handler."""

    def __init__(self, channel: str, sdo_ids: set[int], on_frame: Callable[[str, can.Message], None]) -> None:
        self.channel, self.sdo_ids, self.on_frame = channel, sdo_ids, on_frame

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.arbitration_id not in self.sdo_ids:
            self.on_frame(self.channel, msg)


def configure_drives(
    buses: Mapping[str, can.BusABC],
    can_config: CanConfig,
    parameters: Sequence[DriveParameters],
    *,
    timeout_s: float = SDO_TIMEOUT_S,
    on_frame: Callable[[str, can.Message], None] | None = None,
) -> DriveSetupReport:
    """Configure every drive of `parameters` (channel from `can_config`); raise DriveSetupError on any
    difference. The drives of all channels are configured concurrently, one thread per drive."""
    report = DriveSetupReport()
    if not parameters:
        return report
    by_node = {(d.channel, d.node_id): d for d in can_config.drives}
    channel_of = {p.joint: next(d.channel for d in can_config.drives if d.joint == p.joint) for p in parameters}
    networks: dict[str, canopen.Network] = {}
    t0 = time.perf_counter()
    results: dict[str, tuple[int, float, str | None]] = {}
    try:
        for name in sorted(set(channel_of.values())):
            network = canopen.Network(buses[name])
            network.NOTIFIER_CYCLE = _NOTIFIER_CYCLE_S
            ids = {0x580 + p.node_id for p in parameters if channel_of[p.joint] == name}
            ids |= {0x600 + p.node_id for p in parameters if channel_of[p.joint] == name}  # echoes (udp_multicast)
            if on_frame is not None:
                network.listeners.append(_Forward(name, ids, on_frame))
            network.connect()
            networks[name] = network
            # CiA 301: configuration happens in pre-operational; a node still operational from an earlier
            # session leaves it here (and reacts as to a lost master).
            network.send_message(cia402.NMT_ID, cia402.encode_nmt(cia402.NmtCommand.PRE_OPERATIONAL, 0))
        threads = []
        for p in parameters:
            node = networks[channel_of[p.joint]].add_node(p.node_id, canopen.import_od(str(CIA402_EDS), p.node_id))
            node.sdo.RESPONSE_TIMEOUT = timeout_s
            t = threading.Thread(
                target=lambda p=p, node=node: results.__setitem__(p.joint, _configure(node, p)),
                name=f"sdo-setup-{p.joint}",
                daemon=True,
            )
            threads.append(t)
            t.start()
        for t in threads:
            t.join()
    finally:
        for network in networks.values():
            if network.notifier is not None:
                network.notifier.stop(1.0)
    report.wall_s = time.perf_counter() - t0
    errors = []
    for p in parameters:
        transfers, seconds, error = results.get(p.joint, (0, 0.0, "the set-up thread did not finish"))
        report.transfers += transfers
        report.drives[p.joint] = {
            "node_id": p.node_id,
            "channel": by_node[(channel_of[p.joint], p.node_id)].channel,
            "sdo_transfers": transfers,
            "seconds": seconds,
            "error": error,
        }
        if error is not None:
            errors.append(f"drive {p.joint} (node {p.node_id}): {error}")
    if errors:
        raise DriveSetupError("; ".join(errors))
    return report


def _configure(node: canopen.RemoteNode, p: DriveParameters) -> tuple[int, float, str | None]:
    """(SDO transfers, seconds, the first problem or None) of one drive; stops at the first problem."""
    t0 = time.perf_counter()
    transfers = 0
    for step in setup_steps(p):
        try:
            if step.write:
                _sdo(node, step.index, step.sub).raw = step.value
                transfers += 1
            if not step.verify:
                continue
            got, n = _read(node, step)
            transfers += n
        except canopen.SdoAbortedError as exc:
            verb = (
                f"writing {step.name} {step.what} = {_fmt(step, step.value)}"
                if step.write
                else f"reading {step.name} {step.what}"
            )
            return transfers, time.perf_counter() - t0, f"{verb} refused by the drive: SDO abort {exc}"
        except canopen.SdoCommunicationError as exc:
            return (
                transfers,
                time.perf_counter() - t0,
                (
                    f"no SDO answer for {step.name} {step.what} ({exc}); "
                    "is the drive powered, on this channel, with this node id?"
                ),
            )
        problem = _compare(step, got)
        if problem is not None:
            return transfers, time.perf_counter() - t0, problem
    return transfers, time.perf_counter() - t0, None


def _sdo(node: canopen.RemoteNode, index: int, sub: int):
    obj = node.sdo[index]
    return obj if isinstance(obj.od, ODVariable) else obj[sub]


def _read(node: canopen.RemoteNode, step: SetupStep) -> tuple[int | float | tuple, int]:
    if step.check is Check.RESOLUTION:
        values = (
            _sdo(node, ENCODER_RESOLUTION, 1).raw,
            _sdo(node, ENCODER_RESOLUTION, 2).raw,
            _sdo(node, GEAR_RATIO, 1).raw,
            _sdo(node, GEAR_RATIO, 2).raw,
        )
        return values, 4
    return _sdo(node, step.index, step.sub).raw, 1


def _compare(step: SetupStep, got) -> str | None:
    """None when `got` is what the step asks for, else the refusal's text for this object."""
    want = step.value
    if step.check is Check.RESOLUTION:
        inc, revs, gm, gs = got
        if min(revs, gs) <= 0:
            return f"0x608F/0x6091 encoder {inc}/{revs}, gear {gm}/{gs}: not a resolution"
        have = counts_per_rad(inc, revs, gm, gs)
        # Equal to within half an increment over a whole joint revolution (the file's decimals).
        if abs(have - want) * 2 * math.pi <= 0.5:
            return None
        return (
            f"0x608F/0x6091 encoder resolution reads {inc} increments per {revs} motor rev x gear {gm}:{gs} "
            f"= {have:.4f} counts/rad, robot file says {want} ({step.source})"
        )
    if step.check is Check.PROFILE:
        if got & 0xFFFF == want:
            return None
        return f"{step.name} {step.what} reads 0x{got:08X} (profile {got & 0xFFFF}), expected {step.source}"
    if step.check is Check.MODE_SUPPORTED:
        if got >> (want - 1) & 1:
            return None
        modes = [f"{m} {MODE_NAMES.get(m, '?')}" for m in range(1, 11) if got >> (m - 1) & 1]
        return (
            f"{step.name} {step.what} reads 0x{got:08X} ({', '.join(modes) or 'none'}): no "
            f"{MODE_NAMES[want]} ({want}); the stack runs the drives in CSP only"
        )
    if got == want:
        return None
    if step.source.startswith("["):
        return f"{step.name} {step.what} reads {_fmt(step, got)}, robot file says {_fmt(step, want)} ({step.source})"
    return f"{step.name} {step.what} reads {_fmt(step, got)}, expected {_fmt(step, want)}" + (
        f" ({step.source})" if step.source else ""
    )


def _fmt(step: SetupStep, value) -> str:
    if isinstance(value, float):
        return repr(value)
    pdo_comm = any(base <= step.index < base + N_PDO for base in (RPDO_COMM, TPDO_COMM))
    pdo_map = any(base <= step.index < base + N_PDO for base in (RPDO_MAP, TPDO_MAP))
    if pdo_comm and step.sub == PDO_COB_ID:
        return f"0x{value:08X}" + (" (disabled)" if value & COB_INVALID else "")
    if pdo_map and step.sub >= 1:
        return f"0x{value:08X}"
    if step.index in (MODES_OF_OPERATION, MODES_DISPLAY):
        return f"{value} ({MODE_NAMES.get(value, 'no mode')})"
    return str(value)
