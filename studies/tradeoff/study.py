"""Speed-accuracy trade: what EFGM and FEM P1/P2 cost to reach a relative energy-norm error, on problems
with exact solutions.

Every compared configuration runs as a *chain*: the problem's listed spacings, then finer levels (the DOFs
times ``refinement.dofs_factor`` per level), until the level reaches the finest target error, the next
level's predicted matrix nonzeros exceed the common budget, or the error stalls (above ``stall_reduction``
times its value two levels before) - the same rule for every method. The budget is in nonzeros, the
measure of a level's cost that does not depend on the machine's load (so that the levels run, and the
tables, are reproducible): a DOF budget would stop P1, whose DOFs are cheap, long before EFGM. Each level
is timed on the same pipeline for every method (:data:`PIPELINE`), ``timing_repeats`` times, in a worker
process of its own (spawned, one BLAS thread); the median is the time and :func:`timing_spread` the noise.

The claims compare the paper's EFGM defaults (``[roles]`` paper) with P1, and separately with P2, and the
better of EFGM's two configurations (``[roles]`` linear, quadratic) with the better of FEM's two (P1, P2):
the same number of configurations per method. The Nitsche stabilisation of the interface configurations
is chosen on a calibration disc (``[calibration]``), not on the scored one. Cost ratios within the tie
margin are ties, and the claims are graded by :mod:`studies.verdicts`. Tables without timings
(runs.csv, chains.csv, dofs_to_accuracy.csv, rates.csv, calibration.csv) are byte-reproducible; timings,
peak memory and what depends on them go to timings.csv, time_to_accuracy.csv and comparisons.csv.
"""

import math
import multiprocessing
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from meshfree.provenance import provenance
from studies import config as configuration
from studies import verdicts
from studies.output import REPO, atomic_write_text, results_dir, save_figure, write_csv, write_json

from . import problems

HERE = Path(__file__).resolve().parent
CACHE = REPO / "results" / "_cache" / "tradeoff"
FEM = ("fem_p1", "fem_p2")
PIPELINE = ("the scene's construction from its tables (for a gmsh file: meshing the file in a gmsh child process, "
            "as the scene contract does), then the backend's `solve`: geometry (EFGM: nodes and quadrature "
            "points; FEM: the gmsh mesh of an analytic geometry, or the scene's own mesh of a gmsh file, "
            "`discretization.fem.mesh = \"nodes\"`, so that a file is meshed once for either method), "
            "shape functions or function spaces (dolfinx form compilation: cached on disk, and the median "
            "of the repeats leaves out a first call), assembly, linear solve and post-processing. Not "
            "included: the error evaluation, process start and imports")


# ============================================================================ configurations
def backend_of(config):
    return "fem" if config.startswith("fem") else "efgm"


def overrides_of(cfg, problem, config):
    """The scene overrides of a configuration: [configs], or the problem's own [problem_configs.NAME]."""
    if config in cfg["configs"]:
        return cfg["configs"][config]
    return cfg["problem_configs"][problem][config]


def defined_configs(cfg, problem):
    return set(cfg["configs"]) | set(cfg.get("problem_configs", {}).get(problem, {}))


def roles_of(cfg, problem):
    """{"paper", "linear", "quadratic"}: the EFGM configurations a problem's claims compare."""
    roles = cfg["roles"]
    return dict(roles[problem] if problem in roles else roles["default"])


def chain_configs(cfg, problem, quick):
    """The configurations refined to the target or the budget on a problem: [quick] configs with --quick,
    else the problem's roles (paper, linear, quadratic) and FEM P1 and P2."""
    if quick:
        return list(cfg["quick"]["configs"])
    out = []
    for name in list(roles_of(cfg, problem).values()) + list(FEM):
        if name not in out:
            out.append(name)
    return out


def sensitivity_configs(cfg, problem, quick):
    """[sensitivity] configurations defined for the problem and not already compared (none on the sphere
    and with --quick)."""
    if quick or problem == "sphere":
        return []
    compared = set(chain_configs(cfg, problem, False))
    return [c for c in cfg.get("sensitivity", {}).get("configs", [])
            if c in defined_configs(cfg, problem) and c not in compared]


def epsilons_of(cfg, problem):
    return sorted(cfg["problems"][problem].get("epsilons", cfg["epsilons"]), reverse=True)


def is_interface(overrides):
    return overrides.get("interface", "none") == "nitsche"


def pipeline_overrides(cfg, problem, config, beta, gmsh_file):
    """The overrides a configuration runs with: its own, the calibrated interface_beta for a compared
    interface configuration without one, and for FEM on a gmsh file the scene's mesh (no second meshing)."""
    over = dict(overrides_of(cfg, problem, config))
    if beta is not None and is_interface(over) and "interface_beta" not in over:
        over["interface_beta"] = beta
    if backend_of(config) == "fem" and gmsh_file:
        over["discretization__fem__mesh"] = "nodes"
    return over


def level_spacings(cfg, problem, dim, quick, continued):
    """The spacings of a chain: the listed ones (quick_spacings with --quick), then, if ``continued``, the
    last one divided by dofs_factor^(1/dim) per level up to max_levels levels in all."""
    pc, r = cfg["problems"][problem], cfg["refinement"]
    hs = [float(h) for h in pc["quick_spacings" if quick else "spacings"]]
    if continued and hs:
        step = float(r["dofs_factor"]) ** (-1.0 / dim)
        while len(hs) < int(r["max_levels"]):
            hs.append(hs[-1] * step)
    return hs


def budget_nnz(cfg, dim):
    return float(cfg["refinement"]["budget_nnz_3d" if dim == 3 else "budget_nnz_2d"])


# ============================================================================ one level, one chain
def _current_rss_mb():
    """Resident set size of this process now (VmRSS, MiB)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def backend_solve(backend):
    if backend == "fem":
        import fem_reference
        return fem_reference.solve
    import meshfree
    return meshfree.solve


def timing_spread(walls):
    """The noise of a median of repeated wall times: (max - min) / median, without the slowest repeat when
    there are three or more (on a shared machine another job only ever slows a run down, and one slow
    repeat does not move the median)."""
    w = np.sort(np.asarray(walls, dtype=float))
    median = float(np.median(w))
    if median <= 0:
        return 0.0
    if len(w) >= 3:
        w = w[:-1]
    return float((w[-1] - w[0]) / median)


def run_level(prob, overrides, backend, h, repeats, baseline=0.0):
    """Time ``repeats`` pipelines (:data:`PIPELINE`) at spacing ``h`` and measure the last solution.
    Returns (row, timing): sizes and errors (no timings), the medians of the wall times and phases with
    their spread, and the peak memory: the largest RSS high-water mark of a pipeline above ``baseline``
    (the process's resident size once the modules are imported)."""
    from meshfree.exact import error_norms
    from meshfree.results import reset_rss_high_water, rss_high_water_mb
    solve = backend_solve(backend)
    walls, scenes, phases, peaks = [], [], [], []
    result = scene = None
    for _ in range(repeats):
        result = scene = None                      # the previous solve's memory is freed before the next
        reset_rss_high_water()
        t0 = time.perf_counter()
        scene = prob.scene(h, **overrides)
        t1 = time.perf_counter()
        result = solve(scene)
        t2 = time.perf_counter()
        walls.append(t2 - t0)
        scenes.append(t1 - t0)
        phases.append(result.stats["timings"])
        peaks.append(max(0.0, rss_high_water_mb() - baseline))
    pts, w = prob.quadrature(scene)
    e = error_norms(result, prob.u, prob.strain, prob.c, pts, w)
    st = result.stats
    row = {"n_nodes": int(st["n_nodes"]), "dofs": int(st["dofs"]), "nnz": int(st["nnz"]),
           "n_quadrature": int(st["n_quadrature"]), "l2": float(e["l2"]), "energy": float(e["energy"])}
    median = float(np.median(walls))
    timing = {"seconds": median, "spread": timing_spread(walls),
              "repeats": len(walls), "t_scene": float(np.median(scenes)),
              **{f"t_{k}": float(np.median([p[k] for p in phases])) for k in phases[0]},
              "peak_mb": float(max(peaks))}
    return row, timing


def stop_reason(errors, nnz, h, h_next, dim, finest, budget, stall):
    """Why a chain stops after a level with energy errors ``errors`` so far (this level last) and ``nnz``
    matrix nonzeros at spacing ``h`` (None: go on): it reached ``finest``; its error stalled (above
    ``stall`` times the error two levels before); or the next level (spacing ``h_next``) would have more
    than ``budget`` nonzeros, predicted as nnz (h / h_next)^dim."""
    if errors[-1] <= finest:
        return "reached the finest target"
    if len(errors) >= 3 and errors[-1] > stall * errors[-3]:
        return "stalled"
    if h_next is not None and nnz * (h / h_next) ** dim > budget:
        return "budget"
    return None


def run_chain(task):
    """One configuration on one problem, level by level (:func:`level_spacings`) until it stops. Returns
    (rows, timing rows, chain summary). A failed level is a row (failed, reason) and ends the chain."""
    cfg, problem, config, overrides, repeats, quick, kind = task
    prob = problems.build(problem, cfg, CACHE)
    compared = kind == "compared"
    hs = level_spacings(cfg, problem, prob.dim, quick, compared and not quick)
    finest = min(epsilons_of(cfg, problem))
    budget = budget_nnz(cfg, prob.dim)
    stall = float(cfg["refinement"]["stall_reduction"])
    rows, timings, stop = [], [], None
    backend_solve(backend_of(config))
    baseline = _current_rss_mb()              # memory of the process with its modules, before any solve
    if repeats > 1:          # untimed warm-up at the coarsest level (first calls, compiled forms), so
        try:                 # that the spread of the repeats is the machine's noise, not a cold start
            run_level(prob, overrides, backend_of(config), hs[0], 1)
        except Exception:    # the level itself records the failure below
            pass
    for level, h in enumerate(hs):
        key = {"problem": problem, "config": config, "level": level}
        row = dict(key, set=kind, backend=backend_of(config), spacing=h)
        start = time.perf_counter()
        try:
            sizes, timing = run_level(prob, overrides, row["backend"], h, repeats, baseline)
        except Exception as exc:  # a failed run is a result: record why, keep the table finite
            row.update(n_nodes=0, dofs=0, nnz=0, n_quadrature=0, l2=1.0, energy=1.0, failed=True,
                       reason=f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}")
            rows.append(row)
            timings.append(dict(key, seconds=time.perf_counter() - start, spread=0.0, repeats=0))
            stop = "failed"
            break
        row.update(sizes, failed=False, reason="")
        rows.append(row)
        timings.append(dict(key, **timing))
        if not compared:
            continue
        stop = stop_reason([r["energy"] for r in rows], row["nnz"], h, hs[level + 1] if level + 1 < len(hs) else None,
                           prob.dim, finest, budget, stall)
        if stop:
            break
    else:
        stop = "level limit" if compared and not quick else "listed spacings done"
    good = [r for r in rows if not r["failed"]]
    summary = {"problem": problem, "config": config, "set": kind, "levels": len(rows), "stop": stop,
               "finest_spacing": rows[-1]["spacing"], "finest_dofs": good[-1]["dofs"] if good else 0,
               "finest_energy": min(r["energy"] for r in good) if good else 1.0}
    return rows, timings, summary


def run_calibration(task):
    """The interface configuration with one interface_beta on the calibration disc at every calibration
    spacing: rows (beta, spacing, dofs, energy, l2)."""
    cfg, config, beta = task
    import meshfree
    from meshfree.exact import error_norms
    prob = problems.bimaterial(cfg, CACHE, p=cfg["calibration"], name="bimaterial_calibration")
    over = dict(overrides_of(cfg, "bimaterial", config), interface_beta=beta)
    rows = []
    for h in cfg["calibration"]["spacings"]:
        scene = prob.scene(float(h), **over)
        result = meshfree.solve(scene)
        e = error_norms(result, prob.u, prob.strain, prob.c, *prob.quadrature(scene))
        rows.append({"config": config, "interface_beta": float(beta), "spacing": float(h),
                     "dofs": int(result.stats["dofs"]), "energy": float(e["energy"]), "l2": float(e["l2"])})
    return rows


def calibrated_beta(calibration):
    """The interface_beta with the smallest mean log energy error over the calibration spacings (the
    first listed on a tie)."""
    scores = {}
    for beta, d in calibration.groupby("interface_beta", sort=False):
        scores[beta] = float(np.mean(np.log(d.energy.to_numpy(float))))
    return min(scores, key=lambda b: (scores[b], list(scores).index(b)))


# ============================================================================ tables
def fitted_rates(runs):
    rows = []
    for (prob, config), d in runs[~runs.failed].groupby(["problem", "config"], sort=True):
        if len(d) < 3:
            continue
        dim = 3 if prob == "sphere" else 2
        hh = d.dofs.to_numpy(float) ** (-1.0 / dim)          # effective spacing from the DOF count
        rows.append({"problem": prob, "config": config, "set": d.set.iloc[0], "levels": len(d),
                     "rate_energy": np.polyfit(np.log(hh), np.log(d.energy), 1)[0],
                     "rate_l2": np.polyfit(np.log(hh), np.log(d.l2), 1)[0],
                     "finest_energy": float(d.energy.iloc[-1]), "finest_l2": float(d.l2.iloc[-1])})
    return pd.DataFrame(rows, columns=["problem", "config", "set", "levels", "rate_energy", "rate_l2",
                                       "finest_energy", "finest_l2"])


def cost_to_error(costs, errors, eps):
    """(cost, (i, j)) to reach error ``eps`` along a refinement curve: log-log interpolation between the
    cheapest run whose running-best error reaches eps (index j in the input order) and the run before it
    in cost order (i; i == j when the cheapest run already reaches it). (inf, None) if never reached."""
    costs, errors = np.asarray(costs, float), np.asarray(errors, float)
    order = np.argsort(costs, kind="stable")
    t, e = costs[order], errors[order]
    best = np.minimum.accumulate(e)
    if best[-1] > eps:
        return math.inf, None
    k = int(np.argmax(best <= eps))
    if k == 0:
        return float(t[0]), (int(order[0]), int(order[0]))
    if best[k] == best[k - 1]:
        return float(t[k]), (int(order[k]), int(order[k]))
    lt = np.interp(np.log(eps), [np.log(best[k]), np.log(best[k - 1])], [np.log(t[k]), np.log(t[k - 1])])
    return float(np.exp(lt)), (int(order[k - 1]), int(order[k]))


def accuracy_tables(runs, timings, cfg):
    """(dofs_to_accuracy, time_to_accuracy): per problem, epsilon and compared configuration the DOFs and
    matrix nonzeros (interpolated along the chain; -1 when not reached), and the wall time with its spread
    (the larger spread of the two levels interpolated between) and peak memory (inf when not reached)."""
    m = runs.merge(timings, on=["problem", "config", "level"])
    m = m[~m.failed & (m.set == "compared")]
    det, tim = [], []
    for (prob, config), d in m.groupby(["problem", "config"], sort=True):
        d = d.sort_values("level").reset_index(drop=True)
        for eps in epsilons_of(cfg, prob):
            n, _ = cost_to_error(d.dofs, d.energy, eps)
            z, _ = cost_to_error(d.nnz, d.energy, eps)
            s, where = cost_to_error(d.seconds, d.energy, eps)
            mem, _ = cost_to_error(d.peak_mb.clip(lower=1e-3), d.energy, eps)
            reached = bool(np.isfinite(n))
            det.append({"problem": prob, "epsilon": eps, "config": config, "reached": reached,
                        "dofs": n if reached else -1.0, "nnz": z if reached else -1.0})
            spread = max(d.spread.iloc[where[0]], d.spread.iloc[where[1]]) if where else math.inf
            tim.append({"problem": prob, "epsilon": eps, "config": config, "seconds": s, "spread": spread,
                        "peak_mb": mem})
    return pd.DataFrame(det), pd.DataFrame(tim)


COMPARISONS = {"paper_vs_p1": "paper EFGM vs P1", "paper_vs_p2": "paper EFGM vs P2",
               "best_of_two": "best of EFGM's two vs best of FEM's two"}
MEASURES = ("seconds", "dofs", "nnz", "peak_mb")


def comparison_table(det, tim, cfg):
    """One row per (comparison, problem, epsilon, measure): the EFGM and FEM configurations compared, their
    costs, the ratio EFGM / FEM (-1 unless both reached the error), the tie margin (``tie_margin``; for wall
    time the sum of the two spreads if larger; peak memory below ``memory_floor_mb`` counts as that floor) and
    the outcome for EFGM (win, loss, tie; "neither" when
    neither reached the error; a cost not reached is -1). Best of two: each side's cheaper configuration for that measure."""
    floor = float(cfg["tie_margin"])
    cost = det.merge(tim, on=["problem", "epsilon", "config"])
    cost.loc[~cost.reached.astype(bool), list(MEASURES)] = math.inf
    rows = []
    for (prob, eps), d in cost.groupby(["problem", "epsilon"], sort=True):
        d = d.set_index("config")
        roles = roles_of(cfg, prob)
        sides = {"paper_vs_p1": ([roles["paper"]], ["fem_p1"]), "paper_vs_p2": ([roles["paper"]], ["fem_p2"]),
                 "best_of_two": ([roles["linear"], roles["quadratic"]], list(FEM))}
        for comp, (efgm_side, fem_side) in sides.items():
            efgm_side = [c for c in efgm_side if c in d.index]
            fem_side = [c for c in fem_side if c in d.index]
            if not efgm_side or not fem_side:
                continue
            for measure in MEASURES:
                ce = min(efgm_side, key=lambda c: (d.loc[c, measure], efgm_side.index(c)))
                cf = min(fem_side, key=lambda c: (d.loc[c, measure], fem_side.index(c)))
                ve, vf = float(d.loc[ce, measure]), float(d.loc[cf, measure])
                if measure == "peak_mb":          # below the floor the RSS of small runs tells nothing
                    ve, vf = max(ve, float(cfg["memory_floor_mb"])), max(vf, float(cfg["memory_floor_mb"]))
                margin = floor
                if measure == "seconds" and np.isfinite(ve) and np.isfinite(vf):
                    margin = max(floor, float(d.loc[ce, "spread"] + d.loc[cf, "spread"]))
                if np.isfinite(ve) and np.isfinite(vf):
                    reached, ratio = "both", ve / vf
                    result = verdicts.outcome(ratio, margin)
                elif np.isfinite(ve) or np.isfinite(vf):
                    reached, ratio = ("efgm only", 0.0) if np.isfinite(ve) else ("fem only", math.inf)
                    result = verdicts.outcome(ratio, margin)
                else:
                    reached, ratio, result = "neither", math.nan, "neither"
                rows.append({"comparison": comp, "problem": prob, "epsilon": eps, "measure": measure,
                             "efgm_config": ce, "fem_config": cf, "efgm": ve if np.isfinite(ve) else -1.0,
                             "fem": vf if np.isfinite(vf) else -1.0, "reached": reached,
                             "ratio": ratio if reached == "both" else -1.0, "margin": margin, "outcome": result})
    return pd.DataFrame(rows)


def tally_of(comp, comparison, measure):
    """(verdict, text) of one comparison and measure over its (problem, epsilon) cases."""
    d = comp[(comp.comparison == comparison) & (comp.measure == measure)]
    outcomes = [o for o in d.outcome if o != "neither"]
    grade, text = verdicts.summary(outcomes)
    only = [f"{int((d.reached == side).sum())} {who}" for side, who in (("efgm only", "won because only EFGM"),
                                                                       ("fem only", "lost because only FEM"))
            if (d.reached == side).any()]
    if only:
        text += f" ({' and '.join(only)} reached the error within the budget)"
    neither = int((d.outcome == "neither").sum())
    if neither:
        text += f"; {neither} reached by neither"
    return grade, text


# ============================================================================ figure
def figure_pareto(runs, timings, out, cfg):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    m = runs.merge(timings[["problem", "config", "level", "seconds"]], on=["problem", "config", "level"])
    m = m[~m.failed & (m.set == "compared")]
    probs = sorted(m.problem.unique())
    fig, axes = plt.subplots(2, len(probs), figsize=(4.2 * len(probs), 7), squeeze=False)
    for j, prob in enumerate(probs):
        d = m[m.problem == prob]
        roles = roles_of(cfg, prob)
        color = {"fem_p1": "C2", "fem_p2": "C3", roles["quadratic"]: "C1", roles["linear"]: "C4", roles["paper"]: "C0"}
        for config, dd in d.groupby("config", sort=True):
            dd = dd.sort_values("level")
            style = "s-" if config.startswith("fem") else "o-"
            label = config + (" (paper)" if config == roles["paper"] else "")
            axes[0, j].loglog(dd.seconds, dd.energy, style, ms=3, color=color.get(config), label=label)
            axes[1, j].loglog(dd.dofs, dd.energy, style, ms=3, color=color.get(config), label=label)
        axes[0, j].set_title(prob)
        axes[0, j].set_xlabel("wall time of the pipeline, median (s)")
        axes[1, j].set_xlabel("degrees of freedom")
        for ax in axes[:, j]:
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=6)
    axes[0, 0].set_ylabel("relative energy-norm error")
    axes[1, 0].set_ylabel("relative energy-norm error")
    save_figure(fig, out)


# ============================================================================ README and claims
def _num(v, digits=3):
    return f"{v:.{digits}g}" if np.isfinite(v) and v >= 0 else "not reached"


def _outcome_cell(r):
    if r.outcome == "neither":
        return "neither"
    word = {"win": "EFGM", "loss": "FEM", "tie": "**tie**"}[r.outcome]
    if r.reached == "both":
        return f"{r.ratio:.3g} {word}" + (f" (±{100 * r.margin:.0f} %)" if r.outcome == "tie" else "")
    return f"{word} ({r.reached})"


def comparison_lines(comp, tim, comparison):
    """Markdown table of one comparison: per (problem, epsilon) each measure's values and outcome."""
    d = comp[comp.comparison == comparison]
    t = tim.set_index(["problem", "epsilon", "config"])
    lines = ["| problem | epsilon | EFGM (s) | FEM (s) | time ratio | DOFs EFGM / FEM | DOF ratio | nonzeros ratio "
             "| peak memory (MB) EFGM / FEM | memory ratio |", "|---|---|---|---|---|---|---|---|---|---|"]
    for (prob, eps), g in d.groupby(["problem", "epsilon"], sort=True):
        g = g.set_index("measure")
        s, n, z, mem = (g.loc[k] for k in ("seconds", "dofs", "nnz", "peak_mb"))

        def timed(config, value):
            if not (np.isfinite(value) and value >= 0):
                return f"{config}: not reached"
            return f"{config}: {value:.3g} ± {100 * t.loc[(prob, eps, config), 'spread'] / 2:.0f} %"
        lines.append(f"| {prob} | {eps:g} | {timed(s.efgm_config, s.efgm)} | {timed(s.fem_config, s.fem)} | "
                     f"{_outcome_cell(s)} | {_num(n.efgm)} / {_num(n.fem)} | {_outcome_cell(n)} | {_outcome_cell(z)} | "
                     f"{_num(t.loc[(prob, eps, mem.efgm_config), 'peak_mb'], 2)} / "
                     f"{_num(t.loc[(prob, eps, mem.fem_config), 'peak_mb'], 2)} | {_outcome_cell(mem)} |")
    return lines


def claims(comp):
    """The claims.json rows: the paper's EFGM defaults against P1 and against P2 (DOFs, then wall time) and
    the best of two configurations per method (wall time), each graded by :func:`studies.verdicts.grade`."""
    def also(comparison, measures):
        return "; ".join(f"{name}: EFGM cheaper in {tally_of(comp, comparison, m)[1]}" for m, name in measures)
    out = []
    for comparison, fem, note in (("paper_vs_p1", "linear FEM (P1)", ""),
                                  ("paper_vs_p2", "quadratic FEM (P2)", ", not in the paper")):
        grade, text = tally_of(comp, comparison, "dofs")
        out.append({"study": "tradeoff", "claim": "Meshfree reaches the accuracy of FEM with fewer nodes (Conclusion): "
                    f"the paper's EFGM defaults against {fem}{note}", "paper": "stated, not measured",
                    "ours": f"fewer DOFs to the same energy error in {text}; "
                            + also(comparison, (("nnz", "matrix nonzeros"), ("peak_mb", "peak memory"))),
                    "verdict": grade})
        grade, text = tally_of(comp, comparison, "seconds")
        out.append({"study": "tradeoff", "claim": "Meshfree is more efficient than FEM at equal accuracy (Conclusion): "
                    f"wall time, the paper's EFGM defaults against {fem}{note}", "paper": "stated, not measured",
                    "ours": f"faster to the same energy error (the whole pipeline; ratios within the timing noise are "
                            f"ties) in {text}", "verdict": grade})
    grade, text = tally_of(comp, "best_of_two", "seconds")
    out.append({"study": "tradeoff", "claim": "Meshfree is more efficient than FEM at equal accuracy: wall time, the "
                "better of two configurations per method (EFGM linear and quadratic, FEM P1 and P2)",
                "paper": "stated, not measured",
                "ours": f"faster in {text}; " + also("best_of_two", (("dofs", "DOFs"),)), "verdict": grade})
    return out


def headline_lines(comp, tim):
    """The README's first table: per (problem, epsilon) the paper's EFGM defaults against P1 and against P2,
    wall time and DOFs, ties marked."""
    t = tim.set_index(["problem", "epsilon", "config"])
    lines = ["| problem | epsilon | EFGM (paper) s | P1 s | P2 s | time EFGM/P1 | time EFGM/P2 | DOFs EFGM / P1 / P2 "
             "| DOFs EFGM/P1 | DOFs EFGM/P2 |", "|---|---|---|---|---|---|---|---|---|---|"]
    d = comp[comp.comparison.isin(["paper_vs_p1", "paper_vs_p2"]) & comp.measure.isin(["seconds", "dofs"])]
    for (prob, eps), g in d.groupby(["problem", "epsilon"], sort=True):
        g = g.set_index(["comparison", "measure"])
        s1, s2 = g.loc[("paper_vs_p1", "seconds")], g.loc[("paper_vs_p2", "seconds")]
        n1, n2 = g.loc[("paper_vs_p1", "dofs")], g.loc[("paper_vs_p2", "dofs")]

        def timed(config, value):
            if not (np.isfinite(value) and value >= 0):
                return "not reached"
            return f"{value:.3g} ± {100 * t.loc[(prob, eps, config), 'spread'] / 2:.0f} %"
        lines.append(f"| {prob} | {eps:g} | {timed(s1.efgm_config, s1.efgm)} ({s1.efgm_config}) | "
                     f"{timed('fem_p1', s1.fem)} | {timed('fem_p2', s2.fem)} | {_outcome_cell(s1)} | {_outcome_cell(s2)} | "
                     f"{_num(n1.efgm)} / {_num(n1.fem)} / {_num(n2.fem)} | {_outcome_cell(n1)} | {_outcome_cell(n2)} |")
    return lines


def write_readme(out, cfg, runs, chains, rates, det, tim, comp, calibration, beta, quick):
    r = cfg["refinement"]
    g = {(c, m): tally_of(comp, c, m) for c in COMPARISONS for m in ("seconds", "dofs")}
    lead = (f"Rules, fixed before the numbers: a case is a (problem, target energy error) pair; EFGM wins, loses or "
            f"ties it (a cost ratio within {100 * cfg['tie_margin']:g} %, or within the timing noise if larger); ties "
            "are left out and the share of wins grades the claim (`studies/verdicts.py`: holds >= 80 %, mostly holds "
            "60-80 %, mixed, mostly does not hold 20-40 %, does not hold <= 20 %). Every method is refined by the "
            "same rule to the finest target or a common budget of matrix nonzeros, and timed on the same pipeline "
            "(the scene's construction with any meshing, discretisation, assembly, solve) in one worker process. "
            f"**The paper's EFGM defaults against P1: fewer DOFs {g[('paper_vs_p1', 'dofs')][0]} "
            f"({g[('paper_vs_p1', 'dofs')][1]}), faster {g[('paper_vs_p1', 'seconds')][0]} "
            f"({g[('paper_vs_p1', 'seconds')][1]}). Against P2: fewer DOFs {g[('paper_vs_p2', 'dofs')][0]} "
            f"({g[('paper_vs_p2', 'dofs')][1]}), faster {g[('paper_vs_p2', 'seconds')][0]} "
            f"({g[('paper_vs_p2', 'seconds')][1]}). The better of two configurations per method (EFGM linear and "
            f"quadratic, FEM P1 and P2), wall time: {g[('best_of_two', 'seconds')][0]} "
            f"({g[('best_of_two', 'seconds')][1]}).**")
    lines = ["# Speed-accuracy trade-off — generated by `python -m studies.tradeoff`" + (" --quick" if quick else ""), "",
             lead, ""] + headline_lines(comp, tim) + [
             "", "Ratio cells: EFGM / FEM and who is cheaper; **tie**: inside the margin; `efgm only` / `fem only`: only "
             "that method reached the error within the budget. Times: median of the pipeline ± half the spread.", "",
             "## Rules (fixed before the numbers)", "",
             f"- **What each timing includes**: {PIPELINE}. Every level runs {cfg['timing_repeats']} times in a worker "
             "process of its own (spawned, one BLAS thread; two workers share the machine's cores); the time is the "
             "median and the noise is the spread (max - min) / median without the slowest repeat (another job on the "
             "machine only slows a run down), shown as ± half of it.",
             f"- **Ties**: a cost ratio EFGM / FEM within a factor 1 + margin either way is a tie, margin = "
             f"{100 * cfg['tie_margin']:g} % for DOFs, nonzeros and peak memory, and for wall time the larger of "
             f"{100 * cfg['tie_margin']:g} % and the sum of the two spreads. Peak memory is the largest rise of the "
             "process's resident size during a pipeline over its size with the modules imported; below "
             f"{cfg['memory_floor_mb']:g} MB it counts as {cfg['memory_floor_mb']:g} MB. A method that reaches the error when the "
             "other does not wins the case.",
             f"- **Refinement**: every compared configuration runs the problem's listed spacings, then finer levels "
             f"with {r['dofs_factor']:g} x the DOFs each, until a level reaches the finest target error, or the next "
             f"level's predicted matrix nonzeros exceed the common budget ({r['budget_nnz_2d']:g} in 2D, "
             f"{r['budget_nnz_3d']:g} in 3D: the cost measure that does not depend on the machine's load; a DOF "
             "budget would stop P1, whose DOFs are cheap, long before EFGM), or the error stalls (above "
             f"{r['stall_reduction']:g} x its value two levels before); `chains.csv` says which. Targets no method "
             "reaches within the budget are no case.",
             "- **Equal effort**: the headline compares the paper's EFGM defaults (`[roles]` paper: linear basis, "
             "cubic spline, circular supports, dilation 2, the paper's quadrature, penalty 1e3 E/h; on the material "
             "interface the paper's visibility rule) with P1 (the paper's comparison) and, separately, with P2. The "
             "best-of-two claim takes the cheaper of EFGM's two configurations (`[roles]` linear and quadratic) "
             "against the cheaper of FEM's two (P1, P2), per case and measure. The Nitsche stabilisation of the "
             "interface configurations is chosen on a calibration disc, not on the scored one (below).",
             f"- {verdicts.RULE_TEXT} A case is a (problem, target error) pair; pairs that neither method reaches "
             "within the budget are not counted.", ""]
    lines += ["## The paper's EFGM defaults against P1: every measure", ""] + comparison_lines(comp, tim, "paper_vs_p1")
    lines += ["", "## The paper's EFGM defaults against P2: every measure", ""] + comparison_lines(comp, tim, "paper_vs_p2")
    lines += ["", "## Best of two configurations per method", ""] + comparison_lines(comp, tim, "best_of_two")
    lines += ["", "Ratio cells: EFGM / FEM and who is cheaper; **tie** marks a ratio inside the margin; `efgm only` / "
              "`fem only`: only that method reached the error within the budget.", "", "Verdicts:", ""]
    for c in claims(comp):
        lines.append(f"- {c['claim']}: **{c['verdict']}** ({c['ours']}).")
    lines += ["", "## Refinement chains (`chains.csv`)", "", "| problem | config | levels | finest spacing | finest DOFs "
              "| best energy error | stopped by |", "|---|---|---|---|---|---|---|"]
    for _, c in chains[chains.set == "compared"].iterrows():
        lines.append(f"| {c.problem} | {c.config} | {c.levels} | {c.finest_spacing:.4g} | {c.finest_dofs} | "
                     f"{c.finest_energy:.3g} | {c.stop} |")
    if calibration is not None and len(calibration):
        cal = cfg["calibration"]
        lines += ["", "## Calibration of the interface stabilisation (`calibration.csv`)", "",
                  f"On a bimaterial disc other than the scored one (inclusion radius {cal['a']:g}, E1/E2 = "
                  f"{cal['E1']:g}/{cal['E2']:g}, nu {cal['nu1']:g}/{cal['nu2']:g}) at spacings "
                  f"{', '.join(f'{h:g}' for h in cal['spacings'])}: mean log energy error per interface_beta; "
                  f"the smallest, **interface_beta = {beta:g}**, is used by the scored interface configurations.", "",
                  "| config | interface_beta | " + " | ".join(f"h = {h:g}" for h in cal["spacings"]) + " |",
                  "|---|---|" + "---|" * len(cal["spacings"])]
        for (config, b), d in calibration.groupby(["config", "interface_beta"], sort=False):
            lines.append(f"| {config} | {b:g} | " + " | ".join(f"{v:.3g}" for v in d.sort_values("spacing",
                                                                                             ascending=False).energy) + " |")
    lines += ["", "## Fitted convergence rates (`rates.csv`)", "",
              "Slope of log error against log of DOFs^(-1/dim). `sensitivity`: one knob at a time around the paper's "
              "defaults at the listed spacings only, timed once, in no claim.", "",
              "| problem | config | set | levels | energy rate | L2 rate | finest energy | finest L2 |",
              "|---|---|---|---|---|---|---|---|"]
    for _, x in rates.iterrows():
        lines.append(f"| {x.problem} | {x.config} | {x.set} | {x.levels} | {x.rate_energy:.2f} | {x.rate_l2:.2f} | "
                     f"{x.finest_energy:.3g} | {x.finest_l2:.3g} |")
    lines += ["", "Configurations (scene overrides; `fem_pK` is dolfinx degree K):", ""]
    per_problem = {c: p for p, cs in cfg.get("problem_configs", {}).items() for c in cs}
    for config in sorted(set(runs.config)):
        where = f" (only {per_problem[config]})" if config in per_problem else ""
        over = dict(overrides_of(cfg, per_problem.get(config, ""), config))
        if beta is not None and is_interface(over) and "interface_beta" not in over:
            over["interface_beta"] = f"{beta:g} (calibrated)"
        lines.append(f"- `{config}`{where}: " + (", ".join(f"{k} = {v!r}" if not isinstance(v, str) or "calibrated"
                                                            not in v else f"{k} = {v}" for k, v in over.items())
                                                  or "defaults"))
    if "bimaterial" in set(runs.problem):
        lines += ["", "On the bimaterial, shape functions shared across the interface cannot bend there, so EFGM "
                  "without visibility converges at about h^0.5 in energy; `efgm_visibility` (the paper's rule) gives "
                  "each side its own nodes but leaves the sides coupled only through the shared interface nodes, "
                  "which MLS does not interpolate; `efgm_interface*` couple the two sides by symmetric Nitsche terms "
                  "(`meshfree.efgm.interfaces.interface_terms`)."]
    failed = runs[runs.failed]
    lines += ["", f"Failed runs: {len(failed)}" + ("".join(f"\n- {x.problem} {x.config} h={x.spacing:g}: {x.reason}"
                                                      for _, x in failed.iterrows()) if len(failed) else ""),
              "", "Files: `runs.csv` (errors, sizes), `chains.csv`, `dofs_to_accuracy.csv`, `rates.csv`, "
              "`calibration.csv` (byte-reproducible); `timings.csv` (per-level median seconds, spread, per-phase "
              "seconds, peak memory), `time_to_accuracy.csv`, `comparisons.csv` (every case, measure and outcome), "
              "`pareto.png`. Boundary conditions: each backend's natural method (EFGM penalty alpha = 1e3 E/h as in "
              "the paper; FEM strong Dirichlet)."]
    atomic_write_text(out / "README.md", "\n".join(lines) + "\n")


# ============================================================================ configuration checks
PROBLEMS = ("cantilever", "kirsch", "annulus", "bimaterial", "sphere")      # problems.build
RULES = {"epsilons": ["nonempty", "fraction"], "timing_repeats": "count", "tie_margin": "nonnegative",
         "memory_floor_mb": "nonnegative", "quick.timing_repeats": "count",
         "refinement.dofs_factor": "positive", "refinement.budget_nnz_2d": "positive",
         "refinement.budget_nnz_3d": "positive", "refinement.stall_reduction": "positive",
         "refinement.max_levels": "count",
         "problems.*.spacings": ["nonempty", "positive"], "problems.*.p1_extra_spacings": "positive",
         "problems.*.epsilons": ["nonempty", "fraction"],
         "problems.*.E*": "positive", "problems.*.nu*": "poisson",
         "problems.*.a": "positive", "problems.*.b": "positive", "problems.*.L": "positive",
         "problems.*.ri": "positive", "problems.*.ro": "positive",
         "calibration.a": "positive", "calibration.b": "positive", "calibration.E*": "positive",
         "calibration.nu*": "poisson", "calibration.spacings": ["nonempty", "positive"],
         "calibration.interface_betas": ["nonempty", "positive"]}


def check_values(cfg):
    """Values the kind check cannot judge (ConfigError naming the file and key): RULES, known problem
    names, inner radii below outer ones, a dofs_factor above 1, every configuration named in [quick],
    [roles] and [sensitivity] defined, and every configuration's override keys known (their values are
    checked by the scene on each run)."""
    configuration.check_rules(cfg, RULES)
    src = cfg.source
    fail = configuration.ConfigError
    for name, pc in cfg["problems"].items():
        if name not in PROBLEMS:
            raise fail(f"{src}: key problems.{name}: unknown problem; known: {', '.join(PROBLEMS)}")
        for inner, outer in (("ri", "ro"), ("a", "b")):
            if inner in pc and outer in pc and not pc[inner] < pc[outer]:
                raise fail(f"{src}: key problems.{name}.{inner} must be below problems.{name}.{outer}, got "
                           f"{pc[inner]!r} >= {pc[outer]!r}")
    cal = cfg.get("calibration", {})
    if "a" in cal and "b" in cal and not cal["a"] < cal["b"]:
        raise fail(f"{src}: key calibration.a must be below calibration.b, got {cal['a']!r} >= {cal['b']!r}")
    if not cfg["refinement"]["dofs_factor"] > 1:
        raise fail(f"{src}: key refinement.dofs_factor must be > 1, got {cfg['refinement']['dofs_factor']!r}")
    defined = set(cfg["configs"]) | {c for t in cfg.get("problem_configs", {}).values() for c in t}
    for table, names in (("quick", cfg["quick"]["configs"]), ("sensitivity", cfg.get("sensitivity", {}).get("configs", []))):
        for i, name in enumerate(names):
            if name not in defined:
                raise fail(f"{src}: key {table}.configs[{i}]: {name!r} is not a configuration of [configs] or "
                           "[problem_configs]")
    kinds = {name.startswith("fem") for name in cfg["quick"]["configs"]}
    if kinds != {True, False}:
        raise fail(f"{src}: key quick.configs: needs at least one EFGM and one FEM (fem_*) configuration to compare")
    if "default" not in cfg["roles"]:
        raise fail(f"{src}: missing key roles.default")
    for problem, roles in cfg["roles"].items():
        if problem != "default" and problem not in PROBLEMS:
            raise fail(f"{src}: key roles.{problem}: unknown problem; known: default, {', '.join(PROBLEMS)}")
        known = set(cfg["configs"]) | set(cfg.get("problem_configs", {}).get(problem, {}))
        for role in ("paper", "linear", "quadratic"):
            name = roles[role]
            if name not in known or name.startswith("fem"):
                raise fail(f"{src}: key roles.{problem}.{role}: {name!r} is not an EFGM configuration of [configs]"
                           + ("" if problem == "default" else f" or [problem_configs.{problem}]"))
    from meshfree.scene import OVERRIDE_SHORTCUTS
    tables = [("configs", cfg["configs"])] + [(f"problem_configs.{p}", t) for p, t in cfg.get("problem_configs", {}).items()]
    for where, table in tables:
        for name, overrides in table.items():
            for key in overrides:                         # a shortcut or a dotted scene path; values at run time
                if key not in OVERRIDE_SHORTCUTS and "." not in key and "__" not in key:
                    raise fail(f"{src}: key {where}.{name}.{key}: unknown override; shortcuts: "
                               f"{', '.join(sorted(OVERRIDE_SHORTCUTS))} (or a dotted scene key)")


# ============================================================================ main
@configuration.command
def main(argv=None):
    parser = configuration.study_parser("python -m studies.tradeoff", HERE / "config.toml")
    parser.add_argument("--report", action="store_true",
                        help="only rewrite README.md, claims.json and the figure from the existing tables")
    args = parser.parse_args(argv)
    cfg = configuration.load(args.config, HERE / "config.toml",
                             optional=("problems.*", "problems.*.p1_extra_spacings", "problems.*.epsilons",
                                       "configs.**", "problem_configs.**", "roles.*", "calibration.**",
                                       "sensitivity.**"))
    check_values(cfg)
    out = results_dir("tradeoff", args.quick)
    if args.report:
        report_from_tables(out, cfg, args.quick)
        return 0
    start = time.perf_counter()
    probs = list(cfg["problems"])
    if args.quick:
        probs = [p for p in probs if cfg["problems"][p]["quick_spacings"]]
    repeats = int(cfg["quick"]["timing_repeats"] if args.quick else cfg["timing_repeats"])
    calibration, beta = None, None
    context = multiprocessing.get_context("spawn")
    # one process per task: each chain's memory is its own, and no chain inherits another's state (not
    # with --quick, whose few small cases would spend most of their time starting processes)
    fresh = {} if args.quick else {"max_tasks_per_child": 1}
    with configuration.worker_environment(), configuration.process_pool(args.jobs, mp_context=context,
                                                                        **fresh) as pool:
        interface_roles = {c for p in probs for c in chain_configs(cfg, p, args.quick)
                           if backend_of(c) == "efgm" and c in defined_configs(cfg, p)
                           and is_interface(overrides_of(cfg, p, c)) and "interface_beta" not in overrides_of(cfg, p, c)}
        if interface_roles and not args.quick:
            config = "efgm_interface" if "efgm_interface" in interface_roles else sorted(interface_roles)[0]
            tasks = [(cfg, config, float(b)) for b in cfg["calibration"]["interface_betas"]]
            calibration = pd.DataFrame([row for rows in pool.map(run_calibration, tasks) for row in rows])
            beta = calibrated_beta(calibration)
        tasks = []
        for prob in probs:
            first = float(cfg["problems"][prob]["spacings"][0])
            gmsh_file = problems.build(prob, cfg, CACHE).raw(first)["geometry"]["kind"] == "gmsh"
            for kind, names in (("compared", chain_configs(cfg, prob, args.quick)),
                                ("sensitivity", sensitivity_configs(cfg, prob, args.quick))):
                for config in names:
                    if config not in defined_configs(cfg, prob):
                        continue
                    over = pipeline_overrides(cfg, prob, config, beta, gmsh_file)
                    tasks.append((cfg, prob, config, over, repeats if kind == "compared" else 1, args.quick, kind))
        # the 3D and interface chains are the longest: first, so that the pool stays busy to the end
        weight = {"sphere": 0, "bimaterial": 1}
        tasks.sort(key=lambda t: (t[6] != "compared", weight.get(t[1], 2)))
        rows, timing_rows, chain_rows = [], [], []
        for r, t, c in tqdm(pool.map(run_chain, tasks), total=len(tasks), desc="tradeoff", disable=None):
            rows += r
            timing_rows += t
            chain_rows.append(c)
    keys = ["problem", "config", "level"]
    runs = pd.DataFrame(rows).sort_values(keys).reset_index(drop=True)
    timings = pd.DataFrame(timing_rows).sort_values(keys).reset_index(drop=True)
    chains = pd.DataFrame(chain_rows).sort_values(["set", "problem", "config"]).reset_index(drop=True)
    rates = fitted_rates(runs)
    det, tim = accuracy_tables(runs, timings, cfg)
    comp = comparison_table(det, tim, cfg)
    write_csv(runs, out / "runs.csv")
    write_csv(chains, out / "chains.csv")
    write_csv(timings, out / "timings.csv")
    write_csv(rates, out / "rates.csv")
    write_csv(det, out / "dofs_to_accuracy.csv")
    write_csv(tim, out / "time_to_accuracy.csv")
    write_csv(comp, out / "comparisons.csv")
    if calibration is not None:
        write_csv(calibration, out / "calibration.csv")
    write_json(provenance(parameters=dict(cfg, calibrated_interface_beta=beta), timestamp=False),
               out / "provenance.json")
    report_from_tables(out, cfg, args.quick)
    write_json({"seconds": time.perf_counter() - start, "jobs": args.jobs}, out / "timings.json")
    return 0


def report_from_tables(out, cfg, quick):
    """README.md, claims.json and pareto.png from the tables in ``out`` (as written: a full run and
    ``--report`` give the same files) and the calibrated interface_beta in provenance.json."""
    import json
    if not (out / "comparisons.csv").exists():
        raise configuration.ConfigError(f"{out}: no tables to report from (run the study first)")

    def read(name):
        return pd.read_csv(out / name, keep_default_na=False, na_values=[""])
    runs, chains, rates = read("runs.csv"), read("chains.csv"), read("rates.csv")
    runs["failed"] = runs.failed.astype(str) == "True"
    runs["reason"] = runs.reason.fillna("").astype(str)
    timings, det, tim, comp = read("timings.csv"), read("dofs_to_accuracy.csv"), read("time_to_accuracy.csv"), \
        read("comparisons.csv")
    det["reached"] = det.reached.astype(str) == "True"
    calibration = read("calibration.csv") if (out / "calibration.csv").exists() else None
    beta = json.loads((out / "provenance.json").read_text())["parameters"].get("calibrated_interface_beta")
    figure_pareto(runs, timings, out / "pareto", cfg)
    write_readme(out, cfg, runs, chains, rates, det, tim, comp, calibration, beta, quick)
    write_json(claims(comp), out / "claims.json")
