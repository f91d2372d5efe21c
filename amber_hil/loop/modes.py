"""The loop's operating modes and their transitions, as data (docs/design.md §6).

INIT → ENABLING (NMT start, CiA 402 shutdown / switch on / enable with the current position as the
target) → STANDING (stand up to the squat, hold it) → WALKING → STANDING (gait finished, double
support; or an operator stop's crouch, held) → STOPPING → DISABLED, and FAULT from anywhere
(drive fault/EMCY, stale feedback, QP fault, limit breach, fall, e-stop). `limp` runs never
enable the drives: INIT → STANDING directly, with that as the logged reason. FAULT is terminal: the loop quick-stops
every drive and ends the run.

Every transition is kept (time, from, to, reason) and logged; they are rare, so logging them from
the tick costs nothing per sample.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

log = logging.getLogger("amber_hil.loop.modes")


class Mode(enum.Enum):
    INIT = "INIT"
    ENABLING = "ENABLING"
    STANDING = "STANDING"
    WALKING = "WALKING"
    STOPPING = "STOPPING"
    DISABLED = "DISABLED"
    FAULT = "FAULT"


# The normal transitions. FAULT is reachable from every mode but itself (see ModeMachine.fault).
TRANSITIONS: dict[Mode, frozenset[Mode]] = {
    Mode.INIT: frozenset({Mode.ENABLING, Mode.STANDING, Mode.STOPPING}),
    Mode.ENABLING: frozenset({Mode.STANDING, Mode.STOPPING}),
    Mode.STANDING: frozenset({Mode.WALKING, Mode.STOPPING}),
    Mode.WALKING: frozenset({Mode.STANDING, Mode.STOPPING}),
    Mode.STOPPING: frozenset({Mode.DISABLED}),
    Mode.DISABLED: frozenset(),
    Mode.FAULT: frozenset(),
}

# Modes in which the drives are commanded from the controller's setpoints.
COMMANDING = frozenset({Mode.STANDING, Mode.WALKING})
TERMINAL = frozenset({Mode.DISABLED, Mode.FAULT})


class TransitionError(RuntimeError):
    """A transition the table does not allow: a bug in the loop, never a user error."""


@dataclass(frozen=True)
class Transition:
    t: float
    source: Mode
    target: Mode
    reason: str


class ModeMachine:
    def __init__(self) -> None:
        self.mode = Mode.INIT
        self.history: list[Transition] = []

    def can(self, target: Mode) -> bool:
        if target is Mode.FAULT:
            return self.mode is not Mode.FAULT
        return target in TRANSITIONS[self.mode]

    def to(self, target: Mode, reason: str, t: float) -> None:
        if not self.can(target):
            raise TransitionError(f"mode {self.mode.value} cannot go to {target.value} ({reason})")
        self.history.append(Transition(t, self.mode, target, reason))
        log.info("t=%.3f s mode %s -> %s: %s", t, self.mode.value, target.value, reason)
        self.mode = target

    def fault(self, reason: str, t: float) -> bool:
        """Enter FAULT; False (and nothing changes) if already there: the first reason is the one kept."""
        if self.mode is Mode.FAULT:
            return False
        self.to(Mode.FAULT, reason, t)
        return True

    @property
    def terminal(self) -> bool:
        return self.mode in TERMINAL

    @property
    def commanding(self) -> bool:
        return self.mode in COMMANDING
