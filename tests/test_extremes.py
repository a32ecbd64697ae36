"""Stability-at-the-extremes study, quick mode: every table exists and is finite, failures carry reasons,
and the headline numbers (penalty error window, dilation invertibility limit, volumetric locking) hold."""

import numpy as np
import pandas as pd
import pytest

from studies.output import REPO
from meshfree.solvers import iterative

OUT = REPO / "results" / "_quick" / "extremes"
SWEEPS = ("penalty", "poisson", "cg", "dilation", "min_neighbours", "quadrature", "irregularity", "scale_offset", "snake_tau",
          "kalman")
TEXT = ["method", "backend", "stage", "failure_kind", "reason", "constraint", "basis", "kind", "problem", "solver",
        "sweep", "condition", "knob", "tolerance", "lo_limited_by", "hi_limited_by", "example"]
EXPECTED_FAILURES = {"SingularMomentError", "NumericalError", "divergence", "KalmanError"}


def read(name):
    df = pd.read_csv(OUT / f"{name}.csv", keep_default_na=False)
    for c in set(TEXT) & set(df.columns):
        df[c] = df[c].astype(str)
    return df


@pytest.fixture(scope="module")
def tables():
    from studies import extremes
    assert extremes.main(["--quick"]) == 0
    return {name: read(name) for name in SWEEPS + ("ranges", "failures")}


def test_every_table_exists_and_is_finite(tables):
    for name, df in tables.items():
        assert len(df), name
        num = df.drop(columns=[c for c in TEXT if c in df.columns]).select_dtypes(exclude=[bool])
        assert len(num.columns) and all(np.issubdtype(t, np.number) for t in num.dtypes), (name, num.dtypes)
        assert np.all(np.isfinite(num.to_numpy(dtype=float))), name
    for name in SWEEPS:
        assert (OUT / f"{name}.png").exists() and (OUT / f"{name}.pdf").exists()
    for name in ("README.md", "provenance.json", "timings.json"):
        assert (OUT / name).exists()
    text = (OUT / "README.md").read_text()
    assert "| sweep | method |" in text and "-1 means not applicable" in text


def test_failed_rows_have_reasons_and_sentinel_metrics(tables):
    n_failed = 0
    for name in SWEEPS:
        df = tables[name]
        bad = df[df.failed]
        n_failed += len(bad)
        assert (bad.reason.str.len() > 0).all() and (bad.stage.str.len() > 0).all(), name
        assert set(bad.failure_kind) <= EXPECTED_FAILURES, (name, set(bad.failure_kind))   # no stray bug
        good = df[~df.failed]
        assert (good.reason == "").all() and (good.failure_kind == "").all(), name
        metric = "filtered_error" if name == "kalman" else "mean_dist" if name == "snake_tau" else "energy_error"
        assert (good[metric] >= 0).all(), name
        assert (bad[metric] == -1).all(), name
    assert n_failed > 0
    assert tables["failures"].runs.sum() == n_failed


def test_penalty_has_an_error_window_for_efgm(tables):
    df = tables["penalty"]
    e = df[df.method == "efgm_penalty"].set_index("alpha_factor")
    assert not e.failed.any()
    for metric in ("l2_error", "bc_error"):
        assert e.loc[1e3, metric] < e.loc[1e0, metric]
    assert e.loc[1e3, "l2_error"] < e.loc[1e12, "l2_error"] / 10      # measured 1.2e-4 vs 8.1e-2
    assert e.loc[1e12, "system_cond"] > 1e3 * e.loc[1e3, "system_cond"]
    refs = df[df.alpha_factor == -1].set_index("method")
    assert {"efgm_lagrange", "efgm_nitsche", "fem_p1_dirichlet"} <= set(refs.index)
    assert (refs.l2_error < 1e-3).loc[["efgm_lagrange", "efgm_nitsche"]].all()


def test_dilation_without_adaptivity_fails_below_a_limit(tables):
    df = tables["dilation"]
    fixed = df[(df.method == "efgm_linear_fixed")].set_index("dilation")
    failed = fixed[fixed.failed]
    assert len(failed) and (failed.failure_kind == "SingularMomentError").all()
    assert (failed.stage == "discretize").all()
    assert failed.index.max() < 2.0
    assert not fixed.loc[2.0, "failed"] and fixed.loc[2.0, "energy_error"] < 0.03      # measured 0.0225
    adaptive = df[(df.method == "efgm_linear_adaptive")].set_index("dilation")
    assert not adaptive.loc[failed.index.min(), "failed"]             # adaptive growth rescues the smallest support


def test_quadrature_sweep_names_under_integration(tables):
    """Quick sweep (cells_x 8, 32; orders 1, 2 on the cantilever's 175 nodes): 8 x 2 cells with 1 or 2 points
    per direction are below K's rank (16 / 64 points x 3 strains < 347 DOFs) and fail (in discretize, stage
    "solve" by the study's convention) with the count check's NumericalError; 32 x 8 solve with a zero-energy
    ratio of ~7e-3 (measured 6.7e-3, 6.8e-3) and an energy error below 0.05."""
    t = tables["quadrature"]
    low, high = t[t.cells_x == 8], t[t.cells_x == 32]
    assert low.failed.all() and (low.stage == "solve").all() and (low.failure_kind == "NumericalError").all()
    assert low.reason.str.contains("strains").all()
    assert (~high.failed).all() and high.zero_energy_ratio.between(3e-3, 2e-2).all(), high.zero_energy_ratio
    assert (high.energy_error < 0.05).all()
    assert np.allclose(t.points_per_node, t.n_quadrature / 175)


def test_cg_sweep_converges_or_falls_back_to_the_direct_solution(tables):
    """Quick sweep (nu = 0.3, 0.499999; plane strain, h = 1, 1274 DOFs): at nu = 0.3 CG + GAMG converges
    in 10-40 iterations (measured 16 EFGM, 21 P1) to the direct solution within 1e-8; at nu = 0.499999
    neither converges: EFGM's CG stalls and stops early (measured after 503 iterations, the stall rule),
    P1's runs to the 2000-iteration limit, and both fall back to MUMPS, whose solution is the direct one."""
    from meshfree import efgm
    t = tables["cg"].set_index(["method", "nu"])
    assert not t.failed.any()
    for m in ("efgm", "fem_p1"):
        easy, hard = t.loc[(m, 0.3)], t.loc[(m, 0.499999)]
        assert easy.solver == "cg_gamg" and easy.fallback in (False, "False") and 10 <= easy.cg_iterations <= 40
        assert easy.cg_difference < 1e-8
        assert hard.solver == "mumps" and hard.fallback in (True, "True") and hard.cg_difference < 1e-12
    stalled = t.loc[("efgm", 0.499999)]
    assert iterative.CG_STALL_WINDOW < stalled.cg_iterations < 2000, stalled.cg_iterations
    assert t.loc[("fem_p1", 0.499999)].cg_iterations <= 2000


def test_volumetric_locking_of_p1(tables):
    df = tables["poisson"]
    p1 = df[df.method == "fem_p1"].set_index("nu")
    assert not p1.failed.any()
    assert p1.loc[0.4999, "energy_error"] > 3 * p1.loc[0.3, "energy_error"]            # measured x4.4
    p2 = df[df.method == "fem_p2"].set_index("nu")
    assert p2.loc[0.4999, "energy_error"] < 0.1 * p1.loc[0.4999, "energy_error"]


def test_ranges_table(tables):
    r = tables["ranges"]
    assert set(r.sweep) == set(SWEEPS)
    ok = r[r.range_lo != -1]
    assert (ok.range_lo <= ok.comfortable).all() and (ok.comfortable <= ok.range_hi).all()
    assert (r.n_within <= r.n_values).all()
    pen = r[(r.sweep == "penalty") & (r.method == "efgm_penalty")].iloc[0]
    assert pen.range_hi < 1e12 and pen.hi_limited_by == "tolerance"
    snake = r[r.sweep == "snake_tau"]
    assert (snake.range_hi < 1000).all()                               # tau = 1000 diverges


def test_penalty_is_judged_by_the_distance_from_the_exact_constraint_solution(tables):
    """Every penalty run carries its distance from the same discretisation's exact-constraint solution (EFGM
    Lagrange, FEM strong Dirichlet, h = 2); those references are at distance 0 from themselves. A weak EFGM
    penalty (alpha_factor 1) lets the clamp move: far from the Lagrange solution (measured L2 0.14)."""
    df = tables["penalty"]
    pen = df[df.constraint == "penalty"]
    assert (pen.deviation >= 0).all() and np.allclose(pen.deviation, np.maximum(pen.deviation_l2, pen.deviation_energy))
    refs = df[df.method.isin(["efgm_lagrange", "fem_p1_dirichlet"])]
    assert (refs.deviation.abs() < 1e-10).all(), refs.deviation
    e = pen[pen.method == "efgm_penalty"].set_index("alpha_factor")
    assert e.loc[1e0, "deviation_l2"] > 0.05 and e.loc[1e3, "deviation"] < 0.01


def test_saddle_point_condition_is_scaled(tables):
    """The Lagrange saddle-point matrix with G scaled by ||K|| / ||G||: no longer the 1e15-1e21 of mixed units
    (measured 1.6e6 on the cantilever at h = 2), of the order of the penalty systems' (1e7 at the default)."""
    lag = tables["penalty"].set_index("method").loc["efgm_lagrange"]
    assert 1e3 < lag.system_cond < 1e9, lag.system_cond
    poisson = tables["poisson"]
    efgm = poisson[poisson.method.str.startswith("efgm")]
    assert (efgm.system_cond < 1e13).all(), efgm.system_cond


def test_range_rules_on_constructed_tables():
    """kind 'absolute' (a distance from the reference solution, the same tolerance for every method) and
    kind 'deviation' (two-sided: an error that drops by more than the tolerance also ends the range)."""
    from studies.extremes import ranges
    base = {"failed": False, "failure_kind": ""}
    df = pd.DataFrame([dict(base, method="a", knob=k, deviation=d) for k, d in
                       ((1, 0.5), (10, 0.009), (100, 0.0), (1000, 0.004), (1e4, 0.02))]
                      + [dict(base, method="b", knob=k, deviation=d) for k, d in
                         ((1, 0.001), (10, 0.0), (100, 0.0), (1000, 0.0), (1e4, -1.0))])
    rows = {r["method"]: r for r in ranges.range_rows(df, "knob", ["deviation"], lambda k: 100, 0.01, "absolute")}
    assert (rows["a"]["range_lo"], rows["a"]["range_hi"]) == (10, 1000)
    assert (rows["b"]["range_lo"], rows["b"]["range_hi"]) == (1, 1000)        # -1 (not measured) is not within
    assert rows["a"]["tolerance"] == "deviation <= 0.01"
    df = pd.DataFrame([dict(base, method="p1", knob=nu, energy_error=e) for nu, e in
                       ((0.3, 0.30), (0.4, 0.351), (0.45, 0.44))]
                      + [dict(base, method="efgm", knob=nu, energy_error=e) for nu, e in
                         ((0.3, 0.025), (0.4, 0.0366), (0.45, 0.054))]
                      + [dict(base, method="down", knob=nu, energy_error=e) for nu, e in
                         ((0.3, 0.10), (0.4, 0.07), (0.45, 0.06))])
    rows = {r["method"]: r for r in ranges.range_rows(df, "knob", ["energy_error"], lambda k: 0.3, 0.0, "deviation",
                                                      absolute=0.02)}
    assert rows["p1"]["range_hi"] == 0.3 and rows["efgm"]["range_hi"] == 0.4        # +0.051 vs +0.0116
    assert rows["down"]["range_hi"] == 0.3 and rows["down"]["hi_limited_by"] == "tolerance"   # -0.03: two-sided
    assert rows["p1"]["tolerance"] == "|energy_error - reference| <= 0.02"


def test_the_study_module_keeps_the_names_other_code_takes_from_it():
    """The study is split by concern into modules; the names other code imports from studies.extremes.study
    (the command, the cantilever scene and the graded nodes of tests/test_efgm_models.py, the range rule) are
    the modules' own objects, re-exported."""
    from studies.extremes import ranges, scenes, study
    assert study.cantilever_scene is scenes.cantilever_scene and study.graded_nodes is scenes.graded_nodes
    assert study.range_rows is ranges.range_rows and callable(study.main)
    assert set(study.__all__) <= set(dir(study))


def test_figure_axes_are_labelled_in_words(tables, tmp_path, monkeypatch):
    """Every axis of every figure has a label, and none is a raw column name of the tables."""
    import matplotlib.pyplot as plt
    from studies.extremes import common, figures
    drawn = []
    monkeypatch.setattr(figures, "_save", lambda fig, out: drawn.append(fig))
    for name in SWEEPS:
        figures.FIGURES[name](tables[name], tmp_path / name)
    assert len(drawn) == len(SWEEPS)
    columns = {c for cols in common.COLUMNS.values() for c in cols} | {"incompressibility", "offset_plot"}
    labels = [label for fig in drawn for ax in fig.axes for label in (ax.get_xlabel(), ax.get_ylabel())]
    for fig in drawn:
        plt.close(fig)
    assert all(labels), labels
    assert not [label for label in labels if label in columns], labels
