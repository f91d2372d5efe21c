"""The campaign's cases: each is the realistic plant with exactly its own change, as a valid plant file."""

from __future__ import annotations

import tomllib

import pytest

from amber_hil.campaign.cases import (
    LEDGE_X_M,
    PUSH_NS,
    CaseError,
    GaitTiming,
    PlantChange,
    apply_changes,
    quick_table,
    table,
)
from amber_hil.campaign.runner import _joint_names, plant_table, timing, walk_start_s
from amber_hil.cli.config import to_toml
from amber_hil.sim_plant.profile import load_plant_file, validate_plant_table

REALISTIC = load_plant_file("realistic").model_dump(exclude_none=True)


def _diff(a, b, path=""):
    """Dotted paths where two plant tables differ (name and description aside)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if path == "" and k in ("name", "description"):
                continue
            out += _diff(a.get(k), b.get(k), f"{path}.{k}" if path else k)
        return out
    return [] if a == b else [path]


def _case(key):
    return next(c for c in table(timing()) if c.key == key)


def test_the_table_has_every_case_of_the_campaign_once():
    keys = [c.key for c in table()]
    assert len(keys) == len(set(keys)) == 28
    for key in (
        "nominal",
        "mass_x0.9",
        "mass_x1.1",
        "inertia_x0.8",
        "inertia_x1.2",
        "torso_com_fwd",
        "torso_com_back",
        "support_start",
        "joint_friction",
        "current_lag",
        "delay_1",
        "sensor_noise",
        "imu_bias",
        "loss_1pct",
        "loss_5pct",
        "rate_500",
        "rate_250",
        "ground_up_1cm",
        "ground_down_2cm",
        "friction_0.5",
    ):
        assert key in keys
    pushes = [c for c in table() if c.group == "push"]
    assert len(pushes) == 8 and sorted(c.push_ns for c in pushes) == [-PUSH_NS] * 4 + [PUSH_NS] * 4
    quick = quick_table()
    assert {c.key for c in quick} < set(keys) and len(quick) == 14


@pytest.mark.parametrize("case", table(), ids=lambda c: c.key)
def test_each_case_is_a_valid_plant_file_that_round_trips_through_toml(case):
    t = plant_table(case, case.rate_hz)
    again = validate_plant_table(tomllib.loads(to_toml(t)), case.key)
    assert again == validate_plant_table(t, case.key)


@pytest.mark.parametrize(
    ("key", "changed"),
    [
        ("nominal", []),
        ("mass_x1.1", ["mass_scale"]),
        ("inertia_x0.8", ["inertia_scale"]),
        ("torso_com_fwd", ["links.torso.com_offset_m"]),
        ("current_lag", ["drives.current_time_constant_s"]),
        ("delay_1", ["drives.feedback_delay_cycles"]),
        ("imu_bias", ["drives.imu_pitch_bias_rad"]),
        ("loss_5pct", ["drives.rx_loss", "drives.tx_loss"]),
        ("sensor_noise", ["drives.encoder_noise_counts", "drives.imu_pitch_noise_rad", "drives.imu_rate_noise_rad_s"]),
        ("ground_down_2cm", ["ground.step"]),
        ("friction_0.5", ["ground.friction"]),
        ("support_start", ["start.mode"]),
        ("rate_250", []),  # the run's rate, not the plant
    ],
)
def test_a_case_changes_the_realistic_plant_only_where_it_says(key, changed):
    assert _diff(REALISTIC, plant_table(_case(key), None)) == changed


def test_the_values_of_the_cases_are_the_campaigns():
    p = lambda key: validate_plant_table(plant_table(_case(key), None), key)  # noqa: E731
    base = load_plant_file("realistic")
    assert p("torso_com_fwd").links["torso"].com_offset_m == pytest.approx(
        (base.links["torso"].com_offset_m[0] + 0.01, base.links["torso"].com_offset_m[1])
    )
    assert p("torso_com_back").links["torso"].com_offset_m[0] == pytest.approx(
        base.links["torso"].com_offset_m[0] - 0.01
    )
    friction = p("joint_friction")
    assert {j: (friction.joints[j].viscous_nms_per_rad, friction.joints[j].coulomb_nm) for j in _joint_names()} == {
        j: (0.5, 1.0) for j in _joint_names()
    }
    assert friction.joints["left_knee"].armature_scale == base.joints["left_knee"].armature_scale  # kept
    assert p("current_lag").drives.current_time_constant_s == 1e-3
    assert p("imu_bias").drives.imu_pitch_bias_rad == 0.01
    assert p("loss_1pct").drives.tx_loss == p("loss_1pct").drives.rx_loss == 0.01
    step = p("ground_up_1cm").ground.step
    assert (step.x_m, step.height_m) == (LEDGE_X_M, 0.01)
    assert _case("rate_500").rate_hz == 500.0 and _case("rate_250").rate_hz == 250.0


def test_pushes_land_at_four_phases_of_the_third_step_on_the_plants_clock():
    g = GaitTiming(t_start_ds=1.0, t_ss=2.0, t_ds=1.0)
    assert g.phases(3) == {"early SS": 7.5, "late SS": 8.5, "DS": 9.5, "after touchdown": 9.05}
    case = _case("push_late_SS_back")
    push = validate_plant_table(plant_table(case, None), case.key).push
    assert len(push) == 1 and push[0].impulse_ns == -PUSH_NS
    assert push[0].time_s == pytest.approx(walk_start_s(None) + timing().phases(3)["late SS"])
    assert walk_start_s(None) == pytest.approx(0.303)  # 3 enabling cycles at 1 kHz + [loop] stand_s 0.3


def test_apply_changes_adds_pairs_sets_every_joint_and_names_a_bad_path():
    t = {"links": {"torso": {"com_offset_m": [0.005, -0.01]}}, "joints": {}}
    out = apply_changes(t, (PlantChange("links.torso.com_offset_m", (0.01, 0.0), add=True),), ("a", "b"))
    assert out["links"]["torso"]["com_offset_m"] == pytest.approx([0.015, -0.01])
    assert t["links"]["torso"]["com_offset_m"] == [0.005, -0.01]  # the input is not changed
    out = apply_changes(t, (PlantChange("joints.*.coulomb_nm", 1.0),), ("a", "b"))
    assert out["joints"] == {"a": {"coulomb_nm": 1.0}, "b": {"coulomb_nm": 1.0}}
    with pytest.raises(CaseError, match="no value to add to"):
        apply_changes(t, (PlantChange("links.thigh.com_offset_m", (0.01, 0.0), add=True),), ())
    with pytest.raises(CaseError, match="is not a table"):
        apply_changes({"mass_scale": 1.0}, (PlantChange("mass_scale.x", 1.0),), ())


def test_a_walk_is_capped_at_one_and_a_half_times_its_length():
    from amber_hil.campaign.runner import walk_cap_s

    # stand, first DS, 10 steps of SS + DS, the final DS's transfer before the walk-out, its hold
    length = walk_start_s(None) + 1.0 + 10 * 3.0 + 1.0 + 0.5
    assert walk_cap_s(10, None) == pytest.approx(1.5 * length, abs=1e-3)
    assert walk_cap_s(10, "support") > walk_cap_s(10, None) > 45.0
