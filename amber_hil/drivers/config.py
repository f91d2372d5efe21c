"""Typed CAN configuration built from the robot file's `[can]`, `[imu]` and `[[drives]]` tables.

Every error is a `CanConfigError` (a ValueError) whose message names the field and the values that
would be accepted; nothing is opened or sent before the whole configuration is valid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from amber_hil.drivers import cia402, mit

INTERFACES = ("socketcan", "virtual", "udp_multicast")
PROTOCOLS = ("cia402", "mit")
# ISO 11898 / CiA 301 §7.4 standard nominal bit rates; CAN FD data-phase rates of common transceivers.
BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
DATA_BITRATES = (500_000, 1_000_000, 2_000_000, 4_000_000, 5_000_000, 8_000_000)
MIT_RANGE_FIELDS = tuple(f"{n}_{e}" for n in ("p", "v", "kp", "kd", "t") for e in ("min", "max"))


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

    def channel(self, name: str) -> ChannelConfig:
        for c in self.channels:
            if c.name == name:
                return c
        raise CanConfigError(f"no channel {name!r}; channels are {', '.join(c.name for c in self.channels)}")

    def drives_on(self, name: str) -> tuple[DriveConfig, ...]:
        return tuple(d for d in self.drives if d.channel == name)


def _get(table: Mapping[str, Any], key: str, where: str, kind: type | tuple, default: Any = ...) -> Any:
    if key not in table:
        if default is ...:
            raise CanConfigError(f"{where}: missing field {key!r}")
        return default
    value = table[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(value, bool) and kind is not bool:
        raise CanConfigError(f"{where}.{key} = {value!r}: expected {_kind_name(kind)}")
    if not isinstance(value, kind):
        raise CanConfigError(f"{where}.{key} = {value!r}: expected {_kind_name(kind)}")
    if isinstance(value, float) and not math.isfinite(value):
        raise CanConfigError(f"{where}.{key} = {value!r}: expected a finite number")
    return value


def _kind_name(kind: type | tuple) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false", list: "a list"}
    return names.get(kind, str(kind))


def _channel(raw: Mapping[str, Any], i: int) -> ChannelConfig:
    where = f"[[can.channels]] #{i + 1}"
    if not isinstance(raw, Mapping):
        raise CanConfigError(f"{where}: expected a table, got {raw!r}")
    name = _get(raw, "name", where, str)
    if not name:
        raise CanConfigError(f"{where}.name: must not be empty")
    where = f"[[can.channels]] {name!r}"
    interface = _get(raw, "interface", where, str)
    if interface not in INTERFACES:
        raise CanConfigError(f"{where}.interface = {interface!r}: allowed {', '.join(INTERFACES)}")
    fd = _get(raw, "fd", where, bool, False)
    bitrate = _get(raw, "bitrate", where, int)
    if bitrate not in BITRATES:
        raise CanConfigError(
            f"{where}.bitrate = {bitrate}: not a standard CAN bit rate; allowed {', '.join(map(str, BITRATES))}"
        )
    dbitrate = _get(raw, "dbitrate", where, int, None)
    if not fd:
        if dbitrate is not None:
            raise CanConfigError(
                f"{where}.dbitrate = {dbitrate} on a classic channel (fd = false): remove dbitrate or set fd = true"
            )
    else:
        if dbitrate is None:
            raise CanConfigError(f"{where}: fd = true needs dbitrate, one of {', '.join(map(str, DATA_BITRATES))}")
        if dbitrate not in DATA_BITRATES:
            raise CanConfigError(
                f"{where}.dbitrate = {dbitrate}: allowed {', '.join(map(str, DATA_BITRATES))}"
            )
        if dbitrate < bitrate:
            raise CanConfigError(
                f"{where}.dbitrate = {dbitrate} is below bitrate = {bitrate}: the data phase must be at least "
                f"the nominal rate"
            )
    return ChannelConfig(name, interface, fd, bitrate, dbitrate)


def _node_id(table: Mapping[str, Any], where: str) -> int:
    node_id = _get(table, "node_id", where, int)
    if not cia402.NODE_ID_MIN <= node_id <= cia402.NODE_ID_MAX:
        raise CanConfigError(
            f"{where}.node_id = {node_id}: outside {cia402.NODE_ID_MIN}..{cia402.NODE_ID_MAX}"
        )
    return node_id


def _drive(raw: Mapping[str, Any], i: int, channels: Mapping[str, ChannelConfig]) -> DriveConfig:
    where = f"[[drives]] #{i + 1}"
    if not isinstance(raw, Mapping):
        raise CanConfigError(f"{where}: expected a table, got {raw!r}")
    joint = _get(raw, "joint", where, str)
    where = f"[[drives]] {joint!r}"
    channel = _get(raw, "channel", where, str)
    if channel not in channels:
        raise CanConfigError(
            f"{where}.channel = {channel!r}: not declared in [[can.channels]]; declared: {', '.join(channels)}"
        )
    node_id = _node_id(raw, where)
    protocol = _get(raw, "protocol", where, str, "cia402")
    if protocol not in PROTOCOLS:
        raise CanConfigError(f"{where}.protocol = {protocol!r}: allowed {', '.join(PROTOCOLS)}")
    direction = _get(raw, "direction", where, int, 1)
    if direction not in (1, -1):
        raise CanConfigError(f"{where}.direction = {direction}: allowed 1, -1")
    offset = _get(raw, "offset_rad", where, float, 0.0)
    kp = _get(raw, "kp", where, float)
    kd = _get(raw, "kd", where, float)
    for key, value in (("kp", kp), ("kd", kd)):
        if value < 0:
            raise CanConfigError(f"{where}.{key} = {value}: must be >= 0")
    if protocol == "cia402":
        counts = _get(raw, "counts_per_rad", where, float)
        rated = _get(raw, "rated_torque_nm", where, float)
        for key, value in (("counts_per_rad", counts), ("rated_torque_nm", rated)):
            if value <= 0:
                raise CanConfigError(f"{where}.{key} = {value}: must be > 0")
        return DriveConfig(joint, channel, node_id, protocol, direction, offset, counts, rated, kp, kd)
    reply_id = _get(raw, "reply_id", where, int, 0)
    if not 0 <= reply_id <= 0x7FF:
        raise CanConfigError(f"{where}.reply_id = {reply_id}: allowed 0..2047 (an 11-bit id)")
    defaults = mit.MitRanges()
    values = {k: _get(raw, k, where, float, getattr(defaults, k)) for k in MIT_RANGE_FIELDS}
    try:
        ranges = mit.MitRanges(**values)
    except ValueError as exc:
        raise CanConfigError(f"{where}: {exc}") from None
    for key, lo, hi in (("kp", ranges.kp_min, ranges.kp_max), ("kd", ranges.kd_min, ranges.kd_max)):
        value = kp if key == "kp" else kd
        if not lo <= value <= hi:
            raise CanConfigError(f"{where}.{key} = {value}: outside the motor's range {key}_min..{key}_max = {lo}..{hi}")
    return DriveConfig(
        joint, channel, node_id, protocol, direction, offset, 0.0, ranges.t_max, kp, kd, reply_id, ranges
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


def parse_can_config(raw: Mapping[str, Any], joint_order: Sequence[str], check_budget: bool = True) -> CanConfig:
    """Build and validate the CAN configuration; drives come out in `joint_order`.

    `check_budget` refuses a layout whose worst-case load exceeds `[can] max_load_pct` on any channel
    (the `can budget` tool turns it off to report the numbers instead).
    """
    can_table = raw.get("can")
    if not isinstance(can_table, Mapping):
        raise CanConfigError("robot file: missing table [can] (rate_hz, max_load_pct, [[can.channels]])")
    rate = _get(can_table, "rate_hz", "[can]", float)
    if rate <= 0:
        raise CanConfigError(f"[can].rate_hz = {rate}: must be > 0")
    max_load = _get(can_table, "max_load_pct", "[can]", float, 70.0)
    if not 0 < max_load <= 100:
        raise CanConfigError(f"[can].max_load_pct = {max_load}: allowed 0 < max_load_pct <= 100")
    raw_channels = _get(can_table, "channels", "[can]", list)
    if not raw_channels:
        raise CanConfigError("[can].channels: declare at least one [[can.channels]] table")
    channels: dict[str, ChannelConfig] = {}
    for i, rc in enumerate(raw_channels):
        c = _channel(rc, i)
        if c.name in channels:
            raise CanConfigError(f"[[can.channels]] {c.name!r}: declared twice; channel names must be unique")
        channels[c.name] = c

    imu = None
    if "imu" in raw:
        it = raw["imu"]
        if not isinstance(it, Mapping):
            raise CanConfigError(f"[imu]: expected a table, got {it!r}")
        ch = _get(it, "channel", "[imu]", str)
        if ch not in channels:
            raise CanConfigError(f"[imu].channel = {ch!r}: not declared in [[can.channels]]; declared: {', '.join(channels)}")
        imu = ImuConfig(ch, _node_id(it, "[imu]"))

    raw_drives = raw.get("drives")
    if not isinstance(raw_drives, list) or not raw_drives:
        raise CanConfigError(f"robot file: missing [[drives]]; one per joint of {', '.join(joint_order)}")
    by_joint: dict[str, DriveConfig] = {}
    for i, rd in enumerate(raw_drives):
        d = _drive(rd, i, channels)
        if d.joint not in joint_order:
            raise CanConfigError(f"[[drives]] joint = {d.joint!r}: unknown; the joints are {', '.join(joint_order)}")
        if d.joint in by_joint:
            raise CanConfigError(f"[[drives]] joint = {d.joint!r}: listed twice; one drive per joint")
        by_joint[d.joint] = d
    missing = [j for j in joint_order if j not in by_joint]
    if missing:
        raise CanConfigError(f"[[drives]]: no drive for joint(s) {', '.join(missing)}; one drive per joint is needed")
    drives = tuple(by_joint[j] for j in joint_order)

    for name, c in channels.items():
        on = [d for d in drives if d.channel == name]
        seen: dict[int, str] = {}
        for d in on:
            if d.node_id in seen:
                raise CanConfigError(
                    f"[[drives]] {d.joint!r}.node_id = {d.node_id}: already used by {seen[d.node_id]!r} on channel "
                    f"{name!r}; node ids must be unique per channel"
                )
            seen[d.node_id] = d.joint
        chan_imu = imu if imu is not None and imu.channel == name else None
        if chan_imu is not None and chan_imu.node_id in seen:
            raise CanConfigError(
                f"[imu].node_id = {chan_imu.node_id}: already used by drive {seen[chan_imu.node_id]!r} on channel {name!r}"
            )
        frame_ids(c, on, chan_imu)

    cfg = CanConfig(tuple(channels.values()), drives, imu, rate, max_load)
    if check_budget:
        from amber_hil.drivers.budget import check_budget as _check

        _check(cfg)
    return cfg
