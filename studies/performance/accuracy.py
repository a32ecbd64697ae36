"""Time to accuracy, everything included, EFGM against dolfinx P1 on its fastest path: the Timoshenko
cantilever and the trade-off study's problems with exact solutions; the time to a target (measured, or
extrapolated a bounded distance), the EFGM / FEM ratios or their bounds, and their text."""

import tomllib

import numpy as np
import pandas as pd

import meshfree
from meshfree import solvers
from meshfree.exact import error_norms, timoshenko_cantilever
from meshfree.scene.geometry import Box
from studies.output import REPO

from .common import cantilever
from .linear_solvers import petsc_cg_gamg

# a time to accuracy is extrapolated to at most this many times the finest run's DOFs (config key
# max_extrapolation of [accuracy] and [problems]); beyond it only a bound is reported
MAX_EXTRAPOLATION = 10.0


# ----------------------------------------------------------------------------- time to accuracy
class CantileverErrors:
    def __init__(self):
        scene = cantilever(1.0)
        self.u, stress = timoshenko_cantilever()
        self.c = scene.materials["all"].stiffness(None)
        S = np.linalg.inv(self.c)
        self.strain = lambda p: stress(p) @ S.T
        self.pts, self.w = Box([0.0, -6.0], [48.0, 12.0]).conforming_quadrature(0.5, 5)

    def __call__(self, result, scene=None):
        e = error_norms(result, self.u, self.strain, self.c, self.pts, self.w)
        return e["energy"], e["l2"]


def fem_amg_solve(scene):
    """FEM with CG + GAMG: the same model and system as fem_reference.solve, solved iteratively with the
    rigid-body modes as near-null space (plain GAMG if that does not converge); the FEM's multigrid path."""
    import fem_reference
    model = fem_reference.discretize(scene)
    A, b = model.system()
    x = solvers.amg_cg_solve(A, b, model.nodes, 1e-10)
    return petsc_cg_gamg(A, b) if x is None else x


def accuracy_sweep(bench, name, scenes, errors, targets, repeats=None, max_extrapolation=MAX_EXTRAPOLATION):
    """Time to accuracy, everything included: every (backend, spacing, scene) solved and timed, errors
    from ``errors(result, scene) -> (energy, l2)``; FEM also timed with CG + GAMG and its best solver
    kept. Returns the runs and, per norm, each backend's time to the target and their ratio."""
    import fem_reference
    runs = []
    for backend, h, scene in scenes:
        solve = meshfree.solve if backend == "efgm" else fem_reference.solve
        sec, rep, result = bench.time_solve(lambda: solve(scene), repeats)
        energy, l2 = errors(result, scene)
        st = result.stats
        row = (f"{name}_h{h:g}", backend, st["n_nodes"], st["dofs"], st["nnz"])
        bench.add(*row, "total_direct", sec, rep)
        best, solver = sec, "direct"
        if backend == "fem":
            gsec, grep, _ = bench.time(lambda: fem_amg_solve(scene), st["dofs"], repeats=repeats)
            bench.add(*row, "total_cg_gamg", gsec, grep)
            if gsec < sec:
                best, solver = gsec, "cg_gamg"
        bench.add(*row, "total_best", best, rep)
        runs.append(dict(backend=backend, spacing=h, dofs=st["dofs"], seconds=best, solver=solver,
                         energy=energy, l2=l2))
    runs = pd.DataFrame(runs)
    out = {"runs": runs.to_dict(orient="records"), "targets": targets}
    for norm, target in targets.items():
        t = {b: time_to(runs[runs.backend == b], norm, target, max_extrapolation) for b in ("efgm", "fem")}
        out[f"{norm}_time_to_target"] = t
        out[f"{norm}_ratio_efgm_over_fem"] = time_ratio(t)
        out[f"{norm}_ratio_bound"] = ratio_bound(t)
        out[f"{norm}_common"] = common_accuracy(runs, norm)
    return out


def common_accuracy(runs, norm):
    """The finest accuracy in ``norm`` that both backends reach within their runs (the larger of their
    smallest errors), each one's least time to it and the EFGM / FEM ratio: a measured ratio (no
    extrapolation) where a fixed target is out of one backend's reach."""
    finest = {b: float(runs[runs.backend == b][norm].min()) for b in ("efgm", "fem")}
    target = max(finest.values())
    if not np.isfinite(target):
        return {"target": None, "finest": finest, "time_to_target": None, "ratio_efgm_over_fem": None}
    t = {b: time_to(runs[runs.backend == b], norm, target) for b in ("efgm", "fem")}
    return {"target": target, "finest": finest, "time_to_target": t, "ratio_efgm_over_fem": time_ratio(t)}


def common_text(pr, norm):
    """The ratio at the finest accuracy both backends reach, as text."""
    c = pr.get(f"{norm}_common")
    if not c or c["ratio_efgm_over_fem"] is None:
        return "n/a"
    return f"{c['ratio_efgm_over_fem']:.3g} ({norm} {c['target']:.3g})"


def bench_accuracy(cfg, bench, efgm_spacings, fem_spacings):
    scenes = [(b, h, cantilever(h)) for b, hs in (("efgm", efgm_spacings), ("fem", fem_spacings)) for h in hs]
    targets = {"energy": cfg["accuracy"]["energy_target"], "l2": cfg["accuracy"]["l2_target"]}
    return accuracy_sweep(bench, "accuracy", scenes, CantileverErrors(), targets,
                          max_extrapolation=cfg["accuracy"].get("max_extrapolation", MAX_EXTRAPOLATION))


def time_to(runs, norm, target, max_extrapolation=MAX_EXTRAPOLATION):
    """Least time among the runs reaching ``target``; if none does, extrapolate error and time as
    power laws of the DOFs fitted to the three finest runs (marked ``extrapolated``), but at most to
    ``max_extrapolation`` times the finest run's DOFs. Past that (or if the error does not fall) there is
    no estimate: ``seconds`` is None, and ``at_least_seconds`` (the finest run's time, which did not reach
    the target) bounds the time from below."""
    ok = runs[runs[norm] <= target]
    if len(ok):
        best = ok.loc[ok.seconds.idxmin()]
        return {"seconds": float(best.seconds), "dofs": int(best.dofs), "spacing": float(best.spacing),
                "extrapolated": False}
    last = runs.sort_values("dofs").tail(3)
    ld = np.log(last.dofs.to_numpy(float))
    pe = np.polyfit(ld, np.log(last[norm].to_numpy(float)), 1)
    pt = np.polyfit(ld, np.log(last.seconds.to_numpy(float)), 1)
    rec = {"seconds": None, "dofs": None, "spacing": None, "extrapolated": True,
           "error_rate_vs_dofs": float(pe[0]), "time_rate_vs_dofs": float(pt[0]),
           "at_least_seconds": float(last.seconds.iloc[-1])}
    if pe[0] >= 0:                                              # not converging: no estimate
        return rec
    dofs = float(np.exp((np.log(target) - pe[1]) / pe[0]))
    rec["dofs_estimate"] = dofs
    if dofs > max_extrapolation * float(last.dofs.iloc[-1]):   # too far beyond the runs: a bound only
        return rec
    return {**rec, "seconds": float(np.exp(np.polyval(pt, np.log(dofs)))), "dofs": dofs}


def time_ratio(t):
    """EFGM / FEM time to a target (None if either has no estimate)."""
    a, b = t["efgm"]["seconds"], t["fem"]["seconds"]
    return None if a is None or b is None else a / b


def ratio_bound(t):
    """When only one backend has a time to the target: the bound on EFGM / FEM from the other's finest
    run, which did not reach it - (">", value) if EFGM has no estimate, ("<", value) if FEM has none;
    None otherwise."""
    a, b = t["efgm"], t["fem"]
    if a["seconds"] is None and b["seconds"] is not None:
        return [">", a["at_least_seconds"] / b["seconds"]]
    if b["seconds"] is None and a["seconds"] is not None:
        return ["<", a["seconds"] / b["at_least_seconds"]]
    return None


def time_text(d):
    """A time to accuracy (:func:`time_to`) as text."""
    if d["seconds"] is None:
        far = f", ~{d['dofs_estimate']:.3g} dofs needed" if "dofs_estimate" in d else ", error not falling"
        return f"n/a (> {d['at_least_seconds']:.3g} s{far})"
    return f"{d['seconds']:.3g} s{' (extrapolated)' if d['extrapolated'] else ''} @ {d['dofs']:.0f} dofs"


def ratio_text(pr, norm):
    """The EFGM / FEM ratio of ``pr`` for ``norm`` as text: the ratio, a bound (> or <), or n/a."""
    r, bound = pr[f"{norm}_ratio_efgm_over_fem"], pr.get(f"{norm}_ratio_bound")
    if r is not None:
        return f"{r:.3g}"
    return "n/a" if bound is None else f"{bound[0]} {bound[1]:.3g}"


# ----------------------------------------------------------------------------- other problems
def problem_spacings(pcfg, p, name, quick):
    """(EFGM, P1) spacings of problem ``name``: its trade-off table ``p``'s spacings (P1 also its
    p1_extra_spacings), then this config's ``[problems]`` efgm_extra_spacings / p1_extra_spacings for it;
    --quick: the two coarsest trade-off spacings for both."""
    if quick:
        return p["spacings"][:2], p["spacings"][:2]
    extra = {k: list(pcfg.get(k, {}).get(name, [])) for k in ("efgm_extra_spacings", "p1_extra_spacings")}
    return (list(p["spacings"]) + extra["efgm_extra_spacings"],
            list(p["spacings"]) + list(p.get("p1_extra_spacings", [])) + extra["p1_extra_spacings"])


def bench_problems(pcfg, bench, quick):
    """Time to accuracy, everything included, on the trade-off study's problems with exact solutions
    (studies/tradeoff: Kirsch plate, pressurised annulus, bimaterial disc, 3D spherical shell), measured
    in this run: EFGM in the trade-off configuration ``efgm_configs`` names for the problem (default
    ``efgm``, the paper's defaults) against dolfinx P1 on its fastest path (best of MUMPS and CG + GAMG
    with the rigid-body near-null space) at the same targets as the cantilever."""
    from studies.tradeoff import problems as tp
    from studies.tradeoff.study import overrides_of
    tcfg = tomllib.loads((REPO / "studies" / "tradeoff" / "config.toml").read_text())
    cache = REPO / "results" / "_cache" / "tradeoff"
    targets = {"energy": pcfg["energy_target"], "l2": pcfg["l2_target"]}
    out = {}
    for name in pcfg["quick_names"] if quick else pcfg["names"]:
        prob = tp.build(name, tcfg, cache)
        p = tcfg["problems"][name]
        efgm_h, fem_h = problem_spacings(pcfg, p, name, quick)
        config = pcfg.get("efgm_configs", {}).get(name, "efgm")
        efgm = overrides_of(tcfg, name, config)
        scenes = ([("efgm", h, prob.scene(h).with_overrides(**efgm)) for h in efgm_h]
                  + [("fem", h, prob.scene(h).with_overrides(degree=1)) for h in fem_h])

        def errors(result, scene, prob=prob):
            e = error_norms(result, prob.u, prob.strain, prob.c, *prob.quadrature(scene))
            return e["energy"], e["l2"]

        out[name] = dict(accuracy_sweep(bench, name, scenes, errors, targets, pcfg["repeats"],
                                        pcfg.get("max_extrapolation", MAX_EXTRAPOLATION)), dim=prob.dim,
                         efgm_config=config)
    return out
