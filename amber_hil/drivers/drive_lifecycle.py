"""The drives' lifecycle, run by the loop through the seams of `drivers.seams`: SDO set-up, NMT start
and enable, the checks of every tick, and the safe stop (docs/drives.md, CiA 402 / CiA 301).

- `configure`: before NMT start, the SDO set-up of every CiA 402 drive (`drivers.drive_setup`); a drive
  that does not hold what the robot file says refuses the start, and nothing is ever enabled.
- `start`: NMT start (before the first SYNC, so the first SYNC is already answered), then the CiA 402
  sequence shutdown → switch on → enable with the actual position as the target, or for a behaviour
  that never enables (limp) the drives are left disabled.
- `check`: EMCYs since the last look, feedback older than the stale budget, a drive in FAULT while
  enabling or one that left operation enabled (what the caller `Expect`s of the drives this tick);
  each a `DriveFault` the loop turns into FAULT.
- `safe_stop`: quick stop every drive, then keep cycling (SYNC, feedback, quick-stop controlword)
  until each has reported, in a fresh frame, quick stop active or a state without torque, or the
  bound passed; a drive still unconfirmed gets NMT stop (CiA 301: a node that leaves operational
  drops its PDOs and reacts as to a lost master, i.e. quick stop). Never raises.
"""

from __future__ import annotations

import enum
import gc
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from amber_hil.drivers.cia402 import NmtCommand, State
from amber_hil.drivers.drive_objects import DriveParameters
from amber_hil.drivers.feedback import JointFeedback
from amber_hil.drivers.seams import CyclePacer, DriveBus, LifecycleRecord

# After the safe stop is requested: how long to keep asking every drive to report quick stop /
# disabled before NMT stop: SAFE_STOP_S of loop time and at least SAFE_STOP_CYCLES cycles, at most
# SAFE_STOP_WALL_S of wall time (a lockstep plant that no longer answers costs a timeout per cycle).
SAFE_STOP_CYCLES = 200
SAFE_STOP_S = 0.5
SAFE_STOP_WALL_S = 3.0
_STOPPED = (
    int(State.QUICK_STOP_ACTIVE),
    int(State.SWITCH_ON_DISABLED),
    int(State.FAULT),
    int(State.FAULT_REACTION_ACTIVE),
    int(State.READY_TO_SWITCH_ON),
    int(State.SWITCHED_ON),
)
_ENABLED = int(State.OPERATION_ENABLED)


@dataclass(frozen=True)
class LifecycleLimits:
    """The lifecycle's bounds as plain numbers (the robot file's [loop] table, docs/drives.md)."""

    stale_budget_cycles: int  # a drive or the IMU without fresh feedback this many cycles in a row: fault
    enable_timeout_s: float  # every drive in operation enabled within this after NMT start
    lockstep_timeout_s: float  # lockstep: the wait for the plant's replies (the safe stop waits at most 0.1 s)


class Expect(enum.Enum):
    """What the caller expects of the drives' CiA 402 states this tick (`DriveLifecycle.check`)."""

    NOTHING = "nothing"  # before start, limp, stopping, fault: only EMCY and stale feedback count
    ENABLING = "enabling"  # the enable sequence runs: a drive in FAULT, or the timeout, is a fault
    ENABLED = "enabled"  # commanding: a drive that left operation enabled is a fault


@dataclass(frozen=True)
class DriveFault:
    source: str  # "drive left_knee", "feedback", "drives"
    reason: str


# (source, reason, t): a fault found during the safe stop (an EMCY), reported to the loop.
FaultSink = Callable[[str, str, float], None]


class DriveLifecycle:
    def __init__(
        self,
        bus: DriveBus,
        names: tuple[str, ...],
        limits: LifecycleLimits,
        clock: CyclePacer,
        record: LifecycleRecord,
        parameters: tuple[DriveParameters, ...] = (),
    ) -> None:
        self.bus = bus
        self.names = names
        self.limits = limits
        self.clock = clock
        self.record = record
        self.parameters = parameters
        self.nmt_started = False
        self.setup_line = ""  # the SDO set-up in one line, once `configure` succeeded
        n = len(names)
        self._emcy_seen = np.zeros(n, dtype=np.int64)
        self._imu_emcy_seen = 0
        self._changed = np.zeros(n, dtype=bool)
        self._zeros = np.zeros(n)
        self._imu_stale = 0
        self.seen_feedback = False  # every drive has answered once (the estimate is measured, not the reset)

    # ------------------------------------------------------------------------------ start
    def configure(self) -> str | None:
        """The SDO set-up; None when every drive holds its parameters, else why the start is refused."""
        from amber_hil.drivers.drive_setup import DriveSetupError

        try:
            report = self.bus.configure_drives(self.parameters)
        except DriveSetupError as exc:
            self.record.note("drive_setup", {"refused": str(exc)})
            return f"start refused: {exc}"
        self.record.note("drive_setup", report.as_dict())
        self.setup_line = report.line()
        # The set-up's objects (object dictionaries, canopen's network) are garbage now: collect them
        # before the clock starts, not in a pause of the hard-period loop.
        gc.collect()
        return None

    def start(self, enable: bool) -> None:
        self.nmt_started = True
        if enable:
            self.bus.enable()
        else:
            # The nodes must be operational to report (TPDOs), but the drives are never enabled.
            self.bus.nmt(NmtCommand.START)
            self.bus.disable()

    # ------------------------------------------------------------------------------ every tick
    def check(self, fb: JointFeedback, expect: Expect, t: float, since: float) -> DriveFault | None:
        """The drives' part of the tick's checks after `new_emcy`: the first fault found, or None.
        `since`: when the caller began expecting `expect` (the enable timeout counts from it)."""
        budget = self.limits.stale_budget_cycles
        stale = fb.stale_cycles
        if int(stale.max()) >= budget:
            i = int(np.argmax(stale))
            rejected = int(fb.rejected[i])
            return DriveFault(
                "feedback",
                f"no feedback from drive {self.names[i]} for {int(stale[i])} cycles (budget {budget})"
                + (f"; {rejected} implausible frame(s) from its node rejected since start" if rejected else ""),
            )
        self._imu_stale = 0 if fb.imu_fresh else self._imu_stale + 1
        if self._imu_stale >= budget:
            return DriveFault("feedback", f"no IMU frame for {self._imu_stale} cycles (budget {budget})")
        if fb.fresh.all():
            self.seen_feedback = True
        states = fb.state
        if expect is Expect.ENABLING:
            if (states == int(State.FAULT)).any():
                i = int(np.argmax(states == int(State.FAULT)))
                name = self.names[i]
                return DriveFault(
                    f"drive {name}",
                    f"drive {name} in FAULT while enabling (statusword 0x{int(fb.statusword[i]):04X})",
                )
            timeout = self.limits.enable_timeout_s
            if not self.bus.all_enabled and t - since > timeout:
                late = [f"{n} {State(int(v)).name}" for n, v in zip(self.names, states) if v != _ENABLED]
                return DriveFault("drives", f"not enabled within {timeout} s: {', '.join(late)}")
        elif expect is Expect.ENABLED:
            off = states != _ENABLED
            if off.any():
                i = int(np.argmax(off))
                name = self.names[i]
                return DriveFault(
                    f"drive {name}",
                    f"drive {name} left operation enabled: now "
                    f"{State(int(states[i])).name} (statusword 0x{int(fb.statusword[i]):04X})",
                )
        return None

    @property
    def all_enabled(self) -> bool:
        return self.bus.all_enabled

    def new_emcy(self, fb: JointFeedback) -> tuple[DriveFault, ...]:
        """Every drive (and the IMU) with a new EMCY since the last look (the common case, none,
        allocates nothing)."""
        changed = self._changed
        np.not_equal(fb.emcy_count, self._emcy_seen, out=changed)
        imu: tuple[DriveFault, ...] = ()
        if fb.imu_emcy_count != self._imu_emcy_seen:
            self._imu_emcy_seen = fb.imu_emcy_count
            imu = (DriveFault("imu", f"EMCY 0x{fb.imu_emcy_code:04X} from the IMU node"),)
        if not changed.any():
            return imu
        out = imu + tuple(
            DriveFault(f"drive {self.names[i]}", f"EMCY 0x{int(fb.emcy_code[i]):04X} from the node of {self.names[i]}")
            for i in np.flatnonzero(changed)
        )
        self._emcy_seen[:] = fb.emcy_count
        return out

    # ------------------------------------------------------------------------------ safe stop
    def safe_stop(self, on_fault: FaultSink) -> bool:
        """Quick stop until confirmed (see the module's docstring); True if every drive confirmed.
        The record names what was confirmed, per drive."""
        bus, s, names = self.bus, self.record, self.names
        if not self.nmt_started:
            # NMT start was never sent: every node is pre-operational, no PDO, no torque (CiA 301).
            s.note("quick_stop_confirmed", True)
            s.note("quick_stop_drives", {j: "confirmed never started (pre-operational)" for j in names})
            return True
        # Lockstep: the plant answers as soon as it has stepped; do not wait the long start-up timeout.
        wait_s = min(self.limits.lockstep_timeout_s, 0.1)
        clock = self.clock
        cycles = max(SAFE_STOP_CYCLES, int(round(SAFE_STOP_S / clock.period_s)))
        n = len(names)
        confirmed = np.zeros(n, dtype=bool)
        every = False
        try:
            bus.quick_stop()
            fb = bus.feedback
            wall0 = time.monotonic()
            for _ in range(cycles):
                bus.send_sync()
                deadline = clock.feedback_deadline() if clock.realtime else time.monotonic() + wait_s
                fb = bus.collect(deadline)
                bus.send_setpoints(fb.position, self._zeros, self._zeros)
                for f in self.new_emcy(fb):
                    on_fault(f.source, f.reason, clock.time_s)
                # A drive's confirmation is what it last said in a fresh frame (a stale state proves nothing).
                fresh = fb.fresh
                confirmed[fresh] = np.isin(fb.state[fresh], _STOPPED)
                if confirmed.all() or time.monotonic() - wall0 > SAFE_STOP_WALL_S:
                    break
                clock.wait_next()
            unconfirmed = np.flatnonzero(~confirmed)
            every = not len(unconfirmed)
            s.note("quick_stop_confirmed", every)
            s.note("quick_stop_unconfirmed_drives", [names[i] for i in unconfirmed])
            s.note(
                "quick_stop_drives",
                {
                    names[i]: ("confirmed " if confirmed[i] else "NOT confirmed, last seen ")
                    + State(int(fb.state[i])).name
                    for i in range(n)
                },
            )
            if len(unconfirmed):
                s.add_fault(
                    clock.time_s,
                    "drives",
                    "quick stop not confirmed by "
                    + ", ".join(f"{names[i]} (last seen {State(int(fb.state[i])).name})" for i in unconfirmed)
                    + "; NMT stop sent to their nodes",
                )
                self._nmt_stop(unconfirmed)
        except BaseException as exc:  # noqa: BLE001 (the bus itself failed: report, do not mask the first error)
            every = False
            s.note("quick_stop_confirmed", False)
            s.add_fault(clock.time_s, "bus", f"quick stop could not be sent: {exc!r}")
        return every

    def _nmt_stop(self, indices: np.ndarray) -> None:
        """NMT stop to the nodes of the drives at `indices` (the bus sends it on every channel with
        CANopen nodes, so a node with the same id on another channel stops too: it is already stopped)."""
        drives = self.bus.cfg.drives
        nodes = sorted({int(drives[i].node_id) for i in indices})
        for node in nodes:
            self.bus.nmt(NmtCommand.STOP, node)
        self.record.note("nmt_stop_sent", {self.names[i]: int(drives[i].node_id) for i in indices})

    def states_at_end(self) -> dict[str, str]:
        return {j: State(int(v)).name for j, v in zip(self.names, self.bus.feedback.state)}
