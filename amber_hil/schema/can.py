"""[can], [[can.channels]], [imu] and [[drives]]: the buses, the IMU node and the joint -> drive map.

Field checks only need the table itself (bit rates, FD data rate, node ids, MIT ranges); rules across
tables (a drive per joint, channels that exist, node ids unique per channel, limits within the drives'
ratings) are `RobotFile`'s. COB-ID collisions and the bus budget need the protocols' frame layouts
and stay with the driver layer (`amber_hil.drivers.config`).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_serializer, model_validator

from amber_hil.schema.errors import raise_problems
from amber_hil.schema.section import Section

INTERFACES = ("socketcan", "virtual", "udp_multicast")
PROTOCOLS = ("cia402", "mit")
# ISO 11898 / CiA 301 §7.4 standard nominal bit rates; CAN FD data-phase rates of common transceivers.
BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
DATA_BITRATES = (500_000, 1_000_000, 2_000_000, 4_000_000, 5_000_000, 8_000_000)
NODE_ID_MIN, NODE_ID_MAX = 1, 127  # CiA 301 node ids
# The MIT firmware's ranges (motor side, SI) and their defaults: the mini cheetah firmware's.
MIT_RANGE_DEFAULTS = {"p": (-12.5, 12.5), "v": (-65.0, 65.0), "kp": (0.0, 500.0), "kd": (0.0, 5.0), "t": (-18.0, 18.0)}
MIT_FIELDS = ("reply_id", *(f"{n}_{e}" for n in MIT_RANGE_DEFAULTS for e in ("min", "max")))
CIA402_FIELDS = ("counts_per_rad", "rated_torque_nm")

NodeId = Field(ge=NODE_ID_MIN, le=NODE_ID_MAX, description="CANopen node id, 1..127.")


class Channel(Section):
    """[[can.channels]]: one CAN bus."""

    name: str = Field(
        min_length=1,
        max_length=64,
        pattern=r"^\S+$",
        description="The bus's name (SocketCAN interface on the robot, e.g. can0).",
    )
    interface: Literal["socketcan", "virtual", "udp_multicast"] = Field(description="python-can interface.")
    fd: bool = Field(False, description="CAN FD (true) or classic CAN (false).")
    bitrate: Literal[BITRATES] = Field(description="Nominal (arbitration) bit rate, bit/s.")  # type: ignore[valid-type]
    dbitrate: Literal[DATA_BITRATES] | None = Field(  # type: ignore[valid-type]
        None, description="CAN FD data-phase bit rate, bit/s (only with fd = true, at least bitrate)."
    )

    @model_validator(mode="after")
    def _data_phase(self) -> Channel:
        if self.fd and self.dbitrate is None:
            raise_problems(
                "Channel",
                [(("dbitrate",), None, f"fd = true needs dbitrate, one of {', '.join(map(str, DATA_BITRATES))}")],
            )
        if not self.fd and self.dbitrate is not None:
            raise_problems(
                "Channel", [(("dbitrate",), self.dbitrate, "only for CAN FD: remove dbitrate or set fd = true")]
            )
        if self.dbitrate is not None and self.dbitrate < self.bitrate:
            raise_problems(
                "Channel",
                [
                    (
                        ("dbitrate",),
                        self.dbitrate,
                        f"must be at least bitrate = {self.bitrate} (the data phase is never slower)",
                    )
                ],
            )
        return self


class CanBus(Section):
    """[can]: the loop rate and the buses."""

    rate_hz: float = Field(gt=0, le=10_000, description="Control loop and SYNC rate, Hz.")
    max_load_pct: float = Field(
        70.0, gt=0, le=100, description="Refuse a layout whose worst-case load exceeds this, percent per channel."
    )
    channels: tuple[Channel, ...] = Field(min_length=1, description="The CAN buses ([[can.channels]]).")
    heartbeat_ms: int = Field(
        100,
        ge=0,
        le=0xFFFF,
        description="0x1017 producer heartbeat time written to every CiA 402 drive at start, "
        "ms; 0: none (docs/drives.md).",
    )
    rpdo_timeout_ms: int = Field(
        20,
        ge=0,
        le=0xFFFF,
        description="0x1400:05 RPDO event timer written to every CiA 402 drive at start: no "
        "command for this long and the drive quick-stops, ms; 0: not monitored.",
    )

    @model_validator(mode="after")
    def _unique_names(self) -> CanBus:
        seen: set[str] = set()
        problems = []
        for i, c in enumerate(self.channels):
            if c.name in seen:
                problems.append((("channels", i, "name"), c.name, "declared twice; channel names must be unique"))
            seen.add(c.name)
        raise_problems("CanBus", problems)
        return self


class Imu(Section):
    """[imu]: the torso IMU's CANopen node."""

    channel: str = Field(min_length=1, description="The [[can.channels]] name it is on.")
    node_id: int = NodeId


class Drive(Section):
    """[[drives]]: one joint's drive.

    CiA 402 drives need counts_per_rad and rated_torque_nm; MIT motors take reply_id and the firmware ranges.
    """

    joint: str = Field(min_length=1, description="The [robot] joint it moves.")
    channel: str = Field(min_length=1, description="The [[can.channels]] name it is on.")
    node_id: int = NodeId
    protocol: Literal["cia402", "mit"] = Field("cia402", description="CiA 402 CSP drive or MIT-protocol motor.")
    direction: Literal[1, -1] = Field(1, description="+1 or -1: the sign from drive to joint angle.")
    offset_rad: float = Field(0.0, ge=-math.pi, le=math.pi, description="Joint angle at encoder zero, rad.")
    counts_per_rad: float | None = Field(None, gt=0, le=1e9, description="Encoder counts per joint radian (CiA 402).")
    rated_torque_nm: float | None = Field(
        None,
        gt=0,
        le=1000,
        description="Joint-side rated torque, N*m; 0x6071/0x6077/0x60B2 are per mille of it (CiA 402).",
    )
    kp: float = Field(gt=0, le=1e5, description="The drive's position-loop gain K_p, N*m/rad.")
    kd: float = Field(ge=0, le=1e3, description="The drive's velocity gain K_d, N*m*s/rad.")
    reply_id: int = Field(0, ge=0, le=0x7FF, description="MIT only: the 11-bit id the motor answers on.")
    p_min: float = Field(
        MIT_RANGE_DEFAULTS["p"][0], description="MIT only: firmware position range low, rad (motor side)."
    )
    p_max: float = Field(MIT_RANGE_DEFAULTS["p"][1], description="MIT only: firmware position range high, rad.")
    v_min: float = Field(MIT_RANGE_DEFAULTS["v"][0], description="MIT only: firmware velocity range low, rad/s.")
    v_max: float = Field(MIT_RANGE_DEFAULTS["v"][1], description="MIT only: firmware velocity range high, rad/s.")
    kp_min: float = Field(MIT_RANGE_DEFAULTS["kp"][0], description="MIT only: firmware kp range low, N*m/rad.")
    kp_max: float = Field(MIT_RANGE_DEFAULTS["kp"][1], description="MIT only: firmware kp range high, N*m/rad.")
    kd_min: float = Field(MIT_RANGE_DEFAULTS["kd"][0], description="MIT only: firmware kd range low, N*m*s/rad.")
    kd_max: float = Field(MIT_RANGE_DEFAULTS["kd"][1], description="MIT only: firmware kd range high, N*m*s/rad.")
    t_min: float = Field(MIT_RANGE_DEFAULTS["t"][0], description="MIT only: firmware torque range low, N*m.")
    t_max: float = Field(MIT_RANGE_DEFAULTS["t"][1], description="MIT only: firmware torque range high, N*m.")

    @model_validator(mode="after")
    def _protocol_fields(self) -> Drive:
        problems = []
        if self.protocol == "cia402":
            problems += [
                ((k,), getattr(self, k), "MIT only; a cia402 drive does not take it")
                for k in MIT_FIELDS
                if k in self.model_fields_set
            ]
            problems += [((k,), None, "required for a cia402 drive") for k in CIA402_FIELDS if getattr(self, k) is None]
        else:
            problems += [
                ((k,), getattr(self, k), "CiA 402 only; an MIT motor does not take it")
                for k in CIA402_FIELDS
                if k in self.model_fields_set
            ]
            for n in MIT_RANGE_DEFAULTS:
                lo, hi = getattr(self, f"{n}_min"), getattr(self, f"{n}_max")
                if not lo < hi:
                    problems.append(((f"{n}_max",), hi, f"must be > {n}_min = {lo:g}"))
            for k in ("kp", "kd"):
                lo, hi, v = getattr(self, f"{k}_min"), getattr(self, f"{k}_max"), getattr(self, k)
                if not lo <= v <= hi:
                    problems.append(((k,), v, f"outside the motor's range {k}_min..{k}_max = {lo:g}..{hi:g}"))
        raise_problems("Drive", problems)
        return self

    @model_serializer(mode="wrap")
    def _protocol_fields_only(self, handler):  # a dump (config check, updated) is a valid [[drives]] entry again
        data = handler(self)
        drop = MIT_FIELDS if self.protocol == "cia402" else CIA402_FIELDS
        return {k: v for k, v in data.items() if k not in drop}

    @property
    def torque_rating_nm(self) -> float:
        """The joint torque this drive can give: rated torque (CiA 402) or the firmware's torque range (MIT)."""
        if self.protocol == "cia402":
            return float(self.rated_torque_nm)  # type: ignore[arg-type]
        return min(self.t_max, -self.t_min)
