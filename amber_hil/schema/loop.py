"""[loop]: the loop's safety budgets and the real-time set-up of its thread.

Every default suits AMBER 3 in the simulator; a robot overrides them in its file (deploy/robot.toml).
"""

from __future__ import annotations

import math

from pydantic import Field, model_validator

from amber_hil.schema.section import Section


class LoopSettings(Section):
    """[loop]: feedback deadlines, fault budgets, fall and limit checks, timings and the thread's real-time set-up."""

    feedback_fraction: float = Field(
        0.5, ge=0.05, le=0.95, description="Realtime: feedback must be in by this fraction of the period after SYNC."
    )
    lockstep_timeout_s: float = Field(
        0.5, gt=0, le=60, description="Lockstep: wall seconds to wait for the plant's replies, s."
    )
    stale_budget_cycles: int = Field(
        5, ge=1, le=10_000, description="A drive or the IMU without fresh feedback this many ticks in a row is a FAULT."
    )
    fall_pitch_rad: float = Field(
        0.6, gt=0, lt=math.pi / 2, description="Fall: estimated torso pitch beyond +-this, rad."
    )
    fall_height_drop_m: float = Field(
        0.15, gt=0, lt=1, description="Fall: estimated hip height this far below the start squat, m."
    )
    fall_sole_tilt_rad: float = Field(
        0.35, gt=0, lt=math.pi / 2, description="Fall: a sole believed on the ground pitched beyond +-this, rad."
    )
    fall_airborne_s: float = Field(0.2, gt=0, le=5, description="Fall: both feet believed off the ground this long, s.")
    joint_limit_margin_rad: float = Field(
        0.05, ge=0, le=0.5, description="A measured joint angle this far outside [limits] is a breach, rad."
    )
    torque_limit_factor: float = Field(
        1.10, ge=1.0, le=2.0, description="A torque above this times [limits] torque_nm is a breach."
    )
    stand_s: float = Field(
        0.3, ge=0, le=60, description="Stand this long after enabling (and the stand-up move) before the walk, s."
    )
    stand_load_s: float = Field(
        0.2, ge=0, le=60, description="... of which at least this long with the legs carrying the weight, s."
    )
    stand_load_fraction: float = Field(
        0.8,
        ge=0,
        le=1.0,
        description="Loaded feet: the legs carry this share of the weight (walk start, IMU levelling), 0..1.",
    )
    settle_s: float = Field(
        0.5, ge=0, le=60, description="Stand this long after the gait's final double support before disabling, s."
    )
    enable_timeout_s: float = Field(
        1.0, gt=0, le=60, description="Every drive must reach operation enabled within this, s."
    )
    fifo_priority: int = Field(
        80, ge=0, le=99, description="SCHED_FIFO priority of the loop thread in realtime mode, 1..99; 0: off."
    )
    lock_memory: bool = Field(True, description="mlockall the process in realtime mode.")
    cpu: int = Field(
        -1,
        ge=-1,
        le=1023,
        description="Pin the loop thread to this CPU; -1: leave the affinity alone (a realtime sim picks one).",
    )
    helper_fifo_priority: int = Field(
        1,
        ge=0,
        le=99,
        description="Realtime: the process's other threads (telemetry, writers) at this SCHED_FIFO priority on "
        "the loop's CPU, below the loop's; 0: left alone.",
    )
    feedback_spin: bool = Field(
        False,
        description="Realtime, with the loop pinned to a CPU of its own: busy-poll the buses for the feedback "
        "instead of sleeping in select. Only where the kernel's softirq/IRQ threads outrank the loop "
        "(docs/performance.md, 'Realtime walk'): else the spin starves the delivery of its own SYNC.",
    )
    switch_interval_us: int = Field(
        200,
        ge=50,
        le=100_000,
        description="Realtime: Python's GIL switch interval, µs: the longest a helper thread keeps the GIL "
        "from the loop (Python's default 5000).",
    )
    sim_plant_start_timeout_s: float = Field(
        120.0,
        gt=0,
        le=3600,
        description="Sim: wall seconds the plant process may take to come up (its imports), s.",
    )
    sim_plant_fifo_priority: int = Field(
        70, ge=0, le=99, description="Realtime sim: SCHED_FIFO priority of the plant process, 1..99; 0: off."
    )
    sim_plant_cpu: int = Field(
        -1,
        ge=-1,
        le=1023,
        description="Realtime sim: pin the plant process to this CPU; -1: a CPU other than the loop's.",
    )

    @model_validator(mode="after")
    def _helpers_below_the_loop(self) -> LoopSettings:
        # A helper at or above the loop's priority on the loop's CPU would preempt the loop.
        if self.fifo_priority and self.helper_fifo_priority >= self.fifo_priority:
            raise ValueError(
                f"helper_fifo_priority ({self.helper_fifo_priority}) must be below fifo_priority ({self.fifo_priority})"
            )
        return self
