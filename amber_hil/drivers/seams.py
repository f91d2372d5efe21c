"""The bus layer's seams, as Protocols: what a caller of the drivers programs against, and what the
drives' lifecycle (`drivers.drive_lifecycle`) needs from its caller (docs/design.md §1, §6).

- `CycleBus`: one bus cycle, frames in (SYNC, feedback by a deadline) and frames out (RPDOs);
- `DriveBus`: a `CycleBus` that also runs the drives' lifecycle (SDO set-up, NMT, CiA 402 goals);
  `ActuatorBus` is one, the in-memory bus of `bench loop` another;
- `CyclePacer`: the caller's period (the loop's clock), so the safe stop cycles at the loop's rate;
- `LifecycleRecord`: where the lifecycle writes what it found (the loop's run summary).
They are structural: nothing here imports the loop, and the loop passes its own objects.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from amber_hil.drivers.config import CanConfig
from amber_hil.drivers.drive_objects import DriveParameters
from amber_hil.drivers.feedback import JointFeedback


class CycleBus(Protocol):
    """One cycle of the bus (docs/drives.md): SYNC out, feedback in by a deadline, setpoints out."""

    feedback: JointFeedback  # the last cycle's feedback (preallocated, overwritten each cycle)
    intrusion: str | None  # the first NMT / SYNC this master did not send, in words
    emcy_log: list[dict[str, object]]  # the first EMCYs received: time, channel, node, code, register

    def send_sync(self) -> None: ...

    def collect(self, deadline: float) -> JointFeedback:
        """`await_feedback` then `close_cycle`."""
        ...

    def await_feedback(self, deadline: float) -> None: ...

    def close_cycle(self) -> JointFeedback: ...

    def send_setpoints(self, position: np.ndarray, velocity: np.ndarray, torque_offset: np.ndarray) -> None: ...


class SetupReport(Protocol):
    """What the SDO set-up reports (`drivers.drive_setup.DriveSetupReport`)."""

    def as_dict(self) -> dict[str, object]: ...

    def line(self) -> str: ...


class DriveBus(CycleBus, Protocol):
    """A `CycleBus` whose drives the lifecycle configures, starts and stops (CiA 301 / CiA 402)."""

    cfg: CanConfig  # the drives' node ids (NMT stop per node)

    @property
    def all_enabled(self) -> bool: ...

    def configure_drives(self, parameters: tuple[DriveParameters, ...]) -> SetupReport:
        """The SDO set-up; raises `drive_setup.DriveSetupError` when a drive refuses it."""
        ...

    def nmt(self, command: int, node_id: int = 0) -> None: ...

    def enable(self) -> None:
        """NMT start, then shutdown → switch on → enable with the actual position as the target."""
        ...

    def disable(self) -> None: ...

    def quick_stop(self) -> None: ...


class CyclePacer(Protocol):
    """The caller's period (`loop.clock.LoopClock`): deadlines in realtime, none in lockstep."""

    period_s: float
    realtime: bool

    @property
    def time_s(self) -> float:
        """The caller's time (index · period), stamped on faults."""
        ...

    def feedback_deadline(self) -> float: ...

    def wait_next(self) -> bool:
        """Wait for the next period; True if this one overran."""
        ...


class LifecycleRecord(Protocol):
    """Where the lifecycle writes its findings (`loop.summary.RunSummary`)."""

    def note(self, key: str, value: object) -> None:
        """A named result: drive_setup, quick_stop_confirmed, quick_stop_drives, nmt_stop_sent, ..."""
        ...

    def add_fault(self, time: float, source: str, reason: str) -> None: ...
