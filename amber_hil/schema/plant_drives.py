"""The emulated drives of the simulated robot as built: the `drives` table of the plant's description.

What a drive on the simulated AMBER 3 is made of (servo loop rate, current loop, torque peak, encoder,
velocity filter, sensor noise), its factory settings (the values of its configurable objects before
the master writes them over SDO), how a particular drive may deviate (a firmware that clamps a gain,
a drive without CSP), and the disturbances of its link (loss, feedback delay). Never the controller's
beliefs: the gains the drive runs are the factory ones until the master writes its own at start.
`realistic()` is the default drive; `ideal()` is the law the controller inverts (no lag, exact
velocity and torque) for tests that need it. Numbers and their sources: docs/drives.md.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from amber_hil.schema.section import Section

# CiA 402 modes of operation (0x6060) the emulated firmware may support: profile position, velocity,
# torque, homing, interpolated position, cyclic synchronous position, velocity, torque.
KNOWN_MODES = (1, 3, 4, 6, 7, 8, 9, 10)
CSP = 8

Probability = Annotated[float, Field(ge=0, lt=1)]


class DriveDeviation(Section):
    """One joint's drive where it differs from the others (a field left out: the bank's value)."""

    kp_max: float | None = Field(None, gt=0, le=1e5)
    """Largest position-loop K_p (0x60FB:01) the firmware accepts, N*m/rad; a larger write is clamped."""
    kd_max: float | None = Field(None, ge=0, le=1e3)
    """Largest position-loop K_d (0x60FB:02), N*m*s/rad; a larger write is clamped."""
    supported_modes: tuple[int, ...] | None = None
    """Modes of operation this drive implements (0x6502); writing another to 0x6060 is refused."""
    factory_kp: float | None = Field(None, ge=0, le=1e5)
    """This drive's 0x60FB:01 out of the box, N*m/rad."""
    factory_kd: float | None = Field(None, ge=0, le=1e3)
    """This drive's 0x60FB:02 out of the box, N*m*s/rad."""


# What each profile sets; a key given in the table wins over its profile's value. The field defaults
# below are the realistic drive's.
PROFILE_VALUES: dict[str, dict[str, Any]] = {
    "realistic": {},
    "ideal": {
        "position_loop_hz": 0.0,
        "current_time_constant_s": 0.0,
        "velocity_source": "plant",
        "velocity_filter_hz": 0.0,
        "torque_noise_nm": 0.0,
    },
}
# The profile a [drives] table starts from when it names none: the ideal drive (the packaged realistic
# plant names the realistic one).
DEFAULT_PROFILE = "ideal"


class PlantDrives(Section):
    """Every emulated CiA 402 / MIT drive and the IMU of the simulated robot (SI units)."""

    profile: Literal["realistic", "ideal"] = DEFAULT_PROFILE
    """Which drive the keys not given default to: realistic (the field defaults) or ideal."""

    # --- the servo (docs/drives.md "The drive model")
    position_loop_hz: float = Field(4000.0, ge=0, le=100_000)
    """Rate of the drive's position loop; 0: once per physics step (the ideal drive)."""
    current_time_constant_s: float = Field(0.5e-3, ge=0, le=0.1)
    """Closed current loop as a first-order lag of this time constant; 0: torque = demand at once."""
    peak_torque_nm: float = Field(60.0, gt=0, le=1000)
    """Joint-side torque of the drive's peak current: the hardware limit, whatever 0x6072 says."""
    rated_torque_nm: float = Field(30.0, gt=0, le=1000)
    """Joint-side rated torque (0x6076): the unit of 0x6072, 0x6077 and 0x60B2 (per mille)."""
    encoder_counts_per_rev: int = Field(8192, gt=0, le=1 << 24)
    """Motor encoder increments per motor revolution (0x608F:01 / 0x608F:02 = this / 1)."""
    gear_ratio: float = Field(30.0, gt=0, le=1000)
    """Motor revolutions per joint revolution (0x6091:01 / 0x6091:02)."""
    velocity_source: Literal["counts", "plant"] = "counts"
    """counts: velocity differentiated from encoder counts at the loop rate; plant: the exact velocity."""
    velocity_filter_hz: float = Field(500.0, ge=0, le=100_000)
    """Cut-off of the first-order low-pass on the differentiated counts; 0: the unfiltered difference."""
    torque_noise_nm: float = Field(0.1, ge=0, le=100)
    """Standard deviation of the current measurement behind torque actual (0x6077), joint N*m."""
    mit_counts_per_rad: float = Field(16384 * 6 / (2 * math.pi), gt=0, le=1e9)
    """MIT motors: output-side encoder resolution (14-bit encoder behind a 6:1 gear)."""

    # --- factory values of the objects the master configures (until it writes its own)
    factory_kp: float = Field(100.0, ge=0, le=1e5)
    """0x60FB:01 position-loop K_p out of the box, N*m/rad."""
    factory_kd: float = Field(2.0, ge=0, le=1e3)
    """0x60FB:02 position-loop K_d out of the box, N*m*s/rad."""
    kp_max: float = Field(2000.0, gt=0, le=1e5)
    """Largest K_p the firmware accepts (a larger write is clamped to it, as drives clamp parameters)."""
    kd_max: float = Field(50.0, ge=0, le=1e3)
    """Largest K_d the firmware accepts, N*m*s/rad (a larger write is clamped to it)."""
    supported_modes: tuple[int, ...] = KNOWN_MODES
    """0x6502: the modes of operation the firmware implements."""
    heartbeat_ms: int = Field(100, ge=0, le=65535)
    """0x1017 producer heartbeat time out of the box; 0: no periodic heartbeat (boot-up is still sent)."""
    rpdo_timeout_ms: int = Field(20, ge=0, le=65535)
    """0x1400:05 / 0x1401:05 RPDO event timer (deadline monitoring) out of the box; 0: not monitored."""
    quick_stop_option: int = Field(6, ge=1, le=8)
    """0x605A: 1-4 disable after the stop ramp, 5-8 hold in quick stop active."""
    quick_stop_time_s: float = Field(0.1, gt=0, le=10)
    """How long the quick-stop ramp of options 1-4 lasts before the drive disables, s."""

    # --- protection (faults of the drive itself)
    position_margin_rad: float = Field(0.05, ge=0, le=1)
    """Fault (0x8612) beyond the joint's limits by more than this, rad."""
    velocity_fault_factor: float = Field(1.5, gt=0, le=100)
    """Fault (0x8400) above this times the joint's velocity limit."""
    torque_fault_time_s: float = Field(0.5, gt=0, le=60)
    """Fault (0x2310, I^2 t) after the demand was clamped this long without a break, s."""

    # --- sensors and the link (disturbances)
    encoder_noise_counts: float = Field(0.0, ge=0, le=1e6)
    """Gaussian noise on the reported position actual (0x6064), counts."""
    imu_pitch_noise_rad: float = Field(0.0, ge=0, le=1)
    """Gaussian noise on the IMU's pitch, rad (1 sigma)."""
    imu_rate_noise_rad_s: float = Field(0.0, ge=0, le=10)
    """Gaussian noise on the IMU's pitch rate, rad/s (1 sigma)."""
    imu_pitch_bias_rad: float = Field(0.0, ge=-0.5, le=0.5)
    """Constant error added to the IMU's pitch, rad (+: the torso reads as leaning further forward
    than it does): a mounting misalignment or an accelerometer offset the attitude filter settles on."""
    tx_loss: Probability = 0.0
    """Probability a plant -> master frame is lost."""
    rx_loss: Probability = 0.0
    """Probability a command (RPDO, MIT) is lost; SYNC, NMT and SDO are not (SYNC is the lockstep clock)."""
    feedback_delay_cycles: int = Field(0, ge=0, le=100)
    """The TPDOs (and the IMU frame) answering SYNC k carry the state sampled at SYNC k - this."""

    joints: dict[str, DriveDeviation] = Field(default_factory=dict)
    """Per joint name: how that joint's drive differs from the rest."""

    @model_validator(mode="before")
    @classmethod
    def _profile_values(cls, data: Any) -> Any:
        if isinstance(data, dict):
            profile = data.get("profile", DEFAULT_PROFILE)
            return {**PROFILE_VALUES.get(profile, {}), **data}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> PlantDrives:
        for where, modes in (
            ("supported_modes", self.supported_modes),
            *((f"joints.{j}.supported_modes", d.supported_modes) for j, d in self.joints.items()),
        ):
            if modes is not None and (not modes or any(m not in KNOWN_MODES for m in modes)):
                raise ValueError(f"{where} = {list(modes)}: each must be one of {list(KNOWN_MODES)} (0x6060 codes)")
        if self.factory_kp > self.kp_max or self.factory_kd > self.kd_max:
            raise ValueError(
                f"factory_kp/kd = {self.factory_kp}/{self.factory_kd} exceed kp_max/kd_max = "
                f"{self.kp_max}/{self.kd_max}"
            )
        return self

    def for_joint(self, joint: str) -> ResolvedDrive:
        """This joint's drive: the bank's values with its deviation applied."""
        d = self.joints.get(joint) or DriveDeviation()
        pick = lambda own, base: base if own is None else own  # noqa: E731
        return ResolvedDrive(
            kp_max=pick(d.kp_max, self.kp_max),
            kd_max=pick(d.kd_max, self.kd_max),
            supported_modes=pick(d.supported_modes, self.supported_modes),
            factory_kp=pick(d.factory_kp, self.factory_kp),
            factory_kd=pick(d.factory_kd, self.factory_kd),
        )

    @classmethod
    def realistic(cls, **changes: Any) -> PlantDrives:
        return cls(profile="realistic", **changes)

    @classmethod
    def ideal(cls, **changes: Any) -> PlantDrives:
        """The drive the controller's setpoint conversion assumes: its position loop at every physics
        step on the exact velocity, torque = the law at once, torque actual = the applied torque."""
        return cls(profile="ideal", **changes)


class ResolvedDrive(Section):
    """The per-drive values after `PlantDrives.for_joint`."""

    kp_max: float
    kd_max: float
    supported_modes: tuple[int, ...]
    factory_kp: float
    factory_kd: float
