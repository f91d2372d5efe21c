"""The actuator bus: N drives on M channels, one cycle at a time, from the loop's own thread.

A cycle is `send_sync()` (drain what came since the last deadline, open every drive's and the IMU's
window, SYNC on each channel that has one) → `collect(deadline)` (poll until every window is
complete, the lockstep plant says the cycle is served, or the monotonic deadline passes; mark each
drive fresh or stale; convert to joint units in the preallocated `JointFeedback`) →
`send_setpoints(position, velocity, torque_offset)` (RPDOs with the controlword toward the requested
CiA 402 goal, MIT commands whose replies are collected in the next cycle). No threads, no allocation
per frame beyond python-can's own; a malformed or unknown frame never raises, it is counted.

Feedback is checked before it is used (docs/drives.md, "Frames the master checks": `bad_statusword`,
`position_jump`, `duplicate`); a rejected frame leaves the window open. A drive's complete answer that
came after its window closed (counted `late`) stands in for the next cycle's if that one brings no
frame of the drive: one period old, carried forward one period at its own velocity (`late_samples`);
the IMU's late frame likewise, its pitch carried forward at its rate.
A frame this master did not send (NMT, SYNC, drive command) sets `intrusion`; every EMCY is counted
and kept in `emcy_log`.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields

import can
import numpy as np

from amber_hil.drivers import cia402, lockstep, mit
from amber_hil.drivers import imu as imu_codec
from amber_hil.drivers.bus import FrameBatching, echoes_own_frames
from amber_hil.drivers.cia402 import State
from amber_hil.drivers.config import CanConfig
from amber_hil.drivers.feedback import JointFeedback

_TPDO, _IMU, _MIT_REPLY, _EMCY, _HEARTBEAT, _COMMAND, _SYNC, _NMT, _SERVED = range(9)
POLL_SLICE_S = 0.0002  # fallback polling of several buses that have no file descriptor (virtual)
DRAIN_LIMIT = 4096  # frames per bus per drain: a flooded bus cannot hold the loop forever
# Position plausibility: a joint does not move faster than this times its speed bound between two
# samples (the plant's drives fault at 1.5x; a random or corrupted 0x6064 jumps by thousands of rad).
PLAUSIBLE_SPEED_FACTOR = 3.0
POSITION_SLACK_RAD = 0.005  # encoder noise and quantisation on top of the speed allowance
# Own frames awaited back on a transport that echoes (udp_multicast): SYNC / NMT, and the commands
# (RPDOs, MIT frames: up to two per drive per cycle, a cycle's worth may still be in flight).
ECHO_DUE_MAX = 4
COMMAND_ECHO_DUE_MAX = 64
EMCY_LOG_MAX = 64  # EMCYs kept with their payload for the summary (all are counted)
# Statusword bits 0-6 -> whether they code a CiA 402 state (bit 4, voltage enabled, is free): a table
# lookup per frame instead of the pattern search.
_STATE_CODED = tuple(cia402.decode_statusword(bits) is not State.UNKNOWN for bits in range(0x80))


@dataclass
class ChannelCounters:
    """Per channel, since start. `echo`: our own frames seen again (udp_multicast loops them back).
    `duplicate`, `bad_statusword`, `position_jump`: feedback frames not used (module docstring);
    `foreign_nmt`, `foreign_sync`, `foreign_command`: NMT, SYNC and drive commands (RPDO, MIT command,
    SDO request) this master did not send; `emcy`: every EMCY;
    `feedback`: frames taken (TPDOs, IMU, MIT replies), `heartbeat`: heartbeats. Every received frame
    that is not an error frame is in exactly one of these counters and `unknown`, `bad_length`,
    `late`, `echo`; the lockstep plant's served frames (drivers.lockstep) are the simulator's, not
    the robot's traffic: counted apart in `served` / `served_stale`, not in `frames_rx`.
    `late_samples` counts samples, not frames: cycles whose feedback of a drive (or the IMU) was its
    late answer to the SYNC before (module docstring)."""

    frames_tx: int = 0
    frames_rx: int = 0
    unknown: int = 0
    bad_length: int = 0
    late: int = 0
    duplicate: int = 0
    bad_statusword: int = 0
    position_jump: int = 0
    foreign_nmt: int = 0
    foreign_sync: int = 0
    foreign_command: int = 0
    emcy: int = 0
    feedback: int = 0
    heartbeat: int = 0
    error_frames: int = 0
    echo: int = 0
    tx_errors: int = 0
    rx_errors: int = 0
    served: int = 0  # lockstep served frames of the latest cycle (drivers.lockstep; not in frames_rx)
    served_stale: int = 0  # served frames of an older cycle (the plant was later than the deadline)
    late_samples: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class CycleCounters:
    """How the cycles' feedback windows ended, since start: every frame in, closed by the plant's
    served frames with some frames lost, or at the deadline with frames missing."""

    complete: int = 0
    served_short: int = 0
    deadline: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class _Drive:
    __slots__ = (
        "index",
        "cfg",
        "channel",
        "cia",
        "frames",
        "scaling",
        "rx",
        "tx",
        "word_part",
        "position_part",
        "jump_counts_per_s",
        "slack_counts",
        "have_position",
        "position_cycle",
        "position_time",
        "full",
        "received",
        "window",
        "complete_at",
        "late_rx",
        "late",
        "late_at",
        "late_ready",
        "state",
        "goal",
        "previous_cw",
        "reset_allowed",
        "mit_mode",
        "mit_p",
        "mit_v",
        "mit_t",
    )

    def __init__(self, index: int, cfg, channel: int, fd: bool, brs: bool, velocity_limit: float | None) -> None:
        self.index = index
        self.cfg = cfg
        self.channel = channel
        self.cia = cfg.protocol == "cia402"
        if self.cia:
            self.frames = cia402.Cia402Frames(cfg.node_id, fd, brs)
            self.scaling = cia402.Cia402Scaling.from_drive(cfg)
            self.full = (1 << self.frames.n_tpdo) - 1
        else:
            self.frames = mit.MitFrames(cfg.node_id, cfg.reply_id)
            self.scaling = mit.MitScaling.from_drive(cfg)
            self.full = 1
        self.rx = cia402.PdoValues()  # the accepted feedback (only checked values land here)
        self.late_rx = cia402.PdoValues()  # the parts of an answer that came after the window closed
        self.tx = cia402.PdoValues()
        self.word_part = self.position_part = -1
        self.jump_counts_per_s = self.slack_counts = 0.0
        if self.cia:
            self.word_part = self.frames.tpdo_part_of(cia402.STATUSWORD)
            self.position_part = self.frames.tpdo_part_of(cia402.POSITION_ACTUAL)
            if velocity_limit is not None:
                self.jump_counts_per_s = PLAUSIBLE_SPEED_FACTOR * velocity_limit * cfg.counts_per_rad
                self.slack_counts = POSITION_SLACK_RAD * cfg.counts_per_rad
        self.have_position = False
        self.position_cycle = 0
        self.position_time = 0.0
        self.received = 0
        self.window = False
        self.complete_at = float("nan")
        self.late = 0  # parts in late_rx, since the window closed
        self.late_at = float("nan")
        self.late_ready = False  # late_rx holds a whole answer to the SYNC before this window's
        self.state = State.UNKNOWN
        self.goal = State.SWITCH_ON_DISABLED
        self.previous_cw = 0
        self.reset_allowed = False
        self.mit_mode = False
        self.mit_p = self.mit_v = self.mit_t = 0.0


class ActuatorBus:
    """Master side of every drive and the IMU. `buses` maps channel name → an open python-can bus."""

    def __init__(
        self,
        cfg: CanConfig,
        buses: Mapping[str, can.BusABC],
        clock: Callable[[], float] = time.monotonic,
        send_timeout_s: float = 0.001,
        served_frames: bool = False,
        spin_wait: bool = False,
    ) -> None:
        """`served_frames`: honour the lockstep plant's served frame (drivers.lockstep), which closes a
        cycle early. Only for the simulated plant in lockstep: on a robot, 0x7E8 is a stranger's frame
        (counted unknown), else anyone on the bus could cut the feedback window short.
        `spin_wait`: busy-poll for the feedback instead of blocking; only for a loop on a CPU of its
        own (it would starve whatever shares that CPU, a plant thread above all)."""
        missing = [c.name for c in cfg.channels if c.name not in buses]
        if missing:
            raise ValueError(f"no open bus for channel(s) {', '.join(missing)}")
        self.cfg = cfg
        self.clock = clock
        self.send_timeout_s = send_timeout_s
        self.spin_wait = spin_wait
        self.channel_names = tuple(c.name for c in cfg.channels)
        self._buses = tuple(buses[n] for n in self.channel_names)
        self.counters = {n: ChannelCounters() for n in self.channel_names}
        self._counters = tuple(self.counters[n] for n in self.channel_names)
        # A cycle's RPDOs go out per bus in one transfer where the transport can carry several frames
        # (the simulation's UDP bus); on CAN every frame is its own transfer anyway.
        self._batching = tuple(isinstance(b, FrameBatching) for b in self._buses)
        self._any_batching = any(self._batching)
        self._staged: tuple[list[can.Message], ...] = tuple([] for _ in self._buses)
        index = {n: k for k, n in enumerate(self.channel_names)}
        self.feedback = JointFeedback(len(cfg.drives))
        self._period = 1.0 / cfg.rate_hz
        self._drives = tuple(
            _Drive(
                i, d, index[d.channel], cfg.channel(d.channel).fd, cfg.channel(d.channel).brs, cfg.velocity_limit_rad_s
            )
            for i, d in enumerate(cfg.drives)
        )
        self._tables: tuple[dict, ...] = tuple({} for _ in self.channel_names)
        self._has_sync = [False] * len(self.channel_names)
        for d in self._drives:
            table = self._tables[d.channel]
            if d.cia:
                self._has_sync[d.channel] = True
                for part, cob in enumerate(d.frames.tpdo_ids):
                    table[cob] = (_TPDO, d, part)
                table[cia402.EMCY_BASE + d.cfg.node_id] = (_EMCY, d, 0)
                table[cia402.HEARTBEAT_BASE + d.cfg.node_id] = (_HEARTBEAT, d, 0)
                for part, cob in enumerate(d.frames.rpdo_ids):
                    table[cob] = (_COMMAND, f"an RPDO{part + 1} of {d.cfg.joint} (node {d.cfg.node_id})", 0)
                # CiA 301 SDO request: after the set-up only another client would write this drive's objects.
                table[cia402.SDO_RX_BASE + d.cfg.node_id] = (
                    _COMMAND,
                    f"an SDO request to {d.cfg.joint} (node {d.cfg.node_id})",
                    -1,
                )
            else:
                entry = table.setdefault(d.cfg.reply_id, (_MIT_REPLY, {}, 0))
                entry[1][d.cfg.node_id] = d
                table[d.cfg.node_id] = (_COMMAND, f"an MIT command to {d.cfg.joint} (motor {d.cfg.node_id})", 0)
        self._imu = None
        self._imu_window = False
        self._imu_done = False
        self._imu_late: tuple[float, float, float] | None = None  # (pitch, rate, stamp) after its window
        self._imu_late_ready: tuple[float, float, float] | None = None  # ... of the SYNC before this window's
        if cfg.imu is not None:
            k = index[cfg.imu.channel]
            self._imu = (k, imu_codec.imu_cob_id(cfg.imu.node_id))
            self._tables[k][self._imu[1]] = (_IMU, None, 0)
            self._tables[k][cia402.EMCY_BASE + cfg.imu.node_id] = (_EMCY, None, 0)
            self._tables[k][cia402.HEARTBEAT_BASE + cfg.imu.node_id] = (_HEARTBEAT, None, 0)
            self._has_sync[k] = True
        self._sync = []
        self._nmt_buf = []
        for k, c in enumerate(cfg.channels):
            # SYNC and NMT are this master's alone: whoever else sends them is counted (on a channel of
            # MIT motors only, 0x000 may be their reply id, which then stays theirs).
            table = self._tables[k]
            if self._has_sync[k]:
                table[cia402.SYNC_ID] = (_SYNC, None, 0)
                table[cia402.NMT_ID] = (_NMT, None, 0)
            else:
                table.setdefault(cia402.SYNC_ID, (_SYNC, None, 0))
                table.setdefault(cia402.NMT_ID, (_NMT, None, 0))
            self._sync.append(
                can.Message(
                    arbitration_id=cia402.SYNC_ID,
                    data=bytearray(0),
                    is_extended_id=False,
                    is_fd=c.fd,
                    bitrate_switch=c.brs,
                )
            )
            buf = bytearray(2)
            self._nmt_buf.append(
                (
                    buf,
                    can.Message(
                        arbitration_id=cia402.NMT_ID, data=buf, is_extended_id=False, is_fd=c.fd, bitrate_switch=c.brs
                    ),
                )
            )
        self._pending = 0
        # At the deadline: at most this many non-blocking polls for frames already queued (two TPDOs
        # per drive on classic CAN, the IMU, and every frame the other nodes may have sent besides).
        self._drain_polls = 4 * (len(self._drives) + 1)
        self._mit_pending = 0  # open MIT reply windows (the served frames do not cover them)
        self._syncs = 0  # SYNCs sent (cycles): the served frame of this cycle carries this count
        self._sync_channels = tuple(k for k in range(len(self.channel_names)) if self._has_sync[k])
        self._served_missing = 0  # SYNC channels not yet served this cycle
        self._served = [False] * len(self.channel_names)
        if served_frames:
            for k in self._sync_channels:
                self._tables[k][lockstep.SERVED_ID] = (_SERVED, None, 0)
        self.cycles = CycleCounters()
        self._fds = None
        if len(self._buses) > 1:
            try:
                self._fds = {b.fileno(): k for k, b in enumerate(self._buses)}
            except (NotImplementedError, AttributeError, OSError):
                self._fds = None
        self.imu_nmt_state = -1
        # Own SYNC / NMT frames still to come back on a transport that echoes them (udp_multicast).
        self._echoes = tuple(echoes_own_frames(b) for b in self._buses)
        self._sync_due = [0] * len(self._buses)
        self._nmt_due = [0] * len(self._buses)
        self._command_due = [0] * len(self._buses)
        self.intrusion: str | None = None  # the first NMT / SYNC this master did not send, in words
        self.emcy_log: list[dict] = []  # the first EMCY_LOG_MAX EMCYs: time, channel, node, code, register

    @property
    def imu_emcy_code(self) -> int:
        return self.feedback.imu_emcy_code

    # ------------------------------------------------------------------ operator-level requests
    def nmt(self, command: int, node_id: int = 0) -> None:
        """NMT command on every channel with CANopen nodes (node 0 = all nodes)."""
        for k, (buf, msg) in enumerate(self._nmt_buf):
            if self._has_sync[k]:
                buf[0], buf[1] = int(command), node_id
                self._expect_own(self._nmt_due, k)
                self._send(k, msg)

    def _expect_own(self, due: list[int], k: int, most: int = ECHO_DUE_MAX) -> None:
        if self._echoes[k]:
            due[k] = min(due[k] + 1, most)

    def configure_drives(self, parameters, timeout_s: float | None = None):
        """The SDO set-up of every CiA 402 drive before NMT start (`drivers.drive_setup`): returns its
        `DriveSetupReport` or raises `DriveSetupError`. canopen borrows this bus's own python-can buses
        meanwhile; every frame that is not the set-up's SDO traffic still reaches this bus's counters."""
        from amber_hil.drivers.drive_setup import SDO_TIMEOUT_S, configure_drives

        index = {n: k for k, n in enumerate(self.channel_names)}
        joints = {p.joint for p in parameters}
        for name in {d.channel for d in self.cfg.drives if d.joint in joints}:
            self._expect_own(self._nmt_due, index[name])  # the set-up's NMT enter pre-operational
        return configure_drives(
            dict(zip(self.channel_names, self._buses)),
            self.cfg,
            parameters,
            timeout_s=SDO_TIMEOUT_S if timeout_s is None else timeout_s,
            on_frame=lambda channel, msg: self._handle(index[channel], msg),
        )

    def enable(self) -> None:
        """NMT start, then drive every joint to operation enabled over the next cycles (0x06, 0x07,
        0x0F with the actual position as target until enabled; MIT: enter motor mode)."""
        self.nmt(cia402.NmtCommand.START)
        self._set_goal(State.OPERATION_ENABLED)

    def quick_stop(self) -> None:
        """Quick stop every drive (CiA 402 transition 11; MIT: damping only, kp = 0)."""
        self._set_goal(State.QUICK_STOP_ACTIVE)

    def disable(self) -> None:
        """Disable voltage (CiA 402: switch on disabled; MIT: exit motor mode)."""
        self._set_goal(State.SWITCH_ON_DISABLED)

    def fault_reset(self) -> None:
        """Allow the rising edge of controlword bit 7 for drives in FAULT (cleared once they leave it)."""
        for d in self._drives:
            d.reset_allowed = True

    def _set_goal(self, goal: State) -> None:
        for d in self._drives:
            d.goal = goal

    @property
    def all_enabled(self) -> bool:
        return all(d.state is State.OPERATION_ENABLED for d in self._drives)

    def states(self) -> tuple[State, ...]:
        return tuple(d.state for d in self._drives)

    # ------------------------------------------------------------------ the cycle
    def send_sync(self) -> None:
        self.drain()
        for d in self._drives:
            if d.cia:
                self._open(d)
        if self._imu is not None and not self._imu_window:
            self._imu_window, self._imu_done = True, False
            self._imu_late_ready, self._imu_late = self._imu_late, None
            self._pending += 1
        if self._sync_channels:
            self._syncs += 1
            self._served_missing = len(self._sync_channels)
            for k in self._sync_channels:
                self._served[k] = False
        for k, msg in enumerate(self._sync):
            if self._has_sync[k]:
                self._expect_own(self._sync_due, k)
                self._send(k, msg)

    def collect(self, deadline: float) -> JointFeedback:
        """Receive until every expected frame arrived or `deadline` (clock() time) passed."""
        self.await_feedback(deadline)
        return self.close_cycle()

    def await_feedback(self, deadline: float) -> None:
        """The first half of `collect`: receive (and decode frame by frame) until complete or `deadline`."""
        clock = self.clock
        while self._pending > 0:
            if self._served_missing == 0 and self._mit_pending == 0:
                self.cycles.served_short += 1  # the plant answered; what is missing was lost
                break
            remaining = deadline - clock()
            if remaining <= 0.0:
                # Frames that came in before the deadline may still sit in the sockets (the loop was
                # descheduled while they arrived): take what is queued, without waiting, then close.
                for _ in range(self._drain_polls):
                    if self._pending <= 0:
                        break
                    self._poll(0.0)
                if self._pending > 0:
                    self.cycles.deadline += 1
                else:
                    self.cycles.complete += 1
                break
            self._poll(0.0 if self.spin_wait else remaining)
        else:
            self.cycles.complete += 1

    def close_cycle(self) -> JointFeedback:
        """The second half of `collect`: the cycle's feedback in SI units, fresh or stale per drive."""
        self._close()
        return self.feedback

    def send_setpoints(self, position: np.ndarray, velocity: np.ndarray, torque_offset: np.ndarray) -> None:
        """Setpoints in model order, joint side, SI. Only drives in operation enabled follow them; the
        others get their actual position (the field's rule: never enable onto a stale target)."""
        for d in self._drives:
            i = d.index
            if d.cia:
                cw = cia402.controlword_toward(d.state, d.goal, d.previous_cw, d.reset_allowed)
                tx, s = d.tx, d.scaling
                tx.word = cw
                if d.state is State.OPERATION_ENABLED and d.goal is State.OPERATION_ENABLED:
                    tx.position = s.position_to_counts(float(position[i]))
                    tx.velocity = s.velocity_to_counts(float(velocity[i]))
                    tx.torque = s.torque_to_permille(float(torque_offset[i]))
                else:
                    tx.position, tx.velocity, tx.torque = d.rx.position, 0, 0
                d.previous_cw = cw
                for msg in d.frames.rpdo_messages(tx):
                    self._expect_own(self._command_due, d.channel, COMMAND_ECHO_DUE_MAX)
                    if self._batching[d.channel]:
                        self._staged[d.channel].append(msg)
                    else:
                        self._send(d.channel, msg)
            else:
                self._expect_own(self._command_due, d.channel, COMMAND_ECHO_DUE_MAX)
                self._send(d.channel, self._mit_frame(d, position[i], velocity[i], torque_offset[i]))
                self._open(d)
        for k, staged in enumerate(self._staged):
            if staged:
                self._send_batch(k, staged)
                staged.clear()

    def drain(self) -> int:
        """Take every frame already queued on every bus, without waiting. Returns how many."""
        n = 0
        for k, bus in enumerate(self._buses):
            for _ in range(DRAIN_LIMIT):
                msg = self._recv(k, bus, 0.0)
                if msg is None:
                    break
                self._handle(k, msg)
                n += 1
        return n

    # ------------------------------------------------------------------ internals
    def _mit_frame(self, d: _Drive, p: float, v: float, t: float) -> can.Message:
        s, r, cfg = d.scaling, d.scaling.ranges, d.cfg
        if d.goal is State.OPERATION_ENABLED:
            if not d.mit_mode:
                d.mit_mode = True
                d.state = State.OPERATION_ENABLED
                return d.frames.special(mit.ENTER_MOTOR_MODE)
            return d.frames.command(
                s.position_to_motor(float(p)),
                s.velocity_to_motor(float(v)),
                cfg.kp,
                cfg.kd,
                s.torque_to_motor(float(t)),
                r,
            )
        if d.goal is State.QUICK_STOP_ACTIVE and d.mit_mode:
            d.state = State.QUICK_STOP_ACTIVE
            return d.frames.command(d.mit_p, 0.0, 0.0, cfg.kd, 0.0, r)  # damping: brakes, no spring
        d.mit_mode = False
        d.state = State.SWITCH_ON_DISABLED
        return d.frames.special(mit.EXIT_MOTOR_MODE)

    def _open(self, d: _Drive) -> None:
        if not d.window:
            d.window = True
            d.received = 0
            d.late_ready = d.late == d.full and d.cia
            d.late = 0
            self._pending += 1
            if not d.cia:
                self._mit_pending += 1

    def _close(self) -> None:
        fb = self.feedback
        for d in self._drives:
            i = d.index
            if d.window and d.received == d.full:
                fb.fresh[i] = True
                fb.stale_cycles[i] = 0
                fb.stamp[i] = d.complete_at
                if d.cia:
                    r, s = d.rx, d.scaling
                    fb.position[i] = s.counts_to_position(r.position)
                    fb.velocity[i] = s.counts_to_velocity(r.velocity)
                    fb.torque[i] = s.permille_to_torque(r.torque)
                    fb.statusword[i] = r.word
                    d.state = cia402.decode_statusword(r.word)
                    if d.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                        d.reset_allowed = False
                else:
                    s = d.scaling
                    fb.position[i] = s.motor_to_position(d.mit_p)
                    fb.velocity[i] = s.motor_to_velocity(d.mit_v)
                    fb.torque[i] = s.motor_to_torque(d.mit_t)
                    fb.statusword[i] = cia402.encode_statusword(d.state) if d.state is not State.UNKNOWN else 0
                fb.state[i] = d.state
            elif d.late_ready and d.received == 0:
                # Its answer to the SYNC before came after that window closed and none to this one
                # (yet): a real measurement one period old beats a prediction from two periods ago.
                r, s = d.late_rx, d.scaling
                fb.fresh[i] = True
                fb.stale_cycles[i] = 0
                fb.stamp[i] = d.late_at
                velocity = s.counts_to_velocity(r.velocity)
                fb.position[i] = s.counts_to_position(r.position) + velocity * self._period
                fb.velocity[i] = velocity
                fb.torque[i] = s.permille_to_torque(r.torque)
                fb.statusword[i] = r.word
                d.state = cia402.decode_statusword(r.word)
                fb.state[i] = d.state
                self._counters[d.channel].late_samples += 1
            else:
                fb.fresh[i] = False
                fb.stale_cycles[i] += 1
            d.late_ready = False
            d.window = False
        if self._imu is not None:
            fb.imu_fresh = self._imu_window and self._imu_done
            late = self._imu_late_ready
            if not fb.imu_fresh and late is not None:
                # as a drive's: its answer to the SYNC before, one period old, beats the frozen one
                pitch, rate, stamp = late
                fb.imu_pitch, fb.imu_rate, fb.imu_stamp = pitch + rate * self._period, rate, stamp
                fb.imu_fresh = True
                self._counters[self._imu[0]].late_samples += 1
            self._imu_late_ready = None
            self._imu_window = False
        self._pending = 0
        self._mit_pending = 0
        self._served_missing = 0
        fb.cycle += 1

    def _poll(self, timeout: float) -> None:
        buses = self._buses
        if len(buses) == 1:
            msg = self._recv(0, buses[0], timeout)
            if msg is not None:
                self._handle(0, msg)
            return
        if self._fds is not None:
            if self._any_batching:
                # the rest of a batch already read shows on no descriptor: take it before waiting
                queued = False
                for k, bus in enumerate(buses):
                    if self._batching[k] and bus.frames_queued:
                        msg = self._recv(k, bus, 0.0)
                        if msg is not None:
                            self._handle(k, msg)
                        queued = True
                if queued:
                    return
            try:
                readable, _, _ = select.select(list(self._fds), [], [], timeout)
            except (OSError, ValueError):
                readable = ()
            for fd in readable:
                k = self._fds[fd]
                msg = self._recv(k, buses[k], 0.0)
                if msg is not None:
                    self._handle(k, msg)
            return
        got = False
        for k, bus in enumerate(buses):
            msg = self._recv(k, bus, 0.0)
            if msg is not None:
                self._handle(k, msg)
                got = True
        if not got:
            k = self._waiting_channel()
            msg = self._recv(k, buses[k], min(timeout, POLL_SLICE_S))
            if msg is not None:
                self._handle(k, msg)

    def _waiting_channel(self) -> int:
        for d in self._drives:
            if d.window and d.received != d.full:
                return d.channel
        return self._imu[0] if self._imu is not None else 0

    def _recv(self, k: int, bus: can.BusABC, timeout: float) -> can.Message | None:
        try:
            return bus.recv(timeout)
        except (can.CanError, OSError, ValueError):
            self._counters[k].rx_errors += 1
            return None

    def _send(self, k: int, msg: can.Message) -> None:
        try:
            self._buses[k].send(msg, timeout=self.send_timeout_s)
        except (can.CanError, OSError, ValueError):
            self._counters[k].tx_errors += 1
            return
        self._counters[k].frames_tx += 1

    def _send_batch(self, k: int, msgs: list[can.Message]) -> None:
        try:
            self._buses[k].send_batch(msgs, timeout=self.send_timeout_s)
        except (can.CanError, OSError, ValueError):
            self._counters[k].tx_errors += len(msgs)
            return
        self._counters[k].frames_tx += len(msgs)

    def _handle(self, k: int, msg: can.Message) -> None:
        c = self._counters[k]
        if msg.is_error_frame:
            c.error_frames += 1
            return
        c.frames_rx += 1
        entry = None if msg.is_extended_id or msg.is_remote_frame else self._tables[k].get(msg.arbitration_id)
        if entry is None:
            c.unknown += 1
            return
        kind, d, part = entry
        data = msg.data
        n = len(data)
        if kind is _TPDO:
            if n != d.frames.tpdo_sizes[part]:
                c.bad_length += 1
            elif not d.window:
                c.late += 1
                if d.cia:
                    self._take_late_tpdo(d, part, data)
            elif d.received & (1 << part):
                c.duplicate += 1  # the cycle's first frame stays
            else:
                self._take_tpdo(c, d, part, data)
        elif kind is _MIT_REPLY:
            if n != mit.REPLY_LEN:
                c.bad_length += 1
                return
            d = d.get(data[0])
            if d is None:
                c.unknown += 1
            elif not d.window:
                c.late += 1
            elif d.received:
                c.duplicate += 1
            else:
                _, d.mit_p, d.mit_v, d.mit_t = mit.unpack_reply(data, d.scaling.ranges)
                c.feedback += 1
                d.received = 1
                d.complete_at = self.clock()
                self._pending -= 1
                self._mit_pending -= 1
        elif kind is _IMU:
            if n != imu_codec.IMU_LEN:
                c.bad_length += 1
            elif not self._imu_window:
                c.late += 1
                if self._imu_late is None:  # the first one after the window, as in time
                    self._imu_late = (*imu_codec.unpack_imu(data), self.clock())
            elif self._imu_done:
                c.duplicate += 1
            else:
                fb = self.feedback
                fb.imu_pitch, fb.imu_rate = imu_codec.unpack_imu(data)
                c.feedback += 1
                fb.imu_stamp = self.clock()
                self._imu_done = True
                self._pending -= 1
        elif kind is _EMCY:
            if n != 8:
                c.bad_length += 1
                return
            c.emcy += 1
            code = data[0] | (data[1] << 8)
            now = self.clock()
            fb = self.feedback
            if d is None:
                fb.imu_emcy_code = code
                fb.imu_emcy_time = now
                fb.imu_emcy_count += 1
            else:
                fb.emcy_code[d.index] = code
                fb.emcy_time[d.index] = now
                fb.emcy_count[d.index] += 1
            if len(self.emcy_log) < EMCY_LOG_MAX:  # an EMCY ends the run: this is not the steady state
                self.emcy_log.append(
                    {
                        "t": now,
                        "channel": self.channel_names[k],
                        "node_id": msg.arbitration_id - cia402.EMCY_BASE,
                        "source": "imu" if d is None else d.cfg.joint,
                        "code": code,
                        "register": data[2],
                        "vendor": bytes(data[3:8]).hex(),
                    }
                )
        elif kind is _HEARTBEAT:
            if n != 1:
                c.bad_length += 1
                return
            c.heartbeat += 1
            if d is None:
                self.imu_nmt_state = data[0]
            else:
                self.feedback.nmt_state[d.index] = data[0]
        elif kind is _SERVED:
            # The simulator's frame, not the robot's traffic: counted as served, never in frames_rx.
            c.frames_rx -= 1
            if n != lockstep.SERVED_LEN:
                c.bad_length += 1
                return
            cycle, _ = lockstep.unpack_served(data)
            if cycle != self._syncs & 0xFFFFFFFF:
                c.served_stale += 1
                return
            c.served += 1  # also when every frame came first and the window is already closed
            if self._served_missing > 0 and not self._served[k]:
                self._served[k] = True
                self._served_missing -= 1
        elif kind is _SYNC:
            if self._sync_due[k] > 0:
                self._sync_due[k] -= 1
                c.echo += 1
            else:
                c.foreign_sync += 1
                if self.intrusion is None:
                    self.intrusion = (
                        f"a SYNC ({n} bytes) on {self.channel_names[k]} that this master did not send: "
                        "a second master or a stranger is on the bus"
                    )
        elif kind is _NMT:
            if self._nmt_due[k] > 0:
                self._nmt_due[k] -= 1
                c.echo += 1
            else:
                c.foreign_nmt += 1
                if self.intrusion is None:
                    self.intrusion = f"{_nmt_text(data)} on {self.channel_names[k]} that this master did not send"
        elif self._command_due[k] > 0 and part >= 0:
            self._command_due[k] -= 1
            c.echo += 1
        else:
            c.foreign_command += 1
            if self.intrusion is None:
                self.intrusion = (
                    f"{d} (COB-ID 0x{msg.arbitration_id:03X}) on {self.channel_names[k]} that this master "
                    "did not send: another master or a stranger commands the drives"
                )

    def _take_tpdo(self, c: ChannelCounters, d: _Drive, part: int, data) -> None:
        """Check one TPDO of an open window (module docstring) and, if plausible, take it. Decoded in
        place; a rejected frame's statusword and position are put back (the only values used before
        the window completes, which takes an accepted frame of the same part)."""
        rx = d.rx
        word, position = rx.word, rx.position
        d.frames.decode_tpdo(part, data, rx)
        if part == d.word_part and not _STATE_CODED[rx.word & 0x7F]:
            c.bad_statusword += 1
            self.feedback.rejected[d.index] += 1
            rx.word, rx.position = word, position
            return
        now = self.clock()
        if part == d.position_part:
            if d.have_position and self._jumps(d, rx.position, position, now):
                c.position_jump += 1
                self.feedback.rejected[d.index] += 1
                rx.word, rx.position = word, position
                return
            d.have_position = d.jump_counts_per_s > 0.0  # no speed bound given: never checked
            d.position_cycle = self.feedback.cycle
            d.position_time = now
        c.feedback += 1
        d.received |= 1 << part
        if d.received == d.full:
            d.complete_at = now
            self._pending -= 1

    def _jumps(self, d: _Drive, position: int, reference: int, now: float) -> bool:
        """Whether `position` is further from the last accepted `reference` than the joint's speed
        bound allows in the time since that was taken (the longer of wall time and cycles)."""
        dt = (self.feedback.cycle - d.position_cycle) * self._period
        waited = now - d.position_time
        return abs(position - reference) > d.jump_counts_per_s * (waited if waited > dt else dt) + d.slack_counts

    def _take_late_tpdo(self, d: _Drive, part: int, data) -> None:
        """Keep a TPDO that came after its window closed, checked as `_take_tpdo` checks, against the
        last accepted values (a late frame never becomes the reference the next window is checked by)."""
        if d.late & (1 << part):
            return  # the first stays, as in a window
        late = d.late_rx
        d.frames.decode_tpdo(part, data, late)
        if part == d.word_part and not _STATE_CODED[late.word & 0x7F]:
            return
        now = self.clock()
        if part == d.position_part and d.have_position and self._jumps(d, late.position, d.rx.position, now):
            return
        d.late |= 1 << part
        if d.late == d.full:
            d.late_at = now

    def report(self) -> str:
        """One line per channel of counters (for logs and the end-of-run summary)."""
        return "\n".join(
            f"{n}: " + " ".join(f"{k}={v}" for k, v in c.as_dict().items()) for n, c in self.counters.items()
        )


def _nmt_text(data) -> str:
    """An NMT frame in words (only built for the first foreign one)."""
    if len(data) != 2:
        return f"an NMT frame of {len(data)} bytes (not 2)"
    command, node = data[0], data[1]
    try:
        name = cia402.NmtCommand(command).name.lower().replace("_", " ")
    except ValueError:
        name = "unknown command"
    return f"an NMT {name} (0x{command:02X}) to {'every node' if node == 0 else f'node {node}'}"
