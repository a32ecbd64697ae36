"""Quick modes of the studies run in the test suite; their tables are checked for shape and ceilings."""

import numpy as np
import pandas as pd
import pytest

from studies.output import REPO

QUICK = REPO / "results" / "_quick"


@pytest.fixture(scope="module")
def fiber():
    from studies import fiber_fitting
    assert fiber_fitting.main(["--quick"]) == 0
    return pd.read_csv(QUICK / "fiber_fitting" / "errors.csv")


def test_fiber_fitting_quick(fiber):
    assert set(fiber.method) == {"efgm", "efgm_no_visibility", "fem_p1"}
    assert set(fiber.interface) == {"straight", "curved"}
    assert np.all(np.isfinite(fiber[["mean_deg", "sd_deg", "max_deg"]].to_numpy()))
    assert fiber.max_deg.max() <= 90.0
    d = fiber[(fiber.zone == "all") & (fiber.representation == "doubled")]
    efgm = d[d.method == "efgm"].set_index(["interface", "field", "n_nodes"]).mean_deg
    fem = d[d.method == "fem_p1"].set_index(["interface", "field", "n_nodes"]).mean_deg
    # with visibility, EFGM reproduces the piecewise-constant field exactly and is within 1 deg otherwise
    assert efgm.loc[("straight", "constant")].max() < 1e-6
    assert efgm.max() < 1.0
    assert (efgm.loc["curved"] < fem.loc["curved"]).all()
    for name in ("README.md", "fig2.png", "fig2.pdf", "fig2_curved.png", "error_vs_nodes.png", "provenance.json"):
        assert (QUICK / "fiber_fitting" / name).exists()


def test_fiber_fitting_tables_are_reproducible(fiber):
    from studies import fiber_fitting
    first = (QUICK / "fiber_fitting" / "errors.csv").read_bytes()
    assert fiber_fitting.main(["--quick"]) == 0
    assert (QUICK / "fiber_fitting" / "errors.csv").read_bytes() == first


def test_snake_quick():
    from studies import snake
    assert snake.main(["--quick"]) == 0
    df = pd.read_csv(QUICK / "snake" / "results.csv")
    assert set(df.method) == {"efgm", "fem_p1", "skimage_outer"}
    body = df[df.method != "skimage_outer"]
    assert np.all(np.isfinite(body[["mean_dist", "sd_dist", "max_dist"]].to_numpy()))
    # both elastic snakes reach the ring: mean distance below 1.5 px in every quick case
    assert body.mean_dist.max() < 1.5
    assert (body.dice.dropna() > 0.9).all()
    for name in ("README.md", "fig3.png", "error_vs_deformation.png", "timings.csv", "provenance.json"):
        assert (QUICK / "snake" / name).exists()


def test_kalman_quick():
    from studies import kalman
    assert kalman.main(["--quick"]) == 0
    for t in (1, 2):
        df = pd.read_csv(QUICK / "kalman" / f"table{t}.csv", dtype={"frame": str})
        assert list(df.frame) == [str(k) for k in range(1, 17)] + ["total"]
        cols = ["efgm_mean", "efgm_sd", "fem_mean", "fem_sd", "published_efgm_mean", "ratio_efgm_mean"]
        assert np.all(np.isfinite(df[cols].to_numpy()))
        # errors in plate units stay well below the node spacing h = 1/7 and the peak displacement ~0.04
        assert df.efgm_mean.max() < 0.05 and df.fem_mean.max() < 0.05
    mc = pd.read_csv(QUICK / "kalman" / "montecarlo.csv")
    assert set(mc.method) == {"efgm", "fem", "efgm/fem"} and np.all(np.isfinite(mc["mean"]))
    text = (QUICK / "kalman" / "README.md").read_text()
    assert "EFGM/FEM ratio" in text and "Table 2" in text
