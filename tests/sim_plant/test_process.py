"""The plant on CAN: lockstep exchange, determinism, watchdog, bad frames, NMT, faults, realtime, CLI."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from amber_hil.config import can_config as can_config_of
from amber_hil.config import read_robot_document, validate_robot_file
from amber_hil.drivers import cia402
from amber_hil.drivers.cia402 import State
from amber_hil.drivers.drive_objects import drive_parameters
from amber_hil.schema.plant_drives import PlantDrives
from amber_hil.sim_plant.drives import EMCY_REFERENCE_LIMIT, DriveBank
from amber_hil.sim_plant.process import SYNC_TO_STEP

sys.path.insert(0, str(Path(__file__).parent))
from can_master import Rig  # noqa: E402


@pytest.fixture
def rig(robot, can_config):
    made = []

    def make(**kwargs):
        r = Rig(robot, can_config, **kwargs)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def wait_for(condition, what, deadline_s=20.0):
    """Poll `condition` until true; the deadline only catches a plant that stopped (no timing is asserted)."""
    end = time.monotonic() + deadline_s
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"gave up after {deadline_s} s waiting for {what}")
        time.sleep(0.005)


def enable(master, robot, cycles=8):
    master.nmt_start()
    for _ in range(cycles):
        master.cycle(target=None)
    assert all(s is State.OPERATION_ENABLED for s in master.states), master.states


def test_enabled_drives_hold_the_squat_over_can(rig, robot):
    r = rig()
    enable(r.master, robot)
    for _ in range(500):
        assert r.master.cycle(target=robot.initial_pose_rad) == 7
    s = r.close()
    assert not s["fell"], s["fall"]
    assert s["cycles"] == 508 and s["sim_time_s"] == pytest.approx(0.508)
    assert all(v == "OPERATION_ENABLED" for v in s["drive_states"].values())
    assert r.master.imu is not None and abs(r.master.imu[0]) < 0.1
    np.testing.assert_allclose(r.master.position, r.process.plant.q[3:], atol=1e-4)  # counts, 26 µrad each
    assert (0x01 + 0x700 - 0x700, 0x00) in r.master.heartbeats  # boot-up of node 1
    assert (1, 0x05) in r.master.heartbeats  # then operational


def test_with_the_drives_disabled_the_robot_falls_and_the_summary_says_why(rig):
    r = rig()
    r.master.nmt_start()
    for _ in range(1500):
        r.master.cycle(goal=State.SWITCH_ON_DISABLED)
        if r.process.plant.fallen:
            break
    s = r.close()
    assert s["fell"]
    assert s["fall"]["reason"] and 0 < s["fall"]["t"] < 1.5
    assert s["events"]["fall"] == 1
    assert all(v == "SWITCH_ON_DISABLED" for v in s["drive_states"].values())


def _run_lockstep(robot, can_config, seed, cycles=120):
    drives = PlantDrives.realistic(encoder_noise_counts=3.0, imu_pitch_noise_rad=1e-3, tx_loss=0.05, rx_loss=0.02)
    r = Rig(robot, can_config, seed=seed, drive_config=drives)
    try:
        r.master.nmt_start()
        for k in range(cycles):
            r.master.cycle(
                target=None if k < 8 else robot.initial_pose_rad, served=lambda k=k: r.process.cycles_served > k
            )
    finally:
        s = r.close()
    # Each channel is one FIFO; the interleaving of two channels at the master is thread timing.
    return {ch: [f for f in r.master.received if f[0] == ch] for ch in ("can0", "can1")}, s


def test_two_lockstep_runs_with_one_seed_are_identical(robot, can_config):
    a, sa = _run_lockstep(robot, can_config, seed=11)
    b, sb = _run_lockstep(robot, can_config, seed=11)
    c, _ = _run_lockstep(robot, can_config, seed=12)
    assert sa["can"]["tx_lost"] > 0 and sa["can"]["rx_lost"] > 0  # the seed matters for something
    assert a == b
    assert sa["events"] == sb["events"] and sa["can"] == sb["can"]
    assert a != c


def test_the_watchdog_quick_stops_a_drive_whose_master_goes_quiet(rig, robot):
    r = rig()
    enable(r.master, robot)
    r.master.silent.add(2)  # left ankle: no more RPDOs, SYNC goes on
    watchdog = r.process.bank.drives[2].rpdos[0x203].timeout_s  # as the master wrote it (0x1400:05)
    assert watchdog == pytest.approx(r.master.cfg.rpdo_timeout_ms / 1000.0)
    for _ in range(int(watchdog * 1000) + 5):
        r.master.cycle(target=robot.initial_pose_rad)
    states = r.master.states
    assert states[2] is State.QUICK_STOP_ACTIVE
    assert all(s is State.OPERATION_ENABLED for i, s in enumerate(states) if i != 2)
    node = r.process.bank.drives[2].node_id
    assert ("can0", node, cia402.EMCY_COMMUNICATION_TIMEOUT) in r.master.emcy
    s = r.close()
    assert s["can"]["watchdog_quick_stops"] == 1
    assert s["emcy"][0]["joint"] == "left_ankle" and "event timer" in s["emcy"][0]["reason"]
    # Quick stop holds (option 6): the joint still carries torque and the robot still stands.
    assert not s["fell"]


def test_unknown_ids_and_bad_lengths_are_counted_not_fatal(rig, robot, can_config):
    r = rig()
    enable(r.master, robot)
    bus = r.master_buses["can0"]
    bus.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x201, data=b"\x0f\x00\x00", is_extended_id=False))  # RPDO1, 3 bytes
    bus.send(can.Message(arbitration_id=0x000, data=b"\x01", is_extended_id=False))  # NMT, 1 byte
    bus.send(can.Message(arbitration_id=0x080, data=b"\x01\x02", is_extended_id=False))  # SYNC, 2 bytes
    bus.send(can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True))
    for _ in range(5):
        assert r.master.cycle(target=robot.initial_pose_rad) == 7
    s = r.close()
    assert s["can"]["unknown_id"] == 2
    assert s["can"]["bad_length"] == 3
    assert s["error"] is None and s["cycles"] == 8 + 5


def test_echoes_of_the_plants_own_frames_are_counted_apart_not_as_unknown(robot, can_config):
    # udp_multicast loops every sent frame back to its sender: the plant hears its own TPDOs,
    # heartbeats, EMCYs and IMU frames, which are neither commands nor unknown traffic.
    bank = DriveBank(robot, can_config)
    node = can_config.drives[0].node_id
    own = [
        cia402.TPDO1_BASE + node,
        cia402.HEARTBEAT_BASE + node,
        cia402.EMCY_BASE + node,
        cia402.TPDO1_BASE + can_config.imu.node_id,
    ]
    for cob in own:
        assert bank.handle("can0", can.Message(arbitration_id=cob, data=bytes(8), is_extended_id=False), 0.0) == "echo"
    assert bank.handle("can0", can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False), 0.0) == "unknown"
    assert bank.counters["echo"] == len(own)
    assert bank.counters["unknown_id"] == 1 and bank.counters["rx"] == 1


def test_nmt_stop_while_enabled_quick_stops_and_reset_node_reboots(rig, robot):
    r = rig()
    enable(r.master, robot)
    bus = r.master_buses["can1"]

    def cycle(n):  # node 4 does not answer now: drain when the plant has served cycle n, not on 7 replies
        r.master.cycle(target=robot.initial_pose_rad, served=lambda: r.process.cycles_served >= n)

    bus.send(can.Message(arbitration_id=0, data=cia402.encode_nmt(cia402.NmtCommand.STOP, 4), is_extended_id=False))
    cycle(9)
    bank = r.process.bank
    assert bank.drives[3].state is State.QUICK_STOP_ACTIVE and bank.drives[3].nmt == cia402.NmtState.STOPPED
    bus.send(
        can.Message(arbitration_id=0, data=cia402.encode_nmt(cia402.NmtCommand.RESET_NODE, 4), is_extended_id=False)
    )
    cycle(10)
    cycle(11)
    assert bank.drives[3].state is State.SWITCH_ON_DISABLED
    assert r.master.heartbeats.count((4, 0x00)) == 2  # boot-up at start and after the reset


def _enabled_bank(robot, can_config, **settings):
    """Ideal drives (law at every step, no lag) configured as the master would, started and enabled."""
    bank = DriveBank(robot, can_config, PlantDrives.ideal(**settings))
    bank.preconfigure(drive_parameters(can_config, robot.limits.torque_nm))
    for c in can_config.channels:
        bank.handle(
            c.name,
            can.Message(arbitration_id=0, data=cia402.encode_nmt(cia402.NmtCommand.START, 0), is_extended_id=False),
            0.0,
        )
    for d in bank.cia:
        for word in (0x06, 0x07, 0x0F):
            d.sm.controlword(word)
        d.target = float(robot.initial_pose_rad[d.index])
        d.changed = True
    return bank


def test_torque_only_in_operation_enabled_and_saturated(robot, can_config):
    bank = _enabled_bank(robot, can_config)
    q = robot.squat_configuration()
    v = np.zeros(9)
    out = np.zeros(6)
    bank.drives[0].target += 1.0  # 1 rad error × kp 200 = 200 N·m demanded
    bank.drives[0].changed = True
    bank.joint_torque(0.0, q, v, out)
    assert out[0] == pytest.approx(30.0)  # clamped at 0x6072 = the robot file's torque limit (under the 60 N·m peak)
    np.testing.assert_allclose(out[1:], 0.0, atol=200 / 39113.9)  # encoder quantisation only
    bank.drives[0].sm.controlword(0x07)  # disable operation: switched on
    bank.drives[0].changed = True
    bank.joint_torque(0.0005, q, v, out)
    assert out[0] == 0.0


def test_over_limit_position_faults_with_emcy(robot, can_config):
    bank = _enabled_bank(robot, can_config)
    q = robot.squat_configuration()
    q[4] = robot.limits.position_rad[1, 1] + 0.1  # left knee past its upper limit + margin
    out = np.zeros(6)
    bank.joint_torque(0.01, q, np.zeros(9), out)
    assert bank.drives[1].state is State.FAULT
    frames: list = []
    bank.housekeeping(0.01, frames)
    emcy = [m for _, m in frames if m.arbitration_id == cia402.EMCY_BASE + bank.drives[1].node_id]
    assert emcy and cia402.decode_emcy(emcy[0].data)[0] == EMCY_REFERENCE_LIMIT
    bank.joint_torque(0.0105, q, np.zeros(9), out)
    assert out[1] == 0.0


@pytest.mark.parametrize("fd", [True, False])
def test_feedback_frames_are_the_codecs_bytes(robot, can_config, fd):
    """The TPDOs the plant fills in place carry exactly what the driver layer's codec would pack."""
    channels = [dataclasses.replace(c, fd=fd, dbitrate=c.dbitrate if fd else None) for c in can_config.channels]
    cfg = dataclasses.replace(can_config, channels=tuple(channels))
    bank = _enabled_bank(robot, cfg)
    bank.drives[4].sm.controlword(0x07)  # one drive in another state: its own statusword
    rng = np.random.default_rng(5)
    for k in range(20):
        q = robot.squat_configuration() + rng.normal(0.0, 0.3, 9)
        v = rng.normal(0.0, 3.0, 9) * (1e6 if k == 0 else 1.0)  # k = 0: beyond int32 counts/s, saturated
        bank.set_plant_state(q, v, 0.0, 0.0)
        bank.servo.current[:] = rng.uniform(-60.0, 60.0, 6).tolist()
        frames: list = []
        bank.feedback(0.0, frames)
        got = [
            (c, m.arbitration_id, bytes(m.data))
            for c, m in frames
            if m.arbitration_id != cia402.TPDO1_BASE + cfg.imu.node_id
        ]
        expected = []
        for d in bank.cia:
            codec = cia402.Cia402Frames(d.node_id, fd)
            s = cia402.Cia402Scaling.from_drive(d.cfg)
            values = cia402.PdoValues(
                cia402.encode_statusword(d.state),
                s.position_to_counts(q[3 + d.index]),
                s.velocity_to_counts(v[3 + d.index]),
                s.torque_to_permille(bank.servo.current[d.index]),
            )
            expected.extend((d.channel, m.arbitration_id, bytes(m.data)) for m in codec.tpdo_messages(values))
        assert len(got) == 6 * (1 if fd else 2)
        assert got == expected


def test_long_torque_saturation_faults(robot, can_config):
    bank = _enabled_bank(robot, can_config, torque_fault_time_s=0.01)
    bank.drives[5].target += 1.0
    bank.drives[5].changed = True
    q, v, out = robot.squat_configuration(), np.zeros(9), np.zeros(6)
    for k in range(30):
        bank.joint_torque(k * 0.0005, q, v, out)
    assert bank.drives[5].state is State.FAULT and bank.drives[5].fault_code == cia402.EMCY_OVER_CURRENT


def test_realtime_holds_still_until_the_first_sync_then_keeps_simulating_when_the_master_is_late(robot, can_config):
    r = Rig(robot, can_config, mode="realtime", rate_hz=200.0)
    p = r.process
    q0 = p.plant.q.copy()
    try:
        # Before the master's first SYNC the robot hangs as in its gantry: frames are served (NMT,
        # boot-ups) but no simulated time passes, however long the master takes to turn up.
        r.master.nmt_start()
        wait_for(lambda: p.bank.counters["nmt"] >= 1, "the plant to take the NMT start")
        time.sleep(0.3)  # 60 periods of wall time in which a running clock would have advanced
        held_t, held_fallen, held_q = p.t, p.plant.fallen, p.plant.q.copy()
        held_syncs = p.bank.counters["syncs"]
        wall0 = time.perf_counter()
        assert r.master.cycle(goal=State.SWITCH_ON_DISABLED, timeout=20.0) == 7  # the first SYNC: answered at t = 0
        # From the first SYNC on the clock runs on its own: the master goes quiet, the limp robot
        # falls (≈ 0.47 s) and simulated time goes on past the fall. Waited for, however slow the machine.
        wait_for(lambda: p.plant.fallen and p.t >= p.plant.fall.t + 0.1, "the silent plant to fall and go on")
        t_quiet, fall, syncs_quiet = p.t, p.plant.fall, p.bank.counters["syncs"]
        wall_quiet = time.perf_counter() - wall0
        r.master.cycle(goal=State.SWITCH_ON_DISABLED, timeout=20.0)
    finally:
        s = r.close()
    assert held_t == 0.0 and not held_fallen and np.array_equal(held_q, q0) and held_syncs == 0
    assert syncs_quiet == len(
        can_config.channels
    )  # one SYNC per channel only, and still the robot fell and the plant's time went on
    assert 0.0 < fall.t < t_quiet
    # Realtime follows the wall clock from the first SYNC: on a loaded machine it lags; it leads by
    # at most the half period it simulates ahead of the next SYNC (sim_plant.process.SYNC_TO_STEP).
    assert t_quiet <= wall_quiet + SYNC_TO_STEP * p.period + 1e-6
    assert s["fell"] and s["fall"]["t"] == fall.t and s["sim_time_s"] >= t_quiet
    assert s["held_wall_s"] >= 0.3
    assert r.master.imu is not None  # a master that turns up late is answered


def test_cli_plant_exits_on_sigterm_with_a_summary(tmp_path, can_config):
    from amber_hil.drivers.bus import open_bus

    summary = tmp_path / "s.json"
    namespace = f"plant-cli-test-{os.getpid()}"
    drive = can_config.drives[0]
    # The plant's own heartbeats (every 0.1 s of its simulated time) say how far it has got.
    listener = open_bus(can_config.channel(drive.channel), "udp_multicast", namespace)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from amber_hil.cli import main; sys.exit(main(sys.argv[1:]))",
            "plant",
            "--bus",
            "udp_multicast",
            "--namespace",
            namespace,
            "--mode",
            "realtime",
            "--rate",
            "100",
            "--push",
            "0.1,5",
            "--sensor-noise",
            "1",
            "--summary",
            str(summary),
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        env=env,
        text=True,
    )
    try:
        line = proc.stderr.readline()
        assert "stop with Ctrl-C" in line, line
        # A realtime plant holds still until the first SYNC; one SYNC starts its clock.
        listener.send(
            can.Message(
                arbitration_id=cia402.SYNC_ID,
                data=b"",
                is_extended_id=False,
                is_fd=can_config.channel(drive.channel).fd,
            )
        )
        beats, end = 0, time.monotonic() + 20.0
        while beats < 11 and time.monotonic() < end:  # boot-up + 10 periodic: 1 s simulated, past the fall
            msg = listener.recv(timeout=0.1)
            if msg is not None and msg.arbitration_id == cia402.HEARTBEAT_BASE + drive.node_id:
                beats += 1
        assert beats == 11, f"{beats} heartbeats of node {drive.node_id} in 20 s"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
        listener.shutdown()
    assert proc.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["stopped_by"] == "signal" and s["mode"] == "realtime"
    assert s["sim_time_s"] >= 0.99 and s["fell"]
    assert s["disturbances"]["pushes"][0]["impulse_ns"] == 5.0 and s["disturbances"]["encoder_noise_counts"] == 1.0
    assert "fell: yes" in out


def test_cli_plant_rejects_bad_flags_clearly(capsys):
    from amber_hil.cli import main

    assert main(["plant", "--channels", "a,b,c"]) == 2
    assert "--channels lists 3" in capsys.readouterr().err
    assert main(["plant", "--push", "1"]) == 2
    assert "--push takes T,IMPULSE" in capsys.readouterr().err
    assert main(["plant", "--mass-scale", "-1"]) == 2
    assert "--mass-scale is a factor on the plant's links, within (0, 5], got -1.0" in capsys.readouterr().err


def test_drive_settings_errors_name_the_key(tmp_path, capsys):
    from pydantic import ValidationError

    from amber_hil.cli import main

    with pytest.raises(ValidationError, match="quick_stop_option"):
        PlantDrives(quick_stop_option=9)
    with pytest.raises(ValidationError, match="watchdog"):
        PlantDrives.model_validate({"watchdog": 1})
    with pytest.raises(ValidationError, match="profile"):
        PlantDrives.model_validate({"profile": "perfect"})
    plant_file = tmp_path / "plant.toml"
    plant_file.write_text("[drives]\ntx_loss = 1.5\n")
    assert main(["plant", "--plant", str(plant_file)]) == 2
    err = capsys.readouterr().err
    assert "tx_loss" in err and "1.5" in err


def test_an_mit_motor_answers_every_frame_and_runs_its_pd(robot):
    from amber_hil.drivers import mit

    raw = read_robot_document().doc
    raw["drives"][0].update(protocol="mit", reply_id=0x7F0, t_min=-30.0, t_max=30.0)
    del raw["drives"][0]["counts_per_rad"], raw["drives"][0]["rated_torque_nm"]
    cfg = can_config_of(validate_robot_file(raw, lambda loc: "robot.toml"))
    bank = DriveBank(robot, cfg, PlantDrives.ideal(rpdo_timeout_ms=10))
    q, v, out = robot.squat_configuration(), np.zeros(9), np.zeros(6)
    bank.set_plant_state(q, v, 0.0, 0.0)
    node = cfg.drives[0].node_id
    assert (
        bank.handle("can0", can.Message(arbitration_id=node, data=mit.ENTER_MOTOR_MODE, is_extended_id=False), 0.0)
        == "mit"
    )
    frames: list = []
    bank.housekeeping(0.0, frames)
    replies = [m for _, m in frames if m.arbitration_id == 0x7F0]
    assert len(replies) == 1 and len(replies[0].data) == mit.REPLY_LEN
    ranges = cfg.drives[0].mit_ranges
    _, p, _, _ = mit.unpack_reply(replies[0].data, ranges)
    assert p == pytest.approx(q[3], abs=25.0 / 65535 + 1e-9)  # 16-bit position over ±12.5 rad
    buf = bytearray(8)
    mit.pack_command(buf, q[3] + 0.1, 0.0, 50.0, 1.0, 2.0, ranges)
    bank.handle("can0", can.Message(arbitration_id=node, data=bytes(buf), is_extended_id=False), 0.0)
    bank.joint_torque(0.001, q, v, out)
    assert out[0] == pytest.approx(50.0 * 0.1 + 2.0, abs=0.1)  # kp·Δp + τ_ff, quantised on the wire
    bank.joint_torque(0.05, q, v, out)  # no command for longer than the firmware watchdog
    assert out[0] == 0.0
    bad = can.Message(arbitration_id=node, data=b"\x00\x01", is_extended_id=False)
    assert bank.handle("can0", bad, 0.05) == "bad_length" and bank.counters["bad_length"] == 1
