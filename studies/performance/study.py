"""Performance benchmark driver: ``python -m studies.performance [--quick]`` (``make bench``).

Writes ``benchmark.csv`` (tidy: case, backend, n_nodes, dofs, nnz, phase, seconds_median, repeats),
``summary.json`` (per-point costs, ratios, time to accuracy, cost per DOF) and ``provenance.json`` to
results/performance (results/_quick/performance with --quick), and prints the ratio table.
Timings are medians over repeats in one process after a warm-up run; ratios compare numbers
measured in the same run (the machine is shared and noisy).

This module keeps the command line, the configuration check and the order of the sweeps; the sweeps
are in ``shape`` (shape functions vs the per-point loop), ``assembly`` (vs dolfinx), ``linear_solvers``
(and the zero-energy check), ``accuracy`` (time to accuracy, all problems), ``cost_per_dof`` (2D and
3D, memory write rates) and ``kalman_scene``; ``common`` holds the timer, ``report`` the tables, target
rows and figure, ``readme`` the generated README.
"""

import json
import os
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from meshfree.efgm import workers
from meshfree.exact import error_norms
from meshfree.provenance import provenance
from studies import config as configuration
from studies.output import REPO, published, results_dir, write_csv, write_json

from .accuracy import (MAX_EXTRAPOLATION, bench_accuracy, bench_problems, common_accuracy, common_text,
                       problem_spacings, ratio_bound, ratio_text, time_text, time_to)
from .assembly import bench_assembly
from .common import CANTILEVER, Bench, cantilever
from .cost_per_dof import bench_scaling, bench_scaling_one_solver, flatness, memory_touch
from .kalman_scene import bench_kalman
from .linear_solvers import bench_solvers, bench_zero_energy_check
from .readme import write_readme
from .report import figure, growth_text, kdtree_text, loop_text, ratio_table, targets
from .shape import bench_shape, loop_shape_functions, shape_case

# names other code imports from here (the sweeps live in their own modules)
__all__ = ["REPO", "CANTILEVER", "MAX_EXTRAPOLATION", "Bench", "cantilever", "error_norms", "loop_shape_functions",
           "shape_case", "time_to", "ratio_bound", "ratio_text", "time_text", "common_accuracy", "common_text",
           "problem_spacings", "bench_problems", "loop_text", "kdtree_text", "growth_text", "ratio_table",
           "targets", "figure", "write_readme", "check_values", "main"]

HERE = Path(__file__).resolve().parent


RULES = {"repeats": "count", "large_repeats": "count", "single_above_dofs": "count", "shape.points": "count",
         "shape.baseline_points": "count", "shape.cases.dim": (2, 3), "shape.cases.nodes": "count",
         "shape.cases.neighbours": "count", "shape.cases.layout": ("grid", "scattered"),
         "*.spacings": ["nonempty", "positive"], "quick.*_spacings": ["nonempty", "positive"], "accuracy.*_spacings": "positive",
         "problems.*_extra_spacings.*": "positive", "*.warmup_spacing": "positive", "solvers.splu_max_dofs": "count",
         "*.energy_target": "fraction", "*.l2_target": "fraction", "*.max_extrapolation": "positive",
         "problems.repeats": "count", "quick.repeats": "count", "quick.points": "count",
         "quick.baseline_points": "count", "problems.names": ("kirsch", "annulus", "bimaterial", "sphere", "cantilever")}


def check_values(cfg):
    """RULES, the scaling scenes present, and the trade-off configurations [problems] efgm_configs names
    defined in studies/tradeoff/config.toml (ConfigError naming the file and key)."""
    configuration.check_rules(cfg, RULES)
    for table in ("scaling", "scaling_3d"):
        scene = Path(cfg[table]["scene"])
        if not (scene if scene.is_absolute() else REPO / scene).is_file():
            raise configuration.ConfigError(f"{cfg.source}: key {table}.scene: no such file {str(scene)!r}")
    tcfg = tomllib.loads((REPO / "studies" / "tradeoff" / "config.toml").read_text())
    for problem, name in cfg["problems"].get("efgm_configs", {}).items():
        known = set(tcfg["configs"]) | set(tcfg.get("problem_configs", {}).get(problem, {}))
        if name not in known:
            raise configuration.ConfigError(f"{cfg.source}: key problems.efgm_configs.{problem}: {name!r} is not a "
                                            "configuration of studies/tradeoff/config.toml for that problem")


@configuration.command
def main(argv=None):
    parser = configuration.ArgumentParser(prog="python -m studies.performance")
    parser.add_argument("--quick", action="store_true", help="small sizes, written to results/_quick/performance")
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    parser.add_argument("--report", action="store_true",
                        help="only rewrite README.md and the figure from the existing summary.json")
    args = parser.parse_args(argv)
    cfg = configuration.load(args.config, HERE / "config.toml", optional=(
        "accuracy.max_extrapolation", "problems.max_extrapolation", "problems.efgm_configs.**",
        "problems.efgm_extra_spacings.**", "problems.p1_extra_spacings.**"))
    check_values(cfg)
    if args.report:
        out = results_dir("performance", args.quick)
        summary = json.loads((out / "summary.json").read_text())
        figure(summary, out)
        write_readme(out, summary, cfg)
        print(f"wrote {published(out / 'README.md').relative_to(REPO)}")
        return 0
    q = cfg["quick"] if args.quick else {}
    # every comparison runs EFGM in one thread, as dolfinx runs in one process; the shape functions are
    # also timed with the library's default number of threads (both cores here), reported beside
    threads = workers.threads()
    previous_env = os.environ.get(workers.THREADS_ENV)
    os.environ[workers.THREADS_ENV] = "1"                      # also for the scaling sizes' own processes
    try:
        with workers.using_threads(1):
            return _run(args, cfg, q, threads)
    finally:
        if previous_env is None:
            os.environ.pop(workers.THREADS_ENV, None)
        else:
            os.environ[workers.THREADS_ENV] = previous_env


def _run(args, cfg, q, threads):
    bench = Bench(q.get("repeats", cfg["repeats"]), cfg["single_above_dofs"])
    rng = np.random.default_rng(cfg["seed"])
    start = time.perf_counter()
    summary = {"quick": args.quick, "threads": threads}
    sections = [
        ("memory_touch", memory_touch),
        ("shape", lambda: bench_shape(cfg, bench, q.get("points", cfg["shape"]["points"]),
                                      q.get("baseline_points", cfg["shape"]["baseline_points"]), rng, threads)),
        ("assembly", lambda: bench_assembly(q.get("assembly_spacings", cfg["assembly"]["spacings"]), bench,
                                            threads)),
        ("solvers", lambda: bench_solvers(q.get("solver_spacings", cfg["solvers"]["spacings"]), bench,
                                          cfg["solvers"]["splu_max_dofs"])),
        ("zero_energy_check", lambda: bench_zero_energy_check(q.get("solver_spacings", cfg["solvers"]["spacings"]),
                                                              bench)),
        ("accuracy", lambda: bench_accuracy(cfg, bench, q.get("efgm_spacings", cfg["accuracy"]["efgm_spacings"]),
                                            q.get("fem_spacings", cfg["accuracy"]["fem_spacings"]))),
        ("problems", lambda: bench_problems(cfg["problems"], bench, args.quick)),
        ("scaling", lambda: bench_scaling(q.get("scaling_spacings", cfg["scaling"]["spacings"]), bench,
                                          cfg["scaling"]["scene"], cfg["large_repeats"],
                                          warmup_spacing=cfg["scaling"]["warmup_spacing"])),
        ("scaling_3d", lambda: bench_scaling(q.get("scaling_3d_spacings", cfg["scaling_3d"]["spacings"]), bench,
                                             cfg["scaling_3d"]["scene"], cfg["large_repeats"],
                                             warmup_spacing=cfg["scaling_3d"]["warmup_spacing"])),
        ("scaling_3d_cg", lambda: bench_scaling_one_solver(
            summary["scaling_3d"], q.get("scaling_3d_spacings", cfg["scaling_3d"]["spacings"]), bench,
            cfg["scaling_3d"]["scene"], cfg["scaling_3d"]["warmup_spacing"])),
        ("kalman", lambda: bench_kalman(bench)),
    ]
    progress = tqdm(sections, desc="performance", unit="section", file=sys.stderr)
    for name, run in progress:
        progress.set_postfix_str(name)
        summary[name] = run()
        if name.startswith("scaling"):
            summary[f"{name}_flatness"] = flatness(summary[name])
            summary[f"{name}_flatness_first"] = flatness(summary[name], "us_per_dof_first")
    summary["wall_seconds"] = time.perf_counter() - start
    out = results_dir("performance", args.quick)
    write_csv(bench.frame(), out / "benchmark.csv")
    write_json(summary, out / "summary.json")
    write_json(provenance(seed=cfg["seed"], parameters=cfg, timestamp=False), out / "provenance.json")
    figure(summary, out)
    write_readme(out, summary, cfg)
    print(ratio_table(summary), end="")
    print("\ntargets:")
    for t, m, ok in targets(summary):
        print(f"  [{'-' if ok is None else ('x' if ok else ' ')}] {t}: {m}")
    print(f"wrote {published(out).relative_to(REPO)} in {summary['wall_seconds']:.0f} s")
    return 0
