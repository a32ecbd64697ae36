"""``make reproduce QUICK=1`` runs in the test suite: every study at small sizes, then the report.

Each study's tables are checked for their shape, for finite values and against ceilings.
"""

import numpy as np
import pandas as pd
import pytest

from studies.output import REPO

QUICK = REPO / "results" / "_quick"


@pytest.fixture(scope="module")
def reproduced():
    from studies import reproduce
    assert reproduce.main(["--quick"]) == 0
    return QUICK


def finite(df, cols):
    return np.all(np.isfinite(df[cols].to_numpy(dtype=float)))


def test_report_is_complete(reproduced):
    text = (reproduced / "REPORT.md").read_text()
    for title in ("Where the paper's claims hold", "Modelling choices", "Provenance", "Kalman", "Fibre", "snake",
                  "trade-off", "extremes"):
        assert title in text, title
    assert "| kalman |" in text and "| fiber_fitting |" in text and "| snake |" in text and "| tradeoff |" in text
    html = (reproduced / "REPORT.html").read_text()
    assert "<table>" in html and "<img" in html
    for csv in reproduced.glob("*/*.csv"):
        df = pd.read_csv(csv)
        # not-applicable metrics are empty: Dice of a self-intersecting contour, Jacobians of the image baseline
        num = df.select_dtypes("number").drop(columns=["dice", "min_jacobian", "inverted_fraction", "worst_element_quality", "inverted_elements"],
                                                errors="ignore")
        num = num.dropna(axis=1, how="all")      # text columns that are empty in every row (no failure reasons)
        if csv.name in ("table1.csv", "table2.csv", "time_to_accuracy.csv"):
            continue             # published values are missing where the paper has none; inf = not reached
        assert np.all(np.isfinite(num.to_numpy(dtype=float))), csv


def test_fiber_fitting_quick(reproduced):
    fiber = pd.read_csv(reproduced / "fiber_fitting" / "errors.csv")
    assert set(fiber.method) == {"efgm", "efgm_no_visibility", "fem_p1", "fem_p1_per_material"}
    assert set(fiber.interface) == {"straight", "curved"}
    assert finite(fiber, ["mean_deg", "sd_deg", "max_deg"]) and fiber.max_deg.max() <= 90.0
    d = fiber[(fiber.zone == "all") & (fiber.representation == "doubled")]
    efgm = d[d.method == "efgm"].set_index(["interface", "field", "n_nodes"]).sort_index().mean_deg
    fem = d[d.method == "fem_p1"].set_index(["interface", "field", "n_nodes"]).sort_index().mean_deg
    # with visibility, EFGM reproduces the piecewise-constant field exactly and is within 1 deg otherwise
    assert efgm.loc[("straight", "constant")].max() < 1e-6
    assert efgm.max() < 1.0
    assert (efgm.loc["curved"] < fem.loc["curved"]).all()
    # P1 given the same material information is exact on the piecewise-constant field too
    same_info = d[d.method == "fem_p1_per_material"].set_index(["interface", "field", "n_nodes"]).sort_index().mean_deg
    assert same_info.xs("constant", level="field").max() < 1e-6
    import json
    from studies.verdicts import GRADES
    claims = json.loads((reproduced / "fiber_fitting" / "claims.json").read_text())
    assert len(claims) == 2 and {c["verdict"] for c in claims} <= set(GRADES)
    cases = pd.read_csv(reproduced / "fiber_fitting" / "claim_cases.csv")
    assert set(cases.field) == {"smooth"} and set(cases.baseline) == {"fem_p1", "fem_p1_per_material"}
    for name in ("README.md", "fig2.png", "fig2.pdf", "fig2_curved.png", "error_vs_nodes.png", "provenance.json",
                 "claim_cases.csv"):
        assert (reproduced / "fiber_fitting" / name).exists()


def test_fiber_fitting_tables_are_reproducible(reproduced):
    from studies import fiber_fitting
    first = (reproduced / "fiber_fitting" / "errors.csv").read_bytes()
    assert fiber_fitting.main(["--quick"]) == 0
    assert (reproduced / "fiber_fitting" / "errors.csv").read_bytes() == first


def test_snake_quick(reproduced):
    df = pd.read_csv(reproduced / "snake" / "results.csv")
    assert set(df.method) == {"efgm", "fem_p1", "skimage_outer"}
    body = df[df.method != "skimage_outer"]
    assert finite(body, ["mean_dist", "hausdorff", "dice"])
    # no collapsed contour counts as a success: every run that passes the checks reached the ring
    ok = body[~body.failed]
    assert len(ok) and ok.mean_dist.max() < 1.5 and (ok.dice > 0.9).all() and ok.hole_enclosed.astype(bool).all()
    fem = df[df.method == "fem_p1"]
    assert np.all(np.isfinite(fem.worst_element_quality)) and (fem.inverted_elements >= 0).all()
    for name in ("README.md", "fig3.png", "error_vs_deformation.png", "collapse.png", "timings.csv", "provenance.json"):
        assert (reproduced / "snake" / name).exists()


def test_lv_tracking_quick(reproduced):
    """Both bodies start on the wall and stay well inside the field of view; the frame-1 shape held still is off
    by more than a millimetre at the peak of the contraction, and both bodies follow part of it."""
    import json
    from studies.verdicts import GRADES
    out = reproduced / "lv_tracking"
    frames = pd.read_csv(out / "frames.csv")
    assert set(frames.method) == {"efgm", "fem_p1", "static", "threshold"}
    assert finite(frames, ["node_error_mean", "msd", "hausdorff"])
    first = frames[frames.frame == 1].set_index("method")
    assert first.loc["efgm", "node_error_mean"] < 0.6 and first.loc["fem_p1", "node_error_mean"] < 0.6
    mean = frames.groupby("method").node_error_mean.mean()
    assert frames[frames.method == "static"].node_error_mean.max() > 1.0
    assert mean["efgm"] < mean["static"] and mean["fem_p1"] < mean["static"] and mean["threshold"] < 1.0
    assert (frames.hausdorff < 20).all()                      # mm: no surface far off
    failures = pd.read_csv(out / "failures.csv")
    assert (failures.frame == 0).all()                      # no body failed in the quick run
    summary = pd.read_csv(out / "summary.csv").set_index("method")
    assert summary.loc["efgm", "frames_scored"] == summary.loc["fem_p1", "frames_scored"] == frames.frame.max()
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) == 1 and claims[0]["verdict"] in GRADES
    assert "3D left-ventricle tracking" in (reproduced / "REPORT.md").read_text()
    for name in ("README.md", "fig4.png", "error_per_frame.png", "quadrature.csv", "paraview/truth.pvd",
                 "paraview/efgm.pvd", "paraview/image_001.vti", "provenance.json"):
        assert (out / name).exists(), name


def test_lv_motion_quick(reproduced):
    """Protocol (a): both filters remove most of the zero-motion error and beat the model-free baseline; the
    noise-free fits are far below the filters; strains beat the zero-strain estimate; the tables are complete."""
    import json
    import re
    from studies.verdicts import GRADES
    out = reproduced / "lv_motion"
    frames = pd.read_csv(out / "frames.csv")
    assert finite(frames, ["error_mean", "error_sd"])
    a = frames[frames.protocol == "a"].groupby("method").error_mean.mean()
    for m in ("efgm", "fem_p1"):
        assert a[m] < 0.4 * a["zero_motion"] and a[m] < 1.05 * a["nearest"]
        assert a[f"{m}_noise_free"] < 0.5 * a[m]
    rmse = pd.read_csv(out / "strain_rmse.csv")
    r = rmse[rmse.protocol == "a"].groupby(["method", "component"]).rmse_segments.mean()
    for comp in ("circumferential", "radial"):
        assert r[("efgm", comp)] < 0.3 * r[("zero_strain", comp)] and r[("fem_p1", comp)] < 0.3 * r[("zero_strain", comp)]
    cells = pd.read_csv(out / "cells.csv", keep_default_na=False)
    assert set(cells.metric) == {"position", "strain"} and set(cells.basis) == {"modes + load corrections", "modes only"}
    assert set(cells.outcome) <= {"win", "loss", "tie"}
    assert set(cells[cells.protocol == "b"].tracker) == {"efgm", "fem_p1"}     # each tracker feeds both filters
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) == 1 and claims[0]["verdict"] in GRADES and claims[0]["verdict_modes_only"] in GRADES
    check = pd.read_csv(out / "check.csv")
    assert set(check.method) == {"efgm", "fem_p1"}
    assert set(check.corrections) == {True, False}
    for _, g in check.groupby(["method", "corrections"]):
        g = g.sort_values("modes")
        # nearly every mode: the reduced filter is the full one, in its estimates and its error; two modes: far
        assert g.near_complete.iloc[-1] and g.max_relative_difference.iloc[-1] < 0.01
        assert abs(g.error_excess.iloc[-1]) < 0.01 and g.max_relative_difference.iloc[0] > 0.1
    per_frame = pd.read_csv(out / "check_frames.csv")
    for (m, basis_name, k), g in per_frame[per_frame.basis != "full"].groupby(["method", "basis", "modes"]):
        row = check[(check.method == m) & (check.corrections == (basis_name == "corrections")) & (check.modes == k)]
        full = per_frame[(per_frame.method == m) & (per_frame.basis == "full")]
        assert len(g) == len(full) and np.isclose(g.difference_mm.max(), row.max_difference_mm.iloc[0], rtol=1e-5)
        assert np.isclose(g.error_mm.iloc[1:].mean() / full.error_mm.iloc[1:].mean() - 1,
                          row.error_excess.iloc[0], rtol=1e-4, atol=1e-4)
    # one count per basis for both models, the one the check's rule gives
    import tomllib
    from studies.lv_motion import check as check_module
    agreement = tomllib.loads((REPO / "studies" / "lv_motion" / "config.toml").read_text())["basis"]["agreement"]
    counts, _ = check_module.choose(check, agreement)
    basis = pd.read_csv(out / "basis.csv")
    for corr, g in basis.groupby("corrections"):
        assert set(g[g.chosen].modes) == {counts["" if corr else "_modes_only"]} and g.chosen.sum() == 2
    # the ParaView series: every other frame, end-systole and the last
    vtus = sorted(int(p.stem.split("_")[-1]) for p in (out / "paraview").glob("lv_motion_*.vtu"))
    assert vtus[:3] == [1, 3, 5] and 2 not in vtus and vtus[-1] == int(frames.frame.max())
    listed = re.findall(r'file="(lv_motion_\d+\.vtu)"', (out / "paraview" / "lv_motion.pvd").read_text())
    assert sorted(listed) == sorted(p.name for p in (out / "paraview").glob("lv_motion_*.vtu"))   # no stale frames
    assert "3D left-ventricle motion" in (reproduced / "REPORT.md").read_text()
    for name in ("README.md", "bullseye.png", "trajectories.png", "error_per_frame.png", "check.png",
                 "paraview/lv_motion.pvd", "paraview/lv_motion_001.vtu", "provenance.json", "closure.csv"):
        assert (out / name).exists(), name


def test_kalman_quick(reproduced):
    for t in (1, 2):
        df = pd.read_csv(reproduced / "kalman" / f"table{t}.csv", dtype={"frame": str})
        assert list(df.frame) == [str(k) for k in range(1, 17)] + ["total"]
        cols = ["efgm_mean", "efgm_sd", "fem_mean", "fem_sd", "published_efgm_mean", "ratio_efgm_mean"]
        assert finite(df, cols)
        # errors in plate units stay well below the node spacing h = 1/7 and the peak displacement ~0.04
        assert df.efgm_mean.max() < 0.05 and df.fem_mean.max() < 0.05
    mc = pd.read_csv(reproduced / "kalman" / "montecarlo.csv")
    assert set(mc.method) == {"efgm", "fem", "efgm/fem"} and finite(mc, ["mean"])
    text = (reproduced / "kalman" / "README.md").read_text()
    assert "EFGM/FEM ratio" in text and "Table 2" in text


def test_tradeoff_quick(reproduced):
    import json
    from studies.verdicts import GRADES
    out = reproduced / "tradeoff"
    runs = pd.read_csv(out / "runs.csv")
    assert set(runs.problem) == {"cantilever", "kirsch", "annulus", "sphere"}
    assert not runs.failed.any()
    assert finite(runs, ["l2", "energy", "dofs"])
    # coarse levels, still well inside 100 %: every run is a real solution
    assert runs.energy.max() < 1.0 and runs.l2.max() < 0.5
    comp = pd.read_csv(out / "comparisons.csv")
    assert set(comp.comparison) == {"paper_vs_p1", "paper_vs_p2", "best_of_two"}
    assert set(comp.outcome) <= {"win", "loss", "tie", "neither"} and (comp.margin >= 0.1).all()
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims) == 5 and {c["verdict"] for c in claims} <= set(GRADES)
    text = (out / "README.md").read_text()
    assert text.index("Rules, fixed before the numbers") < text.index("| problem | epsilon |")
    assert "## The paper's EFGM defaults against P2" in text and "What each timing includes" in text
    from studies.tradeoff import study             # the report from the tables is the run's report, byte for byte
    assert study.main(["--quick", "--report"]) == 0
    assert (out / "README.md").read_text() == text and json.loads((out / "claims.json").read_text()) == claims


def test_generated_readmes_have_no_unformatted_fields(reproduced):
    """A placeholder such as {x['key']:.3g} left in a generated README means a string that was not formatted."""
    import re
    readmes = sorted(reproduced.glob("*/README.md")) + [reproduced / "REPORT.md"]
    assert len(readmes) >= 7
    for path in readmes:
        hits = re.findall(r"\{[A-Za-z_][A-Za-z_0-9]*(?:\[[^\]]*\])?(?::[^}]*)?\}", path.read_text())
        assert not hits, f"{path.name}: {hits[:3]}"
