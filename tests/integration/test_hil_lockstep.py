"""Lockstep HIL runs: the loop and the simulated plant talking CAN only (virtual bus, plant thread).

What each test asserts comes from two sides: the loop's summary (what the controller side saw and
did) and the plant's own summary (truth: fall, drive states), so "quick stop" is checked at the
drives, not just requested by the loop.
"""

from __future__ import annotations

import pytest

from amber_hil.drivers import cia402
from amber_hil.loop.options import RunOptions, validate
from amber_hil.loop.session import Session


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    # Recordings go to runs/ under the working directory: keep them out of the work tree.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


def run(controller="hold", duration=None, steps=10, on_plant=None, on_parts=None, **kw):
    options = validate(
        RunOptions(bus="virtual", controller=controller, duration_s=duration, steps=steps, mode="lockstep", **kw)
    )
    session = Session(options, on_plant=on_plant, on_parts=on_parts)
    code = session.run()
    return code, session.summary_dict


def test_hold_stands_and_ends_with_every_drive_in_quick_stop():
    code, s = run("hold", duration=1.5)
    assert code == 0, s["faults"]
    assert s["stopped_by"] == "completed" and not s["fell"] and s["faults"] == []
    assert s["sim_time_s"] == pytest.approx(1.5, abs=0.01)
    assert [m["to"] for m in s["modes"]] == ["ENABLING", "STANDING", "STOPPING", "DISABLED"]
    plant = s["plant"]
    ev = plant["events"]
    assert plant["fell"] is False and ev["slip"] == 0 and ev["heel_rotation"] == 0 and ev["toe_rotation"] == 0
    assert set(plant["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}
    assert s["quick_stop_confirmed"] is True
    assert 0 < s["torque_max_nm"] < s["torque_limit_nm"]
    assert s["loop"]["late_feedback"] == 0 and s["can"]["unknown"] == 0 and s["can"]["bad_length"] == 0
    assert s["rrd"].startswith("runs/") and s["telemetry"]["rows_dropped"] == 0
    assert s["telemetry"]["rows_logged"] == s["loop"]["ticks"]


def test_limp_falls_with_a_reason_and_fails():
    code, s = run("limp", duration=3.0)
    assert code != 0
    assert s["fell"] is True and s["stopped_by"] == "fall"
    assert "hip height" in s["fall_reason"] or "pitch" in s["fall_reason"]
    assert s["fall_time_s"] < 3.0
    assert s["faults"][0]["source"] == "estimator"
    assert [m["to"] for m in s["modes"]][:1] == ["STANDING"]  # never enabled
    # No current ever flowed (the plant's truth); torque actual is the current sensor's noise only.
    assert all(d["peak_current_nm"] == 0.0 for d in s["plant"]["drives"].values())
    assert s["torque_max_nm"] <= 6 * s["plant"]["drive_model"]["torque_noise_nm"]


def _silence_drive(joint_index: int, after_s: float):
    def hook(plant):
        proc = plant.process
        drive = proc.bank.cia[joint_index]
        original = proc.bank.feedback

        def feedback(t, out, channel=None):
            if proc.t >= after_s:
                drive.tpdos = ()  # its TPDOs stop (it still hears the master)
            return original(t, out, channel)

        proc.bank.feedback = feedback

    return hook


def test_a_drive_that_stops_answering_faults_and_everything_quick_stops():
    code, s = run("hold", duration=3.0, on_plant=_silence_drive(1, 0.5))
    assert code != 0 and s["stopped_by"] == "fault"
    first = s["faults"][0]
    assert first["source"] == "feedback" and "left_knee" in first["reason"]
    assert 0.5 <= first["time"] <= 0.5 + 0.02  # within the stale budget of 5 cycles
    assert s["modes"][-1]["to"] == "FAULT"
    assert s["quick_stop_unconfirmed_drives"] == ["left_knee"]
    # Truth at the drives: all six in quick stop (the silent one still hears the master).
    assert set(s["plant"]["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}


def _emcy_from_drive(joint_index: int, at_s: float, code: int = cia402.EMCY_OVER_CURRENT):
    def hook(plant):
        drive = plant.process.bank.cia[joint_index]
        original = drive.commit
        fired = []

        def commit(t, q):
            if t >= at_s and not fired:
                fired.append(t)
                drive.fault(t, code, 0x02, "injected by the test")
            return original(t, q)

        drive.commit = commit

    return hook


def test_a_drive_fault_with_its_emcy_faults_and_every_other_drive_quick_stops():
    code, s = run("hold", duration=3.0, on_plant=_emcy_from_drive(3, 0.5))
    assert code != 0 and s["stopped_by"] == "fault"
    first = s["faults"][0]
    assert first["source"] == "drive right_hip" and first["time"] == pytest.approx(0.5, abs=0.01)
    emcy = [f for f in s["faults"] if "EMCY" in f["reason"]]
    assert emcy and emcy[0]["source"] == "drive right_hip" and "EMCY 0x2310" in emcy[0]["reason"]
    states = s["plant"]["drive_states"]
    assert states["right_hip"] == "FAULT"  # no torque; only an operator's fault reset leaves it
    assert {v for k, v in states.items() if k != "right_hip"} == {"QUICK_STOP_ACTIVE"}
    assert s["plant"]["emcy"][0]["code"] == cia402.EMCY_OVER_CURRENT


def test_an_emcy_alone_faults_the_loop_and_quick_stops_every_drive():
    # An EMCY without a state change (e.g. a following-error warning): the loop must not ignore it.
    def hook(plant):
        drive = plant.process.bank.cia[2]
        original = drive.commit
        fired = []

        def commit(t, q):
            if t >= 0.5 and not fired:
                fired.append(t)
                drive.emcy(t, cia402.EMCY_FOLLOWING_ERROR, 0x20, "injected warning")
            return original(t, q)

        drive.commit = commit

    code, s = run("hold", duration=3.0, on_plant=hook)
    assert code != 0 and s["stopped_by"] == "fault"
    first = s["faults"][0]
    assert first["source"] == "drive left_ankle" and "EMCY 0x8611" in first["reason"]
    assert first["time"] == pytest.approx(0.5, abs=0.01)
    assert set(s["plant"]["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}


def test_an_exception_in_the_tick_still_quick_stops_every_drive():
    def break_estimator(parts):
        est = parts.loop.estimator
        original = est.update
        calls = []

        def update(*args):
            calls.append(1)
            if len(calls) == 300:
                raise FloatingPointError("injected failure in the estimator")
            return original(*args)

        est.update = update

    code, s = run("hold", duration=3.0, on_parts=break_estimator)
    assert code != 0 and s["stopped_by"] == "fault"
    assert s["faults"][0]["source"] == "loop" and "FloatingPointError" in s["faults"][0]["reason"]
    assert "traceback" in s and s["quick_stop_confirmed"] is True
    assert set(s["plant"]["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}


def test_a_stop_request_stops_the_same_safe_way():
    holder = {}

    def keep(parts):
        holder["loop"] = parts.loop
        original = parts.loop.estimator.update
        calls = []

        def update(*args):
            calls.append(1)
            if len(calls) == 400:
                parts.loop.stop_reason = "SIGINT"
                parts.loop.stop_request.set()
            return original(*args)

        parts.loop.estimator.update = update

    code, s = run("hold", duration=5.0, on_parts=keep)
    assert code != 0 and s["stopped_by"] == "signal" and s["faults"] == []
    assert s["modes"][-2]["to"] == "STOPPING" and "SIGINT" in s["modes"][-2]["reason"]
    assert set(s["plant"]["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}


def _deaf_and_silent_drive(joint_index: int, after_s: float):
    """The QA's unconfirmed case: a drive that stops reporting AND ignores the controlword (stays
    OPERATION_ENABLED): only the NMT stop can end it."""

    def hook(plant):
        _silence_drive(joint_index, after_s)(plant)
        drive = plant.process.bank.cia[joint_index]
        rpdo = drive.rpdo
        drive.rpdo = lambda cob, data, t, q: "rpdo" if t >= after_s else rpdo(cob, data, t, q)

    return hook


def test_an_unconfirmed_quick_stop_ends_in_nmt_stop_and_says_so():
    from amber_hil.loop.summary import format_table

    code, s = run("hold", duration=3.0, on_plant=_deaf_and_silent_drive(2, 0.5))
    assert code != 0 and s["stopped_by"] == "fault"
    assert s["quick_stop_confirmed"] is False and s["quick_stop_unconfirmed_drives"] == ["left_ankle"]
    assert s["nmt_stop_sent"] == {"left_ankle": 3}
    assert s["quick_stop_drives"]["left_hip"] == "confirmed QUICK_STOP_ACTIVE"
    assert s["quick_stop_drives"]["left_ankle"].startswith("NOT confirmed")
    # Truth at the plant: the deaf drive left operation enabled on the NMT stop.
    assert s["plant"]["drive_states"]["left_ankle"] != "OPERATION_ENABLED"
    assert "NOT confirmed by left_ankle" in format_table(s) and "NMT stop sent to node(s) 3" in format_table(s)


def test_a_pushed_over_robot_is_stopped_as_a_fall_soon_after_the_plant_fell():
    """The plant keeps simulating the toppling robot (IMU and encoders show it), so the loop's own check
    on the estimate trips: a fall, not a later QP or limit fault. The loop's tilt limit comes before the
    plant's fall (the robot on the ground), so the truth checked is the tilt the plant reports."""
    from amber_hil.loop.options import Disturbances, Push

    code, s = run("limp", duration=3.0, disturbances=Disturbances(push=Push(0.05, 30.0)))
    assert code != 0 and s["stopped_by"] == "fall" and s["faults"][0]["source"] == "estimator"
    assert s["plant"]["events"]["push"] == 1
    assert s["plant"]["state"]["pitch_rad"] > 0.5  # really toppling forward when the loop stopped
    assert s["fall_time_s"] < 1.0  # simulated seconds after the push at 0.05 s
    assert s["sim_time_s"] - s["fall_time_s"] < 0.05  # acted on at once: the run ends at the fall
    assert s["fall_detected_by"] == "estimate"


def test_can_counters_are_the_same_on_virtual_and_udp_multicast():
    """The loop's own multicast echo is counted as echo, not as received or unknown frames (the
    transport drops it undecoded, drivers.transports, and the summary still counts it)."""

    def hold_on(bus):
        session = Session(validate(RunOptions(bus=bus, controller="hold", duration_s=0.3, mode="lockstep")))
        assert session.run() == 0
        return session.summary_dict["can"]

    virtual, udp = hold_on("virtual"), hold_on("udp_multicast")
    # Echoes of the last few frames may still be in flight when the bus closes; the echoes of the
    # drives' SDO set-up (canopen's frames, not in frames_tx) are dropped and counted too.
    sdo_setup_frames = 2 * 6 * 30  # at most ~30 SDO requests per drive, two channels' worth
    assert virtual["echo"] == 0 and 0.99 * udp["frames_tx"] <= udp["echo"] <= udp["frames_tx"] + sdo_setup_frames
    for key in ("frames_tx", "frames_rx", "unknown", "bad_length"):
        assert udp[key] == virtual[key], key
    # The loop's own SYNC, NMT and RPDOs coming back are echoes, never a stranger's frames.
    for key in ("foreign_nmt", "foreign_sync", "foreign_command", "bad_statusword", "position_jump", "duplicate"):
        assert udp[key] == virtual[key] == 0, key


def test_an_nmt_stop_from_a_stranger_is_a_fault_that_names_it():
    """The issue's case: one NMT stop from another node stopped every drive. The loop now faults on the
    frame it did not send, with the reason, and ends in its safe stop (the stopped drives cannot
    confirm it: they get the loop's own NMT stop, and the summary says so)."""
    import can

    def hook(plant):
        proc = plant.process
        original = proc.bank.feedback
        sent = []

        def feedback(t, out, channel=None):
            original(t, out, channel)
            if proc.t >= 0.5 and not sent:
                sent.append(t)
                stop = can.Message(arbitration_id=cia402.NMT_ID, data=b"\x02\x00", is_extended_id=False)
                proc.bank.handle("can0", stop, t)  # the drives on can0 obey it, as real ones would
                out.append(("can0", stop))  # and the master hears it on the same bus

        proc.bank.feedback = feedback

    code, s = run("hold", duration=3.0, on_plant=hook)
    assert code != 0 and s["stopped_by"] == "fault"
    first = s["faults"][0]
    assert first["source"] == "bus"
    assert first["reason"] == "an NMT stop (0x02) to every node on can0 that this master did not send"
    assert first["time"] == pytest.approx(0.5, abs=0.01)
    assert s["can"]["foreign_nmt"] == 1 and s["can"]["channels"]["can0"]["foreign_nmt"] == 1
    # can1's drives were not stopped: they confirm the loop's quick stop.
    assert {s["plant"]["drive_states"][j] for j in ("right_hip", "right_knee", "right_ankle")} == {"QUICK_STOP_ACTIVE"}


def test_frame_loss_in_lockstep_costs_no_wait_for_the_frames_that_never_come():
    # 5 % of the plant's frames (and of the loop's RPDOs) lost: each cycle's window still closes when
    # the plant's served frames are in, never at the lockstep timeout. Checked on counts, not on
    # wall time: no window reached its deadline, the lost frames were seen as stale in that one cycle.
    from amber_hil.loop.options import Disturbances

    code, s = run("hold", duration=0.5, disturbances=Disturbances(frame_loss=0.05))
    assert code == 0, s["verdict"]
    windows = s["can"]["feedback_windows"]
    assert windows["deadline"] == 0
    assert (
        windows["served_short"] > 0 and windows["complete"] + windows["served_short"] >= s["loop"]["ticks"]
    )  # + the safe stop's cycles
    assert s["can"]["lost"] >= windows["served_short"] and s["can"]["plant"]["tx_lost"] > 0
    assert s["sim_time_s"] == pytest.approx(0.5, abs=0.01)


def test_a_walk_whose_landings_the_estimate_did_not_see_fails_with_the_reason():
    # The loop's step count is blinded (its contact belief still drives the controller; only the
    # landings are not counted), so the gait runs out on the clock with 0 of 1 steps seen: the run
    # that used to print "OK (completed)" must fail, with exit status 1 and the reason in words.
    def blind(parts):
        parts.loop.behaviour.observe_contact = lambda before, after: None

    code, s = run("unified", steps=1, on_parts=blind)
    assert s["stopped_by"] == "completed" and not s["fell"] and s["faults"] == [], s["verdict"]
    assert s["steps_requested"] == 1 and s["steps_planned"] == 1 and s["steps_seen"] == 0
    assert code == 1 and s["ok"] is False
    assert s["verdict"] == "only 0 of 1 requested steps seen landing, 1 planned by the gait"
