"""The robot file, read once: merged, validated into frozen models, and turned into each package's config.

`load_robot_file(FILE)` reads the packaged amber3.toml with FILE merged over it (a table given replaces
the same keys one level deep; an array of tables such as [[drives]] replaces the packaged one whole)
and validates the result as one `amber_hil.schema.RobotFile`: every problem of the file comes out at
once, one line each, naming the file, table, field, value and what is allowed (docs/config.md).
`load_app_config` adds the run's command-line choices as typed updates (rate, steps, terminal
constraints, the bus of a sim run), builds the `RobotDescription` from plain values and the driver
layer's `CanConfig` (COB-IDs, bus budget). After loading nobody reads the TOML dict.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from amber_hil.robot.description import DEFAULT_ROBOT_FILE, JOINT_KINDS, ConfigError, RobotDescription, build_robot
from amber_hil.schema import RobotFile
from amber_hil.schema.controller import MovesConfig, SetpointConfig, SmoothingConfig
from amber_hil.schema.errors import Location, at, format_errors, toml_value
from amber_hil.schema.loop import LoopSettings

PACKAGED_NAME = DEFAULT_ROBOT_FILE.name


class AppConfigError(ValueError):
    """The robot file (or an override) is invalid: one line per problem, each naming file, table, field and value."""

    def __init__(self, lines: list[str]) -> None:
        self.lines = list(lines)
        text = self.lines[0] if len(self.lines) == 1 else f"{len(self.lines)} problems:\n" + "\n".join(self.lines)
        super().__init__(text)


@dataclass(frozen=True)
class BusOverride:
    """A sim run's bus: every [[can.channels]] interface replaced (the robot file says socketcan)."""

    interface: str


@dataclass(frozen=True)
class RobotFileDocument:
    """The merged TOML document and where each of its tables came from (for messages)."""

    doc: dict[str, Any]
    override: dict[str, Any]
    path: Path | None

    @property
    def name(self) -> str:
        return PACKAGED_NAME if self.path is None else f"{PACKAGED_NAME} + {self.path}"

    def source(self, loc: Location) -> str:
        """The file a location was written in: the user's, or both (a packaged value, a rule across tables)."""
        if self.path is None:
            return PACKAGED_NAME
        return str(self.path) if self._written(loc) else self.name

    def _written(self, loc: Location) -> bool:
        if not loc or loc[0] not in self.override:
            return False
        table = self.override[loc[0]]
        # an array of tables replaces the packaged one whole; a table merges one level deep
        return len(loc) == 1 or not isinstance(table, dict) or loc[1] in table


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise AppConfigError([f"{path}: no such robot file"]) from None
    except IsADirectoryError:
        raise AppConfigError([f"{path}: is a directory, not a robot file"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise AppConfigError([f"{path}: not valid TOML: {exc}"]) from None


def merge_robot_files(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Tables of `override` replace the same keys of `base` one level deep; anything else replaces whole."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def read_robot_document(path: Path | str | None = None) -> RobotFileDocument:
    """The packaged robot file with `path` (if given) merged over it, not yet validated."""
    packaged = _read_toml(DEFAULT_ROBOT_FILE)
    if path is None:
        return RobotFileDocument(packaged, {}, None)
    override = _read_toml(Path(path))
    return RobotFileDocument(merge_robot_files(packaged, override), override, Path(path))


@functools.cache
def robot_file_schema() -> dict[str, Any]:
    """The JSON Schema (Draft 2020-12) of a robot file."""
    return RobotFile.model_json_schema()


def robot_file_json_schema() -> dict[str, Any]:
    """The JSON Schema of a robot file as written (`amber-hil config schema`): a file is merged over amber3.toml,
    so no table and no key of a table is required in it; an entry of an array of tables (a [[drives]]
    entry) replaces the packaged list whole and keeps its required keys."""
    schema = copy.deepcopy(robot_file_schema())
    schema.pop("required", None)
    for node in schema["properties"].values():
        for option in node.get("anyOf", [node]):
            ref = option.get("$ref")
            if ref is not None:
                schema["$defs"][ref.rsplit("/", 1)[1]].pop("required", None)
    schema["description"] = (
        f"{schema.get('description', '')} Every table and key is optional: the file is merged "
        f"over the packaged {PACKAGED_NAME}."
    )
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}


def validate_robot_file(doc: dict[str, Any], source: Callable[[Location], str]) -> RobotFile:
    """`doc` as a RobotFile, or AppConfigError listing every problem (`source(loc)` names the file)."""
    try:
        return RobotFile.model_validate(doc)
    except ValidationError as exc:
        raise AppConfigError(format_errors(exc, doc, robot_file_schema(), source)) from None


def load_robot_file(path: Path | str | None = None) -> RobotFile:
    """The validated robot file: the packaged amber3.toml, with `path` merged over it."""
    document = read_robot_document(path)
    return validate_robot_file(document.doc, document.source)


def robot_description(file: RobotFile, source: str = PACKAGED_NAME) -> RobotDescription:
    """The RobotDescription of a validated robot file (the URDF is loaded here)."""
    try:
        return build_robot(
            name=file.robot.name,
            urdf=file.robot.urdf,
            joints=file.robot.joints,
            torque_nm=file.limits.torque_nm,
            velocity_rad_s=file.limits.velocity_rad_s,
            position_rad={k: file.limits.position_rad(k) for k in JOINT_KINDS},
            initial_pose_rad={k: file.initial_pose.angle_rad(k) for k in JOINT_KINDS},
        )
    except ConfigError as exc:
        raise AppConfigError([config_error_line(source, exc)]) from None


def config_error_line(source: str, exc: ConfigError) -> str:
    """A model-level problem (URDF, sole, joints) in the one format."""
    table, field = exc.loc[:-1], exc.loc[-1]
    return f"{source}: [{'.'.join(table)}] {field} = {toml_value(exc.value)}: {exc.problem}"


def load_robot(path: Path | str | None = None) -> RobotDescription:
    """The RobotDescription of the packaged robot (or of `path` merged over it)."""
    document = read_robot_document(path)
    return robot_description(validate_robot_file(document.doc, document.source), document.name)


def can_config(file: RobotFile, source: str = PACKAGED_NAME, check_budget: bool = True):
    """The driver layer's CAN layout of a validated robot file (COB-ID collisions, bus budget)."""
    from amber_hil.drivers.config import CanConfigError, build_can_config

    try:
        return build_can_config(
            file.can,
            file.imu,
            file.drives,
            file.robot.joints,
            check_budget=check_budget,
            velocity_limit_rad_s=file.limits.velocity_rad_s,
        )
    except CanConfigError as exc:
        raise AppConfigError([f"{source}: {exc}"]) from None


def apply_overrides(
    file: RobotFile,
    *,
    rate_hz: float | None = None,
    steps: int | None = None,
    terminal_constraints: bool | None = None,
    bus: BusOverride | None = None,
) -> RobotFile:
    """The file with the run's command-line choices applied as typed updates, validated again."""
    doc = file.model_dump()
    try:
        can = file.can
        if rate_hz is not None:
            can = at(("can",), lambda: can.updated(rate_hz=float(rate_hz)))
        if bus is not None:
            channels = tuple(
                at(("can", "channels", i), lambda c=c: c.updated(interface=bus.interface))
                for i, c in enumerate(can.channels)
            )
            can = at(("can",), lambda: can.updated(channels=channels))
        gait = file.gait if steps is None else at(("gait",), lambda: file.gait.updated(n_steps=steps))
        mpc = (
            file.mpc
            if terminal_constraints is None
            else at(("mpc",), lambda: file.mpc.updated(terminal_constraints=terminal_constraints))
        )
        return file.updated(can=can, gait=gait, mpc=mpc)
    except ValidationError as exc:
        raise AppConfigError(format_errors(exc, doc, robot_file_schema(), lambda loc: "command line")) from None


@dataclass(frozen=True)
class AppConfig:
    """One run's configuration: the validated file (command-line choices applied) and what is built from it."""

    source: str  # what was read, for messages: "amber3.toml" or "amber3.toml + FILE"
    file: RobotFile
    robot: RobotDescription
    can: Any  # drivers.config.CanConfig

    @property
    def rate_hz(self) -> float:
        return float(self.file.can.rate_hz)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def loop(self) -> LoopSettings:
        return self.file.loop

    @property
    def setpoints(self) -> SetpointConfig:
        return self.file.setpoints

    @property
    def smoothing(self) -> SmoothingConfig:
        return self.file.smoothing

    @property
    def moves(self) -> MovesConfig:
        return self.file.moves

    def with_tables(self, **tables: Any) -> AppConfig:
        """The same run with tables that build nothing else replaced (e.g. loop=...), validated again."""
        unknown = sorted(set(tables) - {"loop", "setpoints", "smoothing", "moves", "controller", "clf", "gait", "mpc"})
        if unknown:
            raise ValueError(f"with_tables cannot replace {unknown}: they shape the robot or the buses")
        return dataclasses.replace(self, file=self.file.updated(**tables))

    def controller_config(self) -> Any:
        """[controller]/[clf]/[gait]/[mpc] → controller.config.ControllerConfig (walking controllers only)."""
        from amber_hil.controller.config import ControllerConfig

        try:
            return ControllerConfig.build(
                self.robot,
                qp=self.file.controller,
                clf=self.file.clf,
                gait=self.file.gait,
                mpc=self.file.mpc,
                control_period_s=self.period_s,
            )
        except ConfigError as exc:
            raise AppConfigError([config_error_line(self.source, exc)]) from None


def load_app_config(
    path: Path | str | None = None,
    *,
    rate_hz: float | None = None,
    steps: int | None = None,
    terminal_constraints: bool | None = None,
    bus: BusOverride | None = None,
    check_budget: bool = True,
) -> AppConfig:
    document = read_robot_document(path)
    file = validate_robot_file(document.doc, document.source)
    file = apply_overrides(file, rate_hz=rate_hz, steps=steps, terminal_constraints=terminal_constraints, bus=bus)
    robot = robot_description(file, document.name)
    can = can_config(file, document.name, check_budget=check_budget)
    return AppConfig(document.name, file, robot, can)
