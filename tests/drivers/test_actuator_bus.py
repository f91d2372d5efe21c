"""Master (ActuatorBus) and emulated drives exchanging full cycles on python-can's virtual bus."""

import copy
import itertools
import threading
import time

import can
import numpy as np
import pytest

from amber_hil.config import can_config, read_robot_document, validate_robot_file
from amber_hil.drivers import cia402
from amber_hil.drivers.actuator_bus import ActuatorBus
from amber_hil.drivers.bus import open_buses, udp_multicast_address
from amber_hil.drivers.cia402 import State

RAW = read_robot_document().doc
JOINTS = tuple(RAW["robot"]["joints"])


def parse_can_config(doc, check_budget=True):
    """The CAN layout of a robot-file document (the packaged one, changed by a test)."""
    return can_config(validate_robot_file(doc, lambda loc: "robot.toml"), check_budget=check_budget)


_ns = itertools.count()
COUNTS = 39113.9188


def make(fd=True, mit_right_ankle=False, served_frames=True):
    raw = copy.deepcopy(RAW)
    for c in raw["can"]["channels"]:
        c["interface"] = "virtual"
        if not fd:
            c["fd"] = False
            c.pop("dbitrate")
    if mit_right_ankle:
        raw["drives"][5].update(protocol="mit", reply_id=0x7F0, kp=50.0, kd=1.0, t_min=-30.0, t_max=30.0)
        del raw["drives"][5]["counts_per_rad"], raw["drives"][5]["rated_torque_nm"]
    if not fd:
        raw["can"]["rate_hz"] = 100  # classic CAN carries the 6 drives only at a lower rate
    cfg = parse_can_config(raw)
    ns = f"t{next(_ns)}-{time.monotonic_ns()}-"
    from device_responder import Responder

    dev = Responder(cfg, ns)
    buses = open_buses(cfg, "virtual", ns)
    master = ActuatorBus(cfg, buses, served_frames=served_frames)
    return cfg, master, dev, buses


@pytest.fixture
def rig(request):
    made = []

    def build(**kw):
        r = make(**kw)
        made.append(r)
        return r

    yield build
    for _, _, dev, buses in made:
        dev.shutdown()
        for b in buses.values():
            b.shutdown()


def cycle(master, dev, setpoints=None, wait_s=0.005):
    master.send_sync()
    dev.service()
    fb = master.collect(time.monotonic() + wait_s)
    pos = fb.position.copy() if setpoints is None else setpoints
    master.send_setpoints(pos, np.zeros(6), np.zeros(6))
    dev.service()
    return fb


@pytest.mark.parametrize("fd", [True, False])
def test_full_cycles_enable_and_track(rig, fd):
    cfg, master, dev, _ = rig(fd=fd)
    master.enable()
    dev.service()
    seen = []
    for _ in range(6):
        fb = cycle(master, dev)
        seen.append(tuple(fb.state))
        if master.all_enabled:
            break
    assert master.all_enabled, seen
    assert fb.all_fresh and fb.imu_fresh
    # The enable sequence the drives saw: shutdown, switch on, enable; target = actual until enabled.
    assert dev.controlwords[0][:3] == [0x06, 0x07, 0x0F]
    # Feedback in joint units: node i starts at 1000·(i+1) counts; right leg has direction -1.
    want = np.array([1000 * (i + 1) / COUNTS * (1 if i < 3 else -1) for i in range(6)])
    np.testing.assert_allclose(fb.position, want, atol=1e-12)
    assert fb.imu_pitch == pytest.approx(0.05) and fb.imu_rate == pytest.approx(-0.2)
    # Now track setpoints: the ideal drives move to the target; feedback shows it next cycle. The step
    # is one the joints' speed bound allows in a cycle (a larger one is rejected as implausible).
    target = want + np.linspace(-0.01, 0.01, 6)
    cycle(master, dev, setpoints=target)
    fb = cycle(master, dev, setpoints=target)
    np.testing.assert_allclose(fb.position, target, atol=0.5 / COUNTS + 1e-12)
    assert dev.targets[3][0] == round(-target[3] * COUNTS)  # direction applied once, at the codec
    for name in master.channel_names:
        c = master.counters[name]
        assert c.unknown == c.bad_length == c.late == c.tx_errors == 0
        assert c.frames_rx > 0 and c.frames_tx > 0


def _enabled_by_full_cycles(rig):
    """The rig with every drive enabled through whole cycles (SYNC, RPDOs, every TPDO answered)."""
    cfg, master, dev, _ = rig()
    master.enable()
    dev.service()
    for _ in range(4):
        cycle(master, dev)
    assert master.all_enabled
    return cfg, master, dev


def test_stale_drive_marked_and_late_frame_counted(rig):
    cfg, master, dev = _enabled_by_full_cycles(rig)
    dev.silent = {4}
    t0 = time.monotonic()
    fb = cycle(master, dev, wait_s=0.01)
    assert time.monotonic() - t0 >= 0.01  # waited for the missing frame until the deadline
    assert fb.fresh.tolist() == [True, True, True, True, False, True]
    assert fb.stale_cycles[4] == 1
    before = fb.position[4]
    # The late TPDO arrives after the deadline: counted late at the next cycle, data not used.
    e = dev.drives[4]
    e["pos"] += 5000
    (m,) = e["frames"].tpdo_messages(cia402.PdoValues(e["sm"].statusword(), e["pos"], 0, 0))
    dev.send("can1", m)
    dev.silent = set()
    fb = cycle(master, dev)
    assert master.counters["can1"].late == 1 and master.counters["can0"].late == 0
    assert fb.all_fresh and fb.stale_cycles[4] == 0
    assert fb.position[4] != before


def test_late_answer_stands_in_for_a_cycle_without_one(rig):
    """A drive that answered SYNC k after the window closed and sends nothing for SYNC k + 1: its late
    answer, carried one period forward at its own velocity, is cycle k + 1's feedback (fresh, not
    stale); a cycle with neither is stale; a late answer whose position jumps is never used."""
    cfg, master, dev = _enabled_by_full_cycles(rig)
    e = dev.drives[4]
    s = cia402.Cia402Scaling.from_drive(cfg.drives[4])
    dev.silent = {4}
    fb = cycle(master, dev, wait_s=0.002)
    assert not fb.fresh[4] and fb.stale_cycles[4] == 1
    # The answer to that SYNC comes after its window: 40 counts further on, moving at 20,000 counts/s.
    late = e["pos"] + 40
    for m in e["frames"].tpdo_messages(cia402.PdoValues(e["sm"].statusword(), late, 20000, 0)):
        dev.send("can1", m)
    fb = cycle(master, dev, wait_s=0.002)  # and nothing for this SYNC (its setpoints move e["pos"])
    c = master.counters["can1"]
    assert c.late >= 1 and c.late_samples == 1
    assert fb.fresh[4] and fb.stale_cycles[4] == 0
    period = 1.0 / cfg.rate_hz
    assert fb.position[4] == pytest.approx(s.counts_to_position(late) + s.counts_to_velocity(20000) * period)
    assert fb.velocity[4] == pytest.approx(s.counts_to_velocity(20000))
    # Nothing in time and nothing late: stale again, the late answer is not used twice.
    fb = cycle(master, dev, wait_s=0.002)
    assert not fb.fresh[4] and fb.stale_cycles[4] == 1 and c.late_samples == 1
    # A late answer 1 rad away from the last accepted position is not a measurement: stale.
    for m in e["frames"].tpdo_messages(cia402.PdoValues(e["sm"].statusword(), e["pos"] + int(COUNTS), 0, 0)):
        dev.send("can1", m)
    fb = cycle(master, dev, wait_s=0.002)
    assert not fb.fresh[4] and fb.stale_cycles[4] == 2 and c.late_samples == 1
    # The drive speaks again in its window: fresh, from its own frames.
    dev.silent = set()
    fb = cycle(master, dev)
    assert fb.fresh[4] and fb.stale_cycles[4] == 0 and c.late_samples == 1


def test_a_late_imu_frame_stands_in_for_a_cycle_without_one(rig):
    """As a drive's: the IMU's answer to SYNC k after the window closed is cycle k + 1's pitch,
    carried one period forward at its rate, when nothing comes for SYNC k + 1; used once."""
    cfg, master, dev = _enabled_by_full_cycles(rig)
    channel = cfg.imu.channel
    dev.imu_silent = True
    fb = cycle(master, dev, wait_s=0.002)
    assert not fb.imu_fresh
    dev.send(channel, dev.imu.encode(0.07, 0.5))  # the answer to that SYNC, after its window
    fb = cycle(master, dev, wait_s=0.002)  # and nothing for this SYNC
    c = master.counters[channel]
    assert c.late >= 1 and c.late_samples == 1
    assert fb.imu_fresh
    assert fb.imu_pitch == pytest.approx(0.07 + 0.5 / cfg.rate_hz, abs=1e-4)  # the frame's resolution
    assert fb.imu_rate == pytest.approx(0.5, abs=1e-3)
    fb = cycle(master, dev, wait_s=0.002)
    assert not fb.imu_fresh and c.late_samples == 1
    dev.imu_silent = False
    fb = cycle(master, dev)
    assert fb.imu_fresh and fb.imu_pitch == pytest.approx(0.05, abs=1e-4)


def test_unknown_and_bad_length_counted_never_raised(rig):
    cfg, master, dev, _ = rig()
    master.enable()
    for _ in range(4):
        cycle(master, dev)
    dev.send("can0", can.Message(arbitration_id=0x555, data=b"\x01\x02", is_extended_id=False))
    dev.send("can0", can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
    dev.send(
        "can0", can.Message(arbitration_id=0x181, data=b"\x00" * 5, is_fd=True, is_extended_id=False)
    )  # TPDO1 of node 1, 5 B
    dev.send("can1", can.Message(arbitration_id=0x704, data=b"\x05\x00", is_extended_id=False))  # heartbeat, 2 B
    dev.send("can1", can.Message(arbitration_id=0x190, data=b"", is_extended_id=False))  # IMU id on can1: unknown
    dev.send("can0", can.Message(is_error_frame=True))
    fb = cycle(master, dev)
    c0, c1 = master.counters["can0"], master.counters["can1"]
    assert (c0.unknown, c0.bad_length, c0.error_frames) == (2, 1, 1)
    assert (c1.unknown, c1.bad_length) == (1, 1)
    assert fb.all_fresh  # the good frames of the same cycle still made it


def test_emcy_heartbeat_fault_and_reset(rig):
    cfg, master, dev, _ = rig()
    master.enable()
    for _ in range(4):
        cycle(master, dev)
    assert master.all_enabled
    dev.send(
        "can0",
        can.Message(arbitration_id=0x082, data=cia402.encode_emcy(0x8611, 0x81), is_fd=True, is_extended_id=False),
    )
    dev.send("can0", can.Message(arbitration_id=0x702, data=b"\x05", is_fd=True, is_extended_id=False))
    dev.fault(1)
    fb = cycle(master, dev)
    assert fb.emcy_code[1] == 0x8611 and fb.emcy_count[1] == 1 and fb.nmt_state[1] == 5
    assert fb.state[1] == State.FAULT and not master.all_enabled
    # Without fault_reset() the master never sends the reset edge.
    for _ in range(3):
        cycle(master, dev)
    assert dev.drives[1]["sm"].state is State.FAULT
    assert all(cw & 0x80 == 0 for cw in dev.controlwords[1])
    master.fault_reset()
    for _ in range(6):
        cycle(master, dev)
    assert master.all_enabled


def test_quick_stop_all(rig):
    cfg, master, dev, _ = rig()
    master.enable()
    for _ in range(4):
        cycle(master, dev)
    master.quick_stop()
    fb = cycle(master, dev)
    fb = cycle(master, dev)
    assert all(s == State.QUICK_STOP_ACTIVE for s in fb.state)
    assert dev.drives[0]["sm"].last_transition.number == 11


def test_mixed_cia402_and_mit_drive(rig):
    cfg, master, dev, _ = rig(mit_right_ankle=True)
    master.enable()
    for _ in range(5):
        fb = cycle(master, dev)
    assert master.all_enabled and fb.all_fresh
    target = fb.position + 0.01  # CiA 402 joints: a step their speed bound allows in one cycle
    target[5] = 0.3  # the MIT motor's replies are not checked for position jumps
    cycle(master, dev, setpoints=target)
    fb = cycle(master, dev, setpoints=target)
    # MIT positions are quantised by float_to_uint truncation on the command and again on the reply
    # (direction -1 flips which way the joint-side error points): within two 16-bit steps of 25 rad.
    assert abs(target[5] - fb.position[5]) < 2 * 25.0 / 65535
    p, v, kp, kd, t = dev.targets[5]
    assert kp == pytest.approx(50.0, abs=500 / 4095) and kd == pytest.approx(1.0, abs=5 / 4095)
    dev.silent = {5}
    # The reply collected in a cycle answers the previous cycle's command: silence shows one cycle later.
    fb = cycle(master, dev, setpoints=target, wait_s=0.003)
    assert fb.fresh.all()
    fb = cycle(master, dev, setpoints=target, wait_s=0.003)
    assert not fb.fresh[5] and fb.fresh[:5].all()


def test_threaded_device_many_cycles(rig):
    """The device side in its own thread, the master blocking on the deadline: 200 cycles, no loss."""
    cfg, master, dev, _ = rig()
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            dev.service(timeout=0.001)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        master.enable()
        stale = 0
        for _k in range(200):
            master.send_sync()
            fb = master.collect(time.monotonic() + 0.05)
            stale += int(not fb.all_fresh)
            master.send_setpoints(fb.position.copy(), np.zeros(6), np.zeros(6))
        assert master.all_enabled and stale <= 2  # first cycles precede NMT start / first answers
        assert fb.cycle == 200
    finally:
        stop.set()
        th.join()


def test_udp_multicast_address_is_deterministic():
    assert udp_multicast_address("can0") == udp_multicast_address("can0")
    assert udp_multicast_address("can0") != udp_multicast_address("can1")
    group, port = udp_multicast_address("can0")
    assert group.startswith("239.74.163.") and 43113 <= port < 44113


# ---------------------------------------------------------------------------------- frames checked
def _enabled(rig, **kw):
    cfg, master, dev, buses = rig(**kw)
    master.enable()
    for _ in range(5):
        _cycle_with(master, dev, "can0", [])
    assert master.all_enabled
    return cfg, master, dev


def _tpdo(dev, i, word=None, position=None):
    """Drive i's TPDO(s) as the responder would send them, with a statusword / position changed."""
    e = dev.drives[i]
    values = cia402.PdoValues(
        e["sm"].statusword() if word is None else word, e["pos"] if position is None else position, e["vel"], e["tq"]
    )
    return [copy.copy(m) for m in e["frames"].tpdo_messages(values)]


def _cycle_with(master, dev, channel, frames, wait_s=0.005):
    """One cycle in which `frames` reach the master before the drives' own answers. Everything is
    queued before the master looks (`drain`), so a busy machine cannot make a frame late."""
    master.send_sync()
    for m in frames:
        dev.send(channel, m)
    dev.service()
    master.drain()
    fb = master.collect(time.monotonic() + wait_s)
    master.send_setpoints(fb.position.copy(), np.zeros(6), np.zeros(6))
    dev.service()
    return fb


@pytest.mark.parametrize("word", [0x0001, 0x0041, 0x0013, 0x004F, 0xFFFF])
def test_a_statusword_no_state_has_is_rejected_and_the_drive_s_own_frame_kept(rig, word):
    _, master, dev = _enabled(rig)
    assert cia402.decode_statusword(word) is State.UNKNOWN
    fb = _cycle_with(master, dev, "can0", _tpdo(dev, 1, word=word))
    c = master.counters["can0"]
    assert c.bad_statusword == 1 and c.duplicate == 0
    assert fb.all_fresh and fb.state[1] == State.OPERATION_ENABLED and fb.rejected[1] == 1
    assert int(fb.statusword[1]) == dev.drives[1]["sm"].statusword()


def test_a_position_jump_beyond_the_speed_bound_is_rejected(rig):
    cfg, master, dev = _enabled(rig)
    e = dev.drives[2]
    # Three times the speed bound over one 1 ms cycle, plus 5 mrad: about 0.023 rad; 0.1 rad is a jump.
    jump = round(0.1 * cfg.drives[2].counts_per_rad)
    fb = _cycle_with(master, dev, "can0", _tpdo(dev, 2, position=e["pos"] + jump))
    assert master.counters["can0"].position_jump == 1
    assert fb.fresh[2] and fb.position[2] == pytest.approx(e["pos"] / COUNTS, abs=1e-12)
    # A step the bound allows is taken (and the drive's own frame is then the duplicate).
    step, before = round(0.004 * cfg.drives[2].counts_per_rad), e["pos"]
    fb = _cycle_with(master, dev, "can0", _tpdo(dev, 2, position=before + step))
    assert master.counters["can0"].duplicate == 1 and master.counters["can0"].position_jump == 1
    assert fb.position[2] == pytest.approx((before + step) / COUNTS, abs=1e-12)


def test_a_drive_that_only_sends_implausible_frames_goes_stale(rig):
    cfg, master, dev = _enabled(rig)
    dev.silent = {0}
    e = dev.drives[0]
    for k in range(3):
        fb = _cycle_with(master, dev, "can0", _tpdo(dev, 0, position=e["pos"] + 10**6 * (k + 1)), wait_s=0.002)
    assert not fb.fresh[0] and fb.stale_cycles[0] == 3 and fb.rejected[0] == 3
    assert fb.position[0] == pytest.approx(e["pos"] / COUNTS, abs=1e-12)  # the last plausible value
    # Setpoints of a drive not enabled never echo a rejected position back (the accepted one goes out).
    assert master._drives[0].rx.position == e["pos"]


def test_a_second_frame_of_the_same_node_in_one_cycle_is_counted_and_the_first_kept(rig):
    _, master, dev = _enabled(rig, fd=False)
    before = dev.drives[4]["pos"]
    fb = _cycle_with(master, dev, "can1", _tpdo(dev, 4, position=before + 3))
    c = master.counters["can1"]
    assert c.duplicate == 2 and c.late == 0  # classic CAN: both of the drive's own TPDOs came second
    assert fb.position[4] == pytest.approx(-(before + 3) / COUNTS, abs=1e-12)


def test_an_nmt_or_sync_the_master_did_not_send_is_an_intrusion_with_a_reason(rig):
    _, master, dev = _enabled(rig)
    assert master.intrusion is None and master.counters["can0"].echo == 0
    dev.send("can1", can.Message(arbitration_id=0x000, data=b"\x02\x00", is_fd=True, is_extended_id=False))
    _cycle_with(master, dev, "can0", [])
    c = master.counters["can1"]
    assert c.foreign_nmt == 1 and c.foreign_sync == 0
    assert master.intrusion == "an NMT stop (0x02) to every node on can1 that this master did not send"
    dev.send("can0", can.Message(arbitration_id=0x080, data=b"", is_fd=True, is_extended_id=False))
    _cycle_with(master, dev, "can0", [])
    assert master.counters["can0"].foreign_sync == 1
    assert master.intrusion.startswith("an NMT stop")  # the first intrusion is the reason


def test_own_sync_and_nmt_echoed_by_udp_multicast_are_not_foreign():
    cfg = parse_can_config(RAW)
    ns = f"echo{time.monotonic_ns()}"
    buses = open_buses(cfg, "udp_multicast", ns)
    try:
        master = ActuatorBus(cfg, buses)
        master.enable()
        for _ in range(20):
            master.send_sync()
            master.collect(time.monotonic() + 0.002)
        master.drain()
        time.sleep(0.05)
        master.drain()
        for name in master.channel_names:
            c = master.counters[name]
            # the echoes are dropped by the transport (drivers.transports.MulticastBus, by source
            # port) or counted by the actuator bus; either way none is taken for a foreign frame
            echoes = c.echo + getattr(buses[name], "echoes_dropped", 0)
            assert c.foreign_nmt == c.foreign_sync == 0 and echoes >= 21, c.as_dict()
        assert master.intrusion is None
        # The same frames from another socket are foreign.
        stranger = open_buses(cfg, "udp_multicast", ns)
        try:
            stranger["can0"].send(can.Message(arbitration_id=0x080, data=b"", is_fd=True, is_extended_id=False))
            time.sleep(0.05)
            master.drain()
        finally:
            for b in stranger.values():
                b.shutdown()
        assert master.counters["can0"].foreign_sync == 1 and "SYNC" in master.intrusion
    finally:
        for b in buses.values():
            b.shutdown()


def test_over_udp_multicast_a_cycle_travels_as_one_batch_per_bus_and_no_frame_waits_unseen():
    """MulticastBus carries several frames per datagram; the rest of a batch is read without its
    socket showing anything, so the master must not wait in select while frames are queued."""
    from device_responder import Responder

    cfg = parse_can_config(RAW)
    ns = f"batch{time.monotonic_ns()}"
    dev = Responder(cfg, ns, interface="udp_multicast", batch=True)  # answers in kind once it got a batch
    buses = open_buses(cfg, "udp_multicast", ns, batches=True)
    try:
        master = ActuatorBus(cfg, buses)
        master.enable()
        dev.service(timeout=0.5)
        for _ in range(6):
            master.send_sync()
            dev.service(timeout=0.5)  # every drive's TPDO and the IMU: one datagram per bus
            t0 = time.monotonic()
            fb = master.collect(t0 + 5.0)
            assert time.monotonic() - t0 < 2.5, "collect waited for its deadline with the frames queued"
            master.send_setpoints(fb.position.copy(), np.zeros(6), np.zeros(6))
            dev.service(timeout=0.5)
        assert master.all_enabled and fb.all_fresh and fb.imu_fresh
        assert master.cycles.deadline == 0 and master.cycles.complete >= 6
        # the next cycle's RPDOs, read on the drives' side: the first frame brings its bus's others
        master.send_setpoints(fb.position.copy(), np.zeros(6), np.zeros(6))
        for name, bus in dev.buses.items():
            n = sum(
                len(cia402.Cia402Frames(d.node_id, True).rpdo_messages(cia402.PdoValues()))
                for d in cfg.drives
                if d.channel == name
            )
            first = bus.recv(0.5)
            assert first is not None and 0x200 < first.arbitration_id < 0x580
            assert bus.frames_queued == n - 1, name
        for name in master.channel_names:
            c = master.counters[name]
            assert c.tx_errors == c.unknown == c.late == 0, c.as_dict()
    finally:
        dev.shutdown()
        for b in buses.values():
            b.shutdown()


def test_every_emcy_is_counted_logged_and_the_imu_s_too(rig):
    cfg, master, dev = _enabled(rig)
    imu_node = cfg.imu.node_id
    dev.send(
        cfg.imu.channel,
        can.Message(
            arbitration_id=0x080 + imu_node,
            data=cia402.encode_emcy(0x5000, 0x01, b"\xab"),
            is_fd=True,
            is_extended_id=False,
        ),
    )
    dev.send(
        "can0",
        can.Message(arbitration_id=0x081, data=cia402.encode_emcy(0x8611, 0x20), is_fd=True, is_extended_id=False),
    )
    fb = _cycle_with(master, dev, "can0", [])
    assert fb.imu_emcy_count == 1 and fb.imu_emcy_code == 0x5000 and master.imu_emcy_code == 0x5000
    assert fb.emcy_count[0] == 1 and fb.emcy_code[0] == 0x8611
    assert sum(master.counters[n].emcy for n in master.channel_names) == 2
    by_source = {e["source"]: e for e in master.emcy_log}
    assert by_source["imu"]["code"] == 0x5000 and by_source["imu"]["vendor"] == "ab00000000"
    assert by_source["left_hip"]["register"] == 0x20 and by_source["left_hip"]["node_id"] == 1


def test_every_received_frame_is_in_exactly_one_counter(rig):
    _, master, dev = _enabled(rig)
    dev.send("can0", can.Message(arbitration_id=0x555, data=b"\x01", is_extended_id=False))
    dev.send("can0", can.Message(arbitration_id=0x702, data=b"\x05", is_fd=True, is_extended_id=False))
    _cycle_with(master, dev, "can0", _tpdo(dev, 1, word=0x0001) + _tpdo(dev, 2, position=0))
    for name in master.channel_names:
        c = master.counters[name].as_dict()
        parts = ("unknown", "bad_length", "late", "duplicate", "bad_statusword", "position_jump")
        parts += ("foreign_nmt", "foreign_sync", "foreign_command", "emcy", "feedback", "heartbeat", "echo")
        assert c["frames_rx"] == sum(c[k] for k in parts), c


def test_a_command_to_a_drive_the_master_did_not_send_is_an_intrusion(rig):
    _, master, dev = _enabled(rig)
    dev.send("can0", can.Message(arbitration_id=0x202, data=bytes(12), is_fd=True, is_extended_id=False))
    dev.send("can0", can.Message(arbitration_id=0x601, data=bytes(8), is_fd=True, is_extended_id=False))
    _cycle_with(master, dev, "can0", [])
    assert master.counters["can0"].foreign_command == 2
    assert master.intrusion.startswith(
        "an RPDO1 of left_knee (node 2) (COB-ID 0x202) on can0 that this master did not send"
    )


def _served(dev, master, sent=0):
    """The lockstep plant's served frame of the master's current cycle on every SYNC channel."""
    from amber_hil.drivers import lockstep

    for name in dev.names:
        msg = lockstep.served_message(dev.cfg.channel(name).fd)
        lockstep.pack_served(msg.data, master._syncs, sent)
        dev.send(name, msg)


def test_a_served_frame_closes_the_cycle_at_once_when_a_frame_was_lost(rig):
    cfg, master, dev, _ = rig()
    master.enable()
    dev.service()
    for _ in range(4):
        cycle(master, dev)
    assert master.all_enabled and master.cycles.deadline == 0
    dev.silent = {4}
    master.send_sync()
    dev.service()
    _served(dev, master)
    # A deadline a minute away: only the served frames can end this collect early (if they did not,
    # the test would take a minute and fail on the counters).
    fb = master.collect(time.monotonic() + 60.0)
    assert fb.fresh.tolist() == [True, True, True, True, False, True] and fb.stale_cycles[4] == 1
    assert master.cycles.served_short == 1 and master.cycles.deadline == 0
    assert {n: c.served for n, c in master.counters.items()} == {"can0": 1, "can1": 1}


def test_a_served_frame_of_an_older_cycle_does_not_close_this_one(rig):
    cfg, master, dev, _ = rig()
    master.enable()
    dev.service()
    cycle(master, dev)
    dev.silent = {4}
    master.send_sync()
    dev.service()
    _served(dev, master)  # this cycle's, then the master moves on without reading them
    master.collect(time.monotonic() + 60.0)
    master.send_sync()  # the next cycle: nothing answers but a repeat of the old served frames
    from amber_hil.drivers import lockstep

    for name in dev.names:
        msg = lockstep.served_message(dev.cfg.channel(name).fd)
        lockstep.pack_served(msg.data, master._syncs - 1, 0)
        dev.send(name, msg)
    fb = master.collect(time.monotonic() + 0.05)
    assert not fb.fresh.any() and master.cycles.deadline == 1
    assert sum(c.served_stale for c in master.counters.values()) == 2


def test_frames_queued_before_the_deadline_are_taken_even_when_the_master_looks_after_it(rig):
    """A loop descheduled past its deadline finds the cycle's answers already in the sockets: they
    arrived in time and are this cycle's feedback, not stale drives and late frames next cycle."""
    cfg, master, dev = _enabled(rig)
    master.send_sync()
    dev.service()  # every drive and the IMU answer now ...
    time.sleep(0.01)  # ... and the master comes back only after the deadline has passed
    late_before = sum(c.late for c in master.counters.values())
    fb = master.collect(time.monotonic() - 0.001)
    assert fb.fresh.all() and fb.imu_fresh
    assert master.cycles.deadline == 0
    master.send_setpoints(fb.position.copy(), np.zeros(6), np.zeros(6))
    dev.service()
    cycle(master, dev)
    assert sum(c.late for c in master.counters.values()) == late_before


def test_a_spinning_master_takes_answers_that_come_later_and_closes_at_the_deadline_without_them(rig):
    """`spin_wait` (busy-polling instead of select) changes how the master waits, not what it sees."""
    cfg, master, dev = _enabled(rig)
    master.spin_wait = True
    master.send_sync()
    answer = threading.Timer(0.01, dev.service)  # the drives answer 10 ms after the SYNC
    answer.start()
    fb = master.collect(time.monotonic() + 30.0)
    answer.join()
    assert fb.fresh.all() and fb.imu_fresh and master.cycles.deadline == 0
    master.send_setpoints(fb.position.copy(), np.zeros(6), np.zeros(6))
    dev.service()
    dev.silent = {2}
    master.send_sync()
    dev.service()
    fb = master.collect(time.monotonic() + 0.02)
    assert fb.fresh.tolist() == [True, True, False, True, True, True] and fb.stale_cycles[2] == 1
    assert master.cycles.deadline == 1


def test_a_master_of_the_robot_ignores_served_frames_and_counts_them_unknown(rig):
    """Only a master of the lockstep plant honours 0x7E8: on the robot anyone could send it to cut the
    feedback window short, turning a late frame into a lost one."""
    cfg, master, dev = _enabled(rig, served_frames=False)
    unknown_before = sum(c.unknown for c in master.counters.values())
    dev.silent = {4}
    master.send_sync()
    dev.service()
    _served(dev, master)
    fb = master.collect(time.monotonic() + 0.05)
    assert fb.fresh.tolist() == [True, True, True, True, False, True]
    assert master.cycles.served_short == 0 and master.cycles.deadline == 1  # the window ran to its end
    assert {n: c.served for n, c in master.counters.items()} == {"can0": 0, "can1": 0}
    assert sum(c.unknown for c in master.counters.values()) == unknown_before + 2
