"""`amber-hil bench bridge`: options, the table from its numbers, and one real variant walked."""

from __future__ import annotations

import argparse
import json

import pytest

from amber_hil.analysis.bridge import Variant, parse_variants
from amber_hil.bench import add_common_arguments, bridge


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    bridge.add_arguments(parser.add_argument_group("bridge"))
    return parser.parse_args(list(argv))


def test_variants_parse_with_an_optional_weight_and_bad_ones_are_named():
    assert parse_variants("1, 100:1e4") == [Variant(1.0), Variant(100.0, 1e4)]
    assert Variant(100.0, 10.0).key == "lead100ms_w10" and Variant(2.0).key == "lead2ms"
    for text, message in (("x", "'x': LEAD_MS"), ("0", "in \\(0, 1000\\] ms"), ("", "no bridge variant")):
        with pytest.raises(ValueError, match=message):
            parse_variants(text)


def test_a_variant_is_a_robot_file_change_of_a_campaign_case():
    from amber_hil.campaign.runner import robot_table

    case = Variant(20.0, 10.0).case()
    assert robot_table(case) == {"mpc": {"bridge_lead": 0.02}, "controller": {"mpc_weight": 10.0}}
    # a lead beyond the MPC's sample is refused by the schema, before any walk
    with pytest.raises(Exception, match="bridge_lead"):
        robot_table(Variant(200.0).case())


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--bridge-variants", "1,abc"], "--bridge-variants: bridge variant 'abc'"),
        (["--bridge-steps", "0"], "--bridge-steps must be 1..100"),
        (["--bridge-coupling-steps", "0"], "--bridge-coupling-steps must be 1..100"),
        (["--bridge-cases", "nominal,bogus"], "--bridge-cases: no case bogus"),
        (["--bridge-doc", "no/such.md"], "--bridge-doc no/such.md: no such file"),
    ],
)
def test_bad_options_are_refused_before_any_walk(argv, message):
    with pytest.raises(bridge.BridgeArgumentError, match=message.replace(".", r"\.")):
        bridge.run(_args(*argv))


FLAT = {
    "bridge/steps": 10,
    "bridge/coupling_steps": 4,
    "lead1ms/lead_ms": 1.0,
    "lead1ms/mpc_weight": 1.0,
    "lead1ms/coupling_first_median_mm": 0.5,
    "lead1ms/coupling_first_p95_mm": 1.0,
    "lead1ms/coupling_plan_max_mm": 3.4,
    "lead1ms/inproc_steps": 4,
    "lead1ms/inproc_fell": 0,
    "lead1ms/inproc_end_s": 14.0,
    "lead1ms/inproc_qp_failures": 0,
    "lead1ms/nominal/survived": 1,
    "lead1ms/nominal/steps": 10,
    "lead1ms/nominal/qp_failures": 0,
    "lead1ms/nominal/cop_margin_min_mm": 50.0,
    "lead1ms/nominal/torque_max_nm": 28.0,
    "lead100ms/lead_ms": 100.0,
    "lead100ms/mpc_weight": 1.0,
    "lead100ms/inproc_steps": 1,
    "lead100ms/inproc_fell": 1,
    "lead100ms/inproc_end_s": 2.83,
    "lead100ms/nominal/survived": 0,
    "lead100ms/nominal/steps": 0,
    "lead100ms/nominal/end_s": 2.9,
    "lead100ms/nominal/qp_failures": 78,
}


def test_the_table_has_a_row_per_variant_and_the_walks_of_each_case(tmp_path):
    text = bridge.markdown(FLAT)
    lines = text.splitlines()
    assert lines[0].startswith("| τ (ms) | mpc_weight |") and "lockstep nominal" in lines[0]
    assert len(lines) == 4  # header, rule, two variants
    assert "| 1 | 1 | 0.50 / 1.00 | 3.4 | walked 4/4 | 0 | walked 10/10 | 0 | 50.0 | 28.0 |" == lines[2]
    assert "| fell at 2.83 s |" in lines[3] and "failed at 2.90 s, 0/10 | 78" in lines[3]
    doc = tmp_path / "paper.md"
    doc.write_text(f"before\n{bridge.BEGIN}\nold\n{bridge.END}\nafter\n")
    saved = tmp_path / "b.json"
    saved.write_text(json.dumps({"results": {"bridge": FLAT}}))
    assert bridge.run(_args("--bridge-from", str(saved), "--bridge-doc", str(doc))) == FLAT
    assert doc.read_text() == f"before\n{bridge.BEGIN}\n{text}{bridge.END}\nafter\n"
    (tmp_path / "plain.md").write_text("no block")
    with pytest.raises(bridge.DocError, match="no generated block"):
        bridge.update_doc(tmp_path / "plain.md", text)


@pytest.mark.slow
def test_one_variant_walks_and_measures_its_coupling():
    out = bridge.run(_args("--bridge-variants", "1", "--bridge-steps", "1"))
    assert out["bridge/steps"] == 1 and out["bridge/coupling_steps"] == 1
    # one control period: the plan is nearly the MPC's alone, but not exactly (the bridge acts)
    assert out["lead1ms/coupling_ticks"] > 3000 and out["lead1ms/standalone_failures"] == 0
    assert 0.0 < out["lead1ms/coupling_first_median_mm"] < 5.0
    assert out["lead1ms/coupling_first_median_mm"] <= out["lead1ms/coupling_first_p95_mm"]
    assert out["lead1ms/inproc_fell"] == 0 and out["lead1ms/inproc_qp_failures"] == 0
    assert out["lead1ms/nominal/survived"] == 1 and out["lead1ms/nominal/steps"] == 1
    assert "walked 1/1" in bridge.format_result(out)
