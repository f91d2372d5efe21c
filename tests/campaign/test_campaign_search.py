"""Bisection: the most extreme value walked and survived, the mildest that was not, in a fixed number of walks."""

from __future__ import annotations

import pytest

from amber_hil.campaign.cases import mass_case
from amber_hil.campaign.search import MASS_DOWN_BOUND, PUSH_BOUND_NS, Search, searches


def _drive(search: Search, survives) -> list[float]:
    walked = []
    while (value := search.next_value()) is not None:
        walked.append(value)
        search.record(value, survives(value))
    return walked


def test_bisection_brackets_the_threshold_within_the_bound_over_two_to_the_iterations():
    s = Search("push", "push", "N·s", "unified", mass_case, 0.0, 20.0, 4)
    walked = _drive(s, lambda v: v < 7.3)
    assert walked == [10.0, 5.0, 7.5, 6.25]
    assert s.extreme_survived == 6.25 and s.mildest_fell == 7.5
    assert s.mildest_fell - s.extreme_survived == pytest.approx(20.0 / 2**4)


def test_bisection_towards_a_lower_bound_reports_the_lightest_survived():
    s = Search("mass_down", "mass", "×", "unified", mass_case, 1.0, MASS_DOWN_BOUND, 3)
    walked = _drive(s, lambda v: v > 0.8)
    assert walked == [0.75, 0.875, 0.8125]
    assert s.extreme_survived == 0.8125 and s.mildest_fell == 0.75


def test_a_controller_that_survives_nothing_has_no_survived_value():
    s = Search("push", "push", "N·s", "unified", mass_case, 0.0, -20.0, 3)
    _drive(s, lambda v: False)
    assert s.extreme_survived is None and s.mildest_fell == -2.5


def test_an_error_ends_the_search():
    s = Search("push", "push", "N·s", "unified", mass_case, 0.0, 20.0, 4)
    s.record(10.0, True)
    s.error = "RuntimeError: broken"
    assert s.next_value() is None


def test_the_campaigns_searches_cover_mass_both_ways_and_every_push_per_controller():
    found = searches(("unified", "sequential"), 4)
    assert len(found) == 20
    unified = {s.key: s for s in found if s.controller == "unified"}
    assert unified["mass_up"].bound > 1.2 and unified["mass_down"].bound < 0.8  # past the aims
    assert unified["push_early_SS_back"].bound == -PUSH_BOUND_NS and unified["push_DS_fwd"].bound == PUSH_BOUND_NS
    probe = unified["push_DS_fwd"].make(6.0)
    assert probe.push_ns == 6.0 and probe.push_at_walk_s is not None and probe.key == "push_DS_fwd@6"
    assert probe.name == "push +6 N·s, DS" and unified["push_DS_fwd"].name == "push forward, DS"
    assert unified["mass_up"].make(1.3).plant[0].value == 1.3
    assert searches(("unified",), 0) == []
