"""Speed-accuracy trade: error vs wall time and vs DOFs for EFGM variants and FEM P1/P2.

Every run is an independent process-pool task: build the problem's scene at a spacing, apply the
configuration's overrides, solve with the backend, and measure relative L2 and energy-norm errors on an
independent quadrature. Tables without timings (runs.csv) are byte-reproducible; timings and peak
memory go to timings.csv.
"""

import argparse
import sys
import time
import tomllib
import traceback
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from meshfree.provenance import provenance
from studies.output import REPO, atomic_write_text, results_dir, save_figure, write_csv, write_json

from . import problems

HERE = Path(__file__).resolve().parent
CACHE = REPO / "results" / "_cache" / "tradeoff"


def backend_of(config):
    return "fem" if config.startswith("fem") else "efgm"


def run_case(args):
    """One solve; returns (row without timings, timing row). Exceptions become failed rows."""
    cfg, problem_name, config, level, h = args
    import meshfree
    from meshfree.exact import error_norms
    from meshfree.results import reset_rss_high_water, rss_high_water_mb
    reset_rss_high_water()
    prob = problems.build(problem_name, cfg, CACHE)
    be = backend_of(config)
    row = {"problem": problem_name, "config": config, "backend": be, "level": level, "spacing": h}
    start = time.perf_counter()
    try:
        scene = prob.scene(h).with_overrides(**cfg["configs"][config])
        if be == "fem":
            import fem_reference
            result = fem_reference.solve(scene)
        else:
            result = meshfree.solve(scene)
        wall = time.perf_counter() - start
        pts, w = prob.quadrature(scene)
        e = error_norms(result, prob.u, prob.strain, prob.c, pts, w)
        st = result.stats
        row.update(n_nodes=st["n_nodes"], dofs=st["dofs"], nnz=st["nnz"], n_quadrature=st["n_quadrature"],
                   l2=e["l2"], energy=e["energy"], failed=False, reason="")
        timing = {"total": wall, **{f"t_{k}": v for k, v in st["timings"].items()}}
    except Exception as exc:  # a failed run is a result: record why, keep the table finite
        row.update(n_nodes=0, dofs=0, nnz=0, n_quadrature=0, l2=1.0, energy=1.0, failed=True,
                   reason=f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
        timing = {"total": time.perf_counter() - start}
    timing.update({k: row[k] for k in ("problem", "config", "level")}, peak_rss_mb=rss_high_water_mb())
    return row, timing


def fitted_rates(runs):
    rows = []
    for (prob, config), d in runs[~runs.failed].groupby(["problem", "config"], sort=True):
        if len(d) < 3:
            continue
        dim = 3 if prob == "sphere" else 2
        hh = d.dofs.to_numpy(float) ** (-1.0 / dim)          # effective spacing from the DOF count
        rows.append({"problem": prob, "config": config, "levels": len(d),
                     "rate_energy": np.polyfit(np.log(hh), np.log(d.energy), 1)[0],
                     "rate_l2": np.polyfit(np.log(hh), np.log(d.l2), 1)[0],
                     "finest_energy": float(d.energy.iloc[-1]), "finest_l2": float(d.l2.iloc[-1])})
    return pd.DataFrame(rows, columns=["problem", "config", "levels", "rate_energy", "rate_l2", "finest_energy",
                                       "finest_l2"])


def time_to_error(times, errors, eps):
    """Wall time to reach error eps by log-log interpolation along a refinement curve; inf if never."""
    order = np.argsort(times)
    t, e = np.asarray(times)[order], np.asarray(errors)[order]
    best = np.minimum.accumulate(e)
    if best[-1] > eps:
        return np.inf
    k = int(np.argmax(best <= eps))
    if k == 0:
        return float(t[0])
    lt = np.interp(np.log(eps), [np.log(best[k]), np.log(best[k - 1])], [np.log(t[k]), np.log(t[k - 1])])
    return float(np.exp(lt))


def accuracy_table(runs, timings, eps_list):
    m = runs.merge(timings[["problem", "config", "level", "total"]], on=["problem", "config", "level"])
    m = m[~m.failed]
    rows = []
    for prob, d in m.groupby("problem", sort=True):
        per = {c: dd.sort_values("level") for c, dd in d.groupby("config")}
        for eps in eps_list:
            t = {c: time_to_error(dd.total, dd.energy, eps) for c, dd in per.items()}
            efgm = {c: v for c, v in t.items() if not c.startswith("fem")}
            fem = {c: v for c, v in t.items() if c.startswith("fem")}
            be, bf = min(efgm, key=efgm.get), min(fem, key=fem.get)
            rows.append({"problem": prob, "epsilon": eps, "efgm_baseline_s": t.get("efgm", np.inf),
                         "fem_p1_s": t.get("fem_p1", np.inf), "best_efgm": be, "best_efgm_s": efgm[be],
                         "best_fem": bf, "best_fem_s": fem[bf],
                         "ratio_baseline_over_p1": t.get("efgm", np.inf) / t.get("fem_p1", np.inf),
                         "ratio_best_efgm_over_best_fem": efgm[be] / fem[bf]})
    return pd.DataFrame(rows)


def figure_pareto(runs, timings, out):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    m = runs.merge(timings[["problem", "config", "level", "total"]], on=["problem", "config", "level"])
    m = m[~m.failed]
    probs = sorted(m.problem.unique())
    fig, axes = plt.subplots(2, len(probs), figsize=(4.2 * len(probs), 7), squeeze=False)
    for j, prob in enumerate(probs):
        d = m[m.problem == prob]
        for config, dd in d.groupby("config", sort=True):
            dd = dd.sort_values("level")
            style = "s-" if config.startswith("fem") else "o-"
            lw = 2.0 if config in ("efgm", "fem_p1", "fem_p2") else 0.8
            axes[0, j].loglog(dd.total, dd.energy, style, lw=lw, ms=3, label=config)
            axes[1, j].loglog(dd.dofs, dd.energy, style, lw=lw, ms=3, label=config)
        axes[0, j].set_title(prob)
        axes[0, j].set_xlabel("wall time, everything included (s)")
        axes[1, j].set_xlabel("DOFs")
        for ax in axes[:, j]:
            ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].set_ylabel("relative energy-norm error")
    axes[1, 0].set_ylabel("relative energy-norm error")
    axes[0, -1].legend(fontsize=6)
    save_figure(fig, out)


def write_readme(out, runs, rates, acc, quick):
    fin = acc[np.isfinite(acc.ratio_best_efgm_over_best_fem)] if len(acc) else acc
    wins = int((fin.ratio_best_efgm_over_best_fem < 1).sum()) if len(fin) else 0
    write_json([{"study": "tradeoff", "claim": "Meshfree with fewer nodes reaches the accuracy of FEM with more nodes, "
                 "so it is more efficient at equal accuracy (Conclusion)", "paper": "stated, not measured",
                 "ours": f"best EFGM faster than best FEM (P1/P2) to a given energy error in {wins} of {len(fin)} "
                         "(problem, epsilon) cases both reach",
                 "verdict": "holds" if len(fin) and wins == len(fin) else
                            ("partly holds" if wins else "does not hold")}], out / "claims.json")
    lines = ["# Speed-accuracy trade-off — generated by `python -m studies.tradeoff`" + (" --quick" if quick else ""), ""]
    if len(acc):
        lines.append("**Time to reach a relative energy-norm error (wall time, everything included; EFGM baseline "
                     "= linear basis, dilation 2, paper quadrature):**")
        lines.append("")
        lines.append("| problem | epsilon | EFGM baseline (s) | FEM P1 (s) | ratio | best EFGM | best FEM | ratio best/best |")
        lines.append("|---|---|---|---|---|---|---|---|")
        for _, r in acc.iterrows():
            lines.append(f"| {r.problem} | {r.epsilon:g} | {r.efgm_baseline_s:.3g} | {r.fem_p1_s:.3g} | "
                         f"{r.ratio_baseline_over_p1:.3g} | {r.best_efgm} ({r.best_efgm_s:.3g}) | "
                         f"{r.best_fem} ({r.best_fem_s:.3g}) | {r.ratio_best_efgm_over_best_fem:.3g} |")
        if len(fin):
            lines += ["", f"The paper's claim 'meshfree is more efficient at equal accuracy' holds in {wins} of "
                      f"{len(fin)} (problem, epsilon) cases where both reach the accuracy (best EFGM configuration "
                      "against the best FEM degree). inf = not reached within the sweep.", ""]
    lines += ["Fitted convergence rates (slope of log error against log of DOFs^(-1/dim)):", "",
              "| problem | config | levels | energy rate | L2 rate | finest energy | finest L2 |",
              "|---|---|---|---|---|---|---|"]
    for _, r in rates.iterrows():
        lines.append(f"| {r.problem} | {r.config} | {r.levels} | {r.rate_energy:.2f} | {r.rate_l2:.2f} | "
                     f"{r.finest_energy:.3g} | {r.finest_l2:.3g} |")
    failed = runs[runs.failed]
    lines += ["", f"Failed runs: {len(failed)}" + ("".join(f"\n- {r.problem} {r.config} h={r.spacing:g}: {r.reason}"
                                                      for _, r in failed.iterrows()) if len(failed) else ""),
              "", "Files: `runs.csv` (errors, sizes; byte-reproducible), `timings.csv` (per-phase seconds, peak RSS), "
              "`rates.csv`, `time_to_accuracy.csv`, `pareto.png`. Boundary conditions: each backend's natural method "
              "(EFGM penalty alpha = 1e3 E/h as in the paper; FEM strong Dirichlet)."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m studies.tradeoff")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    args = parser.parse_args(argv)
    cfg = tomllib.loads(Path(args.config).read_text())
    out = results_dir("tradeoff", args.quick)
    tasks = []
    for prob, pc in cfg["problems"].items():
        spacings = pc["quick_spacings" if args.quick else "spacings"]
        configs = cfg["quick"]["configs"] if args.quick else (cfg["sphere"]["configs"] if prob == "sphere"
                                                              else list(cfg["configs"]))
        for config in configs:
            for level, h in enumerate(spacings):
                tasks.append((cfg, prob, config, level, h))
    rows, timing_rows = [], []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for row, timing in tqdm(pool.map(run_case, tasks), total=len(tasks), desc="tradeoff", disable=None):
            rows.append(row)
            timing_rows.append(timing)
    runs = pd.DataFrame(rows).sort_values(["problem", "config", "level"]).reset_index(drop=True)
    timings = pd.DataFrame(timing_rows).sort_values(["problem", "config", "level"]).reset_index(drop=True)
    rates = fitted_rates(runs)
    acc = accuracy_table(runs, timings, cfg["epsilons"])
    write_csv(runs, out / "runs.csv")
    write_csv(timings, out / "timings.csv")
    write_csv(rates, out / "rates.csv")
    write_csv(acc, out / "time_to_accuracy.csv")
    figure_pareto(runs, timings, out / "pareto")
    write_readme(out, runs, rates, acc, args.quick)
    write_json(provenance(parameters=cfg, timestamp=False), out / "provenance.json")
    return 0
