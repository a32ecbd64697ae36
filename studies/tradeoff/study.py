"""Speed-accuracy trade: error vs wall time and vs DOFs for EFGM variants and FEM P1/P2.

Every run is an independent process-pool task: build the problem's scene at a spacing, apply the
configuration's overrides, solve with the backend, and measure relative L2 and energy-norm errors on an
independent quadrature. Tables without timings (runs.csv) are byte-reproducible; timings and peak
memory go to timings.csv.
"""

import sys
import time
import traceback
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from meshfree.provenance import provenance
from studies import config as configuration
from studies.output import REPO, atomic_write_text, results_dir, save_figure, write_csv, write_json

from . import problems

HERE = Path(__file__).resolve().parent
CACHE = REPO / "results" / "_cache" / "tradeoff"


def backend_of(config):
    return "fem" if config.startswith("fem") else "efgm"


def overrides_of(cfg, problem, config):
    """The scene overrides of a configuration: [configs], or the problem's own [problem_configs.NAME]."""
    if config in cfg["configs"]:
        return cfg["configs"][config]
    return cfg["problem_configs"][problem][config]


def configs_of(cfg, problem, quick):
    """The configurations run on a problem: [quick] configs with --quick, else [sphere] configs for the
    sphere or every [configs] entry, then the problem's [problem_configs.NAME] (not with --quick)."""
    if quick:
        return list(cfg["quick"]["configs"])
    base = list(cfg["sphere"]["configs"]) if problem == "sphere" else list(cfg["configs"])
    return base + list(cfg.get("problem_configs", {}).get(problem, {}))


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
        scene = prob.scene(h).with_overrides(**overrides_of(cfg, problem_name, config))
        if be == "fem":
            import fem_reference
            solve = fem_reference.solve
        else:
            solve = meshfree.solve
        walls, phases = [], []
        for _ in range(cfg["timing_repeats"]):          # median over repeats: the machine is shared
            t0 = time.perf_counter()
            result = solve(scene)
            walls.append(time.perf_counter() - t0)
            phases.append(result.stats["timings"])
        pts, w = prob.quadrature(scene)
        e = error_norms(result, prob.u, prob.strain, prob.c, pts, w)
        st = result.stats
        row.update(n_nodes=st["n_nodes"], dofs=st["dofs"], nnz=st["nnz"], n_quadrature=st["n_quadrature"],
                   l2=e["l2"], energy=e["energy"], failed=False, reason="")
        timing = {"total": float(np.median(walls)), "repeats": len(walls),
                  **{f"t_{k}": float(np.median([p[k] for p in phases])) for k in phases[0]}}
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


def cost_to_error(times, errors, eps):
    """Cost (wall time or DOFs) to reach error eps by log-log interpolation along a refinement curve;
    inf if never reached."""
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
            t = {c: cost_to_error(dd.total, dd.energy, eps) for c, dd in per.items()}
            n = {c: cost_to_error(dd.dofs, dd.energy, eps) for c, dd in per.items()}
            n_efgm = min(v for c, v in n.items() if not c.startswith("fem"))
            n_fem = min(v for c, v in n.items() if c.startswith("fem"))
            efgm = {c: v for c, v in t.items() if not c.startswith("fem")}
            fem = {c: v for c, v in t.items() if c.startswith("fem")}
            be, bf = min(efgm, key=efgm.get), min(fem, key=fem.get)
            tb, tp = t.get("efgm", np.inf), t.get("fem_p1", np.inf)
            # a ratio is only defined when both reach the accuracy; "winner" also covers one reaching it
            winner = ("efgm" if efgm[be] < fem[bf] else "fem") if np.isfinite(min(efgm[be], fem[bf])) else "neither"
            rows.append({"problem": prob, "epsilon": eps, "efgm_baseline_s": tb, "fem_p1_s": tp,
                         "best_efgm": be, "best_efgm_s": efgm[be], "best_fem": bf, "best_fem_s": fem[bf],
                         "ratio_baseline_over_p1": tb / tp if np.isfinite(tb) and np.isfinite(tp) else np.nan,
                         "ratio_best_efgm_over_best_fem": efgm[be] / fem[bf]
                         if np.isfinite(efgm[be]) and np.isfinite(fem[bf]) else np.nan,
                         "faster": winner, "fewest_dofs_efgm": n_efgm, "fewest_dofs_fem": n_fem,
                         "fewer_dofs": ("efgm" if n_efgm < n_fem else "fem") if np.isfinite(min(n_efgm, n_fem))
                         else "neither"})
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


def write_readme(out, runs, rates, acc, quick, cfg=None):
    decided = acc[acc.faster != "neither"] if len(acc) else acc
    wins = int((decided.faster == "efgm").sum()) if len(decided) else 0
    dec_n = acc[acc.fewer_dofs != "neither"] if len(acc) else acc
    wins_n = int((dec_n.fewer_dofs == "efgm").sum()) if len(dec_n) else 0

    lin = acc[(np.isfinite(acc.efgm_baseline_s)) | (np.isfinite(acc.fem_p1_s))] if len(acc) else acc
    wins_lin = int((lin.efgm_baseline_s < lin.fem_p1_s).sum()) if len(lin) else 0
    lin_ratios = lin.ratio_baseline_over_p1.dropna() if len(lin) else lin

    def verdict(w, n):
        return "holds" if n and w == n else ("partly holds" if w else "does not hold")

    write_json([{"study": "tradeoff", "claim": "Meshfree with fewer nodes reaches the accuracy of FEM with more nodes "
                 "(Conclusion)", "paper": "stated, not measured",
                 "ours": f"fewest DOFs to a given energy error: EFGM (any configuration) in {wins_n} of {len(dec_n)} "
                         "(problem, epsilon) cases that at least one method reaches, against FEM P1/P2",
                 "verdict": verdict(wins_n, len(dec_n))},
                {"study": "tradeoff", "claim": "Linear-basis EFGM is more efficient than linear FEM at equal accuracy "
                 "(the paper's comparison, Conclusion)", "paper": "stated, not measured",
                 "ours": f"EFGM (linear basis, paper defaults) reaches the energy error first in {wins_lin} of {len(lin)} "
                         "(problem, epsilon) cases that either reaches; time ratios EFGM/FEM P1 where both do: "
                         + (", ".join(f"{v:.3g}" for v in lin_ratios) if len(lin_ratios) else "none"),
                 "verdict": verdict(wins_lin, len(lin))}, {"study": "tradeoff", "claim": "Meshfree with fewer nodes reaches the accuracy of FEM with more nodes, "
                 "so it is more efficient at equal accuracy: wall time (Conclusion)", "paper": "stated, not measured",
                 "ours": f"best EFGM configuration reaches a given energy error faster than the best FEM degree "
                         f"(P1/P2) in {wins} of {len(decided)} (problem, epsilon) cases that at least one reaches",
                 "verdict": verdict(wins, len(decided))}], out / "claims.json")
    def sec(v):
        return f"{v:.3g}" if np.isfinite(v) else "not reached"

    def ratio(v):
        return f"{v:.3g}" if np.isfinite(v) else "n/a"

    lines = ["# Speed-accuracy trade-off — generated by `python -m studies.tradeoff`" + (" --quick" if quick else ""), ""]
    if len(acc):
        lines.append("**Time to reach a relative energy-norm error (wall time, everything included; EFGM baseline "
                     "= linear basis, dilation 2, paper quadrature):**")
        lines.append("")
        lines.append("| problem | epsilon | EFGM baseline (s) | FEM P1 (s) | ratio | best EFGM | best FEM | ratio best/best "
                     "| fewest DOFs EFGM / FEM |")
        lines.append("|---|---|---|---|---|---|---|---|---|")
        for _, r in acc.iterrows():
            lines.append(f"| {r.problem} | {r.epsilon:g} | {sec(r.efgm_baseline_s)} | {sec(r.fem_p1_s)} | "
                         f"{ratio(r.ratio_baseline_over_p1)} | {r.best_efgm} ({sec(r.best_efgm_s)}) | "
                         f"{r.best_fem} ({sec(r.best_fem_s)}) | {ratio(r.ratio_best_efgm_over_best_fem)} | "
                         f"{sec(r.fewest_dofs_efgm)} / {sec(r.fewest_dofs_fem)} |")
        if len(decided):
            lines += ["", f"The paper's claim 'meshfree is more efficient at equal accuracy': the best EFGM "
                      f"configuration is faster than the best FEM degree in {wins} of {len(decided)} (problem, "
                      "epsilon) cases that at least one of them reaches within the sweep. Times are medians of "
                      "repeated runs on a shared 2-core machine (timings.csv), so dolfinx's one-off form compilation "
                      "(cached on disk) is excluded. FEM P1 gets extra, finer levels (p1_extra_spacings) so that it "
                      "can reach the accuracies at all.",
                      ""]
    lines += ["Fitted convergence rates (slope of log error against log of DOFs^(-1/dim)):", "",
              "| problem | config | levels | energy rate | L2 rate | finest energy | finest L2 |",
              "|---|---|---|---|---|---|---|"]
    for _, r in rates.iterrows():
        lines.append(f"| {r.problem} | {r.config} | {r.levels} | {r.rate_energy:.2f} | {r.rate_l2:.2f} | "
                     f"{r.finest_energy:.3g} | {r.finest_l2:.3g} |")
    if cfg is not None:
        lines += ["", "Configurations (scene overrides; `efgm` is the paper's defaults, `fem_pK` dolfinx degree K):", ""]
        per_problem = {c: p for p, cs in cfg.get("problem_configs", {}).items() for c in cs}
        for config in sorted(set(runs.config)):
            where = f" (only {per_problem[config]})" if config in per_problem else ""
            over = overrides_of(cfg, per_problem.get(config, ""), config)
            lines.append(f"- `{config}`{where}: " + (", ".join(f"{k} = {v!r}" for k, v in over.items()) or "defaults"))
        if set(per_problem) & set(runs.config):
            lines += ["", "The bimaterial's `efgm_interface*` runs couple the two sides of the interface (visibility + "
                      "symmetric Nitsche, `meshfree.efgm.interface_terms`). Shape functions shared across the interface "
                      "cannot bend there, so the EFGM configurations without visibility converge at about h^0.5 in "
                      "energy; `efgm_visibility` gives each side its own nodes but leaves the sides uncoupled "
                      "except through the shared interface nodes, which MLS does not interpolate."]
    failed = runs[runs.failed]
    lines += ["", f"Failed runs: {len(failed)}" + ("".join(f"\n- {r.problem} {r.config} h={r.spacing:g}: {r.reason}"
                                                      for _, r in failed.iterrows()) if len(failed) else ""),
              "", "Files: `runs.csv` (errors, sizes; byte-reproducible), `timings.csv` (per-phase seconds, peak RSS), "
              "`rates.csv`, `time_to_accuracy.csv`, `pareto.png`. Boundary conditions: each backend's natural method "
              "(EFGM penalty alpha = 1e3 E/h as in the paper; FEM strong Dirichlet)."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")


PROBLEMS = ("cantilever", "kirsch", "annulus", "bimaterial", "sphere")      # problems.build
RULES = {"epsilons": ["nonempty", "fraction"], "timing_repeats": "count",
         "problems.*.spacings": ["nonempty", "positive"], "problems.*.p1_extra_spacings": "positive",
         "problems.*.E*": "positive", "problems.*.nu*": "poisson",
         "problems.*.a": "positive", "problems.*.b": "positive", "problems.*.L": "positive",
         "problems.*.ri": "positive", "problems.*.ro": "positive"}


def check_values(cfg):
    """Values the kind check cannot judge (ConfigError naming the file and key): RULES, known problem
    names, inner radii below outer ones, every configuration named in [quick] and [sphere] defined, and
    every configuration's override keys known (their values are checked by the scene on each run)."""
    configuration.check_rules(cfg, RULES)
    src = cfg.source
    for name, pc in cfg["problems"].items():
        if name not in PROBLEMS:
            raise configuration.ConfigError(f"{src}: key problems.{name}: unknown problem; known: {', '.join(PROBLEMS)}")
        for inner, outer in (("ri", "ro"), ("a", "b")):
            if inner in pc and outer in pc and not pc[inner] < pc[outer]:
                raise configuration.ConfigError(f"{src}: key problems.{name}.{inner} must be below "
                                                f"problems.{name}.{outer}, got {pc[inner]!r} >= {pc[outer]!r}")
    defined = set(cfg["configs"]) | {c for t in cfg.get("problem_configs", {}).values() for c in t}
    for table, names in (("quick", cfg["quick"]["configs"]), ("sphere", cfg["sphere"]["configs"]),
                         ("configs", list(cfg["configs"]))):
        for i, name in enumerate(names):
            if name not in defined:
                raise configuration.ConfigError(f"{src}: key {table}.configs[{i}]: {name!r} is not a configuration "
                                                "of [configs] or [problem_configs]")
        kinds = {name.startswith("fem") for name in names}       # the study compares the two (fem_* names)
        if kinds != {True, False}:
            raise configuration.ConfigError(f"{src}: key {table}{'' if table == 'configs' else '.configs'}: needs "
                                            "at least one EFGM and one FEM (fem_*) configuration to compare")
    from meshfree.scene import OVERRIDE_SHORTCUTS
    tables = [("configs", cfg["configs"])] + [(f"problem_configs.{p}", t) for p, t in cfg.get("problem_configs", {}).items()]
    for where, table in tables:
        for name, overrides in table.items():
            for key in overrides:                         # a shortcut or a dotted scene path; values at run time
                if key not in OVERRIDE_SHORTCUTS and "." not in key and "__" not in key:
                    raise configuration.ConfigError(f"{src}: key {where}.{name}.{key}: unknown override; shortcuts: "
                                                    f"{', '.join(sorted(OVERRIDE_SHORTCUTS))} (or a dotted scene key)")


@configuration.command
def main(argv=None):
    parser = configuration.ArgumentParser(prog="python -m studies.tradeoff")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--jobs", type=configuration.jobs_count, default=2,
                        help=f"worker processes (1 to {configuration.MAX_JOBS}, default 2)")
    parser.add_argument("--config", default=str(HERE / "config.toml"))
    args = parser.parse_args(argv)
    cfg = configuration.load(args.config, HERE / "config.toml",
                             optional=("problems.*", "problems.*.p1_extra_spacings", "configs.**", "problem_configs.**"))
    check_values(cfg)
    out = results_dir("tradeoff", args.quick)
    tasks = []
    for prob, pc in cfg["problems"].items():
        spacings = pc["quick_spacings" if args.quick else "spacings"]
        for config in configs_of(cfg, prob, args.quick):
            extra = pc.get("p1_extra_spacings", []) if (config == "fem_p1" and not args.quick) else []
            for level, h in enumerate(list(spacings) + list(extra)):
                tasks.append((cfg, prob, config, level, h))
    rows, timing_rows = [], []
    with configuration.process_pool(args.jobs) as pool:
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
    write_readme(out, runs, rates, acc, args.quick, cfg)
    write_json(provenance(parameters=cfg, timestamp=False), out / "provenance.json")
    return 0
