"""A CAN database of every frame the stack puts on the bus for one configured robot, for cantools,
SavvyCAN, CANalyzer or `candump | cantools decode` users: built as cantools database objects and
written by cantools as DBC, KCD or SYM.

Signals are scaled to joint-side SI units with the same factors as the codecs (`Cia402Scaling`,
`MitScaling`, the IMU's µrad), so a tool decodes a frame to the values the stack itself would.
MIT replies of several motors share a COB-ID; they are one multiplexed message (byte 0 = motor id).
One database describes one bus: when two channels use the same COB-ID, export them one channel at a
time. Every export is loaded back by cantools before it is returned (`export`).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Sequence

import cantools
from cantools.database.can import Database, Message, Node, Signal
from cantools.database.can.formats.dbc import DbcAttribute, DbcAttributeDefinition, DbcSpecifics
from cantools.database.conversion import BaseConversion

from amber_hil.drivers import cia402, imu, mit
from amber_hil.drivers.config import CanConfig, ChannelConfig, DriveConfig

FORMATS = ("dbc", "kcd", "sym")
# What each format keeps of a CAN FD layout as cantools 45 writes it (loaded back and checked here).
FD_MARKED = {"dbc": True, "kcd": False, "sym": False}


class DbcError(ValueError):
    """The requested database cannot describe the layout (e.g. one COB-ID on two channels)."""


def _sig(
    name: str,
    start: int,
    length: int,
    little: bool,
    signed: bool,
    factor: float,
    offset: float,
    unit: str,
    receivers: Sequence[str],
    choices: dict[int, str] | None = None,
    *,
    multiplexer: bool = False,
    mux_id: int | None = None,
    mux_signal: str | None = None,
) -> Signal:
    raw_lo, raw_hi = (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1)
    a, b = raw_lo * factor + offset, raw_hi * factor + offset
    return Signal(
        name=name,
        start=start,
        length=length,
        byte_order="little_endian" if little else "big_endian",
        is_signed=signed,
        conversion=BaseConversion.factory(scale=factor, offset=offset, choices=choices),
        minimum=min(a, b),
        maximum=max(a, b),
        unit=unit or None,
        receivers=list(receivers),
        is_multiplexer=multiplexer,
        multiplexer_ids=None if mux_id is None else [mux_id],
        multiplexer_signal=mux_signal,
    )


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
        return [
            (f"{j}_position", 15, 16, *pos, "rad"),
            (f"{j}_velocity", 31, 12, *vel, "rad/s"),
            (f"{j}_torque", 35, 12, *tq, "N.m"),
        ]
    kpf, kpo = lin(r.kp_min, r.kp_max, mit.KP_BITS)
    kdf, kdo = lin(r.kd_min, r.kd_max, mit.KD_BITS)
    return [
        (f"{j}_position", 7, 16, *pos, "rad"),
        (f"{j}_velocity", 23, 12, *vel, "rad/s"),
        (f"{j}_kp", 27, 12, kpf, kpo, "N.m/rad"),
        (f"{j}_kd", 47, 12, kdf, kdo, "N.m.s/rad"),
        (f"{j}_torque", 51, 12, *tq, "N.m"),
    ]


def _byte(
    name: str, start: int, receivers: Sequence[str], choices: dict[int, str] | None = None, length: int = 8
) -> Signal:
    return _sig(name, start, length, True, False, 1.0, 0.0, "", receivers, choices)


def database(cfg: CanConfig, channels: Sequence[str] | None = None) -> Database:
    """The cantools database for the named channels (default: all; refused if their COB-IDs collide)."""
    names = list(channels) if channels else [c.name for c in cfg.channels]
    chans = [cfg.channel(n) for n in names]
    nodes = ["MASTER"] + [d.joint for d in cfg.drives if d.channel in names]
    if cfg.imu is not None and cfg.imu.channel in names:
        nodes.append("IMU")
    messages: dict[int, Message] = {}
    owner: dict[int, str] = {}

    def add(
        cob: int,
        name: str,
        size: int,
        sender: str,
        signals: Iterable[Signal],
        channel: ChannelConfig,
        fd: bool | None = None,
    ) -> None:
        if cob in messages:
            if messages[cob].name != name:
                raise DbcError(
                    f"COB-ID 0x{cob:03X} is used on channels {owner[cob]!r} and {channel.name!r}: "
                    f"export one channel at a time (--channel {owner[cob]} / --channel {channel.name})"
                )
            return  # SYNC/NMT: the same frame on every channel, one message
        owner[cob] = channel.name
        messages[cob] = Message(
            frame_id=cob,
            name=name,
            length=size,
            signals=list(signals),
            senders=[sender],
            is_fd=channel.fd if fd is None else fd,
        )

    nmt_commands = {c.value: c.name.lower() for c in cia402.NmtCommand}
    nmt_states = {s.value: s.name.lower() for s in cia402.NmtState}
    controlwords = {v: c.name.lower() for c, v in cia402.COMMAND_CONTROLWORD.items()}
    for ch in chans:
        drives = cfg.drives_on(ch.name)
        cia = [d for d in drives if d.protocol == "cia402"]
        chan_imu = cfg.imu if cfg.imu is not None and cfg.imu.channel == ch.name else None
        if cia or chan_imu:
            add(cia402.SYNC_ID, "SYNC", 0, "MASTER", [], ch)
            add(
                cia402.NMT_ID,
                "NMT",
                2,
                "MASTER",
                [_byte("nmt_command", 0, [], nmt_commands), _byte("nmt_node", 8, [])],
                ch,
            )
        layout = cia402.layout_for(ch.fd)
        for d in cia:
            j, n = d.joint, d.node_id
            for frames, sender, receiver in ((layout.tpdo, j, "MASTER"), (layout.rpdo, "MASTER", j)):
                for f in frames:
                    sigs, bit = [], 0
                    for fld in f.fields:
                        factor, offset, unit = _pdo_scale(fld, d)
                        choices = controlwords if fld is cia402.CONTROLWORD else None
                        sigs.append(
                            _sig(
                                f"{j}_{fld.name}",
                                bit,
                                8 * fld.size,
                                True,
                                fld.signed,
                                factor,
                                offset,
                                unit,
                                [receiver],
                                choices,
                            )
                        )
                        bit += 8 * fld.size
                    add(f.cob_id(n), f"{f.name}_{j}", f.size, sender, sigs, ch)
            add(
                cia402.EMCY_BASE + n,
                f"EMCY_{j}",
                8,
                j,
                [
                    _byte(f"{j}_error_code", 0, ["MASTER"], length=16),
                    _byte(f"{j}_error_register", 16, ["MASTER"]),
                    _byte(f"{j}_vendor", 24, ["MASTER"], length=40),
                ],
                ch,
            )
            add(
                cia402.HEARTBEAT_BASE + n,
                f"HEARTBEAT_{j}",
                1,
                j,
                [_byte(f"{j}_nmt_state", 0, ["MASTER"], nmt_states)],
                ch,
            )
        mits = [d for d in drives if d.protocol == "mit"]
        for d in mits:
            sigs = [
                _sig(name, start, length, False, False, fac, off, unit, [d.joint])
                for name, start, length, fac, off, unit in _mit_fields(d, reply=False)
            ]
            add(d.node_id, f"MIT_COMMAND_{d.joint}", mit.COMMAND_LEN, "MASTER", sigs, ch, fd=False)
        for reply_id in sorted({d.reply_id for d in mits}):
            group = [d for d in mits if d.reply_id == reply_id]
            sigs = [_sig("motor_id", 0, 8, True, False, 1.0, 0.0, "", ["MASTER"], multiplexer=True)]
            for d in group:
                sigs += [
                    _sig(
                        name,
                        start,
                        length,
                        False,
                        False,
                        fac,
                        off,
                        unit,
                        ["MASTER"],
                        mux_id=d.node_id,
                        mux_signal="motor_id",
                    )
                    for name, start, length, fac, off, unit in _mit_fields(d, reply=True)
                ]
            add(reply_id, f"MIT_REPLY_{reply_id:03X}", mit.REPLY_LEN, group[0].joint, sigs, ch, fd=False)
        if chan_imu is not None:
            add(
                imu.imu_cob_id(chan_imu.node_id),
                "IMU",
                imu.IMU_LEN,
                "IMU",
                [
                    _sig("imu_pitch", 0, 32, True, True, 1e-6, 0.0, "rad", ["MASTER"]),
                    _sig("imu_pitch_rate", 32, 32, True, True, 1e-6, 0.0, "rad/s", ["MASTER"]),
                ],
                ch,
            )
    specifics = None
    if any(c.fd for c in chans):
        # A DBC marks a CAN FD bus with BusType "CAN FD"; cantools' writer then gives every FD message its
        # VFrameFormat (StandardCAN_FD), which tools read to send and decode 12-byte frames as FD.
        bus_type = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
        specifics = DbcSpecifics(
            attributes=OrderedDict(BusType=DbcAttribute("CAN FD", bus_type)),
            attribute_definitions=OrderedDict(BusType=bus_type),
        )
    return Database(
        messages=[messages[cob] for cob in sorted(messages)],
        nodes=[Node(n) for n in nodes],
        version="",
        dbc_specifics=specifics,
    )


def export(cfg: CanConfig, channels: Sequence[str] | None = None, fmt: str = "dbc") -> str:
    """The database as cantools writes it in `fmt` (dbc, kcd, sym), after loading it back with cantools
    and checking that it holds every message with the same signals (a writer that drops one is an error)."""
    if fmt not in FORMATS:
        raise DbcError(f"--format {fmt!r}: cantools writes {', '.join(FORMATS)}")
    db = database(cfg, channels)
    text = {"dbc": db.as_dbc_string, "kcd": db.as_kcd_string, "sym": db.as_sym_string}[fmt]()
    back = cantools.database.load_string(text, database_format=fmt, strict=True)
    for msg in db.messages:
        got = back.get_message_by_frame_id(msg.frame_id)
        if got.length != msg.length or {s.name for s in got.signals} != {s.name for s in msg.signals}:
            raise DbcError(f"cantools' {fmt.upper()} writer did not keep message {msg.name} (0x{msg.frame_id:03X})")
    return text


def dbc_text(cfg: CanConfig, channels: Sequence[str] | None = None) -> str:
    """The DBC for the named channels (default: all)."""
    return export(cfg, channels, "dbc")
