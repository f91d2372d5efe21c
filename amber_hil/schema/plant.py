"""[plant], [plant.drives] and [[plant.push]]: the simulated robot's physics, its emulated drives and pushes.

These type today's keys of the hybrid plant (amber_hil.sim_plant.dynamics) and its drive emulation
(amber_hil.sim_plant.drives) exactly; the plant reads them as `PlantConfig` / `DriveEmulationConfig`.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from amber_hil.schema.errors import raise_problems
from amber_hil.schema.section import Section


def _no_step_default(schema: dict) -> None:
    """JSON has no infinity: the schema says so in words instead of giving the default inf."""
    schema.pop("default", None)
    schema["allowInfinity"] = True


class Push(Section):
    """[[plant.push]]: a horizontal push on the torso COM."""

    time_s: float = Field(ge=0, le=1e6, description="When, s of simulated time.")
    impulse_ns: float = Field(ge=-1e4, le=1e4, description="Horizontal impulse, N*s (the sign is the direction).")
    duration_s: float = Field(0.0, ge=0, le=10,
                              description="Spread over this long, s; 0: an instantaneous velocity jump.")


class DriveEmulationConfig(Section):
    """[plant.drives]: the emulated drives' and IMU's own behaviour (watchdogs, faults, noise, frame loss)."""

    watchdog_s: float = Field(0.02, gt=0, le=10,
                              description="No RPDO for this long in operation enabled: quick stop, s.")
    heartbeat_period_s: float = Field(0.1, ge=0, le=10, description="Heartbeat period, s; 0: only the boot-up.")
    quick_stop_option: int = Field(6, ge=1, le=8, description="Object 0x605A: 1-4 disable after the stop, 5-8 hold.")
    quick_stop_time_s: float = Field(0.1, gt=0, le=10,
                                     description="Quick-stop duration before a 1-4 option disables, s.")
    position_margin_rad: float = Field(0.05, ge=0, le=1,
                                       description="Fault beyond the joint limits by more than this, rad.")
    velocity_fault_factor: float = Field(1.5, gt=0, le=100, description="Fault above this times the velocity limit.")
    torque_fault_time_s: float = Field(0.5, gt=0, le=60,
                                       description="Fault after the torque saturated this long, s (I^2 t).")
    encoder_noise_counts: float = Field(0.0, ge=0, le=1e6, description="Gaussian encoder noise, counts (1 sigma).")
    imu_pitch_noise_rad: float = Field(0.0, ge=0, le=1, description="Gaussian IMU pitch noise, rad.")
    imu_rate_noise_rad_s: float = Field(0.0, ge=0, le=10, description="Gaussian IMU pitch-rate noise, rad/s.")
    tx_loss: float = Field(0.0, ge=0, lt=1, description="Probability a plant -> master frame is lost.")
    rx_loss: float = Field(0.0, ge=0, lt=1,
                           description="Probability a command (RPDO, MIT) is lost; SYNC and NMT never are.")
    tx_delay_cycles: int = Field(0, ge=0, le=100, description="Feedback frames go out this many SYNCs late.")


class PlantConfig(Section):
    """[plant]: the hybrid dynamics of the simulated robot (docs/design.md §5)."""

    substep_s: float = Field(0.5e-3, gt=0, le=0.5e-3, description="Integration step, s.")
    friction_mu: float = Field(0.8, gt=0, le=5, description="The ground's Coulomb friction coefficient.")
    baumgarte_kp: float = Field(1.0e4, ge=0, le=1e8, description="Contact drift stabilisation stiffness, 1/s^2.")
    baumgarte_kd: float = Field(200.0, ge=0, le=1e5, description="Contact drift stabilisation damping, 1/s.")
    liftoff_force_n: float = Field(0.0, ge=0, le=1000, description="A contact below this normal force is released, N.")
    impact_duration_s: float = Field(5.0e-3, gt=0, le=0.05, description="How long a touchdown impact lasts, s.")
    unloaded_weight_fraction: float = Field(0.01, ge=0, le=0.1,
                                            description="A foot below this share of the weight is nearly unloaded.")
    touchdown_pitch_tol_rad: float = Field(0.05, gt=0, le=0.5,
                                           description="A landing sole within this pitch of flat lands flat, rad.")
    torso_height_range_m: tuple[float, float] = Field((0.45, 1.6),
                                                      description="Fall: hip height outside [lower, upper], m.")
    torso_pitch_range_rad: tuple[float, float] = Field((-0.8, 0.8),
                                                       description="Fall: torso pitch outside [lower, upper], rad.")
    slip_action: Literal["fall", "continue"] = Field("fall",
                                                     description="What a slip does: end the run or keep the contact.")
    tip_action: Literal["fall", "continue"] = Field("fall",
                                                    description="What a tip does: end the run or keep the contact.")
    mass_scale: float = Field(1.0, gt=0, le=10,
                              description="The plant's masses times this (the controller's model is untouched).")
    inertia_scale: float = Field(1.0, gt=0, le=10, description="The plant's inertias times this.")
    ground_step_x_m: float = Field(math.inf, allow_inf_nan=True, json_schema_extra=_no_step_default,
                                   description="The ground is at ground_step_height_m from this x on, m; inf: no step.")
    ground_step_height_m: float = Field(0.0, ge=-0.5, le=0.5, description="Height of the ground step, m.")
    push: tuple[Push, ...] = Field((), description="Pushes on the torso ([[plant.push]]).")
    drives: DriveEmulationConfig = Field(default_factory=DriveEmulationConfig,
                                         description="The emulated drives ([plant.drives]).")

    @model_validator(mode="after")
    def _checks(self) -> PlantConfig:
        problems = [((name,), getattr(self, name), "lower must be < upper")
                    for name in ("torso_height_range_m", "torso_pitch_range_rad")
                    if not getattr(self, name)[0] < getattr(self, name)[1]]
        if math.isnan(self.ground_step_x_m):
            problems.append((("ground_step_x_m",), self.ground_step_x_m, "must be a number (inf: no step)"))
        raise_problems("PlantConfig", problems)
        return self

    @property
    def pushes(self) -> tuple[Push, ...]:
        return self.push
