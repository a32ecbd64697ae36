"""The benchmark's quick mode runs and its fast paths agree with the per-point baseline.

Speed targets are not asserted here (they belong to `make bench` on a quiet machine); correctness is.
"""

import json
import os

import numpy as np
import pandas as pd

import meshfree
from meshfree.efgm import workers

from studies.output import REPO


def test_benchmark_quick_runs_and_fast_path_matches_loop():
    from studies import performance
    before = (workers._threads, os.environ.get(workers.THREADS_ENV))
    assert performance.main(["--quick"]) == 0
    assert (workers._threads, os.environ.get(workers.THREADS_ENV)) == before      # the one-thread run is undone
    out = REPO / "results" / "_quick" / "performance"
    summary = json.loads((out / "summary.json").read_text())
    for name, s in summary["shape"].items():
        # vectorised shape functions and gradients equal the per-point loop to rounding
        assert s["max_abs_difference_vs_loop"] < 1e-10, name
        assert 15 <= s["mean_neighbours"] <= 70, name
        # the k-d tree bound counts the same neighbours (random points: none exactly at a support's edge)
        assert abs(s["kdtree_mean_neighbours"] - s["mean_neighbours"]) < 1e-12, name
        assert s["loop_over_kdtree_count"] > 0 and s["search_us_per_point"] > 0, name
        # timed also with the library's default threads (when > 1): the same entries to the last bit
        assert s.get("threads", 1) == summary["threads"] or summary["threads"] == 1, name
        if summary["threads"] > 1:
            assert s["threads_bit_identical"] and s["us_per_point_threads"] > 0, name
    for name, a in summary["assembly"].items():            # K assembled in threads too: the same K
        if summary["threads"] > 1:
            assert a["threads"] == summary["threads"] and a["threads_bit_identical"], name
            assert a["ratio_stiffness_with_shape_threads"] > 0, name
    df = pd.read_csv(out / "benchmark.csv")
    assert {"efgm", "fem", "loop"} <= set(df.backend)
    assert (df.seconds_median > 0).all()
    for method in ("efgm", "fem"):
        k = summary["kalman"][method]
        assert k["dofs"] == 132
        # both timed, separately: their order is not asserted (a loaded machine reversed it once)
        assert k["filter_s"] > 0 and k["filter_and_smoother_s"] > 0
    # same-run time to accuracy on another problem (quick: the annulus, two levels per backend):
    # errors fall with refinement, and the ratios (or their bounds) are finite positive numbers
    ann = summary["problems"]["annulus"]
    runs = pd.DataFrame(ann["runs"])
    for backend in ("efgm", "fem"):
        r = runs[runs.backend == backend].sort_values("dofs")
        assert len(r) == 2 and (r.energy.diff().dropna() < 0).all() and (r.l2.diff().dropna() < 0).all()
        # measured at h = 0.28: EFGM 0.039, P1 0.21 (relative energy error)
        assert r.energy.iloc[-1] < {"efgm": 0.05, "fem": 0.25}[backend], backend
    # quick mode's two P1 levels leave its target beyond 10x its finest run: then the ratio is a bound
    ratio, bound = ann["energy_ratio_efgm_over_fem"], ann["energy_ratio_bound"]
    assert (ratio is None) != (bound is None)
    assert 0 < (ratio if ratio is not None else bound[1]) < 1e3
    # cost per DOF in 2D and 3D: every size ran, in its own process, with a first solve and at least one
    # repeated solve, whose phases add up to (at most) the totals
    for key in ("scaling", "scaling_3d"):
        for r in summary[key]:
            assert "error" not in r and r["dofs"] > 0 and r["repeats"] >= 1, (key, r)
            assert 0 < r["reference"]["dofs"] and 0 < r["reference_us_per_dof"] < 1e5, (key, r["reference"])
            assert 0 < r["reference"]["total_after"] < 1e3, (key, r["reference"])
            # the warm-up paid the one-time imports: the first timed solve imports nothing (the 3D warm-up
            # solves on SuperLU, so without the worker's own petsc4py import the first 3D solve paid PETSc's
            # initialisation: 0.46 s against 0.16 s at h = 0.25, 2026-12-22)
            assert r["first_solve_imports"] == [], (key, r["first_solve_imports"])
            for timings in (r["timings"], r["timings_first"]):
                phases = sum(v for k, v in timings.items() if k != "total")
                assert 0 < phases <= timings["total"] * (1 + 1e-9), (key, timings)
        for suffix in ("", "_first"):
            f = summary[f"{key}_flatness{suffix}"]
            assert f["max_over_min"] >= 1.0 and 0 <= f["plus_minus_percent"] < 100
            assert f["normalised_max_over_min"] >= 1.0
    # the machine's memory write rates are measured (finite, positive) and printed in the README
    m = summary["memory_touch"]
    assert 0 < m["fresh_gb_per_s"] < 1e3 and 0 < m["recycled_gb_per_s"] < 1e3
    assert f"{m['fresh_gb_per_s']:.2f} GB/s" in (out / "README.md").read_text()


def test_solver_3d_diagnostic_agrees_with_direct_and_finds_oscillatory_low_modes():
    """The 3D solver diagnostic (studies/performance/solver_3d.py) on a coarse shell: every CG variant
    converges to the direct solution; the field/nodal ratio measures a rigid translation as sqrt(3)
    (MLS reproduces constants), and the lowest modes of the Jacobi-scaled matrix are far from smooth
    (measured 0.54 at h = 0.7, 0.22 at h = 0.3)."""
    from studies.performance import solver_3d
    out = solver_3d.main(["--spacing", "0.7", "--eigen-spacing", "0.7"])
    for label, run in out["cg"].items():
        assert run["reason"] > 0 and run["difference"] < 1e-6, (label, run)
    eig = out["eigen"]
    assert abs(eig["translation_ratio"] - np.sqrt(3)) < 1e-9
    assert eig["median_low_ratio"] < 0.4 * np.sqrt(3), eig


def test_time_to_accuracy_extrapolates_at_most_max_extrapolation_and_bounds_the_ratio_beyond():
    """Errors e = 10 / dofs (rate -1) and times t = dofs / 1e4 over dofs 100, 200, 400: the target 1e-2
    needs 1000 DOFs (2.5x the finest run: extrapolated, 0.1 s); 1e-4 needs 1e5 (250x: no estimate, the
    finest run's 0.04 s bounds it from below); a run that reaches the target is taken as measured."""
    from studies.performance.study import ratio_bound, ratio_text, time_to
    dofs = np.array([100.0, 200.0, 400.0])
    runs = pd.DataFrame({"dofs": dofs, "seconds": dofs / 1e4, "energy": 10 / dofs, "spacing": [1.0, 0.7, 0.5]})
    near = time_to(runs, "energy", 1e-2, max_extrapolation=10)
    assert near["extrapolated"] and abs(near["dofs"] - 1000) < 1e-6 and abs(near["seconds"] - 0.1) < 1e-9
    far = time_to(runs, "energy", 1e-4, max_extrapolation=10)
    assert far["seconds"] is None and abs(far["dofs_estimate"] - 1e5) < 1e-3 and far["at_least_seconds"] == 0.04
    assert abs(time_to(runs, "energy", 1e-4, max_extrapolation=1e3)["seconds"] - 10.0) < 1e-6
    measured = time_to(runs, "energy", 0.05, max_extrapolation=10)
    assert not measured["extrapolated"] and measured["dofs"] == 200 and measured["seconds"] == 0.02
    fem = {"seconds": 0.01, "extrapolated": False}
    assert ratio_bound({"efgm": far, "fem": fem}) == [">", 4.0]
    assert ratio_bound({"efgm": fem, "fem": far}) == ["<", 0.25]
    assert ratio_bound({"efgm": near, "fem": fem}) is None
    pr = {"energy_ratio_efgm_over_fem": None, "energy_ratio_bound": [">", 4.0]}
    assert ratio_text(pr, "energy") == "> 4"


def test_common_accuracy_is_the_finest_both_reach_and_needs_no_extrapolation():
    """EFGM errors 0.2, 0.1, 0.05 at 0.1, 0.2, 0.4 s; FEM errors 0.3, 0.2, 0.15 at 0.1, 0.3, 0.9 s: the finest
    accuracy both reach is FEM's 0.15 (EFGM first reaches it at 0.2 s, FEM at 0.9 s): ratio 0.2/0.9, measured."""
    from studies.performance.study import common_accuracy, common_text
    runs = pd.DataFrame({"backend": ["efgm"] * 3 + ["fem"] * 3, "dofs": [100, 200, 400] * 2,
                         "seconds": [0.1, 0.2, 0.4, 0.1, 0.3, 0.9], "spacing": [1.0, 0.7, 0.5] * 2,
                         "energy": [0.2, 0.1, 0.05, 0.3, 0.2, 0.15]})
    c = common_accuracy(runs, "energy")
    assert c["target"] == 0.15 and c["finest"] == {"efgm": 0.05, "fem": 0.15}
    t = c["time_to_target"]
    assert not t["efgm"]["extrapolated"] and not t["fem"]["extrapolated"]
    assert t["efgm"]["seconds"] == 0.2 and t["fem"]["seconds"] == 0.9     # EFGM's 0.1 at 0.2 s is <= 0.15
    assert abs(c["ratio_efgm_over_fem"] - 0.2 / 0.9) < 1e-12
    assert common_text({"energy_common": c}, "energy") == "0.222 (energy 0.15)"


def test_interleaved_timing_runs_the_callables_round_by_round_and_takes_each_median(monkeypatch):
    from studies.performance import common, study
    now, calls = [0.0], []
    costs = {"a": [100.0, 5.0, 1.0, 3.0], "b": [100.0, 10.0, 30.0, 20.0]}    # warm-up first

    def make(name):
        def f():
            now[0] += costs[name][sum(c == name for c in calls)]
            calls.append(name)
            return name
        return f

    monkeypatch.setattr(common.time, "perf_counter", lambda: now[0])     # the module that times
    assert study.Bench is common.Bench                   # still importable from the driver
    timed = study.Bench(repeats=3, single_above_dofs=10).time_interleaved({"a": make("a"), "b": make("b")})
    assert calls == ["a", "b"] * 4                       # one warm-up round, then 3 timed rounds
    assert timed == {"a": (3.0, 3, "a"), "b": (20.0, 3, "b")}     # medians without the warm-up


def test_loop_text_states_the_3d_budget_from_the_run():
    from studies.performance.study import loop_text
    shape = {"2d_scattered": {"loop_us_per_point": 150.0, "us_per_point": 3.7, "mean_neighbours": 20.0},
             "3d_scattered": {"loop_us_per_point": 194.0, "us_per_point": 14.8, "mean_neighbours": 57.0},
             "3d_grid": {"loop_us_per_point": 180.0, "us_per_point": 11.0, "mean_neighbours": 57.0}}
    text = loop_text({"shape": shape})
    # the slowest loop and the slowest vectorised case of each dimension; 194 / 40 = 4.85 us
    assert "150 us in 2D, 194 us in 3D" in text and "3.70 -> 14.80 us" in text
    assert f"40x in 3D needs {194.0 / 40:.1f} us per point in one thread" in text
    # the pair of per-point targets presumes a loop of 3 * 40 and 15 * 40 us per point
    assert "at least 120 us per point in 2D and 600 us per point in 3D" in text
    assert "600 us per point in 3D; this loop costs 150 and 194 us." in text
    assert loop_text({"shape": {"2d_grid": shape["2d_scattered"]}}) == ""      # one dimension: nothing to say


def test_kdtree_text_states_the_bound_from_the_run():
    """The k-d tree sentence quotes each case's count time and its loop ratio, and says whether the lowest
    ratio is below the target; summaries without the k-d tree timings (older runs) get no sentence."""
    from studies.performance.study import kdtree_text
    shape = {"2d_scattered": {"kdtree_count_us_per_point": 1.74, "loop_over_kdtree_count": 60.3,
                              "search_us_per_point": 1.5},
             "3d_scattered": {"kdtree_count_us_per_point": 6.65, "loop_over_kdtree_count": 35.2,
                              "search_us_per_point": 7.1}}
    text = kdtree_text({"shape": shape})
    assert "3d_scattered 6.65 us (35x the loop; the library's search alone 7.10 us)" in text
    assert "the lowest is 35x, so no implementation" in text
    shape["3d_scattered"]["loop_over_kdtree_count"] = 41.0
    assert "leaves room for 40x" in kdtree_text({"shape": shape})
    assert kdtree_text({"shape": {"2d_grid": {"us_per_point": 2.0}}}) == ""


def test_problems_run_the_efgm_configuration_named_for_them():
    """``[problems] efgm_configs`` picks the trade-off configuration EFGM runs: the bimaterial runs
    efgm_interface (visibility + Nitsche interface), recorded in the summary; its EFGM energy errors at
    the two coarse spacings are the coupled method's (measured 0.0177 and 0.0116 at h = 0.2 and 0.14,
    against 0.178 and 0.149 with shared shape functions), and P1's are unchanged by it."""
    import tomllib
    from studies.performance import study
    pcfg = tomllib.loads((REPO / "studies" / "performance" / "config.toml").read_text())["problems"]
    assert pcfg["efgm_configs"]["bimaterial"] == "efgm_interface"
    pcfg = dict(pcfg, quick_names=["bimaterial"], repeats=1)
    out = study.bench_problems(pcfg, study.Bench(repeats=1, single_above_dofs=0), quick=True)["bimaterial"]
    assert out["efgm_config"] == "efgm_interface"
    runs = pd.DataFrame(out["runs"]).sort_values(["backend", "spacing"], ascending=[True, False])
    efgm = runs[runs.backend == "efgm"].energy.to_numpy()
    fem = runs[runs.backend == "fem"].energy.to_numpy()
    assert np.allclose(efgm, [0.0177, 0.0116], rtol=0.02)
    assert np.all(efgm < 0.5 * fem)                        # P1: 0.041 and ~0.03 on the same meshes


def test_problem_spacings_add_the_bench_extra_spacings():
    """The bench runs each problem at the trade-off spacings plus its own finer ones (P1 also the trade-off
    p1_extra_spacings); --quick keeps the two coarsest trade-off spacings for both backends."""
    from studies.performance.study import problem_spacings
    p = {"spacings": [0.4, 0.2, 0.1], "p1_extra_spacings": [0.05]}
    pcfg = {"efgm_extra_spacings": {"annulus": [0.07]}, "p1_extra_spacings": {"annulus": [0.01]}}
    assert problem_spacings(pcfg, p, "annulus", False) == ([0.4, 0.2, 0.1, 0.07], [0.4, 0.2, 0.1, 0.05, 0.01])
    assert problem_spacings(pcfg, p, "kirsch", False) == ([0.4, 0.2, 0.1], [0.4, 0.2, 0.1, 0.05])
    assert problem_spacings({}, p, "annulus", True) == ([0.4, 0.2], [0.4, 0.2])


def test_extra_annulus_spacing_reaches_both_targets_by_measurement():
    """The finest EFGM spacing the bench adds for the annulus reaches both time-to-accuracy targets, so its
    times to them are measured, not extrapolated (2026-12-22: energy 4.37e-3, L2 4.08e-5 at h = 0.05,
    7916 DOFs; the trade-off's finest, 0.1, stops at 1.19e-2 / 2.06e-4)."""
    import tomllib
    from studies.performance.study import error_norms
    from studies.tradeoff import problems as tp
    from studies.tradeoff.study import overrides_of
    cfg = tomllib.loads((REPO / "studies" / "performance" / "config.toml").read_text())["problems"]
    tcfg = tomllib.loads((REPO / "studies" / "tradeoff" / "config.toml").read_text())
    h = min(cfg["efgm_extra_spacings"]["annulus"])
    prob = tp.build("annulus", tcfg, REPO / "results" / "_cache" / "tradeoff")
    scene = prob.scene(h).with_overrides(**overrides_of(tcfg, "annulus", "efgm"))
    e = error_norms(meshfree.solve(scene), prob.u, prob.strain, prob.c, *prob.quadrature(scene))
    assert e["energy"] < 0.9 * cfg["energy_target"] and e["l2"] < 0.5 * cfg["l2_target"]
    assert np.isclose(e["energy"], 4.37e-3, rtol=0.02) and np.isclose(e["l2"], 4.08e-5, rtol=0.02)
