"""Property-based fuzz of the emulated drives (DriveBank): random and mutated frames from the bus.

The bank is brought to operation enabled as a master would (SDO set-up values, NMT start, 0x06 ->
0x07 -> 0x0F); then every example feeds it a stream of frames: random ids and payloads, frames on its
own ids (SYNC, NMT with any command and node, RPDOs, SDO requests, MIT commands) with random or wrong
lengths, corrupted copies of the master's genuine RPDOs, extended / remote / error frames, with SYNC
commits, feedback, housekeeping and physics steps in between. No exception may escape; every frame
is accounted for in the bank's counters; a frame of the wrong length on an id the node listens to is
always `bad_length`, and a frame taken (rpdo, sdo, nmt, sync, mit) always had the right length.
"""

from __future__ import annotations

import copy
from collections import Counter

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amber_hil.config import can_config as can_config_of
from amber_hil.config import read_robot_document, validate_robot_file
from amber_hil.drivers import cia402, mit
from amber_hil.drivers.drive_objects import drive_parameters
from amber_hil.schema.plant_drives import PlantDrives
from amber_hil.sim_plant.drives import Cia402Drive, DriveBank

KINDS = {"sync", "nmt", "sdo", "rpdo", "mit", "echo", "unknown", "bad_length", "lost"}
TAKEN = {"sync", "nmt", "sdo", "rpdo", "mit"}
FED = Counter()


def _config(mit_ankle: bool):
    raw = copy.deepcopy(read_robot_document().doc)
    if mit_ankle:
        raw["drives"][5].update(protocol="mit", reply_id=0x7F0, kp=50.0, kd=1.0, t_min=-30.0, t_max=30.0)
        del raw["drives"][5]["counts_per_rad"], raw["drives"][5]["rated_torque_nm"]
    return can_config_of(validate_robot_file(raw, lambda loc: "robot.toml"))


CONFIGS = {}


def _bank(robot, mit_ankle: bool, seed: int):
    if mit_ankle not in CONFIGS:
        CONFIGS[mit_ankle] = _config(mit_ankle)
    cfg = CONFIGS[mit_ankle]
    bank = DriveBank(robot, cfg, PlantDrives.realistic(), seed=seed)
    bank.preconfigure(drive_parameters(cfg, robot.limits.torque_nm))
    q = robot.squat_configuration()
    bank.set_plant_state(q, np.zeros(robot.nv), 0.0, 0.0)
    for c in cfg.channels:
        bank.handle(c.name, can.Message(arbitration_id=0, data=b"\x01\x00", is_extended_id=False), 0.0)
    return cfg, bank, q


def _rpdos(cfg, word: int, targets) -> list[tuple[str, can.Message]]:
    out = []
    for i, d in enumerate(cfg.drives):
        if d.protocol != "cia402":
            continue
        codec = cia402.Cia402Frames(d.node_id, cfg.channel(d.channel).fd)
        s = cia402.Cia402Scaling.from_drive(d)
        values = cia402.PdoValues(word, s.position_to_counts(float(targets[i])))
        out += [(d.channel, copy.deepcopy(m)) for m in codec.rpdo_messages(values)]
    return out


def _expected_length(bank: DriveBank, channel: str, msg: can.Message) -> int | None:
    """The length the node listening on this id takes (None: nobody listens, or any length <= 1)."""
    cob = msg.arbitration_id
    if cob == cia402.NMT_ID:
        return 2
    for d in bank.drives:
        if d.channel != channel:
            continue
        if isinstance(d, Cia402Drive):
            if cob == d.objects.sdo.rx_cobid:
                return 8
            if d.nmt == cia402.NmtState.OPERATIONAL and cob in d.rpdos:
                return d.rpdos[cob].size
        elif cob == d.node_id:
            return mit.COMMAND_LEN
    return None


@st.composite
def frame(draw, cfg, genuine):
    channels = [c.name for c in cfg.channels]
    how = draw(st.sampled_from(("random", "own_id", "mutated", "nmt", "sync", "sdo", "mit", "flags")))
    if how == "mutated" and genuine:
        channel, base = draw(st.sampled_from(genuine))
        data = bytearray(base.data)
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
        return channel, can.Message(arbitration_id=base.arbitration_id, data=bytes(data), is_extended_id=False)
    channel = draw(st.sampled_from(channels))
    data = draw(st.binary(max_size=64))
    if how == "nmt":
        if draw(st.integers(0, 3)):
            node = draw(st.sampled_from([0, *(d.node_id for d in cfg.drives), draw(st.integers(0, 255))]))
            # mostly harmless commands, so the stream keeps reaching operational drives
            command = draw(st.sampled_from([0x01, 0x01, 0x01, 0x80, 0x02, 0x81, 0x82, draw(st.integers(0, 255))]))
            data = bytes((command, node))
        return channel, can.Message(arbitration_id=cia402.NMT_ID, data=data[:3], is_extended_id=False)
    if how == "sync":
        return channel, can.Message(
            arbitration_id=cia402.SYNC_ID, data=data[: draw(st.integers(0, 2))], is_extended_id=False
        )
    if how == "sdo":  # an SDO request of any command specifier to a node of the channel
        nodes = [d.node_id for d in cfg.drives if d.channel == channel and d.protocol == "cia402"]
        body = (data + bytes(8))[:8]
        return channel, can.Message(
            arbitration_id=0x600 + draw(st.sampled_from(nodes)), data=body, is_extended_id=False
        )
    if how == "mit":
        motors = [d.node_id for d in cfg.drives if d.channel == channel and d.protocol == "mit"]
        if motors:
            special = draw(st.sampled_from((None, mit.ENTER_MOTOR_MODE, mit.EXIT_MOTOR_MODE, mit.SET_ZERO)))
            body = (data + bytes(8))[:8] if special is None else bytes(special)
            return channel, can.Message(arbitration_id=motors[0], data=body, is_extended_id=False)
    if how == "flags":
        flag = draw(st.sampled_from(("extended", "remote", "error")))
        if flag == "extended":
            return channel, can.Message(
                arbitration_id=draw(st.integers(0, 0x1FFFFFFF)), data=data[:8], is_extended_id=True
            )
        if flag == "remote":
            return channel, can.Message(
                arbitration_id=draw(st.integers(0, 0x7FF)), is_remote_frame=True, is_extended_id=False
            )
        return channel, can.Message(is_error_frame=True, is_extended_id=False)
    if how == "own_id":
        ids = []
        for d in cfg.drives:
            if d.channel == channel:
                ids += [0x200 + d.node_id, 0x300 + d.node_id, 0x600 + d.node_id, d.node_id]
        cob = draw(st.sampled_from(ids))
        size = draw(st.sampled_from((0, 1, 2, 5, 6, 7, 8, 11, 12, 13, 64)))
        return channel, can.Message(arbitration_id=cob, data=(data + bytes(64))[:size], is_extended_id=False)
    return channel, can.Message(arbitration_id=draw(st.integers(0, 0x7FF)), data=data, is_extended_id=False)


def _fuzz(robot):
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(mit_ankle=st.booleans(), seed=st.integers(0, 2**16), data=st.data())
    def run(mit_ankle, seed, data):
        cfg, bank, q = _bank(robot, mit_ankle, seed)
        v = np.zeros(robot.nv)
        tau = np.zeros(robot.n_joints)
        t, period = 0.0, 1.0 / cfg.rate_hz
        targets = robot.initial_pose_rad.copy()
        kinds = Counter()
        fed = 0
        before = dict(bank.counters)
        for cycle in range(data.draw(st.integers(3, 10))):
            word = (0x06, 0x07, 0x0F)[min(cycle, 2)]
            genuine = _rpdos(cfg, word, targets)
            stream = list(genuine)
            for f in data.draw(st.lists(frame(cfg, genuine), max_size=15)):
                stream.insert(data.draw(st.integers(0, len(stream))), f)
            for channel, msg in stream:
                want = _expected_length(bank, channel, msg)
                kind = bank.handle(channel, msg, t)  # nothing may escape
                fed += 1
                assert kind in KINDS, kind
                kinds[kind] += 1
                plain = not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id)
                n = len(msg.data)
                if plain and kind != "lost" and want is not None and n != want:
                    assert kind == "bad_length", (hex(msg.arbitration_id), n, want, kind)
                if plain and msg.arbitration_id == cia402.SYNC_ID and n > 1:
                    assert kind == "bad_length", (n, kind)
                if kind in TAKEN:
                    assert want is None or n == want, (hex(msg.arbitration_id), n, want, kind)
                    if kind == "sync":
                        assert n <= 1
            bank.commit(t)
            out: list = []
            bank.feedback(t, out)
            bank.housekeeping(t, out)
            for _ in range(4):
                t += period / 4
                bank.set_plant_state(q, v, 0.0, 0.0)
                bank.joint_torque(t, q, v, tau)
            assert np.isfinite(tau).all()
            for _, m in out:
                assert isinstance(m, can.Message) and len(m.data) <= 64
        c = bank.counters
        delta = {k: c[k] - before[k] for k in c}
        # Every frame in exactly one place: the kinds handle() returned add up to what was fed, and
        # the ones the bank counts are counted as returned.
        assert sum(kinds.values()) == fed
        assert delta["bad_length"] == kinds["bad_length"]
        assert delta["unknown_id"] == kinds["unknown"]
        assert delta["echo"] == kinds["echo"]
        assert delta["nmt"] == kinds["nmt"]
        assert delta["sdo"] == kinds["sdo"]
        assert delta["rx_lost"] == kinds["lost"]
        FED["frames"] += fed
        FED["examples"] += 1
        for k, n in kinds.items():
            FED[k] += n

    run()


def test_fuzzed_frames_never_raise_in_the_emulated_drives_and_each_is_counted(robot):
    FED.clear()
    _fuzz(robot)
    print(f"\ndrive fuzz: {FED['frames']} frames fed in {FED['examples']} examples; by kind {dict(FED)}")
    assert FED["examples"] >= 30 and FED["bad_length"] > 0 and FED["rpdo"] > 0 and FED["sdo"] > 0
