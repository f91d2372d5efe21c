"""The robot file as one model: unknown keys and non-finite numbers refused everywhere, rules across tables,
and one error format (file, table, field, value, what is allowed) with every problem reported at once."""

import copy
import math

import pytest
from robot_files import problems, write

from amber_hil.cli import main
from amber_hil.config import AppConfigError, load_app_config, load_robot_file


def test_the_packaged_file_is_valid_and_frozen(doc):
    assert problems(doc) == []
    f = load_robot_file()
    assert f.limits.torque_nm == 30.0 and f.drives[3].direction == -1 and f.robot.joints[0] == "left_hip"
    with pytest.raises(ValueError):
        f.limits.torque_nm = 1e9  # type: ignore[misc]


@pytest.mark.parametrize(
    "path",
    [
        ("robot",),
        ("limits",),
        ("initial_pose",),
        ("can",),
        ("can", "channels", 0),
        ("imu",),
        ("drives", 3),
        ("controller",),
        ("clf",),
        ("gait",),
        ("mpc",),
        ("setpoints",),
        ("smoothing",),
        ("moves",),
        ("loop",),
    ],
)
def test_an_unknown_key_is_refused_in_every_table(doc, path):
    table = doc
    for part in path:
        if isinstance(table, dict) and part not in table:
            table[part] = {}
        table = table[part]
    table["directon"] = -1
    lines = problems(doc)
    assert len(lines) == 1 and "directon: unknown field; allowed: " in lines[0], lines


def test_unknown_table_is_refused_naming_the_tables():
    lines = problems({**load_robot_file().model_dump(), "limts": {"torque_nm": 20.0}})
    assert lines == [
        "robot.toml: [limts]: unknown table; allowed: [robot], [limits], [initial_pose], [can], [imu], "
        "[drives], [controller], [clf], [gait], [mpc], [setpoints], [smoothing], [moves], [loop], [ops]"
    ]


def test_the_simulated_robot_is_not_a_robot_file_table():
    """The plant is its own plant file (schema.plant): a [plant] table in a robot file is a mistake."""
    lines = problems({**load_robot_file().model_dump(), "plant": {"substep_s": 0.0005}})
    assert len(lines) == 1 and lines[0].startswith("robot.toml: [plant]: unknown table; allowed: [robot]"), lines


def _numbers(node, path=()):
    """Every numeric leaf of a dumped robot file: (path, value)."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _numbers(v, (*path, k))
    elif isinstance(node, (list, tuple)):
        for i, v in enumerate(node):
            yield from _numbers(v, (*path, i))
    elif isinstance(node, (int, float)) and not isinstance(node, bool):
        yield path, node


def _lists(node):
    if isinstance(node, dict):
        return {k: _lists(v) for k, v in node.items()}
    if isinstance(node, (list, tuple)):
        return [_lists(v) for v in node]
    return node


def test_non_finite_numbers_are_refused_everywhere():
    full = _lists(load_robot_file().model_dump(exclude_none=True))  # every field, defaults filled in
    accepted = []
    checked = 0
    for path, _ in _numbers(full):
        for bad in (math.nan, math.inf):
            doc = copy.deepcopy(full)
            node = doc
            for part in path[:-1]:
                node = node[part]
            node[path[-1]] = bad
            checked += 1
            if not problems(doc):
                accepted.append((path, bad))
    assert checked > 200
    assert accepted == []


@pytest.mark.parametrize(
    "table, key, value, words",
    [
        ("limits", "torque_nm", "inf", "[limits] torque_nm = inf: must be a finite number > 0 and <= 1000"),
        ("limits", "torque_nm", "1e9", "[limits] torque_nm = 1e9: must be a finite number > 0 and <= 1000"),
        ("gait", "step_length", "5.0", "[gait] step_length = 5.0: must be a finite number >= 0 and <= 0.2"),
        ("gait", "t_ss", "1e9", "[gait] t_ss = 1e9: must be a finite number >= 0.5 and <= 4"),
        ("loop", "stale_budget_cycles", "0", "[loop] stale_budget_cycles = 0: must be an integer from 1 to 10000"),
        ("setpoints", "mode", "'both'", '[setpoints] mode = "both": must be one of "setpoints", "feedforward"'),
        ("can", "rate_hz", "'fast'", '[can] rate_hz = "fast": must be a finite number > 0 and <= 10000'),
    ],
)
def test_each_lie_is_refused_by_config_check_naming_file_table_field_and_value(
    tmp_path, capsys, table, key, value, words
):
    path = write(tmp_path, f"[{table}]\n{key} = {value}\n")
    assert main(["config", "check", str(path)]) == 2
    out = capsys.readouterr()
    assert out.out == ""  # nothing printed as if valid
    assert f"{path}: {words}" in out.err, out.err


def test_a_misspelt_drive_key_is_refused_naming_the_entry(tmp_path, capsys):
    entries = "".join(
        f"[[drives]]\njoint = '{j}'\nchannel = 'can{i // 3}'\nnode_id = {i + 1}\n"
        f"{'directon' if j == 'right_hip' else 'direction'} = {-1 if i >= 3 else 1}\n"
        "counts_per_rad = 39113.8961\nrated_torque_nm = 30.0\nkp = 200.0\nkd = 5.0\n"
        for i, j in enumerate(["left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle"])
    )
    path = write(tmp_path, entries)
    assert main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: [[drives]] #4 (right_hip) directon: unknown field; allowed: joint, channel, node_id, " in err


def test_every_problem_of_a_file_at_once(tmp_path):
    path = write(tmp_path, "[limits]\ntorque_nm = inf\n[gait]\nstep_length = 5.0\nt_ss = 1e9\n[bogus]\n")
    with pytest.raises(AppConfigError) as exc:
        load_app_config(path)
    lines = exc.value.lines
    assert str(exc.value).startswith("4 problems:\n")
    assert {line.split(" = ")[0].split(":")[1].strip() for line in lines} == {
        "[limits] torque_nm",
        "[gait] step_length",
        "[gait] t_ss",
        "[bogus]",
    }
    assert all(line.startswith(f"{path}: ") for line in lines)


def test_limits_no_larger_than_the_weakest_drive(doc):
    doc["drives"][4]["rated_torque_nm"] = 25.0
    assert problems(doc) == [
        "robot.toml: [limits] torque_nm = 30.0: must be <= 25 N*m, the smallest drive rating ([[drives]] right_knee)"
    ]
    doc["limits"]["torque_nm"] = 25.0
    assert problems(doc) == []


def test_cross_table_rules_name_the_offending_entry(doc):
    doc["drives"][1]["joint"] = "left_hip"  # left_knee has no drive now
    doc["drives"][2]["channel"] = "can7"
    doc["imu"]["node_id"] = 5  # right_knee's node, but the IMU is on can0: fine
    doc["drives"][5]["node_id"] = 4  # right_hip's node on can1
    lines = problems(doc)
    assert 'robot.toml: [[drives]] #2 (left_hip) joint = "left_hip": listed twice; one drive per joint' in lines
    assert "robot.toml: [[drives]]: no drive for left_knee; one drive per joint" in lines
    assert (
        'robot.toml: [[drives]] #3 (left_ankle) channel = "can7": not declared in [[can.channels]]; '
        "declared: can0, can1"
    ) in lines
    assert (
        "robot.toml: [[drives]] #6 (right_ankle) node_id = 4: already used by drive right_hip on channel can1; "
        "node ids are unique per channel"
    ) in lines
    assert len(lines) == 4, lines


def test_imu_node_and_channel_checked_against_the_drives(doc):
    doc["imu"]["node_id"] = 2
    assert problems(doc) == [
        "robot.toml: [[drives]] #2 (left_knee) node_id = 2: already used by the [imu] on channel "
        "can0; node ids are unique per channel"
    ]
    doc["imu"] = {"channel": "can9", "node_id": 16}
    assert problems(doc) == [
        'robot.toml: [imu] channel = "can9": not declared in [[can.channels]]; declared: can0, can1'
    ]


def test_initial_pose_inside_the_joint_limits_and_limits_ordered(doc):
    doc["initial_pose"]["knee_deg"] = -40.0
    doc["limits"]["ankle_rad"] = [1.0, -1.0]
    lines = problems(doc)
    assert lines == ["robot.toml: [limits] ankle_rad = [1.0, -1.0]: lower must be < upper"]  # field rules first
    doc["limits"]["ankle_rad"] = [-1.0, 1.0]
    assert problems(doc) == ["robot.toml: [initial_pose] knee_deg = -40.0: outside [limits] knee_rad = [0, 2.2] rad"]


def test_robot_joints_each_once(doc):
    doc["robot"]["joints"] = ["left_hip"] * 6
    assert problems(doc) == [
        "robot.toml: [robot] joints = [" + ", ".join(['"left_hip"'] * 6) + "]: must name each "
        "of left_hip, left_knee, left_ankle, right_hip, right_knee, right_ankle exactly once"
    ]


def test_merging_names_the_file_a_problem_came_from(tmp_path):
    # [limits] from the user's file, the drives' ratings from the packaged one: a rule across both files.
    path = write(tmp_path, "[limits]\ntorque_nm = 40.0\n")
    with pytest.raises(AppConfigError) as exc:
        load_app_config(path)
    assert exc.value.lines == [
        f"{path}: [limits] torque_nm = 40.0: must be <= 30 N*m, the smallest drive rating ([[drives]] left_hip)"
    ]
    # a table given merges one level deep; an array of tables replaces the packaged one whole
    path = write(
        tmp_path,
        "[limits]\ntorque_nm = 20.0\n[[can.channels]]\nname = 'bus'\ninterface = 'virtual'\n"
        "bitrate = 1000000\nfd = true\ndbitrate = 5000000\n",
    )
    with pytest.raises(AppConfigError) as exc:
        load_app_config(path)
    assert any('channel = "can0": not declared in [[can.channels]]; declared: bus' in line for line in exc.value.lines)
    assert len(exc.value.lines) == 7  # six drives and the IMU, written in the packaged file, on the user's buses
    assert all(
        line.startswith(f"amber3.toml + {path}: [[drives]] #") or line.startswith(f"amber3.toml + {path}: [imu]")
        for line in exc.value.lines
    )


def test_a_missing_or_broken_file_is_one_line(tmp_path):
    with pytest.raises(AppConfigError, match="no such robot file"):
        load_app_config(tmp_path / "nope.toml")
    broken = write(tmp_path, "[limits\n")
    with pytest.raises(AppConfigError, match="not valid TOML"):
        load_app_config(broken)
