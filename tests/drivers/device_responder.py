"""A tiny device side for tests: emulated CiA 402 drives, MIT motors and the IMU, built only from the
device-side codecs (the same ones the simulated plant uses). An ideal drive: position := target."""

from __future__ import annotations

from amber_hil.drivers import cia402, imu, mit
from amber_hil.drivers.bus import open_buses
from amber_hil.drivers.cia402 import Event, State


class Responder:
    def __init__(self, cfg, namespace: str, start_counts=None, interface="virtual", batch=False):
        self.cfg = cfg
        self.buses = open_buses(cfg, interface, namespace)
        # batch: what one service() sends on a bus goes out as one transfer (send_batch)
        self.batch = {name: [] for name in self.buses} if batch else None
        self.names = [c.name for c in cfg.channels]
        self.drives = []
        for i, d in enumerate(cfg.drives):
            fd = cfg.channel(d.channel).fd
            entry = dict(cfg=d, channel=d.channel, nmt=cia402.NmtState.PRE_OPERATIONAL)
            if d.protocol == "cia402":
                sm = cia402.Cia402StateMachine()
                sm.event(Event.INIT_DONE)
                entry.update(
                    frames=cia402.Cia402Frames(d.node_id, fd),
                    sm=sm,
                    rx=cia402.PdoValues(),
                    got=0,
                    pos=(start_counts or {}).get(i, 1000 * (i + 1)),
                    vel=0,
                    tq=0,
                )
            else:
                entry.update(frames=mit.MitFrames(d.node_id, d.reply_id), mode=False, p=0.1 * (i + 1), v=0.0, t=0.0)
            self.drives.append(entry)
        self.imu = imu.ImuFrames(cfg.imu.node_id, cfg.channel(cfg.imu.channel).fd) if cfg.imu else None
        self.imu_pitch, self.imu_rate = 0.05, -0.2
        self.silent: set[int] = set()  # drives that do not answer
        self.imu_silent = False  # the IMU does not answer a SYNC
        self.targets: dict[int, tuple] = {}
        self.controlwords: dict[int, list[int]] = {}
        self.nmt_log: list[tuple[str, int, int]] = []  # (channel, command, node) as received

    def send(self, channel, msg):
        if self.batch is not None:
            self.batch[channel].append(msg)
        else:
            self.buses[channel].send(msg)

    def service(self, timeout=0.0):
        """Answer everything queued (or wait up to `timeout` for the first frame)."""
        n = 0
        for name, bus in self.buses.items():
            t = timeout
            while (msg := bus.recv(t)) is not None:
                t = 0.0
                self.handle(name, msg)
                n += 1
        for name, frames in (self.batch or {}).items():
            if frames:
                self.buses[name].send_batch(frames)
                frames.clear()
        return n

    def handle(self, channel, msg):
        aid, data = msg.arbitration_id, bytes(msg.data)
        if aid == cia402.NMT_ID:
            cmd, node = cia402.decode_nmt(data)
            self.nmt_log.append((channel, int(cmd), int(node)))
            # CiA 301: start -> operational; stop -> stopped (no PDO, no SYNC answer)
            to = {cia402.NmtCommand.START: cia402.NmtState.OPERATIONAL, cia402.NmtCommand.STOP: cia402.NmtState.STOPPED}
            for e in self.drives:
                if e["channel"] == channel and node in (0, e["cfg"].node_id) and cmd in to:
                    e["nmt"] = to[cmd]
            return
        if aid == cia402.SYNC_ID:
            for i, e in enumerate(self.drives):
                if e["channel"] != channel or "sm" not in e or i in self.silent:
                    continue
                if e["nmt"] != cia402.NmtState.OPERATIONAL:
                    continue
                vals = cia402.PdoValues(e["sm"].statusword(), e["pos"], e["vel"], e["tq"])
                for m in e["frames"].tpdo_messages(vals):
                    self.send(channel, m)
            if self.imu is not None and self.cfg.imu.channel == channel and not self.imu_silent:
                self.send(channel, self.imu.encode(self.imu_pitch, self.imu_rate))
            return
        for i, e in enumerate(self.drives):
            if e["channel"] != channel:
                continue
            f = e["frames"]
            if "sm" in e and aid in f.rpdo_ids:
                part = f.rpdo_ids.index(aid)
                f.decode_rpdo(part, data, e["rx"])
                e["got"] |= 1 << part
                if e["got"] == (1 << f.n_rpdo) - 1:
                    e["got"] = 0
                    rx = e["rx"]
                    self.controlwords.setdefault(i, []).append(rx.word)
                    e["sm"].controlword(rx.word)
                    self.targets[i] = (rx.position, rx.velocity, rx.torque)
                    if e["sm"].state is State.OPERATION_ENABLED:
                        e["pos"], e["vel"], e["tq"] = rx.position, rx.velocity, rx.torque
                return
            if "mode" in e and aid == e["cfg"].node_id:
                r = e["cfg"].mit_ranges
                kind = mit.special_frame(data)
                if kind == "enter":
                    e["mode"] = True
                elif kind == "exit":
                    e["mode"] = False
                elif e["mode"]:
                    p, v, kp, kd, t = mit.unpack_command(data, r)
                    e["p"], e["v"], e["t"] = p, v, t
                    self.targets[i] = (p, v, kp, kd, t)
                if i not in self.silent:
                    self.send(channel, f.reply(e["p"], e["v"], e["t"], r))
                return

    def fault(self, i):
        sm = self.drives[i]["sm"]
        sm.event(Event.FAULT)
        sm.event(Event.FAULT_REACTION_DONE)

    def shutdown(self):
        for b in self.buses.values():
            b.shutdown()
