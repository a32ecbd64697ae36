"""What the performance sweeps share: the tidy timing rows and their timer (:class:`Bench`: a warm-up
and the median of repeats, or several callables interleaved round by round) and the 2D cantilever scene."""

import time

import numpy as np
import pandas as pd

import meshfree
from studies.output import REPO

CANTILEVER = REPO / "examples" / "cantilever.toml"
COLUMNS = ["case", "backend", "n_nodes", "dofs", "nnz", "phase", "seconds_median", "repeats"]


# ----------------------------------------------------------------------------- helpers
class Bench:
    """Collects tidy timing rows; ``time`` runs a callable (warm-up + median of repeats)."""

    def __init__(self, repeats, single_above_dofs):
        self.repeats, self.single_above = repeats, single_above_dofs
        self.rows = []

    def repeats_for(self, dofs, repeats=None):
        return 1 if dofs > self.single_above else (self.repeats if repeats is None else repeats)

    def time(self, f, dofs=0, warmup=True, repeats=None):
        n = self.repeats_for(dofs, repeats)
        out = f() if warmup and n > 1 else None
        times = []
        for _ in range(n):
            t = time.perf_counter()
            out = f()
            times.append(time.perf_counter() - t)
        return float(np.median(times)), n, out

    def time_interleaved(self, fs, repeats=None):
        """Time the callables of the dict ``fs`` side by side: one warm-up each, then ``repeats`` rounds
        that run each once in turn, so that the host's drift over the minutes a case takes moves their
        ratios less than timing one after the other would. Returns {name: (median, repeats, output)}."""
        n = self.repeats if repeats is None else repeats
        out = {name: f() for name, f in fs.items()}
        times = {name: [] for name in fs}
        for _ in range(n):
            for name, f in fs.items():
                t = time.perf_counter()
                out[name] = f()
                times[name].append(time.perf_counter() - t)
        return {name: (float(np.median(times[name])), n, out[name]) for name in fs}

    def time_solve(self, solve, repeats=None):
        """Time a solve whose size is known only from its Result: the first run is the warm-up (or the
        single timing, above ``single_above`` DOFs), then the median of repeats."""
        t = time.perf_counter()
        result = solve()
        first = time.perf_counter() - t
        dofs = result.stats["dofs"]
        if self.repeats_for(dofs, repeats) == 1:
            return first, 1, result
        sec, n, _ = self.time(solve, dofs, warmup=False, repeats=repeats)
        return sec, n, result

    def add(self, case, backend, n_nodes, dofs, nnz, phase, seconds, repeats):
        self.rows.append(dict(case=case, backend=backend, n_nodes=int(n_nodes), dofs=int(dofs), nnz=int(nnz),
                              phase=phase, seconds_median=float(seconds), repeats=int(repeats)))

    def frame(self):
        return pd.DataFrame(self.rows, columns=COLUMNS)


def cantilever(spacing):
    return meshfree.Scene.from_toml(CANTILEVER).with_overrides(spacing=spacing)
