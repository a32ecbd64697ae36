"""The trade-off study's rules on constructed numbers: cost interpolation, the refinement and stop rule,
the tie rule on constructed timings, equal-effort comparisons and the graded claims (no solves)."""

import math

import numpy as np
import pandas as pd
import pytest

from studies import config as configuration
from studies.output import REPO
from studies.tradeoff import study

CFG = configuration.load(REPO / "studies" / "tradeoff" / "config.toml", REPO / "studies" / "tradeoff" / "config.toml")


def test_cost_to_error_interpolates_log_log_and_names_the_levels():
    cost, where = study.cost_to_error([1.0, 4.0, 16.0], [0.1, 0.01, 0.001], 0.01)
    assert cost == pytest.approx(4.0) and where == (0, 1)
    cost, where = study.cost_to_error([1.0, 4.0, 16.0], [0.1, 0.01, 0.001], math.sqrt(0.1 * 0.01))
    assert cost == pytest.approx(2.0) and where == (0, 1)              # halfway in log-log
    assert study.cost_to_error([1.0, 4.0], [0.1, 0.02], 0.01) == (math.inf, None)
    cost, where = study.cost_to_error([3.0, 1.0], [0.001, 0.1], 0.5)     # the cheapest run already reaches it
    assert cost == 1.0 and where == (1, 1)


def test_level_spacings_continue_the_listed_ones_by_the_dofs_factor():
    hs = study.level_spacings(CFG, "kirsch", 2, quick=False, continued=True)
    listed = CFG["problems"]["kirsch"]["spacings"]
    assert hs[:len(listed)] == listed and len(hs) == CFG["refinement"]["max_levels"]
    assert hs[len(listed)] == pytest.approx(listed[-1] / math.sqrt(2.0))          # 2x the DOFs in 2D
    assert study.level_spacings(CFG, "sphere", 3, False, True)[6] == pytest.approx(0.25 / 2 ** (1 / 3))
    assert study.level_spacings(CFG, "kirsch", 2, quick=True, continued=False) == CFG["problems"]["kirsch"]["quick_spacings"]
    assert study.level_spacings(CFG, "kirsch", 2, quick=False, continued=False) == listed


def test_stop_rule_is_the_same_for_every_method():
    args = dict(dim=2, finest=1e-3, budget=4e6, stall=0.9)
    assert study.stop_reason([0.01, 0.0009], 500, 0.1, 0.07, **args) == "reached the finest target"
    assert study.stop_reason([0.0100, 0.0095, 0.0091], 500, 0.1, 0.07, **args) == "stalled"     # 0.0091 > 0.9 x 0.01
    assert study.stop_reason([0.0100, 0.0095, 0.0089], 500, 0.1, 0.07, **args) is None
    assert study.stop_reason([0.02, 0.01], 2.1e6, 0.1, 0.1 / math.sqrt(2), **args) == "budget"   # 4.2e6 next
    assert study.stop_reason([0.02, 0.01], 1.9e6, 0.1, 0.1 / math.sqrt(2), **args) is None
    assert study.stop_reason([0.02, 0.01], 1.9e6, 0.1, None, **args) is None
    assert study.stop_reason([0.2, 0.1], 1.9e6, 0.2, 0.2 / 2 ** (1 / 3), **dict(args, dim=3)) is None


def test_timing_spread_leaves_out_the_slowest_of_three_or_more_repeats():
    assert study.timing_spread([1.0, 1.1, 15.0]) == pytest.approx(0.1 / 1.1)        # one repeat slowed by another job
    assert study.timing_spread([1.0, 1.2]) == pytest.approx(0.2 / 1.1)
    assert study.timing_spread([2.0]) == 0.0
    assert study.timing_spread([1.0, 1.0, 1.0, 1.3, 9.0]) == pytest.approx(0.3)


def test_pipeline_overrides():
    fem = study.pipeline_overrides(CFG, "kirsch", "fem_p2", None, gmsh_file=True)
    assert fem == {"degree": 2, "discretization__fem__mesh": "nodes"}          # the scene's mesh, not a second one
    assert study.pipeline_overrides(CFG, "annulus", "fem_p1", None, gmsh_file=False) == {"degree": 1}
    assert study.pipeline_overrides(CFG, "bimaterial", "efgm_interface", 1.0, True)["interface_beta"] == 1.0
    assert study.pipeline_overrides(CFG, "bimaterial", "efgm_interface_beta_100", 1.0, True)["interface_beta"] == 100.0
    assert "interface_beta" not in study.pipeline_overrides(CFG, "bimaterial", "efgm_visibility", 1.0, True)


def test_equal_effort_roles():
    assert study.chain_configs(CFG, "kirsch", False) == ["efgm", "efgm_quadratic", "fem_p1", "fem_p2"]
    assert study.chain_configs(CFG, "bimaterial", False) == ["efgm_visibility", "efgm_interface",
                                                             "efgm_interface_quadratic", "fem_p1", "fem_p2"]
    assert study.sensitivity_configs(CFG, "sphere", False) == []
    sens = study.sensitivity_configs(CFG, "kirsch", False)
    assert "efgm" not in sens and "efgm_interface_beta_1" not in sens and "efgm_dilation_1.5" in sens


def test_calibration_picks_the_smallest_mean_log_error_first_listed_on_a_tie():
    cal = pd.DataFrame({"interface_beta": [1.0, 1.0, 10.0, 10.0, 100.0, 100.0],
                        "energy": [0.02, 0.01, 0.01, 0.01, 0.04, 0.001]})
    assert study.calibrated_beta(cal) == 100.0            # mean log: 0.0141, 0.01, 0.0063 (geometric means)
    cal = pd.DataFrame({"interface_beta": [10.0, 1.0], "energy": [0.01, 0.01]})
    assert study.calibrated_beta(cal) == 10.0


def _tables(seconds, spreads, dofs):
    """det/tim of one problem ('kirsch') at one epsilon for the four configurations; inf = not reached."""
    configs = ["efgm", "efgm_quadratic", "fem_p1", "fem_p2"]
    det = pd.DataFrame({"problem": "kirsch", "epsilon": 0.01, "config": configs,
                        "reached": [np.isfinite(d) for d in dofs], "dofs": [d if np.isfinite(d) else -1.0 for d in dofs],
                        "nnz": [10 * d if np.isfinite(d) else -1.0 for d in dofs]})
    tim = pd.DataFrame({"problem": "kirsch", "epsilon": 0.01, "config": configs, "seconds": seconds,
                        "spread": spreads, "peak_mb": [50.0, 80.0, 40.0, 60.0]})
    return det, tim


def _row(comp, comparison, measure):
    return comp[(comp.comparison == comparison) & (comp.measure == measure)].iloc[0]


def test_tie_rule_on_constructed_timings():
    inf = math.inf
    # EFGM 1.0 s against P1 1.12 s: outside the 10 % floor with small spreads (win), a tie once the two
    # spreads add up to 30 %
    det, tim = _tables([1.0, 2.0, 1.12, 3.0], [0.05, 0.0, 0.02, 0.0], [100.0, 80.0, 400.0, inf])
    comp = study.comparison_table(det, tim, CFG)
    r = _row(comp, "paper_vs_p1", "seconds")
    assert r.outcome == "win" and r.margin == pytest.approx(0.1) and r.ratio == pytest.approx(1 / 1.12)
    det, tim = _tables([1.0, 2.0, 1.12, 3.0], [0.2, 0.0, 0.1, 0.0], [100.0, 80.0, 400.0, inf])
    comp = study.comparison_table(det, tim, CFG)
    r = _row(comp, "paper_vs_p1", "seconds")
    assert r.outcome == "tie" and r.margin == pytest.approx(0.3)
    # P2 did not reach the error: EFGM wins that case whatever the time; DOFs 100 vs 400: win
    assert _row(comp, "paper_vs_p2", "dofs").outcome == "win" and _row(comp, "paper_vs_p2", "dofs").reached == "efgm only"
    assert _row(comp, "paper_vs_p1", "dofs").ratio == pytest.approx(0.25)
    # best of two: EFGM's quadratic has fewer DOFs (80), FEM's best is P1 (400); the time compares EFGM linear
    best = _row(comp, "best_of_two", "dofs")
    assert best.efgm_config == "efgm_quadratic" and best.fem_config == "fem_p1" and best.outcome == "win"
    assert _row(comp, "best_of_two", "seconds").efgm_config == "efgm"
    # peak memory 50 vs 40 MB: 1.25 > 1.1, a loss; below the 10 MB floor both would tie
    assert _row(comp, "paper_vs_p1", "peak_mb").outcome == "loss"


def test_neither_reached_is_not_a_case_and_claims_are_graded():
    inf = math.inf
    det, tim = _tables([inf, inf, inf, inf], [0.0] * 4, [inf, inf, inf, inf])
    comp = study.comparison_table(det, tim, CFG)
    assert set(comp.outcome) == {"neither"} and (comp.ratio == -1).all()
    rows = study.claims(comp)
    assert {c["verdict"] for c in rows} == {"undecided"}
    assert rows[0]["ours"].endswith("1 reached by neither")
    # nine EFGM wins and one loss in DOFs: 'holds'; one win and nine losses: 'does not hold'
    wins = pd.concat([comp.assign(outcome="win", epsilon=k) for k in range(9)] + [comp.assign(outcome="loss", epsilon=9)])
    assert study.tally_of(wins, "paper_vs_p1", "dofs")[0] == "holds"
    losses = wins.assign(outcome=np.where(wins.outcome == "win", "loss", "win"))
    assert study.tally_of(losses, "paper_vs_p1", "dofs")[0] == "does not hold"
