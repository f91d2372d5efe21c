"""The options of one run (`amber-hil sim` / `amber-hil run`), parsed and validated once.

The CLI turns argv into a `RunOptions`; the session and the loop read only this typed value. Every
check names the flag and what would be accepted (bad input changes nothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

CONTROLLERS = ("unified", "sequential", "hold", "limp")
WALKING_CONTROLLERS = ("unified", "sequential")
MODES = ("lockstep", "realtime")
STARTS = ("ground", "support")
# How long a `hold` / `limp` run lasts when --duration is not given (they have no steps to finish).
DEFAULT_STATIC_DURATION_S = 5.0


class OptionError(ValueError):
    """A command-line value is wrong; the message names the flag and what is allowed."""


@dataclass(frozen=True)
class Push:
    time_s: float
    impulse_ns: float  # horizontal impulse on the torso, N*s (+x forward)


@dataclass(frozen=True)
class GroundStep:
    x_m: float  # where the ground changes height, world x
    height_m: float


@dataclass(frozen=True)
class JointFriction:
    viscous_nms_per_rad: float
    coulomb_nm: float


@dataclass(frozen=True)
class Disturbances:
    push: Push | None = None
    mass_scale: float = 1.0
    frame_loss: float = 0.0
    sensor_noise: float = 0.0
    ground_step: GroundStep | None = None
    friction: float | None = None  # sole-floor friction coefficient; None: the plant file's
    joint_friction: JointFriction | None = None  # every joint's; None: the plant file's
    delay_cycles: int = 0  # feedback latency: TPDOs answering SYNC k carry the state of SYNC k - this
    inertia_scale: float = 1.0  # every link's inertia about its COM (masses kept)
    imu_bias_rad: float = 0.0  # constant error of the IMU's pitch

    def as_dict(self) -> dict:
        return {
            "push": None if self.push is None else {"time_s": self.push.time_s, "impulse_ns": self.push.impulse_ns},
            "mass_scale": self.mass_scale,
            "frame_loss": self.frame_loss,
            "sensor_noise": self.sensor_noise,
            "ground_step": None
            if self.ground_step is None
            else {"x_m": self.ground_step.x_m, "height_m": self.ground_step.height_m},
            "friction": self.friction,
            "joint_friction": None
            if self.joint_friction is None
            else {
                "viscous_nms_per_rad": self.joint_friction.viscous_nms_per_rad,
                "coulomb_nm": self.joint_friction.coulomb_nm,
            },
            "delay_cycles": self.delay_cycles,
            "inertia_scale": self.inertia_scale,
            "imu_bias_rad": self.imu_bias_rad,
        }

    @property
    def any(self) -> bool:
        return self != Disturbances()


@dataclass(frozen=True)
class RunOptions:
    bus: str = "auto"
    steps: int = 10
    duration_s: float | None = None
    controller: str = "unified"
    terminal_constraints: bool | None = None  # None: the robot file's [mpc] choice
    mode: str = "lockstep"
    rate_hz: float | None = None  # None: the robot file's [can] rate_hz
    config: Path | None = None
    seed: int = 0
    disturbances: Disturbances = Disturbances()
    rrd: Path | None = None
    spawn: bool = False
    connect: str | None = None
    candump: Path | None = None
    candump_max_mb: float | None = None  # rotate the CAN log at this size (None: one file)
    summary: Path | None = None
    keep_runs: int = 20  # runs/ keeps this many runs (the default recording folder only)
    progress: bool = False  # stderr is a terminal: a live progress display (else a line every ~10 s)
    ops_endpoint: str | None = None  # Zenoh listen endpoint for ops; None: ops off
    plant: bool = True  # sim: a plant is started; run: real drives, no plant
    plant_file: str | None = None  # --plant NAME|FILE: the robot as built (None: the default profile)
    start: str | None = None  # --start ground|support (None: the plant file's)
    record: bool = True  # a Rerun recording under runs/ when --rrd is not given (campaigns run without)

    @property
    def walking(self) -> bool:
        return self.controller in WALKING_CONTROLLERS

    @property
    def steps_requested(self) -> int:
        return self.steps if self.walking else 0

    @property
    def static_duration_s(self) -> float:
        return self.duration_s if self.duration_s is not None else DEFAULT_STATIC_DURATION_S


def _float(flag: str, text: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise OptionError(f"{flag}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise OptionError(f"{flag}: {text!r} must be finite")
    return value


def _pair(flag: str, text: str, names: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise OptionError(f"{flag} takes {names} (two numbers separated by a comma), got {text!r}")
    return _float(flag, parts[0]), _float(flag, parts[1])


def parse_push(text: str) -> Push:
    t, impulse = _pair("--push", text, "T,IMPULSE")
    if t < 0:
        raise OptionError(f"--push: time must be >= 0 s, got {t}")
    if abs(impulse) > 200.0:
        raise OptionError(f"--push: impulse must be within ±200 N*s, got {impulse}")
    return Push(t, impulse)


def parse_ground_step(text: str) -> GroundStep:
    x, h = _pair("--ground-step", text, "X,H")
    if not -0.2 <= h <= 0.2:
        raise OptionError(f"--ground-step: height must be within ±0.2 m, got {h}")
    return GroundStep(x, h)


def parse_mass_scale(text: str) -> float:
    value = _float("--mass-scale", text)
    if not 0.2 <= value <= 5.0:
        raise OptionError(f"--mass-scale must be within 0.2..5 (a factor on the plant's masses), got {value}")
    return value


def parse_inertia_scale(text: str) -> float:
    value = _float("--inertia-scale", text)
    if not 0.2 <= value <= 5.0:
        raise OptionError(f"--inertia-scale must be within 0.2..5 (a factor on the links' inertias), got {value}")
    return value


def parse_imu_bias(text: str) -> float:
    value = _float("--imu-bias", text)
    if not -0.5 <= value <= 0.5:
        raise OptionError(f"--imu-bias is the IMU pitch's constant error in rad, within ±0.5, got {value}")
    return value


def parse_friction(text: str) -> float:
    value = _float("--friction", text)
    if not 0.0 < value <= 5.0:
        raise OptionError(f"--friction is the sole-floor friction coefficient, within (0, 5], got {value}")
    return value


def parse_joint_friction(text: str) -> JointFriction:
    viscous, coulomb = _pair("--joint-friction", text, "VISCOUS,COULOMB (N*m*s/rad, N*m)")
    if not (0.0 <= viscous <= 50.0 and 0.0 <= coulomb <= 30.0):
        raise OptionError(
            f"--joint-friction: viscous within 0..50 N*m*s/rad and Coulomb within 0..30 N*m, got {text!r}"
        )
    return JointFriction(viscous, coulomb)


def parse_frame_loss(text: str) -> float:
    value = _float("--frame-loss", text)
    if not 0.0 <= value < 1.0:
        raise OptionError(f"--frame-loss is a probability in [0, 1), got {value}")
    return value


def parse_sensor_noise(text: str) -> float:
    value = _float("--sensor-noise", text)
    if not 0.0 <= value <= 100.0:
        raise OptionError(f"--sensor-noise is a factor >= 0 on the plant's encoder/IMU noise (0..100), got {value}")
    return value


def parse_delay(text: str) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise OptionError(f"--delay takes a whole number of control cycles (0..100), got {text!r}") from None
    if not 0 <= value <= 100:
        raise OptionError(f"--delay takes a whole number of control cycles (0..100), got {value}")
    return value


def validate(options: RunOptions) -> RunOptions:
    if options.controller not in CONTROLLERS:
        raise OptionError(f"--controller must be one of {', '.join(CONTROLLERS)}, got {options.controller!r}")
    if options.mode not in MODES:
        raise OptionError(f"--mode must be one of {', '.join(MODES)}, got {options.mode!r}")
    if not isinstance(options.steps, int) or options.steps < 0 or options.steps > 10000:
        raise OptionError(f"--steps must be an integer 0..10000, got {options.steps!r}")
    if options.duration_s is not None and not 0 < options.duration_s <= 86400:
        raise OptionError(f"--duration must be > 0 s (and at most a day), got {options.duration_s}")
    if options.rate_hz is not None and not 10 <= options.rate_hz <= 10000:
        raise OptionError(f"--rate must be within 10..10000 Hz, got {options.rate_hz}")
    if options.config is not None and not Path(options.config).is_file():
        raise OptionError(f"--config {options.config}: no such file")
    if options.start is not None and options.start not in STARTS:
        raise OptionError(f"--start must be one of {', '.join(STARTS)}, got {options.start!r}")
    if options.seed < 0:
        raise OptionError(f"--seed must be >= 0, got {options.seed}")
    if not isinstance(options.keep_runs, int) or not 1 <= options.keep_runs <= 10000:
        raise OptionError(f"--keep-runs must be an integer 1..10000 (runs kept in runs/), got {options.keep_runs!r}")
    if options.candump is not None:
        from amber_hil.loop.candump import CandumpError, check_candump

        try:
            check_candump(Path(options.candump), options.candump_max_mb)
        except CandumpError as exc:
            raise OptionError(str(exc)) from None
    elif options.candump_max_mb is not None:
        raise OptionError("--candump-max-mb sizes the --candump log: give --candump PATH too")
    if options.spawn and options.connect:
        raise OptionError("--spawn and --connect are two sinks for the same viewer: give one")
    if options.connect is not None and not options.connect.startswith(
        ("rerun+http://", "rerun://", "http://", "rerun+https://")
    ):
        raise OptionError(
            f"--connect takes a Rerun gRPC URL like rerun+http://HOST:9876/proxy, got {options.connect!r}"
        )
    return options
