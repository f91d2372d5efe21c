"""Emulated joint drives and IMU of the simulated AMBER 3, speaking the driver layer's own codecs.

One `Cia402Drive` per joint (or `MitDrive` when the robot file's ``protocol = "mit"``) and one
`ImuNode`; a `DriveBank` holds them all and is the `TorqueSource` of `sim_plant.dynamics`: the
drives' position loop runs at every plant sub-step, i.e. at the drive's own rate 1/substep_s
(2 kHz at the default 0.5 ms; 0.25 ms → 4 kHz, 0.125 ms → 8 kHz).

The wire format is not re-implemented here: frames are packed and parsed by `drivers.cia402`,
`drivers.mit` and `drivers.imu` (device side of the same `PdoLayout`), and the CiA 402 state machine
is `drivers.cia402.Cia402StateMachine` fed with the controlwords the master sends.

Behaviour (CiA 301 / CiA 402; docs/design.md §5)
- NMT: a node boots into pre-operational and sends its boot-up heartbeat (0x00); start → operational
  (PDOs are only received and sent in operational), stop → stopped, pre-operational, reset node /
  communication → boot-up again (reset node also resets the drive state machine). A heartbeat with the
  NMT state goes out every ``heartbeat_period_s`` of simulated time. Leaving operational while the
  drive is enabled is a loss of communication: quick stop and EMCY 0x8130.
- RPDOs are synchronous: received values are latched and take effect at the next SYNC (CSP).
- Torque only in operation enabled: τ = K_p (q_d − q̂) + K_d (q̇_d − q̇) + τ_offset, with q_d = target
  position (0x607A), q̇_d = velocity offset (0x60B1), τ_offset = torque offset (0x60B2), q̂ the
  encoder reading (quantised to counts), saturated at the joint's torque limit.
  In quick stop active the drive brakes to and holds the position it had when the quick stop began
  (same gains, no feed-forward): with quick-stop option code 5–8 (default 6) it stays there (a
  standing robot keeps standing); with 1–4 it disables (no torque) after ``quick_stop_time_s``.
  Every other state produces no torque.
- Command watchdog: in operation enabled, no RPDO for ``watchdog_s`` of simulated time → quick stop
  and EMCY 0x8130. (In lockstep the master's SYNC is the clock: a master that stops sending SYNC
  stops time; one that sends SYNC but no RPDOs trips the watchdog.)
- Over-limit faults (→ fault reaction → fault, no torque, EMCY): position beyond the joint's limits by
  more than ``position_margin_rad`` (0x8612 reference limit), |q̇| above ``velocity_fault_factor`` ×
  the velocity limit (0x8400 velocity controller), torque saturated continuously for longer than
  ``torque_fault_time_s`` (0x2310 over-current, the drive's I²t protection). Checked while powered.
- Feedback (TPDO after every SYNC): statusword, position (counts, + Gaussian ``encoder_noise_counts``),
  velocity (counts/s), torque actual (per mille of rated torque: the torque the drive applied).
- IMU: pitch and pitch rate (+ Gaussian noise) on its TPDO1 after every SYNC. It is a plain sensor:
  it does not take part in NMT.
- MIT motors (optional, `MitDrive`): "enter motor mode" / "exit" / "set zero" special frames; a
  command (p, v, kp, kd, τ) is latched and used by the motor's PD τ = kp (p − q) + kd (v − q̇) + τ_ff
  (saturated at the firmware's τ range) at every sub-step until the next one; every frame gets a
  reply with the current (quantised) state; the firmware watchdog zeroes the command after
  ``watchdog_s``.

Public API: `DriveEmulationConfig` (`amber_hil.schema.plant`: the robot file's [plant.drives] table),
`DriveBank(robot, can_config, drive_config=None, seed=0)` with
`.handle(channel, msg, t) -> str` (the frame's kind: sync, nmt, rpdo, mit, unknown, bad_length, lost),
`.commit(t, channel=None)` (SYNC: RPDOs take effect, watchdog), `.feedback(t, out, channel=None)`
(TPDO + IMU frames appended to `out` as (channel, Message)), `.housekeeping(t, out)` (heartbeats,
EMCY, MIT replies), `.joint_torque(t, q, v, out)` (the `TorqueSource`), `.set_plant_state(q, v,
pitch, rate)`, `.counters`, `.drive_states()`, `.emcy_log`, `.applied_torque()`.
"""

from __future__ import annotations

import math
from typing import Any

import can
import numpy as np

from amber_hil.robot.description import RobotDescription
from amber_hil.drivers import cia402, mit
from amber_hil.drivers.cia402 import Command, Event, NmtCommand, NmtState, State
from amber_hil.drivers.config import CanConfig, DriveConfig
from amber_hil.drivers.imu import ImuFrames
from amber_hil.schema.plant import DriveEmulationConfig

# CiA 402 error codes used here beyond those `drivers.cia402` names (CiA 402-2 annex, error codes).
EMCY_REFERENCE_LIMIT = 0x8612
EMCY_VELOCITY_CONTROLLER = 0x8400
EMCY_REGISTER_GENERIC = 0x01
EMCY_REGISTER_CURRENT = 0x02
EMCY_REGISTER_COMMUNICATION = 0x10

# Statusword of each state, as the driver layer encodes it (looked up per TPDO instead of re-encoded).
_STATUSWORD = {state: cia402.encode_statusword(state) for state in State if state is not State.UNKNOWN}
# Which `PdoValues` quantity a mapped object carries (the order the codec's `pack` reads them in).
_QUANTITY = {cia402.STATUSWORD: 0, cia402.POSITION_ACTUAL: 1, cia402.VELOCITY_ACTUAL: 2, cia402.TORQUE_ACTUAL: 3}


class Cia402Drive:
    """One emulated CiA 402 drive in CSP mode. Joint `index` in model order; SI on the joint side."""

    def __init__(self, index: int, cfg: DriveConfig, fd: bool, torque_limit: float, position_limits: tuple[float, float],
                 velocity_limit: float, emu: DriveEmulationConfig) -> None:
        self.index = index
        self.cfg = cfg
        self.channel = cfg.channel
        self.node_id = cfg.node_id
        self.frames = cia402.Cia402Frames(cfg.node_id, fd)
        self.scaling = cia402.Cia402Scaling.from_drive(cfg)
        self.emu = emu
        self.torque_limit = torque_limit
        self.position_limits = position_limits
        self.velocity_limit = velocity_limit
        self._rx = cia402.PdoValues()
        # TPDOs are packed straight into the codec's own preallocated message(s), with each frame's
        # struct from the layout and its objects in mapping order: the bytes `frames.tpdo_messages`
        # would produce (tests compare), without building a PdoValues and looking fields up by name.
        self._tpdo = self.frames.tpdo_messages(cia402.PdoValues())
        self._tpdo_packers = tuple(
            (frame.struct.pack_into, msg.data, tuple(_QUANTITY[f] for f in frame.fields))
            for frame, msg in zip(self.frames.layout.tpdo, self._tpdo)
        )
        self._to_counts = self.scaling.position_to_counts
        self._to_counts_s = self.scaling.velocity_to_counts
        self._to_permille = self.scaling.torque_to_permille
        self._rx_parts = [False] * self.frames.n_rpdo
        self._fd = fd
        self._heartbeat = can.Message(arbitration_id=cia402.HEARTBEAT_BASE + cfg.node_id, data=bytearray(1),
                                      is_extended_id=False, is_fd=False)
        self.emcy_log: list[tuple[float, int, str]] = []
        self.reset_node(0.0)

    # -- lifecycle
    def reset_node(self, t: float) -> None:
        self.sm = cia402.Cia402StateMachine(self.emu.quick_stop_option)
        self.sm.event(Event.POWER_ON)
        self.sm.event(Event.INIT_DONE)
        self.reset_communication(t)
        self.target = 0.0  # rad
        self.velocity_offset = 0.0
        self.torque_offset = 0.0
        self.hold = 0.0
        self.quick_stop_since = 0.0
        self.fault_code = 0
        self.watchdog_trips = 0

    def reset_communication(self, t: float) -> None:
        self.nmt = NmtState.PRE_OPERATIONAL
        self.last_rpdo_t = t
        self.pending_boot = True
        self.next_heartbeat = t
        self._rx_parts = [False] * self.frames.n_rpdo

    @property
    def state(self) -> State:
        return self.sm.state

    @property
    def producing_torque(self) -> bool:
        return self.sm.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)

    # -- frames in
    def nmt_command(self, command: int, t: float, q: float) -> None:
        if command == NmtCommand.START:
            self.nmt = NmtState.OPERATIONAL
            self.last_rpdo_t = t
        elif command in (NmtCommand.STOP, NmtCommand.PRE_OPERATIONAL):
            self._lost_communication(t, q, "NMT left operational")
            self.nmt = NmtState.STOPPED if command == NmtCommand.STOP else NmtState.PRE_OPERATIONAL
        elif command == NmtCommand.RESET_NODE:
            self.reset_node(t)
        elif command == NmtCommand.RESET_COMMUNICATION:
            self._lost_communication(t, q, "NMT reset communication")
            self.reset_communication(t)

    def rpdo(self, part: int, data: bytes | bytearray, t: float) -> None:
        if self.nmt != NmtState.OPERATIONAL:
            return
        self.frames.decode_rpdo(part, data, self._rx)
        self._rx_parts[part] = True
        self.last_rpdo_t = t

    # -- at SYNC
    def commit(self, t: float, q: float) -> None:
        """SYNC: latched RPDOs take effect (CSP), the watchdog and the quick-stop ramp are checked."""
        if self.nmt != NmtState.OPERATIONAL:
            return
        if any(self._rx_parts):
            s = self.scaling
            self.target = s.counts_to_position(self._rx.position)
            self.velocity_offset = s.counts_to_velocity(self._rx.velocity)
            self.torque_offset = s.permille_to_torque(self._rx.torque)
            before = self.sm.state
            self.sm.controlword(self._rx.word)
            self._entered(before, t, q)
            self._rx_parts = [False] * self.frames.n_rpdo
        elif self.sm.state is State.OPERATION_ENABLED and t - self.last_rpdo_t > self.emu.watchdog_s + 1e-12:
            self._lost_communication(t, q, f"no RPDO for {t - self.last_rpdo_t:.4f} s (watchdog {self.emu.watchdog_s} s)")
            self.watchdog_trips += 1
        if (
            self.sm.state is State.QUICK_STOP_ACTIVE
            and self.emu.quick_stop_option <= 4
            and t - self.quick_stop_since >= self.emu.quick_stop_time_s
        ):
            self.sm.event(Event.QUICK_STOP_DONE)  # option 1-4: the stop ramp is over, disable

    def feedback(self, q: float, v: float, torque: float, noise: float) -> tuple[can.Message, ...]:
        """The TPDO(s) answering a SYNC (only in NMT operational); the messages are refilled in place."""
        if self.nmt != NmtState.OPERATIONAL:
            return ()
        position = self._to_counts(q)
        if noise:
            position = cia402.saturate(position + int(round(noise)), "i")
        values = (_STATUSWORD[self.sm.state], position, self._to_counts_s(v), self._to_permille(torque))
        for pack_into, buf, order in self._tpdo_packers:
            pack_into(buf, 0, *[values[k] for k in order])
        return self._tpdo

    def _entered(self, before: State, t: float, q: float) -> None:
        if self.sm.state is State.QUICK_STOP_ACTIVE and before is not State.QUICK_STOP_ACTIVE:
            self.hold, self.quick_stop_since = q, t

    def _lost_communication(self, t: float, q: float, why: str) -> None:
        if self.sm.state is State.OPERATION_ENABLED:
            self.sm.state, _ = cia402.step(self.sm.state, Command.QUICK_STOP, self.emu.quick_stop_option)
            self.hold, self.quick_stop_since = q, t
            self.emcy(t, cia402.EMCY_COMMUNICATION_TIMEOUT, EMCY_REGISTER_COMMUNICATION, f"quick stop: {why}")

    def emcy(self, t: float, code: int, register: int, why: str) -> None:
        """Queue an EMCY (sent by `DriveBank.housekeeping`)."""
        self.emcy_log.append((t, code, register, why))

    def fault(self, t: float, code: int, register: int, why: str) -> None:
        if self.sm.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.sm.event(Event.FAULT)
        self.sm.event(Event.FAULT_REACTION_DONE)  # the reaction is a torque cut: done at once
        self.fault_code = code
        self.emcy(t, code, register, why)

    # -- the position loop's set-point (refreshed when the state or the command changes)
    def loop_terms(self) -> tuple[float, float, float, float]:
        """(on, q_d, q̇_d, τ_off) of the CSP law in the current state (on = 0: no torque)."""
        st = self.sm.state
        if st is State.OPERATION_ENABLED:
            return 1.0, self.target, self.velocity_offset, self.torque_offset
        if st is State.QUICK_STOP_ACTIVE:
            return 1.0, self.hold, 0.0, 0.0
        return 0.0, 0.0, 0.0, 0.0

    def heartbeat(self) -> can.Message:
        self._heartbeat.data[0] = 0x00 if self.pending_boot else int(self.nmt)
        self.pending_boot = False
        return self._heartbeat


class MitDrive:
    """One emulated MIT-protocol motor (no NMT, no SYNC: it answers every frame)."""

    def __init__(self, index: int, cfg: DriveConfig, fd: bool, emu: DriveEmulationConfig) -> None:
        self.index = index
        self.cfg = cfg
        self.channel = cfg.channel
        self.node_id = cfg.node_id
        self.ranges = cfg.mit_ranges or mit.MitRanges()
        self.scaling = mit.MitScaling(cfg.direction, cfg.offset_rad, self.ranges)
        self.frames = mit.MitFrames(cfg.node_id, cfg.reply_id, fd)
        self.emu = emu
        self.enabled = False
        self.zero = 0.0  # motor-side position offset set by "set zero"
        self.cmd = (0.0, 0.0, 0.0, 0.0, 0.0)
        self.last_cmd_t = 0.0
        self.torque = 0.0  # joint side, last sub-step

    @property
    def state(self) -> str:
        return "motor" if self.enabled else "rest"

    @property
    def producing_torque(self) -> bool:
        return self.enabled

    def motor_position(self, q: float) -> float:
        return self.scaling.position_to_motor(q) - self.zero

    def frame(self, data: bytes | bytearray, t: float, q: float, v: float) -> can.Message:
        special = mit.special_frame(data)
        if special == "enter":
            self.enabled = True
            self.cmd = (0.0, 0.0, 0.0, 0.0, 0.0)
        elif special == "exit":
            self.enabled = False
        elif special == "zero":
            if not self.enabled:
                self.zero = self.scaling.position_to_motor(q)
        else:
            self.cmd = mit.unpack_command(data, self.ranges)
            self.last_cmd_t = t
        s = self.scaling
        return self.frames.reply(self.motor_position(q), s.velocity_to_motor(v), s.torque_to_motor(self.torque), self.ranges)

    def motor_torque(self, t: float, q: float, v: float) -> float:
        if not self.enabled:
            return 0.0
        if t - self.last_cmd_t > self.emu.watchdog_s:
            self.cmd = (0.0, 0.0, 0.0, 0.0, 0.0)  # firmware watchdog: zero command
        p, vd, kp, kd, tff = self.cmd
        tau_m = kp * (p - self.motor_position(q)) + kd * (vd - self.scaling.velocity_to_motor(v)) + tff
        return min(max(tau_m, self.ranges.t_min), self.ranges.t_max)


class ImuNode:
    def __init__(self, channel: str, node_id: int, fd: bool) -> None:
        self.channel = channel
        self.frames = ImuFrames(node_id, fd)

    def sync(self, pitch: float, rate: float) -> can.Message:
        return self.frames.encode(pitch, rate)


class DriveBank:
    """All emulated nodes of the robot: routes frames in, the torque law every sub-step, frames out."""

    def __init__(self, robot: RobotDescription, can_config: CanConfig, emu: DriveEmulationConfig | None = None,
                 seed: int = 0) -> None:
        self.emu = emu or DriveEmulationConfig()
        self.rng = np.random.default_rng(seed)
        fd = {c.name: c.fd for c in can_config.channels}
        lim = robot.limits
        self.drives: list[Cia402Drive | MitDrive] = []
        for i, d in enumerate(can_config.drives):
            if d.joint != robot.joint_names[i]:
                raise ValueError(f"drive {i} is for joint {d.joint!r}, expected {robot.joint_names[i]!r} (model order)")
            if d.protocol == "mit":
                self.drives.append(MitDrive(i, d, fd[d.channel], self.emu))
            else:
                self.drives.append(Cia402Drive(i, d, fd[d.channel], float(lim.torque_nm[i]),
                                               (float(lim.position_rad[i, 0]), float(lim.position_rad[i, 1])),
                                               float(lim.velocity_rad_s[i]), self.emu))
        self.imu = None if can_config.imu is None else ImuNode(can_config.imu.channel, can_config.imu.node_id,
                                                               fd[can_config.imu.channel])
        self.channels = tuple(c.name for c in can_config.channels)
        # Routing: (channel, COB-ID) → (kind, drive, part, expected length).
        self._routes: dict[tuple[str, int], tuple[str, Any, int, int]] = {}
        for drive in self.drives:
            if isinstance(drive, MitDrive):
                self._routes[(drive.channel, drive.node_id)] = ("mit", drive, 0, mit.COMMAND_LEN)
            else:
                for part, (cob, size) in enumerate(zip(drive.frames.rpdo_ids, drive.frames.rpdo_sizes)):
                    self._routes[(drive.channel, cob)] = ("rpdo", drive, part, size)
        # Frames these nodes send themselves: udp_multicast loops every sent frame back to the sender,
        # and those echoes are neither commands nor unknown traffic.
        self._own: set[tuple[str, int]] = set()
        for drive in self.drives:
            if isinstance(drive, MitDrive):
                self._own.add((drive.channel, drive.cfg.reply_id))
            else:
                self._own.update((drive.channel, cob) for cob in drive.frames.tpdo_ids)
                self._own.add((drive.channel, cia402.EMCY_BASE + drive.node_id))
                self._own.add((drive.channel, cia402.HEARTBEAT_BASE + drive.node_id))
        if self.imu is not None:
            self._own.add((self.imu.channel, self.imu.frames.cob_id))
        self.cia = [d for d in self.drives if isinstance(d, Cia402Drive)]
        self.mit = [d for d in self.drives if isinstance(d, MitDrive)]
        self.sync_channels = tuple(
            c for c in self.channels if any(d.channel == c for d in self.cia) or (self.imu and self.imu.channel == c)
        )
        n = len(self.drives)
        # The CSP law's constants per joint, as Python floats (see joint_torque).
        self._kp = [float(d.cfg.kp) for d in self.drives]
        self._kd = [float(d.cfg.kd) for d in self.drives]
        self._lim = [d.torque_limit if isinstance(d, Cia402Drive) else 0.0 for d in self.drives]
        self._off = [float(d.cfg.offset_rad) for d in self.drives]
        self._scale = [d.cfg.direction * d.cfg.counts_per_rad if isinstance(d, Cia402Drive) else 1.0 for d in self.drives]
        self._pos_lo_list = (robot.limits.position_rad[:, 0] - self.emu.position_margin_rad).tolist()
        self._pos_hi_list = (robot.limits.position_rad[:, 1] + self.emu.position_margin_rad).tolist()
        self._vel_max_list = (robot.limits.velocity_rad_s * self.emu.velocity_fault_factor).tolist()
        self._sat_since: list[float | None] = [None] * n
        self._tau_list = [0.0] * n
        self._loop: tuple = ()
        self._qlist = [0.0] * n
        self._vlist = [0.0] * n
        self._pitch = 0.0
        self._rate = 0.0
        self._delayed: list[list[can.Message]] = []
        self._pending: list[tuple[str, can.Message]] = []
        self.emcy_log: list[dict[str, Any]] = []
        self.counters = {"unknown_id": 0, "bad_length": 0, "echo": 0, "rx": 0, "tx": 0, "tx_lost": 0, "rx_lost": 0,
                         "syncs": 0, "nmt": 0, "watchdog_quick_stops": 0, "faults": 0}
        self._emcy_sent = [0] * n
        self._dirty = True

    # ----------------------------------------------------------------------------- frames in
    def set_plant_state(self, q: np.ndarray, v: np.ndarray, pitch: float, rate: float) -> None:
        """The state the next feedback reports (the plant's state after its last step)."""
        self._qlist = q[3:].tolist()
        self._vlist = v[3:].tolist()
        self._pitch, self._rate = pitch, rate

    def handle(self, channel: str, msg: can.Message, t: float) -> str:
        """Route one received frame. Returns its kind: sync, nmt, rpdo, mit, echo, unknown, bad_length, lost, ignored."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.counters["unknown_id"] += 1
            return "unknown"
        cob = msg.arbitration_id
        if msg.is_extended_id:
            self.counters["unknown_id"] += 1
            return "unknown"
        if (channel, cob) in self._own:
            self.counters["echo"] += 1
            return "echo"
        self.counters["rx"] += 1
        if cob == cia402.SYNC_ID and channel in self.sync_channels:
            if msg.dlc > 1:  # CiA 301: SYNC has 0 bytes, or 1 with the counter
                self.counters["bad_length"] += 1
                return "bad_length"
            return "sync"
        if cob == cia402.NMT_ID and channel in self.sync_channels:
            try:
                command, node = cia402.decode_nmt(msg.data)
            except ValueError:
                self.counters["bad_length"] += 1
                return "bad_length"
            self.counters["nmt"] += 1
            for d in self.cia:
                if d.channel == channel and node in (0, d.node_id):
                    d.nmt_command(command, t, self._qlist[d.index])
                    self._dirty = True
            return "nmt"
        route = self._routes.get((channel, cob))
        if route is None:
            self.counters["unknown_id"] += 1
            return "unknown"
        kind, drive, part, size = route
        if len(msg.data) != size:
            self.counters["bad_length"] += 1
            return "bad_length"
        if self.emu.rx_loss and self.rng.random() < self.emu.rx_loss:
            self.counters["rx_lost"] += 1
            return "lost"
        if kind == "rpdo":
            drive.rpdo(part, msg.data, t)
        else:
            i = drive.index
            was = drive.enabled
            reply = drive.frame(msg.data, t, self._qlist[i], self._vlist[i])
            self._dirty = self._dirty or was != drive.enabled
            self._pending.append((channel, _copy(reply)))
        return kind

    # ------------------------------------------------------------------------------- at SYNC
    def commit(self, t: float, channel: str | None = None) -> None:
        """SYNC on `channel` (None: every channel): the drives there take their latched RPDOs."""
        for d in self.cia:
            if channel is None or d.channel == channel:
                d.commit(t, self._qlist[d.index])
        self.counters["watchdog_quick_stops"] = sum(d.watchdog_trips for d in self.cia)
        self._dirty = True  # targets and states may have changed

    def feedback(self, t: float, out: list[tuple[str, can.Message]], channel: str | None = None) -> None:
        """The answers to a SYNC on `channel` (None: all): TPDOs and the IMU frame, maybe lost or delayed."""
        self.counters["syncs"] += 1
        # Without loss or delay the frames go straight to `out` (same frames, same order, same draws).
        direct = not (self.emu.tx_loss or self.emu.tx_delay_cycles)
        frames: list[tuple[str, can.Message]] = out if direct else []
        first = len(out)
        noise = self.emu.encoder_noise_counts
        for d in self.cia:
            if channel is None or d.channel == channel:
                n = self.rng.normal(0.0, noise) if noise else 0.0
                i = d.index
                for m in d.feedback(self._qlist[i], self._vlist[i], self._tau_list[i], n):
                    frames.append((d.channel, m))
        if self.imu is not None and (channel is None or self.imu.channel == channel):
            pn, rn = self.emu.imu_pitch_noise_rad, self.emu.imu_rate_noise_rad_s
            pitch = self._pitch + (self.rng.normal(0.0, pn) if pn else 0.0)
            rate = self._rate + (self.rng.normal(0.0, rn) if rn else 0.0)
            frames.append((self.imu.channel, self.imu.sync(pitch, rate)))
        if direct:
            self.counters["tx"] += len(out) - first
            return
        if self.emu.tx_delay_cycles:
            # The codecs refill their messages in place: a frame held back must own its bytes.
            self._delayed.append([(c, _copy(m)) for c, m in frames])
            if len(self._delayed) <= self.emu.tx_delay_cycles:
                return
            frames = self._delayed.pop(0)
        self._emit(frames, out)

    def housekeeping(self, t: float, out: list[tuple[str, can.Message]]) -> None:
        """Heartbeats due, boot-ups, EMCYs raised since the last call, MIT replies (appended to `out`)."""
        frames = self._pending
        self._pending = []
        hb = self.emu.heartbeat_period_s
        for d in self.cia:
            if d.pending_boot or (hb > 0 and t >= d.next_heartbeat - 1e-12):
                if not d.pending_boot:
                    d.next_heartbeat += hb * max(1, math.floor((t - d.next_heartbeat) / hb) + 1)
                else:
                    d.next_heartbeat = t + hb if hb > 0 else math.inf
                frames.append((d.channel, _copy(d.heartbeat())))
        for d in self.cia:
            for te, code, register, why in d.emcy_log[self._emcy_sent[d.index]:]:
                self.emcy_log.append({"t": te, "joint": d.cfg.joint, "node_id": d.node_id, "code": code, "reason": why})
                frames.append((d.channel, can.Message(arbitration_id=cia402.EMCY_BASE + d.node_id,
                                                      data=cia402.encode_emcy(code, register), is_extended_id=False)))
            self._emcy_sent[d.index] = len(d.emcy_log)
        self._emit(frames, out)

    def _emit(self, frames: list[tuple[str, can.Message]], out: list[tuple[str, can.Message]]) -> None:
        loss = self.emu.tx_loss
        for item in frames:
            if loss and self.rng.random() < loss:
                self.counters["tx_lost"] += 1
                continue
            self.counters["tx"] += 1
            out.append(item)

    # ---------------------------------------------------------------------- torque, every sub-step
    def _refresh(self) -> None:
        """The CSP law's terms of every powered drive (after a state or command change)."""
        loop = []
        for d in self.cia:
            i = d.index
            on, qd, vd, toff = d.loop_terms()
            if on:
                loop.append((d, i, qd, vd, toff, self._kp[i], self._kd[i], self._lim[i], self._off[i], self._scale[i],
                             self._pos_lo_list[i], self._pos_hi_list[i], self._vel_max_list[i]))
            else:
                self._tau_list[i] = 0.0
        self._loop = tuple(loop)
        self._dirty = False

    def joint_torque(self, t: float, q: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
        """The drives' position loops at this sub-step (the `TorqueSource` of `HybridPlant.advance`).

        Six scalars: plain Python floats are faster here than numpy on 6-vectors. Each powered drive
        also checks its own limits here (position, velocity, how long it has been saturated); a fault
        cuts its torque from the next sub-step, as a drive's fault reaction would.
        """
        qj = q[3:].tolist()
        vj = v[3:].tolist()
        self._qlist, self._vlist = qj, vj
        if self._dirty:
            self._refresh()
        tau = self._tau_list
        sat_since = self._sat_since
        for d, i, qd, vd, toff, kp, kd, lim, off, scale, lo, hi, vmax in self._loop:
            qi, vi = qj[i], vj[i]
            # Encoder quantisation: the drive sees whole counts on its own side of the gear.
            qhat = round((qi - off) * scale) / scale + off
            x = kp * (qd - qhat) + kd * (vd - vi) + toff
            saturated = x > lim or x < -lim
            if saturated:
                x = lim if x > 0 else -lim
            tau[i] = x
            if qi < lo or qi > hi:
                d.fault(t, EMCY_REFERENCE_LIMIT, EMCY_REGISTER_GENERIC, f"position {qi:.3f} rad beyond limits")
            elif abs(vi) > vmax:
                d.fault(t, EMCY_VELOCITY_CONTROLLER, EMCY_REGISTER_GENERIC, f"velocity {vi:.2f} rad/s over limit")
            elif saturated:
                # I²t-style: how long this drive has been saturated without a break.
                since = sat_since[i]
                if since is None:
                    sat_since[i] = t
                    continue
                if t - since <= self.emu.torque_fault_time_s:
                    continue
                d.fault(t, cia402.EMCY_OVER_CURRENT, EMCY_REGISTER_CURRENT,
                        f"torque saturated at {d.torque_limit} N*m for more than {self.emu.torque_fault_time_s} s")
            else:
                sat_since[i] = None
                continue
            sat_since[i] = None
            self.counters["faults"] += 1
            self._dirty = True  # the fault reaction cuts the torque from the next sub-step
        for d in self.mit:
            i = d.index
            d.torque = d.scaling.motor_to_torque(d.motor_torque(t, qj[i], vj[i]))
            tau[i] = d.torque
        out[:] = tau

    # ------------------------------------------------------------------------------- reporting
    def drive_states(self) -> dict[str, str]:
        return {d.cfg.joint: (d.state.name if isinstance(d, Cia402Drive) else d.state) for d in self.drives}

    def applied_torque(self) -> np.ndarray:
        return np.array(self._tau_list)


def _copy(msg: can.Message) -> can.Message:
    """A frame that owns its data (the codecs refill their preallocated messages in place)."""
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=msg.is_extended_id,
                       is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, timestamp=msg.timestamp)
