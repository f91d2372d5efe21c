"""Emulated joint drives and IMU of the simulated AMBER 3, speaking the driver layer's own codecs.

One `Cia402Drive` per joint (or `MitDrive` when the robot file's ``protocol = "mit"``) and one
`ImuNode`; a `DriveBank` holds them all and is the `TorqueSource` of the physics: at every physics
step `joint_torque(t, q, v, out)` runs each drive's servo (`sim_plant.servo`: its own loop rate,
encoder, velocity filter, current lag, saturation) up to t. Settings: `schema.plant_drives`.
Each CiA 402 drive serves its EDS over SDO (`drive_od`) and runs on what the master wrote there;
NMT, PDO timing, quick stop, deadline and faults follow CiA 301 / CiA 402 as in docs/drives.md,
"The emulated drive's side" and "The drive model".

Public API: `DriveBank(robot, can_config, settings=None, seed=0)` with `.handle(channel, msg, t) -> str`,
`.commit(t, channel=None)`, `.feedback(t, out, channel=None)`, `.housekeeping(t, out)`,
`.joint_torque(t, q, v, out)`, `.set_plant_state(q, v, pitch, rate)`, `.counters`, `.drive_states()`,
`.emcy_log`, `.events`, `.report()`, `.applied_torque()`.
"""

from __future__ import annotations

import math
import struct

import can
import numpy as np

from amber_hil.drivers import cia402, mit
from amber_hil.drivers import drive_objects as obj
from amber_hil.drivers import lockstep as lockstep_frame
from amber_hil.drivers.cia402 import Command, Event, NmtCommand, NmtState, State
from amber_hil.drivers.config import CanConfig, DriveConfig
from amber_hil.drivers.imu import ImuFrames
from amber_hil.robot.description import RobotDescription
from amber_hil.schema.plant_drives import PlantDrives
from amber_hil.sim_plant.drive_od import DriveObjects
from amber_hil.sim_plant.servo import ServoBank

# CiA 402 error codes used here beyond those `drivers.cia402` names (CiA 402-2 annex, error codes).
EMCY_REFERENCE_LIMIT = 0x8612
EMCY_VELOCITY_CONTROLLER = 0x8400
EMCY_REGISTER_GENERIC = 0x01
EMCY_REGISTER_CURRENT = 0x02
EMCY_REGISTER_COMMUNICATION = 0x10
EVENTS_KEPT = 200

_STATUSWORD = {state: cia402.encode_statusword(state) for state in State if state is not State.UNKNOWN}
# Where a mapped object's value sits in the (statusword, position, velocity, torque) sample of a TPDO.
_QUANTITY = {
    cia402.STATUSWORD.index: 0,
    cia402.POSITION_ACTUAL.index: 1,
    cia402.VELOCITY_ACTUAL.index: 2,
    cia402.TORQUE_ACTUAL.index: 3,
}
_RX_SLOT = {
    cia402.CONTROLWORD.index: "word",
    cia402.TARGET_POSITION.index: "position",
    cia402.VELOCITY_OFFSET.index: "velocity",
    cia402.TORQUE_OFFSET.index: "torque",
}
_NO_COMMAND = (0.0, 0.0, 0.0, 0.0, 0.0)


class DriveConfigError(ValueError):
    """The plant's drive settings do not fit the robot; the message names what and what is allowed."""


class _Outbox:
    """What canopen's SDO server sends through: frames queued for the bank's next housekeeping."""

    def __init__(self, channel: str, pending: list) -> None:
        self.channel, self.pending = channel, pending

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:  # noqa: ARG002 (canopen's signature)
        self.pending.append((self.channel, can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False)))


class _Tpdo:
    __slots__ = ("pack_into", "buf", "order", "message", "every")

    def __init__(self, cfg, fd: bool) -> None:
        st = struct.Struct("<" + "".join(f.code for f in cfg.fields))
        self.buf = bytearray(st.size)
        self.pack_into = st.pack_into
        self.order = tuple(_QUANTITY[f.index] for f in cfg.fields)
        self.message = can.Message(
            arbitration_id=cfg.cob_id, data=self.buf, is_extended_id=False, is_fd=fd, bitrate_switch=fd
        )
        self.every = cfg.transmission


class _Rpdo:
    __slots__ = ("unpack", "slots", "size", "synchronous", "timeout_s", "last_t")

    def __init__(self, cfg) -> None:
        st = struct.Struct("<" + "".join(f.code for f in cfg.fields))
        self.unpack = st.unpack
        self.slots = tuple(_RX_SLOT[f.index] for f in cfg.fields)
        self.size = st.size
        self.synchronous = cfg.transmission <= 240
        self.timeout_s = cfg.event_timer_ms / 1000.0
        self.last_t = 0.0


class Cia402Drive:
    """One emulated CiA 402 drive. Joint `index` in model order; SI on the joint side."""

    def __init__(
        self,
        index: int,
        cfg: DriveConfig,
        fd: bool,
        settings: PlantDrives,
        position_limits: tuple[float, float],
        velocity_limit: float,
    ) -> None:
        self.index = index
        self.cfg = cfg
        self.channel = cfg.channel
        self.node_id = cfg.node_id
        self.fd = fd
        self.settings = settings
        hw = settings.for_joint(cfg.joint)
        # The wire carries the drive's own encoder increments and per mille of its own rated torque.
        self.counts_per_rad = obj.counts_per_rad(settings.encoder_counts_per_rev, 1, *_gear(settings.gear_ratio))
        self.scaling = cia402.Cia402Scaling(
            cfg.direction, cfg.offset_rad, self.counts_per_rad, settings.rated_torque_nm
        )
        self.position_limits = position_limits
        self.velocity_limit = velocity_limit
        self.objects = DriveObjects(cfg.node_id, fd, settings, hw, lambda: int(self.nmt), self._live, self._written)
        self._rx = cia402.PdoValues()
        self._heartbeat = can.Message(
            arbitration_id=cia402.HEARTBEAT_BASE + cfg.node_id, data=bytearray(1), is_extended_id=False, is_fd=False
        )
        self.emcy_log: list[tuple[float, int, int, str]] = []
        self.gains_written = False  # 0x60FB written since power-on / reset node
        self.changed = True  # the servo's command must be refreshed
        self.nmt = NmtState.PRE_OPERATIONAL
        self.reset_node(0.0, 0.0)

    # -- lifecycle
    def reset_node(self, t: float, q: float) -> None:
        self.objects.reset_node()
        self.gains_written = False
        self.sm = cia402.Cia402StateMachine(int(self.objects.get(0x605A)))
        self.sm.event(Event.POWER_ON)
        self.sm.event(Event.INIT_DONE)
        self.target = self.hold = self.enabled_at = q
        self.velocity_offset = self.torque_offset = 0.0
        self.quick_stop_since = 0.0
        self.fault_code = 0
        self.watchdog_trips = 0
        self.reset_communication(t)

    def reset_communication(self, t: float) -> None:
        self.objects.reset_communication()
        self.nmt = NmtState.PRE_OPERATIONAL
        self.pending_boot = True
        self.next_heartbeat = t
        self._configure_pdos(t)

    def _configure_pdos(self, t: float) -> None:
        """The PDO engine as the objects say (at NMT start and after a reset)."""
        self.tpdos = tuple(_Tpdo(c, self.fd) for c in self.objects.pdos(rx=False))
        self.rpdos = {c.cob_id: _Rpdo(c) for c in self.objects.pdos(rx=True)}
        self._rx_seen = {cob: False for cob in self.rpdos}
        for r in self.rpdos.values():
            r.last_t = t
        self.changed = True

    @property
    def state(self) -> State:
        return self.sm.state

    @property
    def csp(self) -> bool:
        return self.objects.get(obj.MODES_DISPLAY) == obj.CSP

    @property
    def heartbeat_s(self) -> float:
        return self.objects.get(obj.PRODUCER_HEARTBEAT) / 1000.0

    def torque_limit(self) -> float:
        """The demand clamp: the lower of the drive's peak and 0x6072 (per mille of its rated torque)."""
        st = self.settings
        return min(st.peak_torque_nm, self.objects.get(obj.MAX_TORQUE) * st.rated_torque_nm / 1000.0)

    def gains(self) -> tuple[float, float]:
        return float(self.objects.get(obj.POSITION_GAINS, 1)), float(self.objects.get(obj.POSITION_GAINS, 2))

    def _written(self, index: int, sub: int) -> None:  # noqa: ARG002 (the drive_od callback's signature)
        if index == obj.POSITION_GAINS:
            self.gains_written = True
        self.changed = True

    def _live(self, index: int) -> int | None:
        if index == cia402.STATUSWORD.index:
            return _STATUSWORD[self.sm.state]
        return None

    # -- frames in
    def nmt_command(self, command: int, t: float, q: float) -> None:
        if command == NmtCommand.START:
            if self.nmt != NmtState.OPERATIONAL:
                self._configure_pdos(t)
            self.nmt = NmtState.OPERATIONAL
        elif command in (NmtCommand.STOP, NmtCommand.PRE_OPERATIONAL):
            self._lost_communication(t, q, "NMT left operational")
            self.nmt = NmtState.STOPPED if command == NmtCommand.STOP else NmtState.PRE_OPERATIONAL
        elif command == NmtCommand.RESET_NODE:
            self.reset_node(t, q)
        elif command == NmtCommand.RESET_COMMUNICATION:
            self._lost_communication(t, q, "NMT reset communication")
            self.reset_communication(t)
        self.changed = True

    def rpdo(self, cob: int, data: bytes | bytearray, t: float, q: float) -> str:
        """One RPDO frame; returns its kind for the bank's counters (rpdo or bad_length)."""
        r = self.rpdos[cob]
        if len(data) != r.size:
            return "bad_length"
        for slot, value in zip(r.slots, r.unpack(data), strict=True):
            setattr(self._rx, slot, value)
        r.last_t = t
        self._rx_seen[cob] = True
        if not r.synchronous:
            self._take(t, q)
        return "rpdo"

    # -- at SYNC
    def commit(self, t: float, q: float) -> None:
        """SYNC: latched RPDOs take effect (CSP), the deadline and the quick-stop ramp are checked."""
        if self.nmt != NmtState.OPERATIONAL:
            return
        if any(self._rx_seen.values()):
            self._take(t, q)
        self.check_deadline(t, q)

    def _take(self, t: float, q: float) -> None:
        s = self.scaling
        self.target = s.counts_to_position(self._rx.position)
        self.velocity_offset = s.counts_to_velocity(self._rx.velocity)
        self.torque_offset = s.permille_to_torque(self._rx.torque)
        before = self.sm.state
        self.sm.controlword(self._rx.word)
        self._entered(before, t, q)
        for cob in self._rx_seen:
            self._rx_seen[cob] = False
        self.changed = True

    def check_deadline(self, t: float, q: float) -> None:
        st = self.sm.state
        if st is State.OPERATION_ENABLED:
            for r in self.rpdos.values():
                if r.timeout_s > 0 and t - r.last_t > r.timeout_s + 1e-12:
                    self._lost_communication(
                        t, q, f"no RPDO for {t - r.last_t:.4f} s (event timer {r.timeout_s * 1e3:g} ms)"
                    )
                    self.watchdog_trips += 1
                    break
        elif (
            st is State.QUICK_STOP_ACTIVE
            and self.sm.quick_stop_option <= 4
            and t - self.quick_stop_since >= self.settings.quick_stop_time_s
        ):
            self.sm.event(Event.QUICK_STOP_DONE)  # option 1-4: the stop ramp is over, disable
            self.changed = True

    def _entered(self, before: State, t: float, q: float) -> None:
        now = self.sm.state
        if now is State.QUICK_STOP_ACTIVE and before is not State.QUICK_STOP_ACTIVE:
            self.hold, self.quick_stop_since = q, t
        if now is State.OPERATION_ENABLED and before is not State.OPERATION_ENABLED:
            self.enabled_at = q

    def _lost_communication(self, t: float, q: float, why: str) -> None:
        if self.sm.state is State.OPERATION_ENABLED:
            self.sm.state, _ = cia402.step(self.sm.state, Command.QUICK_STOP, self.sm.quick_stop_option)
            self.hold, self.quick_stop_since = q, t
            self.emcy(t, cia402.EMCY_COMMUNICATION_TIMEOUT, EMCY_REGISTER_COMMUNICATION, f"quick stop: {why}")
            self.changed = True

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
        self.changed = True

    def loop_terms(self) -> tuple[bool, float, float, float]:
        """(on, q_d, q̇_d, τ_off) of the position loop in the current state."""
        st = self.sm.state
        if st is State.OPERATION_ENABLED:
            if not self.csp:
                return True, self.enabled_at, 0.0, 0.0
            return True, self.target, self.velocity_offset, self.torque_offset
        if st is State.QUICK_STOP_ACTIVE:
            return True, self.hold, 0.0, 0.0
        return False, 0.0, 0.0, 0.0

    def heartbeat(self) -> can.Message:
        self._heartbeat.data[0] = 0x00 if self.pending_boot else int(self.nmt)
        self.pending_boot = False
        return self._heartbeat


class MitDrive:
    """One emulated MIT-protocol motor (no NMT, no SYNC, no SDO: it answers every frame)."""

    def __init__(self, index: int, cfg: DriveConfig, fd: bool, settings: PlantDrives) -> None:
        self.index = index
        self.cfg = cfg
        self.channel = cfg.channel
        self.node_id = cfg.node_id
        self.ranges = cfg.mit_ranges or mit.MitRanges()
        self.scaling = mit.MitScaling(cfg.direction, cfg.offset_rad, self.ranges)
        self.frames = mit.MitFrames(cfg.node_id, cfg.reply_id, fd)
        self.watchdog_s = settings.rpdo_timeout_ms / 1000.0
        self.enabled = False
        self.zero = 0.0  # motor-side position offset set by "set zero"
        self.cmd = _NO_COMMAND
        self.last_cmd_t = 0.0
        self.changed = True
        self.watchdog_trips = 0

    @property
    def state(self) -> str:
        return "motor" if self.enabled else "rest"

    def frame(self, data: bytes | bytearray, t: float, q: float, v: float, torque: float) -> can.Message:
        special = mit.special_frame(data)
        if special == "enter":
            self.enabled = True
            self.cmd = _NO_COMMAND
        elif special == "exit":
            self.enabled = False
        elif special == "zero":
            if not self.enabled:
                self.zero = self.scaling.position_to_motor(q)
        else:
            self.cmd = mit.unpack_command(data, self.ranges)
            self.last_cmd_t = t
        self.changed = True
        s = self.scaling
        return self.frames.reply(
            s.position_to_motor(q) - self.zero, s.velocity_to_motor(v), s.torque_to_motor(torque), self.ranges
        )

    def check_watchdog(self, t: float) -> None:
        if self.enabled and self.cmd is not _NO_COMMAND and t - self.last_cmd_t > self.watchdog_s:
            self.cmd = _NO_COMMAND  # firmware watchdog: zero command
            self.watchdog_trips += 1
            self.changed = True

    def loop_terms(self) -> tuple[bool, float, float, float, float, float]:
        """(on, q_d, q̇_d, τ_ff, kp, kd) on the joint side (the law is the same in either sign)."""
        if not self.enabled:
            return False, 0.0, 0.0, 0.0, 0.0, 0.0
        p, vd, kp, kd, tff = self.cmd
        s = self.scaling
        return True, s.motor_to_position(p + self.zero), s.motor_to_velocity(vd), s.motor_to_torque(tff), kp, kd


class ImuNode:
    def __init__(self, channel: str, node_id: int, fd: bool) -> None:
        self.channel = channel
        self.frames = ImuFrames(node_id, fd)

    def sync(self, pitch: float, rate: float) -> can.Message:
        return self.frames.encode(pitch, rate)


class DriveBank:
    """All emulated nodes of the robot: routes frames in, runs the servos every physics step, frames out."""

    def __init__(
        self, robot: RobotDescription, can_config: CanConfig, settings: PlantDrives | None = None, seed: int = 0
    ) -> None:
        self.settings = settings or PlantDrives()
        st = self.settings
        unknown = sorted(set(st.joints) - set(robot.joint_names))
        if unknown:
            raise DriveConfigError(
                f"plant drives: joints {unknown} are not joints of the robot ({', '.join(robot.joint_names)})"
            )
        self.rng = np.random.default_rng(seed)
        # Received frames are lost by a stream of their own bus: each bus is one FIFO, but the order
        # in which the plant reads two buses' frames depends on thread timing, and one stream for
        # both made a seed's losses depend on it.
        self._rx_rng = {c.name: np.random.default_rng((seed, k + 1)) for k, c in enumerate(can_config.channels)}
        fd = {c.name: c.fd for c in can_config.channels}
        lim = robot.limits
        self.drives: list[Cia402Drive | MitDrive] = []
        for i, d in enumerate(can_config.drives):
            if d.joint != robot.joint_names[i]:
                raise DriveConfigError(
                    f"drive {i} is for joint {d.joint!r}, expected {robot.joint_names[i]!r} (model order)"
                )
            if d.protocol == "mit":
                self.drives.append(MitDrive(i, d, fd[d.channel], st))
            else:
                self.drives.append(
                    Cia402Drive(
                        i,
                        d,
                        fd[d.channel],
                        st,
                        (float(lim.position_rad[i, 0]), float(lim.position_rad[i, 1])),
                        float(lim.velocity_rad_s[i]),
                    )
                )
        self.imu = (
            None
            if can_config.imu is None
            else ImuNode(can_config.imu.channel, can_config.imu.node_id, fd[can_config.imu.channel])
        )
        self.channels = tuple(c.name for c in can_config.channels)
        self.cia = [d for d in self.drives if isinstance(d, Cia402Drive)]
        self.mit = [d for d in self.drives if isinstance(d, MitDrive)]
        self._pending: list[tuple[str, can.Message]] = []
        for d in self.cia:
            d.objects.sdo.network = _Outbox(d.channel, self._pending)
        self.sync_channels = tuple(
            c for c in self.channels if any(d.channel == c for d in self.cia) or (self.imu and self.imu.channel == c)
        )
        n = len(self.drives)
        cpr = [
            d.cfg.direction * (d.counts_per_rad if isinstance(d, Cia402Drive) else st.mit_counts_per_rad)
            for d in self.drives
        ]
        self.servo = ServoBank(st, cpr, [float(d.cfg.offset_rad) for d in self.drives])
        self._pos_lo = (lim.position_rad[:, 0] - st.position_margin_rad).tolist()
        self._pos_hi = (lim.position_rad[:, 1] + st.position_margin_rad).tolist()
        self._vel_max = (lim.velocity_rad_s * st.velocity_fault_factor).tolist()
        self._sat_since: list[float | None] = [None] * n
        # Per CiA 402 drive: (drive, joint index, position limits with margin, velocity fault limit).
        self._limits = tuple(
            (d, d.index, self._pos_lo[d.index], self._pos_hi[d.index], self._vel_max[d.index]) for d in self.cia
        )
        self._tau = [0.0] * n
        self._qlist = [0.0] * n
        self._vlist = [0.0] * n
        self._pitch = self._rate = 0.0
        self._t = 0.0
        # Feedback delay: per SYNC a sample per drive (position, velocity, torque in wire units) and of the IMU.
        depth = st.feedback_delay_cycles + 1
        self._samples = [[(0, 0, 0)] * depth for _ in range(n)]
        self._imu_samples = [(0.0, 0.0)] * depth
        # SYNCs answered per channel (None: all at once, lockstep): in realtime each channel's SYNC
        # comes as its own frame, and a drive's delay ring and TPDO transmission type (CiA 301
        # 0x1800 sub 2, every n-th SYNC) count the SYNCs of its own bus only.
        self._sync_count: dict[str | None, int] = {}
        self.emcy_log: list[dict] = []
        self.events: list[dict] = []
        self.counters = {
            "unknown_id": 0,
            "bad_length": 0,
            "echo": 0,
            "rx": 0,
            "tx": 0,
            "tx_lost": 0,
            "rx_lost": 0,
            "syncs": 0,
            "nmt": 0,
            "sdo": 0,
            "watchdog_quick_stops": 0,
            "faults": 0,
        }
        self._emcy_sent = [0] * n
        self._peak_current = [0.0] * n
        self._sat_events = [0] * n
        self._rebuild_routes()

    def preconfigure(self, parameters) -> None:
        """Write the master's set-up (`drivers.drive_objects.setup_steps`) straight into each drive's
        objects, through the same firmware rules as over SDO but without a bus: for benchmarks and unit
        tests of the servo. A run configures the drives over SDO (`drivers.drive_setup`)."""
        by_node = {(d.node_id, d.cfg.joint): d for d in self.cia}
        for p in parameters:
            d = by_node[(p.node_id, p.joint)]
            for step in obj.setup_steps(p):
                if step.write:
                    var = d.objects.find(step.index, step.sub)
                    d.objects.set_data(step.index, step.sub, var.encode_raw(step.value), check_writable=True)

    # ----------------------------------------------------------------------------- routing
    def _rebuild_routes(self) -> None:
        """(channel, COB-ID) → (kind, drive) for what the nodes receive, and the frames they send
        themselves (udp_multicast loops every sent frame back to its sender: echoes are not commands)."""
        routes: dict[tuple[str, int], tuple[str, object]] = {}
        own: set[tuple[str, int]] = set()
        for d in self.cia:
            routes[(d.channel, d.objects.sdo.rx_cobid)] = ("sdo", d)
            if d.nmt == NmtState.OPERATIONAL:
                for cob in d.rpdos:
                    routes[(d.channel, cob)] = ("rpdo", d)
            for c in (
                *(cfg.cob_id for cfg in d.objects.pdos(rx=False)),
                cia402.TPDO1_BASE + d.node_id,
                cia402.TPDO2_BASE + d.node_id,
                d.objects.sdo.tx_cobid,
                cia402.EMCY_BASE + d.node_id,
                cia402.HEARTBEAT_BASE + d.node_id,
            ):
                own.add((d.channel, c))
        for d in self.mit:
            routes[(d.channel, d.node_id)] = ("mit", d)
            own.add((d.channel, d.cfg.reply_id))
        if self.imu is not None:
            own.add((self.imu.channel, self.imu.frames.cob_id))
        for c in self.sync_channels:
            own.add((c, lockstep_frame.SERVED_ID))  # the plant's own served frame (udp_multicast echo)
        self._routes, self._own = routes, own

    # ----------------------------------------------------------------------------- frames in
    def set_plant_state(self, q: np.ndarray, v: np.ndarray, pitch: float, rate: float) -> None:
        """The state the next feedback samples (the plant's state after its last step)."""
        self._qlist = q[3:].tolist()
        self._vlist = v[3:].tolist()
        self._pitch, self._rate = pitch, rate
        if math.isnan(self.servo.t):  # power-on: the encoders read where the joints are
            self.servo.reset(self._t, self._qlist, self._vlist)

    def handle(self, channel: str, msg: can.Message, t: float) -> str:
        """Route one received frame. Returns its kind: sync, nmt, sdo, rpdo, mit, echo, unknown, bad_length, lost."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.counters["unknown_id"] += 1
            return "unknown"
        cob = msg.arbitration_id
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
                    if command == NmtCommand.START:
                        self._event(t, d, "configuration", self._configuration(d))
            self._rebuild_routes()
            return "nmt"
        route = self._routes.get((channel, cob))
        if route is None:
            self.counters["unknown_id"] += 1
            return "unknown"
        kind, drive = route
        if kind == "sdo":
            if drive.nmt == NmtState.STOPPED or len(msg.data) != 8:
                self.counters["bad_length" if len(msg.data) != 8 else "unknown_id"] += 1
                return "bad_length" if len(msg.data) != 8 else "unknown"
            self.counters["sdo"] += 1
            drive.objects.on_sdo_request(cob, msg.data, t)
            return "sdo"
        if self.settings.rx_loss and self._rx_rng[channel].random() < self.settings.rx_loss:
            self.counters["rx_lost"] += 1
            return "lost"
        i = drive.index
        if kind == "rpdo":
            got = drive.rpdo(cob, msg.data, t, self._qlist[i])
            if got == "bad_length":
                self.counters["bad_length"] += 1
            return got
        if len(msg.data) != mit.COMMAND_LEN:
            self.counters["bad_length"] += 1
            return "bad_length"
        reply = drive.frame(msg.data, t, self.servo.position(i), self.servo.velocity[i], self.servo.current[i])
        self._pending.append((channel, _copy(reply)))
        return "mit"

    # ------------------------------------------------------------------------------- at SYNC
    def commit(self, t: float, channel: str | None = None) -> None:
        """SYNC on `channel` (None: every channel): the drives there take their latched RPDOs."""
        for d in self.cia:
            if channel is None or d.channel == channel:
                d.commit(t, self._qlist[d.index])
        self.counters["watchdog_quick_stops"] = sum(d.watchdog_trips for d in self.cia)

    def feedback(self, t: float, out: list[tuple[str, can.Message]], channel: str | None = None) -> None:
        """The answers to a SYNC on `channel` (None: all): TPDOs and the IMU frame, each carrying the
        state sampled `feedback_delay_cycles` SYNCs ago, maybe lost."""
        self.counters["syncs"] += 1
        st = self.settings
        depth = st.feedback_delay_cycles + 1
        k = self._sync_count.get(channel, 0)
        self._sync_count[channel] = k + 1
        # ring of `depth` samples: this SYNC's goes to slot k, the one sent is from SYNC k - delay (the
        # first sample until there is one that old)
        now, then = k % depth, (k + 1) % depth if k >= depth - 1 else 0
        frames: list[tuple[str, can.Message]] = []
        noise = st.encoder_noise_counts
        tnoise = st.torque_noise_nm
        servo = self.servo
        for d in self.cia:
            if channel is not None and d.channel != channel:
                continue
            i = d.index
            s = d.scaling
            position = s.position_to_counts(self._qlist[i])  # the encoder latched at SYNC
            if noise:
                position = cia402.saturate(position + int(round(self.rng.normal(0.0, noise))), "i")
            torque = servo.current[i] + (self.rng.normal(0.0, tnoise) if tnoise else 0.0)
            velocity = self._vlist[i] if servo.exact_velocity else servo.velocity[i]
            ring = self._samples[i]
            ring[now] = (position, s.velocity_to_counts(velocity), s.torque_to_permille(torque))
            if d.nmt != NmtState.OPERATIONAL:
                continue
            values = (_STATUSWORD[d.sm.state], *ring[then])
            for p in d.tpdos:
                if k % p.every == 0:
                    p.pack_into(p.buf, 0, *[values[j] for j in p.order])
                    frames.append((d.channel, p.message))
        if self.imu is not None and (channel is None or self.imu.channel == channel):
            pn, rn = st.imu_pitch_noise_rad, st.imu_rate_noise_rad_s
            self._imu_samples[now] = (
                self._pitch + st.imu_pitch_bias_rad + (self.rng.normal(0.0, pn) if pn else 0.0),
                self._rate + (self.rng.normal(0.0, rn) if rn else 0.0),
            )
            frames.append((self.imu.channel, self.imu.sync(*self._imu_samples[then])))
        self._emit(frames, out)

    def housekeeping(self, t: float, out: list[tuple[str, can.Message]]) -> None:
        """Heartbeats due, boot-ups, EMCYs raised since the last call, SDO answers and MIT replies (to `out`)."""
        frames = self._pending[:]
        self._pending.clear()
        for d in self.cia:
            d.check_deadline(t, self._qlist[d.index])
            hb = d.heartbeat_s
            if d.pending_boot or (hb > 0 and t >= d.next_heartbeat - 1e-12):
                if not d.pending_boot:
                    d.next_heartbeat += hb * max(1, math.floor((t - d.next_heartbeat) / hb) + 1)
                else:
                    d.next_heartbeat = t + hb if hb > 0 else math.inf
                frames.append((d.channel, _copy(d.heartbeat())))
        for d in self.mit:
            d.check_watchdog(t)
        self.counters["watchdog_quick_stops"] = sum(d.watchdog_trips for d in self.cia)
        for d in self.cia:
            for te, code, register, why in d.emcy_log[self._emcy_sent[d.index] :]:
                self.emcy_log.append({"t": te, "joint": d.cfg.joint, "node_id": d.node_id, "code": code, "reason": why})
                self._event(te, d, "emcy", f"0x{code:04X} {why}")
                frames.append(
                    (
                        d.channel,
                        can.Message(
                            arbitration_id=cia402.EMCY_BASE + d.node_id,
                            data=cia402.encode_emcy(code, register),
                            is_extended_id=False,
                        ),
                    )
                )
            self._emcy_sent[d.index] = len(d.emcy_log)
        self._emit(frames, out, sdo_kept=True)

    def _emit(
        self, frames: list[tuple[str, can.Message]], out: list[tuple[str, can.Message]], sdo_kept: bool = False
    ) -> None:
        loss = self.settings.tx_loss
        for item in frames:
            # SDO answers are never dropped: the set-up is not a target of the link's disturbances.
            if loss and not (sdo_kept and 0x580 < item[1].arbitration_id < 0x600) and self.rng.random() < loss:
                self.counters["tx_lost"] += 1
                continue
            self.counters["tx"] += 1
            out.append(item)

    # ---------------------------------------------------------------------- torque, every physics step
    def _refresh(self) -> None:
        """The servo's command of every drive whose state, set-point or objects changed."""
        sv = self.servo
        for d in self.drives:
            if not d.changed:
                continue
            i = d.index
            if isinstance(d, Cia402Drive):
                on, qd, vd, toff = d.loop_terms()
                kp, kd = d.gains()
                lim = d.torque_limit()
                lo, hi = -lim, lim
            else:
                on, qd, vd, toff, kp, kd = d.loop_terms()
                r, sign = d.ranges, d.cfg.direction
                lo, hi = (r.t_min, r.t_max) if sign > 0 else (-r.t_max, -r.t_min)
            sv.on[i], sv.qd[i], sv.vd[i], sv.toff[i], sv.kp[i], sv.kd[i], sv.lo[i], sv.hi[i] = (
                on,
                qd,
                vd,
                toff,
                kp,
                kd,
                lo,
                hi,
            )
            d.changed = False

    def joint_torque(self, t: float, q: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
        """The drives' servos up to this physics step (the physics' `TorqueSource`).

        Each powered drive also checks its own limits here (position, velocity, how long its demand has
        been clamped); a fault cuts its demand from the next step (the current then decays)."""
        qj = q[3:].tolist()
        vj = v[3:].tolist()
        self._qlist, self._vlist, self._t = qj, vj, t
        for m in self.mit:
            m.check_watchdog(t)
        self._refresh()
        tau = self._tau
        sv = self.servo
        sv.advance(t, qj, vj, tau)
        peak, sat_since, on, saturated = self._peak_current, self._sat_since, sv.on, sv.saturated
        for d, i, q_lo, q_hi, v_max in self._limits:
            x = tau[i]
            if x > peak[i] or -x > peak[i]:
                peak[i] = x if x > 0 else -x
            if not on[i]:
                sat_since[i] = None
                continue
            qi, vi = qj[i], vj[i]
            if q_lo <= qi <= q_hi and -v_max <= vi <= v_max and not saturated[i]:
                sat_since[i] = None  # the common case: within every limit
                continue
            self._check_limits(d, i, t, qi, vi, q_lo, q_hi, v_max)
        out[:] = tau

    def _check_limits(
        self, d: Cia402Drive, i: int, t: float, qi: float, vi: float, q_lo: float, q_hi: float, v_max: float
    ) -> None:
        """A powered drive outside a limit or clamped: fault at once, or after `torque_fault_time_s` clamped."""
        sv = self.servo
        if qi < q_lo or qi > q_hi:
            d.fault(t, EMCY_REFERENCE_LIMIT, EMCY_REGISTER_GENERIC, f"position {qi:.3f} rad beyond limits")
        elif abs(vi) > v_max:
            d.fault(t, EMCY_VELOCITY_CONTROLLER, EMCY_REGISTER_GENERIC, f"velocity {vi:.2f} rad/s over limit")
        else:  # clamped: the drive's I²t protection, how long without a break
            since = self._sat_since[i]
            if since is None:
                self._sat_since[i] = t
                self._sat_events[i] += 1
                if self._sat_events[i] <= 20:
                    self._event(t, d, "saturation", f"demand clamped at {sv.hi[i]:.1f} N*m")
                return
            if t - since <= self.settings.torque_fault_time_s:
                return
            d.fault(
                t,
                cia402.EMCY_OVER_CURRENT,
                EMCY_REGISTER_CURRENT,
                f"torque clamped at {sv.hi[i]:.1f} N*m for more than {self.settings.torque_fault_time_s} s",
            )
        self._sat_since[i] = None
        self.counters["faults"] += 1

    # ------------------------------------------------------------------------------- reporting
    def _event(self, t: float, d, kind: str, detail: str) -> None:
        if len(self.events) < EVENTS_KEPT:
            self.events.append({"t": t, "joint": d.cfg.joint, "kind": kind, "detail": detail})

    def _configuration(self, d: Cia402Drive) -> str:
        kp, kd = d.gains()
        mode = d.objects.get(obj.MODES_DISPLAY)
        return (
            f"NMT start with Kp {kp:g}, Kd {kd:g} ({'written by the master' if d.gains_written else 'factory'}), "
            f"mode {mode}{'' if mode == obj.CSP else ' (not CSP: holds where enabled)'}, max torque "
            f"{d.torque_limit():g} N*m, RPDOs {[hex(c) for c in d.rpdos]}, TPDOs "
            f"{[hex(p.message.arbitration_id) for p in d.tpdos]}"
        )

    def report(self) -> dict[str, dict]:
        """Per joint: what the drive ran on and what it did (for the plant's summary)."""
        sv = self.servo
        out = {}
        for d in self.drives:
            i = d.index
            row = {
                "state": d.state.name if isinstance(d, Cia402Drive) else d.state,
                "peak_current_nm": round(self._peak_current[i], 4),
                "saturated_s": sv.saturated_ticks[i] * (sv.period or 0.0) if sv.period else None,
                "saturation_events": self._sat_events[i],
            }
            if isinstance(d, Cia402Drive):
                kp, kd = d.gains()
                row.update(
                    nmt=NmtState(d.nmt).name,
                    kp=kp,
                    kd=kd,
                    gains="master (SDO)" if d.gains_written else "factory",
                    mode=int(d.objects.get(obj.MODES_DISPLAY)),
                    max_torque_nm=d.torque_limit(),
                    sdo_writes=d.objects.writes,
                    sdo_aborts=d.objects.aborts,
                    deadline_trips=d.watchdog_trips,
                )
            out[d.cfg.joint] = row
        return out

    def model(self) -> dict:
        """The drive model the servos run (for the summary: what 'the drives' were in this run)."""
        st = self.settings
        return {
            "profile": st.profile,
            "position_loop_hz": st.position_loop_hz,
            "current_time_constant_s": st.current_time_constant_s,
            "peak_torque_nm": st.peak_torque_nm,
            "encoder_counts_per_rad": abs(self.servo.cpr[0]) if self.drives else None,
            "velocity_source": st.velocity_source,
            "velocity_filter_hz": st.velocity_filter_hz,
            "torque_noise_nm": st.torque_noise_nm,
            "feedback_delay_cycles": st.feedback_delay_cycles,
        }

    def all_enabled(self) -> bool:
        """Every drive applies its law (CiA 402 operation enabled; MIT motor mode)."""
        for d in self.cia:
            if d.state is not State.OPERATION_ENABLED:
                return False
        for d in self.mit:
            if not d.enabled:
                return False
        return True

    def drive_states(self) -> dict[str, str]:
        return {d.cfg.joint: (d.state.name if isinstance(d, Cia402Drive) else d.state) for d in self.drives}

    def applied_torque(self) -> np.ndarray:
        return np.array(self._tau)


def _gear(ratio: float) -> tuple[int, int]:
    g = obj.gear_fraction(ratio)
    return g.numerator, g.denominator


def _copy(msg: can.Message) -> can.Message:
    """A frame that owns its data (the codecs refill their preallocated messages in place)."""
    return can.Message(
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data),
        is_extended_id=msg.is_extended_id,
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
        timestamp=msg.timestamp,
    )
