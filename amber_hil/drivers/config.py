"""The CAN layout the driver layer runs on, built from the robot file's validated [can], [imu], [[drives]].

The tables' own fields and the rules across them are checked by the schema (`amber_hil.schema.can`,
`RobotFile`); what needs the protocols' frame layouts is checked here: no two users of one COB-ID on a
channel, and (optionally) the worst-case bus load under [can] max_load_pct. A failure is a
`CanConfigError` (a ValueError) naming the channel, drives and ids; nothing is opened or sent before.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from amber_hil.drivers import cia402, lockstep, mit
from amber_hil.schema import can as schema_can
from amber_hil.schema.can import BITRATES, DATA_BITRATES, INTERFACES, PROTOCOLS  # noqa: F401 (the layer's names)


class CanConfigError(ValueError):
    """A CAN configuration field is missing or invalid; the message says what is allowed."""


@dataclass(frozen=True)
class ChannelConfig:
    name: str
    interface: str
    fd: bool
    bitrate: int
    dbitrate: int | None  # FD data-phase rate; None on classic CAN

    @property
    def brs(self) -> bool:
        """Bit-rate switch: on when the data phase is faster than arbitration."""
        return self.fd and self.dbitrate is not None and self.dbitrate > self.bitrate


@dataclass(frozen=True)
class DriveConfig:
    joint: str
    channel: str
    node_id: int
    protocol: str
    direction: int
    offset_rad: float
    counts_per_rad: float
    rated_torque_nm: float
    kp: float
    kd: float
    reply_id: int = 0  # MIT only: the master id the motor answers on
    mit_ranges: mit.MitRanges | None = None  # MIT only


@dataclass(frozen=True)
class ImuConfig:
    channel: str
    node_id: int


@dataclass(frozen=True)
class CanConfig:
    channels: tuple[ChannelConfig, ...]
    drives: tuple[DriveConfig, ...]  # in the model's joint order
    imu: ImuConfig | None
    rate_hz: float
    max_load_pct: float
    heartbeat_ms: int = 100  # 0x1017 written to every CiA 402 drive at start (drivers.drive_setup)
    rpdo_timeout_ms: int = 20  # 0x1400:05 RPDO event timer: the drive's watchdog on the master's commands
    # [limits] velocity_rad_s: the joint speed bound; the master's plausibility check of position actual
    # (drivers.actuator_bus). None: no such check (a layout read without the robot's limits).
    velocity_limit_rad_s: float | None = None

    def channel(self, name: str) -> ChannelConfig:
        for c in self.channels:
            if c.name == name:
                return c
        raise CanConfigError(f"no channel {name!r}; channels are {', '.join(c.name for c in self.channels)}")

    def drives_on(self, name: str) -> tuple[DriveConfig, ...]:
        return tuple(d for d in self.drives if d.channel == name)


def _channel(c: schema_can.Channel) -> ChannelConfig:
    return ChannelConfig(c.name, c.interface, c.fd, c.bitrate, c.dbitrate)


def _drive(d: schema_can.Drive) -> DriveConfig:
    if d.protocol == "cia402":
        return DriveConfig(
            d.joint,
            d.channel,
            d.node_id,
            d.protocol,
            d.direction,
            d.offset_rad,
            float(d.counts_per_rad),
            float(d.rated_torque_nm),
            d.kp,
            d.kd,
        )
    ranges = mit.MitRanges(**{k: getattr(d, k) for k in schema_can.MIT_FIELDS if k != "reply_id"})
    return DriveConfig(
        d.joint,
        d.channel,
        d.node_id,
        d.protocol,
        d.direction,
        d.offset_rad,
        0.0,
        ranges.t_max,
        d.kp,
        d.kd,
        d.reply_id,
        ranges,
    )


def frame_ids(cfg_channel: ChannelConfig, drives: Sequence[DriveConfig], imu: ImuConfig | None) -> dict[int, str]:
    """Every COB-ID used on one channel → who uses it; raises on a collision (two users of one id)."""
    used: dict[int, str] = {}

    def claim(cob: int, who: str, shareable: bool = False) -> None:
        other = used.get(cob)
        if other is not None and not (shareable and other == who):
            raise CanConfigError(
                f"channel {cfg_channel.name!r}: COB-ID 0x{cob:03X} used by both {other} and {who}; "
                f"choose node ids / reply_id so every frame has its own id"
            )
        used[cob] = who

    layout = cia402.layout_for(cfg_channel.fd)
    if any(d.protocol == "cia402" for d in drives) or imu is not None:
        claim(cia402.NMT_ID, "NMT")
        claim(cia402.SYNC_ID, "SYNC")
        claim(lockstep.SERVED_ID, "the lockstep plant's served frame")
    for d in drives:
        who = f"drive {d.joint!r} (node {d.node_id})"
        if d.protocol == "cia402":
            for f in layout.tpdo + layout.rpdo:
                claim(f.cob_id(d.node_id), f"{who} {f.name}")
            claim(cia402.EMCY_BASE + d.node_id, f"{who} EMCY")
            claim(cia402.HEARTBEAT_BASE + d.node_id, f"{who} heartbeat")
        else:
            claim(d.node_id, f"{who} MIT command")
            claim(d.reply_id, f"MIT replies on 0x{d.reply_id:03X}", shareable=True)
    if imu is not None:
        claim(cia402.TPDO1_BASE + imu.node_id, f"IMU (node {imu.node_id}) TPDO1")
    return used


def build_can_config(
    can: schema_can.CanBus,
    imu: schema_can.Imu | None,
    drives: Sequence[schema_can.Drive],
    joint_order: Sequence[str],
    check_budget: bool = True,
    velocity_limit_rad_s: float | None = None,
) -> CanConfig:
    """The layout of validated tables; drives come out in `joint_order` (one per joint, as RobotFile checked).

    `check_budget` refuses a layout whose worst-case load exceeds `[can] max_load_pct` on any channel
    (the `can budget` tool turns it off to report the numbers instead).
    """
    by_joint = {d.joint: _drive(d) for d in drives}
    missing = [j for j in joint_order if j not in by_joint]
    if missing or len(by_joint) != len(drives):
        raise CanConfigError(f"[[drives]]: one drive per joint of {', '.join(joint_order)} is needed")
    ordered = tuple(by_joint[j] for j in joint_order)
    channels = tuple(_channel(c) for c in can.channels)
    imu_cfg = None if imu is None else ImuConfig(imu.channel, imu.node_id)
    for c in channels:
        frame_ids(
            c, [d for d in ordered if d.channel == c.name], imu_cfg if imu_cfg and imu_cfg.channel == c.name else None
        )
    cfg = CanConfig(
        channels,
        ordered,
        imu_cfg,
        float(can.rate_hz),
        float(can.max_load_pct),
        int(can.heartbeat_ms),
        int(can.rpdo_timeout_ms),
        None if velocity_limit_rad_s is None else float(velocity_limit_rad_s),
    )
    if check_budget:
        from amber_hil.drivers.budget import check_budget as _check

        _check(cfg)
    return cfg
