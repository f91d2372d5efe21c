"""Property-based fuzz of the master (ActuatorBus): random and mutated frames among the drives' own.

Each example runs a few cycles on python-can's virtual bus: the test plays every drive and the IMU
(their genuine TPDOs, a position walking within the speed bound) and a stranger who sends random
frames, corrupted copies of the genuine ones, out-of-range positions, impossible statuswords,
duplicates, NMT / SYNC / commands, EMCYs and heartbeats, before, between and after the drives'
frames. An oracle written from the documented rules (the PDO mapping of docs/drives.md, CiA 402 state
coding, the speed-bound rule of drivers.actuator_bus) says which counter every frame belongs to; the
master's counters must equal it exactly, and the feedback must be the frames the oracle accepted.
The clock is the test's (one period per cycle), so the position rule is deterministic.
"""

from __future__ import annotations

import copy
import itertools
import struct
import time

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amber_hil.config import can_config, read_robot_document, validate_robot_file
from amber_hil.drivers import cia402, lockstep
from amber_hil.drivers.actuator_bus import PLAUSIBLE_SPEED_FACTOR, POSITION_SLACK_RAD, ActuatorBus
from amber_hil.drivers.bus import open_buses

RAW = read_robot_document().doc
_ns = itertools.count()
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
COUNTERS = (
    "frames_rx",
    "unknown",
    "bad_length",
    "late",
    "duplicate",
    "bad_statusword",
    "position_jump",
    "foreign_nmt",
    "foreign_sync",
    "foreign_command",
    "emcy",
    "feedback",
    "heartbeat",
    "echo",
    "error_frames",
)


def statusword_has_a_state(word: int) -> bool:
    """CiA 402 "state coding" of 0x6041 (bits 0-3, 5, 6), written out independently of the codec."""
    return (word & 0x4F) in (0x00, 0x40, 0x0F, 0x08) or (word & 0x6F) in (0x21, 0x23, 0x27, 0x07)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Oracle:
    """What the documented rules say each frame is, cycle by cycle."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.period = 1.0 / cfg.rate_hz
        self.count = {c.name: dict.fromkeys(COUNTERS, 0) for c in cfg.channels}
        self.ids: dict[tuple[str, int], tuple] = {}
        self.layout = {}
        for i, d in enumerate(cfg.drives):
            layout = cia402.layout_for(cfg.channel(d.channel).fd)
            self.layout[i] = layout
            for part, f in enumerate(layout.tpdo):
                self.ids[(d.channel, f.cob_id(d.node_id))] = ("tpdo", i, part)
            for f in layout.rpdo:
                self.ids[(d.channel, f.cob_id(d.node_id))] = ("command", i, 0)
            self.ids[(d.channel, 0x600 + d.node_id)] = ("command", i, 0)
            self.ids[(d.channel, 0x080 + d.node_id)] = ("emcy", i, 0)
            self.ids[(d.channel, 0x700 + d.node_id)] = ("heartbeat", i, 0)
        imu = cfg.imu
        self.ids[(imu.channel, 0x180 + imu.node_id)] = ("imu", None, 0)
        self.ids[(imu.channel, 0x080 + imu.node_id)] = ("emcy", None, 0)
        self.ids[(imu.channel, 0x700 + imu.node_id)] = ("heartbeat", None, 0)
        for c in cfg.channels:
            self.ids[(c.name, 0x000)] = ("nmt", None, 0)
            self.ids[(c.name, 0x080)] = ("sync", None, 0)
        # The lockstep plant's served frame (docs/drives.md): on every channel the master sends SYNC on,
        # counted apart from the robot's traffic (never in frames_rx), its length still checked.
        sync_channels = {d.channel for d in cfg.drives if d.protocol == "cia402"} | {imu.channel}
        for name in sync_channels:
            self.ids[(name, lockstep.SERVED_ID)] = ("served", None, 0)
        n = len(cfg.drives)
        self.jump_rate = [PLAUSIBLE_SPEED_FACTOR * cfg.velocity_limit_rad_s * d.counts_per_rad for d in cfg.drives]
        self.slack = [POSITION_SLACK_RAD * d.counts_per_rad for d in cfg.drives]
        self.ref = [None] * n  # (position counts, cycle, time) of the last accepted position
        self.accepted = [dict() for _ in range(n)]  # slot -> value of the cycle's accepted parts
        self.filled = [0] * n
        self.imu_done = False
        self.window = False
        self.cycle = 0
        self.fresh = [False] * n
        self.values = [None] * n  # the accepted (word, position, velocity, torque) of the last complete cycle
        self.late = [False] * n  # that cycle's feedback was the drive's late answer to the SYNC before
        # A drive's answer after its window: the plausible parts, and whether they made a whole one
        # when the next window opened (the master uses it if that window brings nothing of the drive).
        self.late_parts = [dict() for _ in range(n)]
        self.late_filled = [0] * n
        self.late_ready = [False] * n

    def open(self) -> None:
        self.window = True
        self.filled = [0] * len(self.filled)
        self.imu_done = False
        for i, layout in self.layout.items():
            self.late_ready[i] = self.late_filled[i] == (1 << len(layout.tpdo)) - 1
            self.late_filled[i] = 0

    def close(self) -> None:
        for i, layout in self.layout.items():
            full = (1 << len(layout.tpdo)) - 1
            self.fresh[i] = self.filled[i] == full
            self.late[i] = not self.fresh[i] and self.late_ready[i] and self.filled[i] == 0
            if self.fresh[i] or self.late[i]:
                a = self.accepted[i] if self.fresh[i] else self.late_parts[i]
                self.values[i] = (a["word"], a["position"], a["velocity"], a["torque"])
                self.fresh[i] = True
            self.late_ready[i] = False
        self.window = False
        self.cycle += 1

    def frame(self, channel: str, msg: can.Message, now: float) -> str:
        kind = self._kind(channel, msg, now)
        count = self.count[channel]
        if kind == "served":
            return kind  # counted by the master as served / served_stale, not in COUNTERS
        if kind == "served_bad_length":
            count["bad_length"] += 1
            return kind
        count[kind] += 1
        if kind != "error_frames":
            count["frames_rx"] += 1
        return kind

    def _kind(self, channel: str, msg: can.Message, now: float) -> str:
        if msg.is_error_frame:
            return "error_frames"
        if msg.is_extended_id or msg.is_remote_frame:
            return "unknown"
        entry = self.ids.get((channel, msg.arbitration_id))
        if entry is None:
            return "unknown"
        what, i, part = entry
        data = bytes(msg.data)
        if what in ("nmt", "sync", "command"):
            return "foreign_" + what
        if what == "served":
            return "served" if len(data) == lockstep.SERVED_LEN else "served_bad_length"
        if what == "emcy":
            return "emcy" if len(data) == 8 else "bad_length"
        if what == "heartbeat":
            return "heartbeat" if len(data) == 1 else "bad_length"
        if what == "imu":
            if len(data) != 8:
                return "bad_length"
            if not self.window:
                return "late"
            if self.imu_done:
                return "duplicate"
            self.imu_done = True
            return "feedback"
        frame = self.layout[i].tpdo[part]
        if len(data) != frame.size:
            return "bad_length"
        if not self.window:
            if not self.late_filled[i] & (1 << part) and self._plausible(i, values := self._values(frame, data), now):
                self.late_parts[i].update(values)
                self.late_filled[i] |= 1 << part
            return "late"
        if self.filled[i] & (1 << part):
            return "duplicate"
        values = self._values(frame, data)
        if "word" in values and not statusword_has_a_state(values["word"]):
            return "bad_statusword"
        if "position" in values:
            if not self._plausible(i, values, now):
                return "position_jump"
            self.ref[i] = (values["position"], self.cycle, now)
        self.accepted[i].update(values)
        self.filled[i] |= 1 << part
        return "feedback"

    @staticmethod
    def _values(frame, data: bytes) -> dict[str, int]:
        return dict(zip((_slot(f) for f in frame.fields), frame.struct.unpack(data)))

    def _plausible(self, i: int, values: dict[str, int], now: float) -> bool:
        """The master's checks of a TPDO's statusword and position (against the last accepted one)."""
        if "word" in values and not statusword_has_a_state(values["word"]):
            return False
        ref = self.ref[i]
        if "position" not in values or ref is None:
            return True
        position, cycle, t = ref
        dt = (self.cycle - cycle) * self.period
        waited = now - t
        return abs(values["position"] - position) <= self.jump_rate[i] * (waited if waited > dt else dt) + self.slack[i]


def _slot(f: cia402.PdoField) -> str:
    return {
        cia402.STATUSWORD: "word",
        cia402.POSITION_ACTUAL: "position",
        cia402.VELOCITY_ACTUAL: "velocity",
        cia402.TORQUE_ACTUAL: "torque",
    }[f]


def _config(fd: bool):
    raw = copy.deepcopy(RAW)
    for c in raw["can"]["channels"]:
        c["interface"] = "virtual"
        if not fd:
            c["fd"] = False
            c.pop("dbitrate")
    if not fd:
        raw["can"]["rate_hz"] = 100
    return can_config(validate_robot_file(raw, lambda loc: "robot.toml"))


OE_WORD = cia402.encode_statusword(cia402.State.OPERATION_ENABLED)
FED = {"frames": 0, "injected": 0, "examples": 0, "cycles": 0}


def _genuine(cfg, i: int, position: int, velocity: int, torque: int, word: int = OE_WORD) -> list[can.Message]:
    d = cfg.drives[i]
    fd = cfg.channel(d.channel).fd
    frames = cia402.Cia402Frames(d.node_id, fd)
    return [copy.deepcopy(m) for m in frames.tpdo_messages(cia402.PdoValues(word, position, velocity, torque))]


@st.composite
def injected_frame(draw, cfg, oracle: Oracle, genuine: list[tuple[str, can.Message]]):
    """One stranger's frame: random, on a known id, or a corrupted copy of a genuine one."""
    channels = [c.name for c in cfg.channels]
    how = draw(st.sampled_from(("random", "known_id", "mutated", "position", "statusword", "copy", "flags")))
    if how in ("mutated", "position", "statusword", "copy") and genuine:
        channel, base = draw(st.sampled_from(genuine))
        data = bytearray(base.data)
        if how == "mutated":
            for _ in range(draw(st.integers(1, 4))):
                op = draw(st.sampled_from(("flip", "byte", "truncate", "extend")))
                if op == "flip" and data:
                    k = draw(st.integers(0, len(data) * 8 - 1))
                    data[k // 8] ^= 1 << (k % 8)
                elif op == "byte" and data:
                    data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
                elif op == "truncate" and data:
                    data = data[: draw(st.integers(0, len(data) - 1))]
                else:
                    data += bytes(draw(st.integers(1, 4)))
        elif how == "position" and len(data) >= 6 and base.arbitration_id < 0x280:  # TPDO1: bytes 2..5
            if draw(st.booleans()):  # anywhere in the i32 range
                counts = draw(st.integers(-(2**31), 2**31 - 1))
            else:  # near the speed bound's allowance: either side of it
                one_cycle = int(max(oracle.jump_rate) * oracle.period + max(oracle.slack))
                counts = struct.unpack("<i", bytes(data[2:6]))[0] + draw(st.integers(-3 * one_cycle, 3 * one_cycle))
                counts = max(-(2**31), min(2**31 - 1, counts))
            data[2:6] = struct.pack("<i", counts)
        elif how == "statusword" and base.arbitration_id < 0x280:
            data[0:2] = struct.pack("<H", draw(st.integers(0, 0xFFFF)))
        return channel, can.Message(
            arbitration_id=base.arbitration_id, data=bytes(data), is_fd=base.is_fd, is_extended_id=False
        )
    channel = draw(st.sampled_from(channels))
    fd = cfg.channel(channel).fd
    lengths = FD_LENGTHS if fd else tuple(range(9))
    data = draw(st.binary(min_size=0, max_size=64))
    data = data[: draw(st.sampled_from(lengths))]
    if how == "known_id":
        cob = draw(st.sampled_from(sorted(cob for ch, cob in oracle.ids if ch == channel)))
    else:
        cob = draw(st.integers(0, 0x7FF))
    if how == "flags":
        flag = draw(st.sampled_from(("extended", "remote", "error")))
        if flag == "extended":
            return channel, can.Message(
                arbitration_id=draw(st.integers(0, 0x1FFFFFFF)), data=data, is_fd=fd, is_extended_id=True
            )
        if flag == "remote":
            return channel, can.Message(arbitration_id=cob, is_remote_frame=True, dlc=len(data), is_extended_id=False)
        return channel, can.Message(is_error_frame=True, is_extended_id=False)
    return channel, can.Message(arbitration_id=cob, data=data, is_fd=fd, is_extended_id=False)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(fd=st.booleans(), data=st.data())
def _fuzz_master(fd: bool, data) -> None:
    cfg = _config(fd)
    ns = f"fuzz{next(_ns)}-{time.monotonic_ns()}-"
    master_buses = open_buses(cfg, "virtual", ns)
    wire = open_buses(cfg, "virtual", ns)
    clock = Clock()
    master = ActuatorBus(cfg, master_buses, clock=clock, served_frames=True)
    oracle = Oracle(cfg)
    n = len(cfg.drives)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    # The drives' own positions walk at up to half the speed bound.
    position = [int(v) for v in rng.integers(-(10**6), 10**6, n)]
    step = [int(0.5 * oracle.jump_rate[i] * oracle.period) for i in range(n)]
    pending_between: list[tuple[str, can.Message]] = []
    fed = 0
    try:
        for _ in range(data.draw(st.integers(1, 6))):
            clock.t += oracle.period
            for channel, msg in pending_between:  # drained by send_sync before the windows open
                oracle.frame(channel, msg, clock.t)
            master.send_sync()
            oracle.open()
            genuine: list[tuple[str, can.Message]] = []
            for i in range(n):
                position[i] += int(rng.integers(-step[i], step[i] + 1))
                if data.draw(st.integers(0, 9)) == 0:
                    continue  # this drive's frames are lost this cycle
                channel = cfg.drives[i].channel
                tq = int(rng.integers(-1000, 1000))
                genuine += [(channel, m) for m in _genuine(cfg, i, position[i], int(rng.integers(-9999, 9999)), tq)]
            genuine.append((cfg.imu.channel, cia402_imu(cfg, rng)))
            stranger = data.draw(st.lists(injected_frame(cfg, oracle, genuine), max_size=12))
            where = data.draw(st.lists(st.integers(0, len(genuine)), min_size=len(stranger), max_size=len(stranger)))
            order = list(genuine)
            for k, frame in sorted(zip(where, stranger), key=lambda x: -x[0]):
                order.insert(k, frame)
            for channel, msg in order:
                wire[channel].send(msg)
                oracle.frame(channel, msg, clock.t)
            master.drain()
            fb = master.collect(clock.t - 1.0)  # everything is queued already: close the windows now
            oracle.close()
            pending_between = data.draw(st.lists(injected_frame(cfg, oracle, genuine), max_size=3))
            for channel, msg in pending_between:
                wire[channel].send(msg)
            fed += len(order) + len(pending_between)
            FED["injected"] += len(stranger) + len(pending_between)
            FED["cycles"] += 1
            for b in wire.values():  # the master's SYNCs
                while b.recv(0.0) is not None:
                    pass
            for name in master.channel_names:
                got = master.counters[name].as_dict()
                assert {k: got[k] for k in COUNTERS} == oracle.count[name], name
            for i in range(n):
                assert bool(fb.fresh[i]) == oracle.fresh[i], i
                if oracle.fresh[i]:
                    word, counts, velocity, torque = oracle.values[i]
                    s = cia402.Cia402Scaling.from_drive(cfg.drives[i])
                    assert int(fb.statusword[i]) == word and statusword_has_a_state(word)
                    # a late answer is carried one period forward at its own velocity
                    ahead = s.counts_to_velocity(velocity) * oracle.period if oracle.late[i] else 0.0
                    assert fb.position[i] == s.counts_to_position(counts) + ahead
                    assert fb.velocity[i] == s.counts_to_velocity(velocity)
                    assert fb.torque[i] == s.permille_to_torque(torque)
        clock.t += oracle.period
        for channel, msg in pending_between:
            oracle.frame(channel, msg, clock.t)
        master.drain()
        for name in master.channel_names:
            got = master.counters[name].as_dict()
            assert {k: got[k] for k in COUNTERS} == oracle.count[name], name
        foreign = sum(
            oracle.count[c][k] for c in oracle.count for k in ("foreign_nmt", "foreign_sync", "foreign_command")
        )
        assert (master.intrusion is not None) == (foreign > 0)
    finally:
        for b in (*master_buses.values(), *wire.values()):
            b.shutdown()
    FED["frames"] += fed
    FED["examples"] += 1


def cia402_imu(cfg, rng) -> can.Message:
    from amber_hil.drivers.imu import ImuFrames

    frames = ImuFrames(cfg.imu.node_id, cfg.channel(cfg.imu.channel).fd)
    return copy.deepcopy(frames.encode(float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-2, 2))))


def test_fuzzed_frames_never_raise_and_each_is_counted_where_the_rules_say():
    for k in FED:
        FED[k] = 0
    _fuzz_master()
    print(
        f"\nmaster fuzz: {FED['frames']} frames fed ({FED['injected']} from the stranger) in {FED['cycles']} cycles "
        f"of {FED['examples']} examples"
    )
    assert FED["examples"] >= 50 and FED["injected"] >= 500
