"""Stability at the extremes: every knob swept far past its comfortable range, on both backends where it
applies, recording accuracy, a condition estimate where relevant and whether (and how) a run failed.

Sweeps (one CSV and one figure each, in ``results/extremes/``; ``results/_quick/extremes/`` with --quick):

* ``penalty``        penalty alpha_factor 1e0 .. 1e14 on the Timoshenko cantilever (h = 2), EFGM and FEM
  P1/P2, against EFGM Nitsche / Lagrange and FEM strong Dirichlet / Nitsche;
* ``poisson``        nu = 0.3 .. 0.4999 in plane strain (volumetric locking), EFGM linear/quadratic, FEM P1/P2;
* ``cg``             the CG solver (multigrid-preconditioned, stall rule, direct fallback) at nu = 0.3 .. 0.499999,
  EFGM and FEM P1: iterations, fallbacks and the difference to the direct solution;
* ``dilation``       EFGM support dilation 0.5 .. 6 with adaptive growth off and on;
* ``min_neighbours`` the adaptive minimum neighbour count;
* ``quadrature``     EFGM background cells 2 x 1 .. 48 x 12 with 1 .. 3 Gauss points per direction, down to
  under-integration (zero-energy modes, caught by meshfree.efgm's count and zero-energy checks);
* ``irregularity``   jittered nodes (up to 0.45 h), graded (clustered) nodes, a node-free hole;
* ``scale_offset``   the cantilever and a linear patch test scaled by 1e-3 .. 1e3 and translated by up to 1e8;
* ``snake_tau``      the time step of the elastic GVF snake (studies/snake) up to divergence;
* ``kalman``         measurement SNR 20 .. -5 dB and process-noise mismatch (studies/kalman).

``ranges.csv`` (and the generated README.md) names, per method, the range of each knob over which the
method stays within the tolerance stated in config.toml. A method is judged against the same discretisation
at the same spacing, not against its own error: for the penalty, the dilation, the neighbour count, the
quadrature and the node irregularity, by the distance of its solution from the reference solution (the exact
constraint, the comfortable setting, the regular nodes) relative to the exact solution's norms, with one
stated absolute tolerance for every method (``kind = "absolute"``); for Poisson's ratio by the two-sided change
of its energy error from nu = 0.3, again an absolute tolerance (``kind = "deviation"``). Conventions (also in
the README): failed runs
are rows with ``failed = True``, ``stage``, ``failure_kind`` (exception class or "divergence") and
``reason``; every numeric column is finite, -1 marks "not applicable / not available" (never a measured
value: every such column is >= 0 when measured); condition numbers are np.linalg.cond of the dense
matrix actually solved (saddle-point systems with the constraint block scaled to the stiffness block),
capped at 1e300 when singular to working precision.

Modules: ``common`` (paths, sentinel values, table columns, configuration), ``scenes`` (the cantilever and
patch scenes, exact solutions, node sets), ``measure`` (one run's metrics and failures), ``sweeps`` (the
cases, one runner per sweep, the tables), ``ranges`` (ranges.csv), ``figures``, ``report`` (the README);
this module holds the command line.

Independent cases run in a process pool (``--jobs``, default 2; spawned workers with one BLAS thread
each and a fixed PYTHONHASHSEED, so that the tables do not depend on the number of jobs or the run).
"""

import multiprocessing
import time
import tomllib
from concurrent.futures import as_completed

import numpy as np
from tqdm import tqdm

from meshfree.provenance import provenance
from studies import config as configuration
from studies.extremes.common import HERE, KALMAN_CONFIG, SWEEPS, load_config
from studies.extremes.figures import FIGURES
from studies.extremes.ranges import range_rows, ranges_table
from studies.extremes.report import failure_table, write_readme
from studies.extremes.scenes import cantilever_scene, graded_nodes
from studies.extremes.sweeps import build_cases, finalize, run_case
from studies.output import REPO, results_dir, write_csv, write_json

# names other code takes from here (the study's modules hold them)
__all__ = ["main", "kalman_truth", "cantilever_scene", "graded_nodes", "range_rows"]


def kalman_truth():
    from studies.kalman import model as km
    kcfg = tomllib.loads(KALMAN_CONFIG.read_text())
    Lx, Ly = km.plate_size(kcfg)
    gx, gy = np.meshgrid(np.linspace(0, Lx, 41), np.linspace(0, Ly, 21))   # the Kalman study's grid: same cache
    truth, _, _ = km.ground_truth(kcfg, REPO / "results" / "_cache", np.column_stack([gx.ravel(), gy.ravel()]))
    return truth


@configuration.command
def main(argv=None):
    parser = configuration.ArgumentParser(prog="python -m studies.extremes")
    parser.add_argument("--quick", action="store_true", help="small sweeps, written to results/_quick/extremes")
    parser.add_argument("--jobs", type=configuration.jobs_count, default=2,
                        help=f"worker processes (1 to {configuration.MAX_JOBS}, default 2)")
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    args = parser.parse_args(argv)
    raw_cfg, cfg = load_config(args.config, args.quick)
    out = results_dir("extremes", args.quick)
    t0 = time.perf_counter()
    cases = build_cases(cfg, truth=kalman_truth())
    # longest first (Kalman, snake), so that the pool stays busy to the end
    weight = {"kalman": 0, "snake_tau": 1}
    order = sorted(cases, key=lambda c: (weight.get(c["sweep"], 2), c["index"]))
    results, timings = {}, {}
    with configuration.worker_environment(), configuration.process_pool(args.jobs,
                                                          mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_case, cfg, c) for c in order]
        for fut in tqdm(as_completed(futures), total=len(futures), desc="extremes", disable=None):
            index, sweep, rows, seconds = fut.result()
            results[index] = (sweep, rows)
            timings[cases[index]["label"]] = seconds
        per_sweep = {s: [] for s in SWEEPS}
        for index in sorted(results):
            sweep, rows = results[index]
            per_sweep[sweep].extend(rows)
        tables = {s: finalize(s, per_sweep[s]) for s in SWEEPS}
        figures = [pool.submit(FIGURES[s], tables[s], out / s) for s in SWEEPS]   # drawn while we write tables
        for s in SWEEPS:
            write_csv(tables[s], out / f"{s}.csv")
        ranges = ranges_table(tables, cfg)
        write_csv(ranges, out / "ranges.csv")
        write_csv(failure_table(tables), out / "failures.csv")
        for fut in figures:
            fut.result()
    write_readme(out, tables, ranges, cfg, args.quick)
    write_json(provenance(seed=cfg["seed"], parameters=dict(raw_cfg, quick=args.quick), timestamp=False),
               out / "provenance.json")
    timings["total"] = time.perf_counter() - t0
    write_json({"seconds": timings, "jobs": args.jobs}, out / "timings.json")
    return 0
