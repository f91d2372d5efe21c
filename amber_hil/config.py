"""One robot file, read once, turned into every package's typed configuration.

`load_app_config` reads the robot TOML (the packaged amber3.toml with `--config FILE` merged over it,
`amber_hil.robot.read_robot_file`), applies the run's command-line overrides (rate, steps, terminal
constraints, the bus chosen for a sim run), and builds each package's frozen config from its own
table: [robot]/[limits]/[initial_pose] → RobotDescription, [can]/[imu]/[[drives]] → CanConfig
(with the bus budget check), [loop] → LoopSettings, [setpoints], [smoothing], and
[controller]/[clf]/[gait]/[mpc] → ControllerConfig. Each package validates its own fields; a failure
becomes one `AppConfigError` naming the file and the field, before anything is opened or sent.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from amber_hil.loop.settings import LoopSettings
from amber_hil.robot.description import RobotDescription, load_robot, read_robot_file


class AppConfigError(ValueError):
    """The robot file (or an override) is invalid; the message names the file, the field and what is allowed."""


@dataclass(frozen=True)
class BusOverride:
    """A sim run's bus: every [[can.channels]] interface replaced (the robot file says socketcan)."""

    interface: str


@dataclass(frozen=True)
class AppConfig:
    source: str  # what was read, for messages: "amber3.toml" or "amber3.toml + FILE"
    raw: Mapping[str, Any]
    robot: RobotDescription
    can: Any  # drivers.config.CanConfig
    loop: LoopSettings
    setpoints: Any  # controller.setpoints.SetpointConfig
    smoothing: Any  # controller.smoothing.SmoothingConfig
    rate_hz: float

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def controller_config(self) -> Any:
        """[controller]/[clf]/[gait]/[mpc] → controller.config.ControllerConfig (walking controllers only)."""
        from amber_hil.controller.config import ControllerConfig

        return _build(self.source, ControllerConfig.from_toml, self.raw, self.robot)


def _build(source: str, build, *args):
    try:
        return build(*args)
    except ValueError as exc:  # every package's config error is a ValueError naming its field
        raise AppConfigError(f"{source}: {exc}") from None


def _table(raw: dict[str, Any], key: str, source: str) -> dict[str, Any]:
    value = raw.setdefault(key, {})
    if not isinstance(value, dict):
        raise AppConfigError(f"{source}: [{key}] must be a table, got {type(value).__name__}")
    return value


def apply_overrides(
    raw: Mapping[str, Any],
    source: str,
    *,
    rate_hz: float | None = None,
    steps: int | None = None,
    terminal_constraints: bool | None = None,
    bus: BusOverride | None = None,
) -> dict[str, Any]:
    """A deep copy of `raw` with the run's command-line choices written into the tables that own them."""
    raw = copy.deepcopy(dict(raw))
    can = _table(raw, "can", source)
    if rate_hz is not None:
        can["rate_hz"] = float(rate_hz)
    rate = can.get("rate_hz")
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not rate > 0:
        raise AppConfigError(f"{source}: [can] rate_hz must be a number > 0 Hz, got {rate!r}")
    period = 1.0 / float(rate)
    # The loop rate is the controller's and the setpoint stream's period: one number, one place.
    _table(raw, "controller", source)["control_period_s"] = period
    _table(raw, "setpoints", source)["period"] = period
    if steps is not None:
        _table(raw, "gait", source)["n_steps"] = int(steps)
    if terminal_constraints is not None:
        _table(raw, "mpc", source)["terminal_constraints"] = bool(terminal_constraints)
    if bus is not None:
        channels = can.get("channels")
        if isinstance(channels, list):
            for channel in channels:
                if isinstance(channel, dict):
                    channel["interface"] = bus.interface
    return raw


def load_app_config(
    path: Path | str | None = None,
    *,
    rate_hz: float | None = None,
    steps: int | None = None,
    terminal_constraints: bool | None = None,
    bus: BusOverride | None = None,
    check_budget: bool = True,
) -> AppConfig:
    from amber_hil.controller.setpoints import SetpointConfig
    from amber_hil.controller.smoothing import SmoothingConfig
    from amber_hil.drivers.config import parse_can_config

    source = "amber3.toml" if path is None else f"amber3.toml + {path}"
    raw = _build(source, read_robot_file, path)
    raw = apply_overrides(raw, source, rate_hz=rate_hz, steps=steps, terminal_constraints=terminal_constraints, bus=bus)
    robot = _build(source, lambda: load_robot(raw=raw))
    can = _build(source, lambda: parse_can_config(raw, robot.joint_names, check_budget=check_budget))
    loop = _build(source, LoopSettings.from_toml, raw.get("loop"))
    setpoints = _build(source, SetpointConfig.from_toml, raw.get("setpoints"))
    smoothing = _build(source, SmoothingConfig.from_toml, raw.get("smoothing"))
    return AppConfig(source, raw, robot, can, loop, setpoints, smoothing, float(raw["can"]["rate_hz"]))
