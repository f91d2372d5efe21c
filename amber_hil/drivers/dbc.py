"""A DBC of every frame the stack puts on the bus for one configured robot, written as text (no
runtime dependency), for cantools, SavvyCAN or `candump | cantools decode` users.

Signals are scaled to joint-side SI units with the same factors as the codecs (`Cia402Scaling`,
`MitScaling`, the IMU's µrad), so a tool decodes a frame to the values the stack itself would.
MIT replies of several motors share a COB-ID; they are one multiplexed message (byte 0 = motor id).
One DBC describes one bus: when two channels use the same COB-ID, export them one channel at a time.
"""

from __future__ import annotations

from typing import Iterable, Sequence

from amber_hil.drivers import cia402, imu, mit
from amber_hil.drivers.config import CanConfig, ChannelConfig, DriveConfig

_FRAME_FORMATS = ["StandardCAN", "ExtendedCAN", "reserved", "J1939PG"] + ["reserved"] * 10 + [
    "StandardCAN_FD", "ExtendedCAN_FD",
]
STANDARD_FD = 14


class DbcError(ValueError):
    """The requested DBC cannot describe the layout (e.g. one COB-ID on two channels)."""


def _sig(name: str, start: int, length: int, little: bool, signed: bool, factor: float, offset: float,
         unit: str, receivers: str, mux: str = "") -> str:
    order = 1 if little else 0
    sign = "-" if signed else "+"
    raw_lo, raw_hi = ((-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1))
    a, b = raw_lo * factor + offset, raw_hi * factor + offset
    lo, hi = min(a, b), max(a, b)
    m = f" {mux}" if mux else ""
    return (f' SG_ {name}{m} : {start}|{length}@{order}{sign} ({factor!r},{offset!r}) [{lo!r}|{hi!r}] '
            f'"{unit}" {receivers}')


def _pdo_scale(field: cia402.PdoField, d: DriveConfig) -> tuple[float, float, str]:
    if field in (cia402.TARGET_POSITION, cia402.POSITION_ACTUAL):
        return d.direction / d.counts_per_rad, d.offset_rad, "rad"
    if field in (cia402.VELOCITY_OFFSET, cia402.VELOCITY_ACTUAL):
        return d.direction / d.counts_per_rad, 0.0, "rad/s"
    if field in (cia402.TORQUE_OFFSET, cia402.TORQUE_ACTUAL):
        return d.direction * d.rated_torque_nm / 1000.0, 0.0, "N.m"
    return 1.0, 0.0, ""


def _mit_fields(d: DriveConfig, reply: bool) -> list[tuple[str, int, int, float, float, str]]:
    """(signal, Motorola start bit, length, factor, offset, unit) per MIT field, joint side."""
    r, s = d.mit_ranges, d.direction
    def lin(lo, hi, bits):
        return (hi - lo) / ((1 << bits) - 1), lo

    pf, po = lin(r.p_min, r.p_max, mit.P_BITS)
    vf, vo = lin(r.v_min, r.v_max, mit.V_BITS)
    tf, to = lin(r.t_min, r.t_max, mit.T_BITS)
    pos = (s * pf, s * po + d.offset_rad)
    vel = (s * vf, s * vo)
    tq = (s * tf, s * to)
    j = d.joint
    if reply:
        return [(f"{j}_position", 15, 16, *pos, "rad"), (f"{j}_velocity", 31, 12, *vel, "rad/s"),
                (f"{j}_torque", 35, 12, *tq, "N.m")]
    kpf, kpo = lin(r.kp_min, r.kp_max, mit.KP_BITS)
    kdf, kdo = lin(r.kd_min, r.kd_max, mit.KD_BITS)
    return [(f"{j}_position", 7, 16, *pos, "rad"), (f"{j}_velocity", 23, 12, *vel, "rad/s"),
            (f"{j}_kp", 27, 12, kpf, kpo, "N.m/rad"), (f"{j}_kd", 47, 12, kdf, kdo, "N.m.s/rad"),
            (f"{j}_torque", 51, 12, *tq, "N.m")]


def dbc_text(cfg: CanConfig, channels: Sequence[str] | None = None) -> str:
    """The DBC for the named channels (default: all; refused if their COB-IDs collide)."""
    names = list(channels) if channels else [c.name for c in cfg.channels]
    chans = [cfg.channel(n) for n in names]
    nodes = ["MASTER"] + [d.joint for d in cfg.drives if d.channel in names]
    if cfg.imu is not None and cfg.imu.channel in names:
        nodes.append("IMU")
    messages: dict[int, tuple[str, list[str]]] = {}
    fd_ids: set[int] = set()
    owner: dict[int, str] = {}
    choices: list[str] = []

    def add(cob: int, name: str, size: int, sender: str, signals: Iterable[str], channel: ChannelConfig,
            fd: bool | None = None) -> None:
        if cob in messages:
            if not messages[cob][0].startswith(f"BO_ {cob} {name}:"):
                raise DbcError(
                    f"COB-ID 0x{cob:03X} is used on channels {owner[cob]!r} and {channel.name!r}: "
                    f"export one channel at a time (--channel {owner[cob]} / --channel {channel.name})"
                )
            return  # SYNC/NMT: the same frame on every channel, one message
        owner[cob] = channel.name
        messages[cob] = (f"BO_ {cob} {name}: {size} {sender}", list(signals))
        if channel.fd if fd is None else fd:
            fd_ids.add(cob)

    for ch in chans:
        drives = cfg.drives_on(ch.name)
        cia = [d for d in drives if d.protocol == "cia402"]
        chan_imu = cfg.imu if cfg.imu is not None and cfg.imu.channel == ch.name else None
        if cia or chan_imu:
            add(cia402.SYNC_ID, "SYNC", 0, "MASTER", [], ch)
            add(cia402.NMT_ID, "NMT", 2, "MASTER", [
                _sig("nmt_command", 0, 8, True, False, 1.0, 0.0, "", "Vector__XXX"),
                _sig("nmt_node", 8, 8, True, False, 1.0, 0.0, "", "Vector__XXX"),
            ], ch)
            choices.append(f'VAL_ {cia402.NMT_ID} nmt_command '
                           + " ".join(f'{c.value} "{c.name.lower()}"' for c in cia402.NmtCommand) + " ;")
        layout = cia402.layout_for(ch.fd)
        for d in cia:
            j, n = d.joint, d.node_id
            for direction, frames, sender, receiver in (("tx", layout.tpdo, j, "MASTER"), ("rx", layout.rpdo, "MASTER", j)):
                for f in frames:
                    sigs, bit = [], 0
                    for fld in f.fields:
                        factor, offset, unit = _pdo_scale(fld, d)
                        sigs.append(_sig(f"{j}_{fld.name}", bit, 8 * fld.size, True, fld.signed, factor, offset,
                                         unit, receiver))
                        if fld is cia402.CONTROLWORD:
                            choices.append(f'VAL_ {f.cob_id(n)} {j}_controlword '
                                           + " ".join(f'{v} "{c.name.lower()}"' for c, v in cia402.COMMAND_CONTROLWORD.items())
                                           + " ;")
                        bit += 8 * fld.size
                    add(f.cob_id(n), f"{f.name}_{j}", f.size, sender, sigs, ch)
            add(cia402.EMCY_BASE + n, f"EMCY_{j}", 8, j, [
                _sig(f"{j}_error_code", 0, 16, True, False, 1.0, 0.0, "", "MASTER"),
                _sig(f"{j}_error_register", 16, 8, True, False, 1.0, 0.0, "", "MASTER"),
                _sig(f"{j}_vendor", 24, 40, True, False, 1.0, 0.0, "", "MASTER"),
            ], ch)
            add(cia402.HEARTBEAT_BASE + n, f"HEARTBEAT_{j}", 1, j,
                [_sig(f"{j}_nmt_state", 0, 8, True, False, 1.0, 0.0, "", "MASTER")], ch)
            choices.append(f"VAL_ {cia402.HEARTBEAT_BASE + n} {j}_nmt_state "
                           + " ".join(f'{s.value} "{s.name.lower()}"' for s in cia402.NmtState) + " ;")
        mits = [d for d in drives if d.protocol == "mit"]
        for d in mits:
            sigs = [_sig(name, start, length, False, False, fac, off, unit, d.joint)
                    for name, start, length, fac, off, unit in _mit_fields(d, reply=False)]
            add(d.node_id, f"MIT_COMMAND_{d.joint}", mit.COMMAND_LEN, "MASTER", sigs, ch, fd=False)
        for reply_id in sorted({d.reply_id for d in mits}):
            group = [d for d in mits if d.reply_id == reply_id]
            sigs = [_sig("motor_id", 0, 8, True, False, 1.0, 0.0, "", "MASTER", mux="M")]
            for d in group:
                sigs += [_sig(name, start, length, False, False, fac, off, unit, "MASTER", mux=f"m{d.node_id}")
                         for name, start, length, fac, off, unit in _mit_fields(d, reply=True)]
            add(reply_id, f"MIT_REPLY_{reply_id:03X}", mit.REPLY_LEN, group[0].joint, sigs, ch, fd=False)
        if chan_imu is not None:
            add(imu.imu_cob_id(chan_imu.node_id), "IMU", imu.IMU_LEN, "IMU", [
                _sig("imu_pitch", 0, 32, True, True, 1e-6, 0.0, "rad", "MASTER"),
                _sig("imu_pitch_rate", 32, 32, True, True, 1e-6, 0.0, "rad/s", "MASTER"),
            ], ch)

    out = ['VERSION ""', "", "NS_ :", "    BA_DEF_", "    BA_", "    VAL_", "", "BS_:", "",
           "BU_: " + " ".join(nodes), ""]
    for cob in sorted(messages):
        header, sigs = messages[cob]
        out.append(header)
        out.extend(sigs)
        out.append("")
    out.append('BA_DEF_ BO_ "VFrameFormat" ENUM ' + ",".join(f'"{c}"' for c in _FRAME_FORMATS) + ";")
    out.append('BA_DEF_ "BusType" STRING ;')
    out.append('BA_DEF_DEF_ "VFrameFormat" "StandardCAN";')
    out.append('BA_DEF_DEF_ "BusType" "CAN";')
    if any(c.fd for c in chans):
        out.append('BA_ "BusType" "CAN FD";')
    for cob in sorted(fd_ids):
        out.append(f'BA_ "VFrameFormat" BO_ {cob} {STANDARD_FD};')
    out.append("")
    out.extend(dict.fromkeys(choices))
    out.append("")
    return "\n".join(out)
