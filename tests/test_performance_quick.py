"""The benchmark's quick mode runs and its fast paths agree with the per-point baseline.

Speed targets are not asserted here (they belong to `make bench` on a quiet machine); correctness is.
"""

import json

import pandas as pd

from studies.output import REPO


def test_benchmark_quick_runs_and_fast_path_matches_loop():
    from studies import performance
    assert performance.main(["--quick"]) == 0
    out = REPO / "results" / "_quick" / "performance"
    summary = json.loads((out / "summary.json").read_text())
    for name, s in summary["shape"].items():
        # vectorised shape functions and gradients equal the per-point loop to rounding
        assert s["max_abs_difference_vs_loop"] < 1e-10, name
        assert 15 <= s["mean_neighbours"] <= 70, name
    df = pd.read_csv(out / "benchmark.csv")
    assert {"efgm", "fem", "loop"} <= set(df.backend)
    assert (df.seconds_median > 0).all()
    for method in ("efgm", "fem"):
        assert summary["kalman"][method]["dofs"] == 132
