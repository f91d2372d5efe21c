"""Operator commands: the wire format, the allowed gait parameters, and validation.

A command is one JSON object, UTF-8: `{"cmd": "start"}`, `{"cmd": "stop"}`, `{"cmd": "estop"}`,
`{"cmd": "set", "params": {"step_length": 0.08, "t_ss": 1.2}}`. Validation is all-or-nothing: one bad
field rejects the whole command and nothing reaches the loop. The reply is a JSON object too:
`{"ok": true, "id": 3, "cmd": "set", "params": {...}}` or `{"ok": false, "error": "..."}`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from amber_hil.schema.controller import GAIT_SET_FIELDS, GaitParams

COMMANDS = ("start", "stop", "estop", "set")
COMMAND_FIELDS = ("cmd", "params")
MAX_PAYLOAD_BYTES = 4096


@dataclass(frozen=True)
class ParameterRange:
    low: float
    high: float
    unit: str
    integer: bool = False
    doc: str = ""

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a number"
        return f"{kind} from {self.low:g} to {self.high:g}{' ' + self.unit if self.unit else ''}"


def _gait_range(name: str) -> ParameterRange:
    """The robot file's [gait] range of one field: ops and the file accept the same values."""
    info = GaitParams.model_fields[name]
    bounds = {k: getattr(m, k) for m in info.metadata for k in ("ge", "le") if getattr(m, k, None) is not None}
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    return ParameterRange(
        bounds["ge"],
        bounds["le"],
        str(extra.get("unit", "")),
        integer=info.annotation is int,
        doc=(info.description or "").rstrip("."),
    )


# Gait parameters the operator may change; the loop applies them while the robot stands before a walk
# (a set received while walking is held, never applied mid-walk; see docs/ops.md).
GAIT_PARAMETERS: Mapping[str, ParameterRange] = {name: _gait_range(name) for name in GAIT_SET_FIELDS}


class CommandError(ValueError):
    """The command is malformed or out of range; the message names the problem and what is allowed."""


@dataclass(frozen=True)
class Command:
    name: str  # one of COMMANDS
    params: Mapping[str, float | int]  # only for "set": validated gait parameters
    id: int = 0  # the server's sequence number, echoed in the reply
    received_monotonic: float = 0.0  # time.monotonic() when the server accepted it


def _check_value(name: str, value: Any, rng: ParameterRange) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CommandError(f"parameter {name} = {value!r} is not a number; allowed: {rng.describe()}")
    if not math.isfinite(value):
        raise CommandError(f"parameter {name} = {value!r} is not finite; allowed: {rng.describe()}")
    if rng.integer:
        if float(value) != int(value):
            raise CommandError(f"parameter {name} = {value!r} is not an integer; allowed: {rng.describe()}")
        value = int(value)
    else:
        value = float(value)
    if not rng.low <= value <= rng.high:
        raise CommandError(f"parameter {name} = {value!r} is out of range; allowed: {rng.describe()}")
    return value


def parse_command(payload: bytes, ranges: Mapping[str, ParameterRange] = GAIT_PARAMETERS) -> tuple[str, dict]:
    """Decode and validate one command payload → (name, params). Raises CommandError naming the problem."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise CommandError(f"malformed command: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        message = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CommandError(f'malformed command: not UTF-8 JSON ({exc}); expected e.g. {{"cmd": "start"}}') from None
    if not isinstance(message, dict):
        raise CommandError(
            f'malformed command: expected a JSON object like {{"cmd": "start"}}, got {type(message).__name__}'
        )
    extra = sorted(set(message) - set(COMMAND_FIELDS))
    if extra:
        raise CommandError(
            f"unknown field(s) {', '.join(map(repr, extra))} in command; allowed fields: {', '.join(COMMAND_FIELDS)}"
        )
    name = message.get("cmd")
    if not isinstance(name, str):
        raise CommandError(f"missing or non-string 'cmd'; the commands are {', '.join(COMMANDS)}")
    if name not in COMMANDS:
        raise CommandError(f"unknown command {name!r}; the commands are {', '.join(COMMANDS)}")
    params = message.get("params")
    if name != "set":
        if params not in (None, {}):
            raise CommandError(f"command {name!r} takes no parameters, got {params!r}")
        return name, {}
    if not isinstance(params, dict) or not params:
        raise CommandError(f"command 'set' needs a non-empty 'params' object; the parameters are {', '.join(ranges)}")
    return name, check_parameters(params, ranges)


def check_parameters(params: Mapping[str, Any], ranges: Mapping[str, ParameterRange] = GAIT_PARAMETERS) -> dict:
    """Validate `set` parameters → {name: float | int}; raises CommandError for the first bad one.

    The server runs this on every `set`; `amber-hil ctl` runs it before connecting, so an operator
    gets the same verdict and text with or without a robot at the other end.
    """
    checked = {}
    for key, value in params.items():
        rng = ranges.get(key)
        if rng is None:
            allowed = "; ".join(f"{k} ({r.describe()})" for k, r in ranges.items())
            raise CommandError(f"unknown parameter {key!r}; the parameters are: {allowed}")
        checked[key] = _check_value(key, value, rng)
    return checked


def encode_command(name: str, params: Mapping[str, Any] | None = None) -> bytes:
    message: dict[str, Any] = {"cmd": name}
    if params:
        message["params"] = dict(params)
    return json.dumps(message).encode("utf-8")
