"""Bus budget: the worst-case load of a CAN layout, per channel, from the frame lengths on the wire.

Frame length follows the Linux kernel's include/linux/can/length.h (can_frame_bits /
canfd_frame_bits with bit stuffing and intermission): worst-case dynamic stuffing adds one bit per
four after the first, over everything from SOF to the end of the data (classic: to the end of the
CRC field); CAN FD's CRC field carries its own fixed stuff bits (CRC17 field 28 bits, CRC21 33).

With bit-rate switching the frame has two speeds, which length.h does not split: arbitration
(SOF … BRS) and the tail (CRC delimiter, ACK, EOF, intermission) run at the nominal rate, the rest
(ESI, DLC, data, stuff count, CRC) at the data rate. The arbitration share of the stuff bits is
counted at the nominal rate (worst case again). Per cycle a channel carries: SYNC (when it has a
CiA 402 drive or the IMU), every drive's TPDO(s) and RPDO(s), the IMU frame, and for MIT motors one
command and one reply (classic frames). Heartbeat and EMCY are not periodic at the cycle rate and are
left out: they are what the remaining headroom is for.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from amber_hil.drivers import cia402, mit
from amber_hil.drivers import imu as imu_codec
from amber_hil.drivers.config import CanConfig, CanConfigError, ChannelConfig, DriveConfig, ImuConfig

# include/linux/can/length.h
CAN_FRAME_HEADER_SFF_BITS = 19
CAN_FRAME_HEADER_EFF_BITS = 39
CANFD_FRAME_HEADER_SFF_BITS = 22
CANFD_FRAME_HEADER_EFF_BITS = 41
CAN_FRAME_CRC_FIELD_BITS = 16
CANFD_FRAME_CRC17_FIELD_BITS = 28
CANFD_FRAME_CRC21_FIELD_BITS = 33
CAN_FRAME_FOOTER_BITS = 9
CAN_INTERMISSION_BITS = 3
# Of the FD header, ESI (1) and DLC (4) follow the BRS bit: they are sent at the data rate.
CANFD_HEADER_DATA_PHASE_BITS = 5
CANFD_CRC_DELIMITER_BITS = 1

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def bitstuffing_len(destuffed: int) -> int:
    """can_bitstuffing_len(): worst case, one stuff bit every four bits after the first."""
    return destuffed + (destuffed - 1) // 4


@dataclass(frozen=True)
class FrameBits:
    """Worst-case bits of one frame: at the nominal rate and (BRS) at the data rate."""

    nominal: int
    data: int

    @property
    def total(self) -> int:
        return self.nominal + self.data

    def time_s(self, bitrate: int, dbitrate: int | None) -> float:
        return self.nominal / bitrate + (self.data / dbitrate if self.data else 0.0)


def frame_bits(data_len: int, fd: bool = False, brs: bool = False, extended: bool = False) -> FrameBits:
    """Worst-case length of a frame with `data_len` payload bytes (kernel formula, split for BRS)."""
    if fd:
        if data_len not in FD_LENGTHS:
            raise ValueError(f"CAN FD payload {data_len} bytes: allowed {', '.join(map(str, FD_LENGTHS))}")
        header = CANFD_FRAME_HEADER_EFF_BITS if extended else CANFD_FRAME_HEADER_SFF_BITS
        crc = CANFD_FRAME_CRC17_FIELD_BITS if data_len <= 16 else CANFD_FRAME_CRC21_FIELD_BITS
        stuffed = bitstuffing_len(header + 8 * data_len)
        tail = CAN_FRAME_FOOTER_BITS + CAN_INTERMISSION_BITS
        if not brs:
            return FrameBits(stuffed + crc + tail, 0)
        arbitration = bitstuffing_len(header - CANFD_HEADER_DATA_PHASE_BITS)
        return FrameBits(
            arbitration + CANFD_CRC_DELIMITER_BITS + tail,
            stuffed - arbitration + crc - CANFD_CRC_DELIMITER_BITS,
        )
    if not 0 <= data_len <= 8:
        raise ValueError(f"classic CAN payload {data_len} bytes: allowed 0..8")
    header = CAN_FRAME_HEADER_EFF_BITS if extended else CAN_FRAME_HEADER_SFF_BITS
    return FrameBits(
        bitstuffing_len(header + 8 * data_len + CAN_FRAME_CRC_FIELD_BITS)
        + CAN_FRAME_FOOTER_BITS
        + CAN_INTERMISSION_BITS,
        0,
    )


@dataclass(frozen=True)
class FrameLoad:
    """One kind of frame on a channel: how many per cycle, its bits and time on the wire."""

    name: str
    per_cycle: int
    data_len: int
    fd: bool
    bits: FrameBits
    time_us: float  # one frame

    @property
    def cycle_time_us(self) -> float:
        return self.per_cycle * self.time_us


@dataclass(frozen=True)
class ChannelLoad:
    channel: ChannelConfig
    rate_hz: float
    frames: tuple[FrameLoad, ...]

    @property
    def cycle_time_us(self) -> float:
        return sum(f.cycle_time_us for f in self.frames)

    @property
    def load_pct(self) -> float:
        return self.cycle_time_us * 1e-6 * self.rate_hz * 100.0

    def report(self) -> str:
        c = self.channel
        kind = f"CAN FD {c.bitrate}/{c.dbitrate} bit/s" if c.fd else f"classic CAN {c.bitrate} bit/s"
        lines = [f"channel {c.name} ({kind}, {self.rate_hz:g} Hz):"]
        for f in self.frames:
            bits = f"{f.bits.nominal} nominal + {f.bits.data} data bits" if f.bits.data else f"{f.bits.nominal} bits"
            lines.append(
                f"  {f.name:<16} x{f.per_cycle:<2} {f.data_len:>2} B {'FD' if f.fd else 'CC'}  {bits:<28} "
                f"{f.time_us:7.1f} us each  {f.cycle_time_us:8.1f} us/cycle"
            )
        lines.append(
            f"  total {self.cycle_time_us:.1f} us per {1e6 / self.rate_hz:.0f} us cycle = {self.load_pct:.1f} % load"
        )
        return "\n".join(lines)


def _frame(name: str, n: int, length: int, channel: ChannelConfig, fd: bool) -> FrameLoad:
    brs = fd and channel.brs
    bits = frame_bits(length, fd=fd, brs=brs)
    return FrameLoad(name, n, length, fd, bits, 1e6 * bits.time_s(channel.bitrate, channel.dbitrate))


def channel_load(
    channel: ChannelConfig, drives: Sequence[DriveConfig], imu: ImuConfig | None, rate_hz: float
) -> ChannelLoad:
    """Worst-case frames of one cycle on `channel` (drives and imu: those on this channel)."""
    fd = channel.fd
    cia = [d for d in drives if d.protocol == "cia402"]
    mits = [d for d in drives if d.protocol == "mit"]
    layout = cia402.layout_for(fd)
    frames: list[FrameLoad] = []
    if cia or imu is not None:
        frames.append(_frame("SYNC", 1, 0, channel, fd))
    if cia:
        for f in layout.tpdo + layout.rpdo:
            frames.append(_frame(f.name, len(cia), f.size, channel, fd))
    if imu is not None:
        frames.append(_frame("IMU", 1, imu_codec.IMU_LEN, channel, fd))
    if mits:
        frames.append(_frame("MIT command", len(mits), mit.COMMAND_LEN, channel, False))
        frames.append(_frame("MIT reply", len(mits), mit.REPLY_LEN, channel, False))
    return ChannelLoad(channel, rate_hz, tuple(frames))


def layout_load(cfg: CanConfig) -> tuple[ChannelLoad, ...]:
    return tuple(
        channel_load(c, cfg.drives_on(c.name), cfg.imu if cfg.imu and cfg.imu.channel == c.name else None, cfg.rate_hz)
        for c in cfg.channels
    )


class BusBudgetError(CanConfigError):
    """A layout's worst-case load exceeds the threshold; the message says what would fit."""


def max_drives(
    channel: ChannelConfig, rate_hz: float, max_load_pct: float, with_imu: bool, protocol: str = "cia402"
) -> int:
    """Most drives of `protocol` one channel carries at `rate_hz` under `max_load_pct` (with SYNC/IMU)."""

    def probe(n: int) -> float:
        ds = [DriveConfig("", channel.name, i + 1, protocol, 1, 0.0, 1.0, 1.0, 0.0, 0.0) for i in range(n)]
        return channel_load(channel, ds, ImuConfig(channel.name, 127) if with_imu else None, rate_hz).load_pct

    n = 0
    while n < 126 and probe(n + 1) <= max_load_pct:
        n += 1
    return n


def what_would_fit(load: ChannelLoad, max_load_pct: float, with_imu: bool) -> str:
    """The alternatives a refused layout has: fewer drives per bus, a lower rate, CAN FD."""
    c = load.channel
    protocols = {f.name for f in load.frames}
    protocol = "mit" if "MIT command" in protocols and "TPDO1" not in protocols else "cia402"
    n_now = max((f.per_cycle for f in load.frames if f.name in ("TPDO1", "MIT command")), default=0)
    parts = []
    n_fit = max_drives(c, load.rate_hz, max_load_pct, with_imu, protocol)
    parts.append(f"at most {n_fit} drive(s) on this bus at {load.rate_hz:g} Hz")
    rate_fit = max_load_pct / 100.0 / (load.cycle_time_us * 1e-6)
    parts.append(f"these {n_now} drive(s) at <= {math.floor(rate_fit)} Hz")
    if not c.fd and protocol == "cia402":
        fd = ChannelConfig(c.name, c.interface, True, max(c.bitrate, 1_000_000), 5_000_000)
        n_fd = max_drives(fd, load.rate_hz, max_load_pct, with_imu, protocol)
        parts.append(f"CAN FD {fd.bitrate}/{fd.dbitrate} bit/s (up to {n_fd} drive(s) per bus at {load.rate_hz:g} Hz)")
    return "; or ".join(parts)


def check_budget(cfg: CanConfig) -> tuple[ChannelLoad, ...]:
    """All channels' loads; raises BusBudgetError naming the first channel over `max_load_pct`."""
    loads = layout_load(cfg)
    for load in loads:
        if load.load_pct > cfg.max_load_pct:
            with_imu = any(f.name == "IMU" for f in load.frames)
            raise BusBudgetError(
                f"[can] layout over budget: channel {load.channel.name!r} needs {load.load_pct:.1f} % of the bus "
                f"(worst case, {load.cycle_time_us:.0f} us of frames per {1e6 / load.rate_hz:.0f} us cycle) "
                f"> max_load_pct = {cfg.max_load_pct:g} %. What would fit: "
                f"{what_would_fit(load, cfg.max_load_pct, with_imu)}"
            )
    return loads
