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
