"""`amber-hil bench endurance`: a short real walk reports its numbers; the memory fit is a slope."""

from __future__ import annotations

import argparse

import pytest

from amber_hil.bench import add_common_arguments, check_result, endurance


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    endurance.add_arguments(parser.add_argument_group("endurance"))
    return parser.parse_args(list(argv))


def test_the_growth_is_the_slope_of_rss_over_steps_from_the_first_step():
    w = endurance.MemoryWatch()
    # start-up (step 0) allocations are not growth; then 3 kB per step
    w.samples = [(0, 1000.0), (0, 50_000.0), (1, 60_000.0), (2, 60_003.0), (3, 60_006.0), (3, 60_006.0)]
    assert w.growth_kb_per_step() == pytest.approx(3.0)
    assert w.at_first_step_kb() == 60_000.0
    w.samples = [(0, 1.0), (1, 2.0)]
    assert w.growth_kb_per_step() != w.growth_kb_per_step()  # NaN: one step is no slope


def test_bad_steps_are_refused():
    with pytest.raises(endurance.EnduranceArgumentError, match="--steps must be 1..10000"):
        endurance.run(_args("--steps", "0"))


@pytest.mark.slow
def test_a_short_endurance_walk_reports_its_numbers():
    out = check_result("endurance", endurance.run(_args("--steps", "2")))
    assert out["steps_requested"] == 2 and out["survived"] == 1 and out["steps_seen"] == 2
    assert out["fell"] == 0 and out["qp_failures"] == 0 and out["qp_solves"] > 5000
    assert 0 < out["qp_solve_us_p50"] <= out["qp_solve_us_p99"]
    assert 0 < out["zmp_margin_min_mm"] and 0 < out["cop_margin_min_mm"]
    assert 0 < out["torque_max_nm"] <= out["torque_limit_nm"] + 1.0
    assert 0 < out["rss_start_kb"] <= out["rss_first_step_kb"] and out["rss_end_kb"] > 0
    assert out["rss_samples"] >= 2
    text = endurance.format_result(out)
    assert text.startswith("walked: 2/2 steps seen") and "kB/step" in text
