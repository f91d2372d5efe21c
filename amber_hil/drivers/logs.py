"""Decode a CAN log (candump -l .log, Vector .asc, .blf, ASAM .mf4: anything `can.LogReader` reads)
into named signals, with the CiA 402 state words spelled out, using the stack's own codecs.

Formats that number their channels (.asc, .blf, .mf4 store python-can's `channel2int` of the
name, e.g. can1 -> 1) are mapped back to the configured channel of that number, so every format
decodes to the same lines as the candump text (timestamps aside: .asc and .blf readers give them
relative to the first frame)."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
from can.io.blf import BLFParseError
from can.util import channel2int

from amber_hil.drivers import cia402, imu, mit
from amber_hil.drivers.config import CanConfig


@dataclass(frozen=True)
class DecodedFrame:
    timestamp: float
    channel: str | None
    arbitration_id: int
    name: str  # e.g. "TPDO1 left_hip", "unknown"
    signals: dict[str, object]

    def line(self) -> str:
        sig = " ".join(f"{k}={_fmt(v)}" for k, v in self.signals.items())
        return f"{self.timestamp:.6f} {self.channel or '-'} 0x{self.arbitration_id:03X} {self.name} {sig}".rstrip()


def _fmt(v: object) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def spell_statusword(word: int) -> str:
    """'0x0237 OPERATION_ENABLED' plus the flags that are set (warning, target reached, ...)."""
    state = cia402.decode_statusword(word)
    flags = [
        n
        for bit, n in (
            (cia402.SW_WARNING, "warning"),
            (cia402.SW_TARGET_REACHED, "target_reached"),
            (cia402.SW_FOLLOWING_ERROR, "following_error"),
        )
        if word & bit
    ]
    return f"0x{word:04X}:{state.name}" + "".join(f"+{f}" for f in flags)


def spell_controlword(word: int) -> str:
    for command, value in cia402.COMMAND_CONTROLWORD.items():
        if word == value:
            return f"0x{word:04X}:{command.name}"
    # Not one of the canonical words: name the command its bits carry (previous word unknown here).
    command = cia402.decode_command(word, 0)
    return f"0x{word:04X}:{command.name if command else 'none'}"


class LogDecoder:
    """Names every frame of a configured robot, per channel (falls back to any channel that knows the id)."""

    def __init__(self, cfg: CanConfig) -> None:
        self.cfg = cfg
        self._tables: dict[str, dict[int, tuple]] = {}
        for ch in cfg.channels:
            t: dict[int, tuple] = {cia402.SYNC_ID: ("SYNC", None, None), cia402.NMT_ID: ("NMT", None, None)}
            for d in cfg.drives_on(ch.name):
                if d.protocol == "cia402":
                    frames = cia402.Cia402Frames(d.node_id, ch.fd)
                    scale = cia402.Cia402Scaling.from_drive(d)
                    for part, cob in enumerate(frames.tpdo_ids):
                        t[cob] = ("TPDO", d, (frames.layout.tpdo[part], scale))
                    for part, cob in enumerate(frames.rpdo_ids):
                        t[cob] = ("RPDO", d, (frames.layout.rpdo[part], scale))
                    t[cia402.EMCY_BASE + d.node_id] = ("EMCY", d, None)
                    t[cia402.HEARTBEAT_BASE + d.node_id] = ("HEARTBEAT", d, None)
                else:
                    t[d.node_id] = ("MIT_COMMAND", d, mit.MitScaling.from_drive(d))
                    t.setdefault(d.reply_id, ("MIT_REPLY", {}, None))[1][d.node_id] = d
            if cfg.imu is not None and cfg.imu.channel == ch.name:
                t[imu.imu_cob_id(cfg.imu.node_id)] = ("IMU", None, None)
            self._tables[ch.name] = t
        self._by_number = {n: ch.name for ch in cfg.channels if (n := channel2int(ch.name)) is not None}

    def channel_name(self, channel: object) -> str | None:
        """The configured channel a log's channel field names: the name itself, or its number."""
        if channel is None:
            return None
        text = str(channel)
        if text in self._tables:
            return text
        if isinstance(channel, int) or text.isdigit():
            return self._by_number.get(int(text), text)
        return text

    def _lookup(self, channel: str | None, aid: int) -> tuple | None:
        if channel in self._tables:
            return self._tables[channel].get(aid)
        for t in self._tables.values():
            if aid in t:
                return t[aid]
        return None

    def decode(self, msg: can.Message) -> DecodedFrame:
        channel = self.channel_name(msg.channel)
        aid, data = msg.arbitration_id, bytes(msg.data)
        entry = None if msg.is_extended_id or msg.is_error_frame else self._lookup(channel, aid)
        if entry is None:
            return DecodedFrame(msg.timestamp, channel, aid, "unknown", {"data": data.hex()})
        kind, d, extra = entry
        try:
            name, signals = self._signals(kind, d, extra, data)
        except (ValueError, IndexError, KeyError, struct.error) as exc:
            name, signals = f"{kind} (malformed: {exc})", {"data": data.hex()}
        return DecodedFrame(msg.timestamp, channel, aid, name, signals)

    def _signals(self, kind: str, d, extra, data: bytes) -> tuple[str, dict[str, object]]:
        if kind == "SYNC":
            return "SYNC", {}
        if kind == "NMT":
            command, node = cia402.decode_nmt(data)
            try:
                spelled = cia402.NmtCommand(command).name
            except ValueError:
                spelled = f"0x{command:02X}"
            return "NMT", {"command": spelled, "node": node}
        if kind in ("TPDO", "RPDO"):
            frame, s = extra
            values = frame.struct.unpack(data)
            out: dict[str, object] = {}
            for fld, v in zip(frame.fields, values, strict=True):
                if fld is cia402.STATUSWORD:
                    out["statusword"] = spell_statusword(v)
                elif fld is cia402.CONTROLWORD:
                    out["controlword"] = spell_controlword(v)
                elif fld in (cia402.POSITION_ACTUAL, cia402.TARGET_POSITION):
                    out[f"{fld.name}_rad"] = s.counts_to_position(v)
                elif fld in (cia402.VELOCITY_ACTUAL, cia402.VELOCITY_OFFSET):
                    out[f"{fld.name}_rad_s"] = s.counts_to_velocity(v)
                else:
                    out[f"{fld.name}_nm"] = s.permille_to_torque(v)
            return f"{frame.name} {d.joint}", out
        if kind == "EMCY":
            code, register, vendor = cia402.decode_emcy(data)
            return f"EMCY {d.joint}", {
                "error_code": f"0x{code:04X}",
                "error_register": f"0x{register:02X}",
                "vendor": vendor.hex(),
            }
        if kind == "HEARTBEAT":
            if len(data) != 1:
                raise ValueError(f"{len(data)} bytes, expected 1")
            try:
                state = cia402.NmtState(data[0]).name
            except ValueError:
                state = f"0x{data[0]:02X}"
            return f"HEARTBEAT {d.joint}", {"nmt_state": state}
        if kind == "IMU":
            if len(data) != imu.IMU_LEN:
                raise ValueError(f"{len(data)} bytes, expected {imu.IMU_LEN}")
            pitch, rate = imu.unpack_imu(data)
            return "IMU", {"pitch_rad": pitch, "pitch_rate_rad_s": rate}
        if kind == "MIT_COMMAND":
            special = mit.special_frame(data)
            if special is not None:
                return f"MIT {d.joint}", {"special": special}
            if len(data) != mit.COMMAND_LEN:
                raise ValueError(f"{len(data)} bytes, expected {mit.COMMAND_LEN}")
            p, v, kp, kd, t = mit.unpack_command(data, extra.ranges)
            return f"MIT_COMMAND {d.joint}", {
                "position_rad": extra.motor_to_position(p),
                "velocity_rad_s": extra.motor_to_velocity(v),
                "kp": kp,
                "kd": kd,
                "torque_nm": extra.motor_to_torque(t),
            }
        if len(data) != mit.REPLY_LEN:
            raise ValueError(f"{len(data)} bytes, expected {mit.REPLY_LEN}")
        drive = d[data[0]]
        s = mit.MitScaling.from_drive(drive)
        _, p, v, t = mit.unpack_reply(data, s.ranges)
        return f"MIT_REPLY {drive.joint}", {
            "position_rad": s.motor_to_position(p),
            "velocity_rad_s": s.motor_to_velocity(v),
            "torque_nm": s.motor_to_torque(t),
        }


ACCEPTED_FORMATS = (
    "candump -l text, one frame a line `(ts) iface id#data` (.log), Vector ASCII (.asc), Vector binary (.blf), "
    "ASAM MDF 4 (.mf4, with asammdf installed); python-can also reads .csv and .trc, and any of them gzipped (.gz)"
)
# What python-can's readers raise on a file that is not what its suffix says (text readers: bad
# UTF-8 or a line that does not split/parse; BLF: a bad header, a short or corrupt object).
_READER_ERRORS = (ValueError, IndexError, KeyError, struct.error, zlib.error, EOFError, BLFParseError)


class LogFormatError(ValueError):
    """The file is not a CAN log of a format python-can reads; the message names the file, what was
    found and the accepted formats."""


def _not_a_log(path: Path, found: str) -> LogFormatError:
    return LogFormatError(f"{path} is not a readable CAN log: {found}. Accepted: {ACCEPTED_FORMATS}")


def _nth_text_line(path: Path, n: int) -> tuple[int, str] | None:
    """(line number, short repr) of the n-th (0-based) non-blank line of a text file: the candump
    reader makes one frame of every non-blank line, so after n good frames it is the one it choked on."""
    with open(path, "rb") as f:
        k = 0
        for number, raw in enumerate(f, start=1):
            if raw.strip():
                if k == n:
                    text = raw.decode("utf-8", "backslashreplace").rstrip("\r\n")
                    return number, repr(text if len(text) <= 60 else text[:57] + "...")
                k += 1
    return None


def _what_was_found(path: Path, frames_read: int, exc: BaseException) -> str:
    after = f" after {frames_read} good frame(s)" if frames_read else ""
    suffix = path.suffix.lower()
    if isinstance(exc, UnicodeDecodeError):
        return f"binary data, not text{after} (byte 0x{exc.object[exc.start]:02x} is not UTF-8)"
    if isinstance(exc, BLFParseError) or suffix == ".blf":
        return f"no valid BLF data{after} (a wrong file signature, or truncated or corrupt objects)"
    if suffix == ".log":
        found = _nth_text_line(path, frames_read)
        if found is not None:
            number, line = found
            return f"line {number} {line} is not a candump line{after}"
    return f"data python-can's {suffix or 'log'} reader cannot parse{after} ({exc})"


def decode_log(path: str | Path, cfg: CanConfig) -> Iterator[DecodedFrame]:
    """Every frame of a log file, decoded. Raises ValueError for a missing file and LogFormatError
    (a ValueError) for one that is not a CAN log, naming what was found and the accepted formats."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"CAN log {path} does not exist")
    if path.is_dir():
        raise _not_a_log(path, "a directory")
    decoder = LogDecoder(cfg)
    try:
        reader = can.LogReader(path)
    except NotImplementedError as exc:
        raise _not_a_log(path, f"a format python-can cannot read here ({exc})") from None
    except ValueError as exc:
        if "No read support" not in str(exc):
            raise _not_a_log(path, _what_was_found(path, 0, exc)) from None
        ending = "".join(path.suffixes) or "(no suffix)"
        raise _not_a_log(path, f"a file name ending {ending!r}, which names no log format") from None
    except _READER_ERRORS as exc:
        raise _not_a_log(path, _what_was_found(path, 0, exc)) from None
    frames_read = 0
    with reader:
        messages = iter(reader)
        while True:
            try:
                msg = next(messages)
            except StopIteration:
                break
            except _READER_ERRORS as exc:
                raise _not_a_log(path, _what_was_found(path, frames_read, exc)) from None
            frames_read += 1
            yield decoder.decode(msg)
    if frames_read == 0:
        size = path.stat().st_size
        raise _not_a_log(path, "an empty file" if size == 0 else f"{size} bytes and no CAN frame in them")
