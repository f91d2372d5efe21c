"""The emulated drive as a servo: current-loop lag, loop rate, torque clamps, encoder, velocity from
counts, feedback delay. Driven through its setpoints (RPDO + SYNC), as the master drives it."""

from __future__ import annotations

import dataclasses
import math

import can
import numpy as np
import pytest

from amber_hil.drivers import cia402
from amber_hil.drivers.drive_objects import drive_parameters
from amber_hil.drivers.imu import unpack_imu
from amber_hil.schema.plant_drives import PlantDrives
from amber_hil.sim_plant.drives import DriveBank


class Bench:
    """A bank whose joints sit where the test puts them; setpoints go in as RPDOs, SYNC commits them."""

    def __init__(self, robot, can_config, settings: PlantDrives, parameters=None):
        self.robot, self.can_config = robot, can_config
        self.bank = DriveBank(robot, can_config, settings)
        self.bank.preconfigure(parameters or drive_parameters(can_config, robot.limits.torque_nm))
        self.q = robot.squat_configuration()
        self.v = np.zeros(robot.nv)
        self.out = np.zeros(6)
        self.t = 0.0
        self.bank.set_plant_state(self.q, self.v, 0.0, 0.0)
        for c in can_config.channels:
            self._frame(c.name, cia402.NMT_ID, cia402.encode_nmt(cia402.NmtCommand.START, 0))
        self.targets = robot.initial_pose_rad.copy()
        for word in (0x06, 0x07, 0x0F):
            self.sync(word)
        assert all(d.state is cia402.State.OPERATION_ENABLED for d in self.bank.cia)

    def _frame(self, channel, cob, data):
        msg = can.Message(arbitration_id=cob, data=bytes(data), is_extended_id=False)
        return self.bank.handle(channel, msg, self.t)

    def sync(self, word=0x0F):
        """RPDOs with `self.targets`, then SYNC: the drives take them (CSP). Returns the answers."""
        for d in self.can_config.drives:
            codec = cia402.Cia402Frames(d.node_id, self.can_config.channel(d.channel).fd)
            s = cia402.Cia402Scaling.from_drive(d)
            values = cia402.PdoValues(word, s.position_to_counts(float(self.targets[self.can_config.drives.index(d)])))
            for m in codec.rpdo_messages(values):
                assert self._frame(d.channel, m.arbitration_id, m.data) == "rpdo"
        self.bank.commit(self.t)
        frames: list = []
        self.bank.feedback(self.t, frames)
        return frames

    def step(self, t):
        """The physics asks for the torque at time t (joints where the test put them)."""
        self.t = t
        self.bank.set_plant_state(self.q, self.v, 0.0, 0.0)
        self.bank.joint_torque(t, self.q, self.v, self.out)
        return self.out.copy()


def test_a_torque_step_through_the_setpoints_rises_as_a_first_order_lag(robot, can_config):
    tau = 1.0e-3
    b = Bench(robot, can_config, PlantDrives.realistic(current_time_constant_s=tau, torque_noise_nm=0.0))
    b.step(0.0)
    for k in range(1, 41):  # settle at the squat: no error, no current
        b.step(k * 0.25e-3)
    assert abs(b.out[0]) < 0.05
    # A 0.05 rad step of the hip's target: K_p 200 (written by the master) x 0.05 = 10 N*m demanded.
    b.targets[0] += 0.05
    t_cmd = b.t
    b.sync()
    kp = b.bank.drives[0].gains()[0]
    demand_at = t_cmd + 0.25e-3  # the next tick of the 4 kHz position loop takes the new target
    times = t_cmd + np.arange(1, 161) * 0.05e-3
    torque = np.array([b.step(t)[0] for t in times])
    demand = b.bank.servo.demand[0]
    assert demand == pytest.approx(kp * 0.05, rel=1e-3)  # 10 N*m (to the encoder count)
    before = torque[times < demand_at - 1e-9]
    assert np.all(np.abs(before) < 0.05)  # nothing before the loop's next tick
    at = lambda t_rel: torque[np.argmin(np.abs(times - (demand_at + t_rel)))] / demand  # noqa: E731
    assert at(tau) == pytest.approx(1 - math.exp(-1), abs=0.005)  # 63 % at one time constant
    assert at(3 * tau) == pytest.approx(1 - math.exp(-3), abs=0.005)  # 95 % at three
    after = torque[times >= demand_at]
    assert np.all(np.diff(after) >= -1e-12) and after.max() <= demand + 1e-9  # monotonic, no overshoot
    # Torque actual (0x6077) reports the modelled current, not the demand.
    frames = b.sync()
    tpdo = next(m for c, m in frames if m.arbitration_id == cia402.TPDO1_BASE + can_config.drives[0].node_id)
    got = cia402.PdoValues()
    cia402.Cia402Frames(can_config.drives[0].node_id, True).decode_tpdo(0, tpdo.data, got)
    assert b.bank.drives[0].scaling.permille_to_torque(got.torque) == pytest.approx(b.out[0], abs=0.03)


def test_the_ideal_drive_applies_the_law_at_once(robot, can_config):
    b = Bench(robot, can_config, PlantDrives.ideal())
    b.step(0.0)
    b.targets[1] += 0.02
    b.sync()
    out = b.step(0.0005)
    assert out[1] == pytest.approx(200.0 * 0.02, rel=1e-3)


def test_the_demand_is_clamped_at_0x6072_and_never_above_the_drives_peak(robot, can_config):
    params = drive_parameters(can_config, robot.limits.torque_nm)
    b = Bench(robot, can_config, PlantDrives.ideal())  # the robot file's 30 N*m = 1000 per mille of rated
    b.step(0.0)
    b.targets[2] += 1.0  # 200 N*m demanded
    b.sync()
    assert b.step(0.0005)[2] == pytest.approx(30.0)
    high = tuple(dataclasses.replace(p, max_torque_permille=3000) for p in params)  # 90 N*m asked
    b = Bench(robot, can_config, PlantDrives.ideal(peak_torque_nm=60.0), high)
    b.step(0.0)
    b.targets[2] += 1.0
    b.sync()
    assert b.step(0.0005)[2] == pytest.approx(60.0)  # the hardware's peak


def _moving(robot, can_config, settings, v0, seconds, h=0.5e-3):
    """Joint 0 at constant speed v0 from rest; per physics step the drive's velocity estimate."""
    b = Bench(robot, can_config, settings)
    q0 = b.q[3]
    est = []
    for k in range(int(round(seconds / h)) + 1):
        b.q[3] = q0 + v0 * k * h
        b.v[3] = v0
        b.step(k * h)
        est.append(b.bank.servo.velocity[0])
    return np.array(est), b


def test_velocity_from_counts_is_quantised_to_counts_per_loop_period(robot, can_config):
    v0 = 0.37
    est, b = _moving(robot, can_config, PlantDrives.realistic(velocity_filter_hz=0.0), v0, 1.0)
    cpr = b.bank.drives[0].counts_per_rad
    quantum = 4000.0 / cpr  # one count per 0.25 ms: 0.102 rad/s at 245760 counts per joint revolution
    steady = est[10:]
    multiples = steady / quantum
    np.testing.assert_allclose(multiples, np.round(multiples), atol=1e-6)  # every estimate: whole counts / T
    assert set(np.round(multiples).astype(int)) <= {3, 4}  # 0.37 rad/s lies between 3 and 4 quanta
    assert steady.mean() == pytest.approx(v0, abs=quantum / 50)  # unbiased over time


def test_the_velocity_filter_is_a_first_order_low_pass_on_the_counts(robot, can_config):
    v0 = 0.37
    raw, _ = _moving(robot, can_config, PlantDrives.realistic(velocity_filter_hz=0.0), v0, 1.0)
    filt, _ = _moving(robot, can_config, PlantDrives.realistic(velocity_filter_hz=500.0), v0, 1.0)
    rms = lambda e: float(np.sqrt(np.mean((e[100:] - v0) ** 2)))  # noqa: E731
    assert rms(filt) < 0.6 * rms(raw)  # the filter takes out quantisation ripple ...
    assert filt[100:].mean() == pytest.approx(v0, abs=0.002)  # ... and keeps the mean
    # Step response from rest: 63 % after 1 / (2 pi f_c) (100 Hz: 1.59 ms), sampled at the physics steps.
    v1 = 20.0  # 2000 quanta per tick, so quantisation is 0.05 % of it
    est, _ = _moving(robot, can_config, PlantDrives.realistic(velocity_filter_hz=100.0), v1, 0.02, h=0.25e-3)
    tf = 1.0 / (2 * math.pi * 100.0)
    times = np.arange(len(est)) * 0.25e-3
    expected = v1 * (1 - np.exp(-times / tf))
    np.testing.assert_allclose(est[1:], expected[1:], atol=0.002 * v1)


def test_feedback_delay_sends_the_state_of_sync_k_minus_cycles(robot, can_config):
    delay = 3
    b = Bench(robot, can_config, PlantDrives.ideal(feedback_delay_cycles=delay))
    node = can_config.drives[0].node_id
    s = b.bank.drives[0].scaling
    sent, got, pitches = [], [], []
    for k in range(10):
        b.q[3] = 0.01 * k - 0.2
        b.bank.set_plant_state(b.q, b.v, 0.001 * k, 0.0)
        frames = b.sync()
        sent.append(s.position_to_counts(b.q[3]))
        tpdo = next(m for c, m in frames if m.arbitration_id == cia402.TPDO1_BASE + node)
        imu = next(m for c, m in frames if m.arbitration_id == cia402.TPDO1_BASE + can_config.imu.node_id)
        v = cia402.PdoValues()
        cia402.Cia402Frames(node, True).decode_tpdo(0, tpdo.data, v)
        got.append(v.position)
        pitches.append(unpack_imu(imu.data)[0])
    # The three enabling SYNCs of Bench came first with the squat's position: they are k = -3..-1 here.
    first = s.position_to_counts(robot.initial_pose_rad[0])
    assert got[:delay] == [first] * delay
    assert got[delay:] == sent[:-delay]
    np.testing.assert_allclose(pitches[delay:], 0.001 * np.arange(10 - delay), atol=1e-6)


def test_feedback_delay_counts_each_buss_own_syncs_when_they_come_one_channel_at_a_time(robot, can_config):
    """In realtime each bus's SYNC is its own frame and the plant answers them one channel at a time:
    a drive's delayed sample is still the state of its own bus's previous SYNC (a count shared by the
    two buses had sent one bus the squat's first sample for ever)."""
    b = Bench(robot, can_config, PlantDrives.ideal(feedback_delay_cycles=1))
    channels = [c.name for c in can_config.channels]
    assert len(channels) == 2
    probes = {c: next(i for i, d in enumerate(can_config.drives) if d.channel == c) for c in channels}
    sent = {c: [] for c in channels}
    got = {c: [] for c in channels}
    for k in range(6):
        for i in probes.values():
            b.q[3 + i] = 0.01 * k - 0.2 + 0.001 * i
        b.bank.set_plant_state(b.q, b.v, 0.0, 0.0)
        for c, i in probes.items():
            d = can_config.drives[i]
            s = b.bank.drives[i].scaling
            frames: list = []
            b.bank.commit(b.t, c)
            b.bank.feedback(b.t, frames, c)
            assert {ch for ch, _ in frames} == {c}
            tpdo = next(m for _, m in frames if m.arbitration_id == cia402.TPDO1_BASE + d.node_id)
            v = cia402.PdoValues()
            cia402.Cia402Frames(d.node_id, True).decode_tpdo(0, tpdo.data, v)
            got[c].append(v.position)
            sent[c].append(s.position_to_counts(b.q[3 + i]))
    for c in channels:
        assert got[c][1:] == sent[c][:-1], c


def test_imu_pitch_bias_is_added_to_every_pitch_the_imu_sends(robot, can_config):
    b = Bench(robot, can_config, PlantDrives.ideal(imu_pitch_bias_rad=0.01))
    pitches = []
    for k in range(5):
        b.bank.set_plant_state(b.q, b.v, 0.002 * k, 0.3)
        imu = next(m for c, m in b.sync() if m.arbitration_id == cia402.TPDO1_BASE + can_config.imu.node_id)
        pitches.append(unpack_imu(imu.data))
    np.testing.assert_allclose([p for p, _ in pitches], 0.01 + 0.002 * np.arange(5), atol=1e-6)
    np.testing.assert_allclose([r for _, r in pitches], 0.3, atol=1e-6)  # the rate carries no bias


def test_all_enabled_is_true_only_while_every_drive_is_in_operation_enabled(robot, can_config):
    b = Bench(robot, can_config, PlantDrives.ideal())
    assert b.bank.all_enabled()
    b.sync(0x02)  # controlword quick stop (CiA 402): the drives leave operation enabled
    assert not b.bank.all_enabled()
