"""The scheduler, the verdict of one walk, the flat table and the generated document (no walks: a fake)."""

from __future__ import annotations

import concurrent.futures as cf
import json
import math

import pytest

from amber_hil.campaign import report
from amber_hil.campaign.campaign import run_campaign
from amber_hil.campaign.cases import table
from amber_hil.campaign.runner import FIELDS, reduce_summary
from amber_hil.campaign.search import searches

CASES = [c for c in table() if c.key in ("nominal", "mass_x1.1", "push_DS_back")]


def _fake(job):
    """A walk that falls at 2 s when the mass is over 1.25 or the push is larger than 5 N*s backward."""
    mass = next((ch.value for ch in job.case.plant if ch.path == "mass_scale"), 1.0)
    if job.case.key == "broken":
        raise RuntimeError("cannot start")
    ok = mass <= 1.25 and job.case.push_ns >= -5.0 and job.controller == "unified"
    return {
        "survived": int(ok),
        "steps": job.steps if ok else 1,
        "fell": int(not ok),
        "faulted": 0,
        "timed_out": 0,
        "loop_ok": int(ok),
        "end_s": 30.0 if ok else 2.0,
        "cop_margin_min_mm": 12.5,
        "zmp_margin_min_mm": 10.0,
        "torque_max_nm": 21.0,
        "qp_failures": 0 if ok else 3,
        "qp_fallbacks": 0,
        "wall_s": 0.0,
        "cpu_s": 20.0,
        "sim_s": 30.0,
        "push_at_walk_s": math.nan if not job.case.push_ns else 9.5,
    }


def _summary(**over):
    s = {
        "ok": True,
        "fell": False,
        "faults": [],
        "steps_completed": 4,
        "fall_time_s": None,
        "sim_time_s": 14.0,
        "wall_time_s": 30.0,
        "zmp_margin_min_m": 0.01,
        "torque_max_nm": 29.5,
        "qp": {"failures": 0, "fallbacks": 0},
        "modes": [{"t": 0.303, "to": "WALKING"}],
        "plant": {"fell": False, "cop_margin_min_m": 0.02, "disturbances": {"pushes_applied": []}},
    }
    s.update(over)
    return s


def test_a_walk_survives_only_with_every_step_done_no_fall_and_no_fault():
    assert reduce_summary(_summary(), 4, None)["survived"] == 1
    r = reduce_summary(_summary(steps_completed=0), 4, None)  # the "OK with 0 of 4 steps" run
    assert r["survived"] == 0 and r["steps"] == 0 and r["loop_ok"] == 1
    assert report._outcome(r, 4) == "loop said OK"
    timed_out = reduce_summary(_summary(ok=False, steps_completed=0, sim_time_s=40.0), 4, None)
    assert report._outcome(timed_out, 4) == "ended 40.0 s"
    fell = reduce_summary(_summary(plant={"fell": True, "cop_margin_min_m": 0.0}, fall_time_s=None), 4, None)
    assert fell["survived"] == 0 and fell["fell"] == 1  # the plant's fall counts though the estimate missed it
    fault = reduce_summary(_summary(ok=False, faults=[{"time": 4.17, "source": "limits", "reason": "x"}]), 4, None)
    assert fault["faulted"] == 1 and fault["end_s"] == 4.17
    assert set(r) == set(FIELDS)


def test_the_push_time_is_measured_from_the_runs_own_walk_start_and_only_if_the_push_came():
    pushed = _summary(plant={"fell": False, "disturbances": {"pushes_applied": [{"t": 9.803, "impulse_ns": -4}]}})
    assert reduce_summary(pushed, 4, 9.803)["push_at_walk_s"] == pytest.approx(9.5)
    assert math.isnan(reduce_summary(_summary(), 4, 9.803)["push_at_walk_s"])  # ended before the push
    r = reduce_summary(_summary(), 4, None)
    assert r["cop_margin_min_mm"] == pytest.approx(20.0) and r["zmp_margin_min_mm"] == pytest.approx(10.0)


def test_the_campaign_walks_every_row_and_each_search_one_walk_after_another():
    found = searches(("unified",), 3)
    mass_up = next(s for s in found if s.key == "mass_up")
    broken = CASES[0].__class__("broken", "broken case", "nominal")
    lines = []
    with cf.ThreadPoolExecutor(4) as ex:
        result = run_campaign(
            [*CASES, broken],
            ex,
            steps=4,
            controllers=("unified", "sequential"),
            searches=found,
            walk_fn=_fake,
            say=lines.append,
        )
    assert set(result.rows) == {(c.key, k) for c in CASES for k in ("unified", "sequential")}
    assert result.errors == {
        ("broken", "unified"): "RuntimeError: cannot start",
        ("broken", "sequential"): "RuntimeError: cannot start",
    }
    assert [v for v, _ in mass_up.probes] == [1.3, 1.15, 1.225]
    assert mass_up.extreme_survived == 1.225 and mass_up.mildest_fell == 1.3
    assert len(lines) == 8 + 10 * 3 and any("ERROR" in line for line in lines)


def test_flat_results_render_as_text_and_as_the_documents_block(tmp_path):
    found = searches(("unified",), 2)
    with cf.ThreadPoolExecutor(2) as ex:
        result = run_campaign(
            CASES, ex, steps=4, controllers=("unified", "sequential"), searches=found, walk_fn=_fake, say=lambda _: None
        )
    flat = report.flatten(result, **{"campaign/quick": 1})
    assert all(isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)) for v in flat.values())
    assert flat["mass_x1.1/unified/survived"] == 1 and flat["mass_x1.1/sequential/survived"] == 0
    assert "nominal/unified/push_at_walk_s" not in flat  # NaN fields are left out
    assert flat["search/mass_up/unified/probes"] == 2 and flat["campaign/walks"] == 6 + 20
    assert flat["campaign/cpu_s"] == 6 * 20.0

    text = report.text_table(flat)
    assert "4-step lockstep walks" in text and "(--quick subset)" in text
    assert "mass ×1.1" in text and "walked" in text and "fell 2.0 s" in text
    md = report.markdown(flat, {"cpu_count": 2, "platform": "Linux"}, "2026-12-24")
    assert "| mass ×1.1 | walked | 4/4 | 12.5 | 10.0 | 21.0 | 0 | fell 2.0 s | 1/4 | 12.5 | 10.0 | 21.0 | 3 |" in md
    assert "| mass, heavier | ×1.15 | ×1.3 | 2 |" in md

    doc = tmp_path / "robustness.md"
    doc.write_text(f"# Robustness\n\nprose\n\n{report.BEGIN}\nold table\n{report.END}\n\nmore prose\n")
    report.update_doc(doc, md)
    text = doc.read_text()
    assert "old table" not in text and md in text and text.startswith("# Robustness") and "more prose" in text
    saved = tmp_path / "r.json"
    saved.write_text(json.dumps({"machine": {"cpu_count": 2, "platform": "Linux"}, "results": {"robustness": flat}}))
    assert report.main([str(saved), str(doc)]) == 0 and md.split("\n", 1)[1] in doc.read_text()
    plain = tmp_path / "plain.md"
    plain.write_text("no markers\n")
    with pytest.raises(report.DocError, match="no generated block"):
        report.update_doc(plain, md)


def test_a_push_row_whose_walk_ended_before_the_push_says_so():
    r = {"survived": 0, "fell": 1, "end_s": 4.2, "steps": 1}
    assert report._outcome(r, 4, push=True) == "fell 4.2 s (before the push)"
    assert report._outcome({**r, "push_at_walk_s": 9.5}, 4, push=True) == "fell 4.2 s"
