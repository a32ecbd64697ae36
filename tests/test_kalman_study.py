"""The Kalman study's formulations, baselines and verdict rule."""

import os

import numpy as np
import pandas as pd
import pytest

try:
    import fem_reference  # noqa: F401
except ImportError:                                      # pragma: no cover - dolfinx missing
    if os.environ.get("CI") == "true":
        raise
    pytest.skip("dolfinx is not installed (the ground truth is a dolfinx model)", allow_module_level=True)

from studies import config as configuration
from studies.kalman import grid as kg
from studies.kalman import model as km
from studies.kalman import study as ks
from studies.output import REPO

HERE = REPO / "studies" / "kalman"


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    cfg = configuration.load(HERE / "config.toml", HERE / "config.toml",
                             alternatives={"filter.process_noise": ("string", "number")})
    truth, _, _ = km.ground_truth(cfg, tmp_path_factory.mktemp("cache"), np.zeros((1, 2)))
    edge = km.edge_node_index(cfg, km.plate_nodes(cfg))
    sigma2 = kg.noise_variance(truth[:, edge, :], cfg["measurement"]["snr_db"])
    return cfg, truth, edge, sigma2


def test_the_consistent_noise_model_is_the_input_noise_taken_out(setting):
    """Q - S R^-1 S^T is the model's own process noise q Q_1 again, and [[Q, S], [S^T, R]] is a covariance."""
    cfg, truth, edge, sigma2 = setting
    fm = km.FilterModel(cfg, "efgm", True)
    y = kg.measurements(truth, edge, sigma2, 1)
    (_, _, _, Q, R, _, _, _), extra = fm._args(y, cfg, sigma2, 1e-3, "consistent")
    S = extra["S"]
    Q1 = fm.system.Q
    np.testing.assert_allclose(Q - S @ np.linalg.solve(R, S.T), 1e-3 * Q1, rtol=0, atol=1e-9 * np.abs(Q).max())
    J = np.block([[Q, S], [S.T, R]])
    assert np.linalg.eigvalsh(J)[0] > -1e-9 * np.abs(J).max()
    (_, _, _, Qp, _, _, _, _), extra_p = fm._args(y, cfg, sigma2, 1e-3, "paper")
    assert extra_p == {} and np.array_equal(Qp, 1e-3 * Q1)


@pytest.mark.parametrize("method", ["efgm", "fem"])
def test_the_consistent_filter_beats_zero_motion_at_the_paper_snr(setting, method):
    """Measured (3 seeds): consistent filter 0.0077 (EFGM) and 0.0078 (FEM) against 0.0114 for "the plate
    does not move"; the paper's formulation 0.0115 and 0.0104; the model driven by the exact edge values
    0.0023 and 0.0027."""
    cfg, truth, edge, sigma2 = setting
    fm = km.FilterModel(cfg, method, True)
    zero = kg.zero_motion_error(truth)
    z = truth[:, edge, :].reshape(len(truth), -1)
    noise_free = kg.nodal_errors(fm.noise_free(z), truth).mean()
    cal = [kg.measurements(truth, edge, sigma2, cfg["seed"] - 1 - k) for k in range(2)]
    q, _ = fm.calibrate(cal, cfg, sigma2, "consistent")
    errors = [kg.nodal_errors(fm.filter(kg.measurements(truth, edge, sigma2, cfg["seed"] + k), cfg, sigma2, q,
                                        "consistent"), truth).mean() for k in range(3)]
    assert np.mean(errors) < 0.8 * zero, (np.mean(errors), zero)
    assert noise_free < 0.3 * zero and noise_free < np.mean(errors)


def _grid(sides, defensible=True):
    rows = [{"formulation": "consistent", "snr_db": 2.912, "dilation": d, "interface": "none", "position": "column",
             "ratio": {"yes": 0.8, "no": 1.2, "unresolved": 1.0}[s], "ratio_ci95": 0.05, "efgm_better": s,
             "defensible": defensible} for d, s in zip((1.25, 1.5, 2.0), sides)]
    return pd.DataFrame(rows)


@pytest.mark.parametrize("sides,expected,text", [
    (("yes", "yes", "yes"), "holds", "3 of 3 decided cases"),
    (("no", "no", "no"), "does not hold", "0 of 3 decided cases"),
    (("yes", "no", "unresolved"), "mixed", "1 of 2 decided cases (1 tie left out)"),
    (("yes", "yes", "unresolved"), "holds", "2 of 2 decided cases (1 tie left out)"),
    (("yes", "no", "no"), "mostly does not hold", "1 of 3 decided cases"),
    (("unresolved",) * 3, "undecided", "0 of 0 decided cases (3 ties left out)"),
])
def test_the_verdict_rule(sides, expected, text):
    """The graded rule of studies.verdicts over the defensible cells: CI below 1 a win, above 1 a loss,
    containing 1 a tie."""
    verdict, cells, counted = ks.verdict_table2(_grid(sides))
    assert verdict == expected and counted == text and len(cells) == 3


def test_no_defensible_cell_cannot_be_judged():
    verdict, cells, text = ks.verdict_table2(_grid(("yes", "yes", "yes"), defensible=False))
    assert verdict == "undecided" and text.startswith("no defensible cell") and cells.empty


@pytest.mark.parametrize("ratio,half,side", [(0.9, 0.05, "yes"), (1.1, 0.05, "no"), (0.97, 0.05, "unresolved")])
def test_side_of_one(ratio, half, side):
    assert ks._side(ratio, half) == side


def test_noise_draws_are_shared_by_every_snr(setting):
    """Common random numbers: seed k gives the same standard normal draws at every SNR."""
    cfg, truth, edge, _ = setting
    z = truth[:, edge, :].reshape(len(truth), -1)
    a = (kg.measurements(truth, edge, 1e-6, 7) - z) / 1e-3
    b = (kg.measurements(truth, edge, 4e-6, 7) - z) / 2e-3
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    from studies import output
    root = tmp_path_factory.mktemp("repo")
    saved = output.REPO
    output.REPO = root
    try:
        assert ks.main(["--quick"]) == 0
    finally:
        output.REPO = saved
    return root / "results" / "_quick" / "kalman"


def test_the_quick_study_writes_baselines_grid_and_time_series(quick_run):
    base = pd.read_csv(quick_run / "baselines.csv")
    assert {"table", "method", "formulation", "snr_db", "estimate", "mean_error", "ci95"} <= set(base.columns)
    assert set(base.estimate) == {"zero_motion", "measurement", "model_noise_free", "filtered", "smoothed"}
    at = base[(base.table == 2) & (base.estimate == "filtered") & (base.formulation == "consistent")]
    zero = float(base[(base.table == 2) & (base.estimate == "zero_motion")].mean_error.iloc[0])
    assert len(at) == 2 and (at.mean_error < 0.8 * zero).all() and at.beats_zero_motion.all()
    grid = pd.read_csv(quick_run / "grid.csv")
    assert set(grid.formulation) == {"paper", "consistent"} and set(grid.interface) == {"none", "nitsche"}
    assert np.isfinite(grid[["ratio", "ratio_ci95", "efgm_error", "fem_error"]].to_numpy()).all()
    pvd = (quick_run / "fields" / "kalman.pvd").read_text()
    assert pvd.count("<DataSet ") == 16 and (quick_run / "fields" / "frame_16.vtu").is_file()
    readme = (quick_run / "README.md").read_text()
    assert "The verdict rule, fixed before the numbers" in readme and "Table 2 claim" in readme.splitlines()[2]
    claims = __import__("json").loads((quick_run / "claims.json").read_text())
    verdict, _, text = ks.verdict_table2(grid)
    assert claims[0]["verdict"] == verdict and text in claims[0]["ours"]
