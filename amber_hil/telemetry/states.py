"""Discrete states drawn by name: the loop mode and each drive's CiA 402 state as lanes over time.

The loop records codes (a small int per tick); the telemetry thread turns the rows where a code
changes into `rr.StateChange` entries carrying the state's name, which Rerun's state timeline view
draws as coloured lanes. A static `rr.StateConfiguration` per lane gives every name its colour
(green: working, amber: stopping, red: fault, grey: not yet enabled), so a fault stands out.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import rerun as rr

# CiA 402 power-state machine states (statusword decoding, CiA 402 part 2 §6.5) in the order the
# drivers number them (amber_hil.drivers.cia402.State); the loop passes its own mapping if its codes differ.
CIA402_STATE_NAMES: Mapping[int, str] = {
    -1: "unknown",
    0: "not_ready_to_switch_on",
    1: "switch_on_disabled",
    2: "ready_to_switch_on",
    3: "switched_on",
    4: "operation_enabled",
    5: "quick_stop_active",
    6: "fault_reaction_active",
    7: "fault",
}

GREEN, AMBER, RED, GREY, BLUE, DARK = 0x43A047FF, 0xFFA000FF, 0xE53935FF, 0x9E9E9EFF, 0x1E88E5FF, 0x616161FF
_DRIVE_COLOURS = {
    "unknown": DARK,
    "not_ready_to_switch_on": GREY,
    "switch_on_disabled": GREY,
    "ready_to_switch_on": BLUE,
    "switched_on": BLUE,
    "operation_enabled": GREEN,
    "quick_stop_active": AMBER,
    "fault_reaction_active": RED,
    "fault": RED,
}
_MODE_COLOURS = {
    "INIT": GREY,
    "ENABLING": BLUE,
    "STANDING": 0x00897BFF,
    "WALKING": GREEN,
    "STOPPING": AMBER,
    "DISABLED": DARK,
    "FAULT": RED,
}


def state_configuration(names: Mapping[int, str], colours: Mapping[str, int]) -> rr.StateConfiguration:
    values = list(dict.fromkeys(names.values()))
    colors = np.array([colours.get(v, DARK) for v in values], dtype=np.uint32)  # 0xRRGGBBAA each
    return rr.StateConfiguration(values=values, labels=values, colors=colors)


def drive_configuration(names: Mapping[int, str]) -> rr.StateConfiguration:
    return state_configuration(names, _DRIVE_COLOURS)


def mode_configuration(names: Mapping[int, str]) -> rr.StateConfiguration:
    return state_configuration(names, _MODE_COLOURS)


def changes(codes: np.ndarray, previous: int | None) -> np.ndarray:
    """Rows of a 1-D code column where the code differs from the row before (row 0 compared with
    `previous`, the last code of the block before; None: the first block, row 0 is a change)."""
    before = np.empty_like(codes)
    before[1:] = codes[:-1]
    before[0] = codes[0] if previous is None else previous
    rows = np.flatnonzero(codes != before)
    if previous is None:
        rows = np.concatenate(([0], rows))
    return rows


def name_of(names: Mapping[int, str], code: int) -> str:
    return names.get(code, str(code))
