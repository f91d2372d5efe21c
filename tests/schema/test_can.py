"""[can], [[can.channels]], [imu], [[drives]]: bit rates, the FD data phase, node ids, each protocol's own fields."""

import pytest
from robot_files import problems


@pytest.mark.parametrize(
    "change, line",
    [
        (
            lambda d: d["can"]["channels"][0].update(interface="pcan"),
            '[[can.channels]] #1 (can0) interface = "pcan": must be one of "socketcan", "virtual", "udp_multicast"',
        ),
        (
            lambda d: d["can"]["channels"][1].update(bitrate=1_200_000),
            "[[can.channels]] #2 (can1) bitrate = 1200000: must be one of 10000, 20000, 50000, 100000, 125000",
        ),
        (
            lambda d: d["can"]["channels"][0].update(dbitrate=3_000_000),
            "[[can.channels]] #1 (can0) dbitrate = 3000000: must be one of 500000, 1000000, 2000000",
        ),
        (
            lambda d: d["can"]["channels"][0].update(dbitrate=500_000),
            "[[can.channels]] #1 (can0) dbitrate = 500000: must be at least bitrate = 1000000",
        ),
        (
            lambda d: d["can"]["channels"][0].update(fd=False),
            "[[can.channels]] #1 (can0) dbitrate = 5000000: only for CAN FD: remove dbitrate or set fd = true",
        ),
        (
            lambda d: d["can"]["channels"][0].pop("dbitrate"),
            "[[can.channels]] #1 (can0) dbitrate: fd = true needs dbitrate, one of 500000",
        ),
        (
            lambda d: d["can"]["channels"].__setitem__(1, dict(d["can"]["channels"][0])),
            '[[can.channels]] #2 (can0) name = "can0": declared twice; channel names must be unique',
        ),
        (lambda d: d["can"].pop("channels"), "[[can.channels]]: missing; required: a list, each a table, at least 1"),
        (
            lambda d: d["can"].update(max_load_pct=120.0),
            "[can] max_load_pct = 120.0: must be a finite number > 0 and <= 100",
        ),
        (
            lambda d: d["drives"][0].update(node_id=128),
            "[[drives]] #1 (left_hip) node_id = 128: must be an integer from 1 to 127",
        ),
        (
            lambda d: d["drives"][0].update(node_id=0),
            "[[drives]] #1 (left_hip) node_id = 0: must be an integer from 1 to 127",
        ),
        (lambda d: d["drives"][0].update(direction=2), "[[drives]] #1 (left_hip) direction = 2: must be one of 1, -1"),
        (
            lambda d: d["drives"][0].update(protocol="canopen"),
            '[[drives]] #1 (left_hip) protocol = "canopen": must be one of "cia402", "mit"',
        ),
        (
            lambda d: d["drives"][0].update(counts_per_rad=-1.0),
            "[[drives]] #1 (left_hip) counts_per_rad = -1.0: must be a finite number > 0 and <= 1e9",
        ),
        (
            lambda d: d["drives"][0].pop("rated_torque_nm"),
            "[[drives]] #1 (left_hip) rated_torque_nm: required for a cia402 drive",
        ),
        (
            lambda d: d["drives"][0].update(reply_id=0x7F0),
            "[[drives]] #1 (left_hip) reply_id = 2032: MIT only; a cia402 drive does not take it",
        ),
        (
            lambda d: d["drives"][0].update(kp=0.0),
            "[[drives]] #1 (left_hip) kp = 0.0: must be a finite number > 0 and <= 100000",
        ),
        (lambda d: d["imu"].update(node_id=200), "[imu] node_id = 200: must be an integer from 1 to 127"),
    ],
)
def test_can_table_errors_name_the_entry_and_what_is_allowed(doc, change, line):
    change(doc)
    lines = problems(doc)
    assert len(lines) == 1 and lines[0].startswith(f"robot.toml: {line}"), lines


def test_an_mit_motor_takes_its_firmware_ranges_not_cia402_scaling(doc):
    d = doc["drives"][5]
    d.update(protocol="mit", reply_id=0x7F0, kp=50.0, kd=1.0, p_min=-4.0, p_max=4.0)
    lines = problems(doc)
    assert lines == [
        "robot.toml: [[drives]] #6 (right_ankle) counts_per_rad = 39113.9188: CiA 402 only; an MIT motor "
        "does not take it",
        "robot.toml: [[drives]] #6 (right_ankle) rated_torque_nm = 30.0: CiA 402 only; an MIT motor does not take it",
    ]
    del d["counts_per_rad"], d["rated_torque_nm"]
    assert problems(doc) == [
        "robot.toml: [limits] torque_nm = 30.0: must be <= 18 N*m, the smallest drive rating ([[drives]] right_ankle)"
    ]  # the firmware's t range is the motor's rating
    d.update(t_min=-30.0, t_max=30.0, kp=600.0, p_max=-5.0)
    assert problems(doc) == [
        "robot.toml: [[drives]] #6 (right_ankle) p_max = -5.0: must be > p_min = -4",
        "robot.toml: [[drives]] #6 (right_ankle) kp = 600.0: outside the motor's range kp_min..kp_max = 0..500",
    ]
