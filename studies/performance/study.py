"""Performance benchmark driver: ``python -m studies.performance [--quick]`` (``make bench``).

Writes ``benchmark.csv`` (tidy: case, backend, n_nodes, dofs, nnz, phase, seconds_median, repeats),
``summary.json`` (per-point costs, ratios, time to accuracy, cost per DOF) and ``provenance.json`` to
results/performance (results/_quick/performance with --quick), and prints the ratio table.
Timings are medians over repeats in one process after a warm-up run; ratios compare numbers
measured in the same run (the machine is shared and noisy).
"""

import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp
from scipy.spatial import cKDTree
from tqdm import tqdm

import meshfree
from meshfree import efgm, solvers
from meshfree.efgm import mls, moments, workers
from meshfree.scene import materials
from meshfree.exact import error_norms, timoshenko_cantilever
from meshfree.scene.geometry import Box
from meshfree.provenance import provenance
from studies import config as configuration
from studies.output import REPO, atomic_write_text, published, results_dir, save_figure, write_csv, write_json

HERE = Path(__file__).resolve().parent
CANTILEVER = REPO / "examples" / "cantilever.toml"
COLUMNS = ["case", "backend", "n_nodes", "dofs", "nnz", "phase", "seconds_median", "repeats"]
# a time to accuracy is extrapolated to at most this many times the finest run's DOFs (config key
# max_extrapolation of [accuracy] and [problems]); beyond it only a bound is reported
MAX_EXTRAPOLATION = 10.0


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


def unit_ball(dim):
    return np.pi if dim == 2 else 4.0 / 3.0 * np.pi


# ----------------------------------------------------------------------------- shape functions
def loop_shape_functions(nodes, points, radius):
    """Per-point reference implementation (the baseline): for every point, find its neighbours with
    the k-d tree, build the moment matrix A and B = [w_I p(x_I)], solve, then the gradients. Linear
    basis, cubic weight, circular supports of one radius - the same MLS formulas as meshfree.efgm.mls."""
    tree = cKDTree(nodes)
    dim = nodes.shape[1]
    e0 = np.zeros(dim + 1)
    e0[0] = 1.0
    rows, cols, vals = [], [], [[] for _ in range(dim + 1)]
    for i, x in enumerate(points):
        idx = np.array(sorted(tree.query_ball_point(x, radius)), dtype=np.int64)
        d = x - nodes[idx]
        dist = np.sqrt(np.sum(d * d, axis=1))
        keep = dist < radius
        idx, d, dist = idx[keep], d[keep], dist[keep]
        w, dw_dr = moments.weight_function(dist / radius)
        dw = (np.where(dist > 0, dw_dr / np.where(dist > 0, dist * radius, 1.0), 0.0))[:, None] * d
        P = np.hstack([np.ones((len(idx), 1)), (nodes[idx] - x) / radius])
        B = (w[:, None] * P).T                                   # (n_basis, k)
        A = B @ P
        gamma = np.linalg.solve(A, e0)
        Pg = P @ gamma
        rows.append(np.full(len(idx), i))
        cols.append(idx)
        vals[0].append(w * Pg)
        for k in range(dim):
            dA = (dw[:, k, None] * P).T @ P
            rhs = -dA @ gamma
            rhs[1 + k] += 1.0 / radius
            dg = np.linalg.solve(A, rhs)
            vals[1 + k].append(dw[:, k] * Pg + w * (P @ dg))
    r, c = np.concatenate(rows), np.concatenate(cols)
    shape = (len(points), len(nodes))
    mats = [sp.csr_matrix((np.concatenate(v), (r, c)), shape=shape) for v in vals]
    return mats[0], mats[1:]


def shape_case(case, n_points, rng):
    dim, n = case["dim"], case["nodes"]
    if case["layout"] == "grid":
        side = int(round(n ** (1.0 / dim)))
        ax = np.linspace(0.0, 1.0, side)
        nodes = np.stack(np.meshgrid(*([ax] * dim), indexing="ij"), -1).reshape(-1, dim)
    else:
        nodes = rng.random((n, dim))
    radius = (case["neighbours"] / (len(nodes) * unit_ball(dim))) ** (1.0 / dim)
    margin = 1.05 * radius                                   # every point has a full support
    points = margin + (1 - 2 * margin) * rng.random((n_points, dim))
    return nodes, points, radius


def bench_shape(cfg, bench, n_points, n_loop, rng, threads=1):
    out = {}
    for case in cfg["shape"]["cases"]:
        nodes, points, radius = shape_case(case, n_points, rng)
        name = f"shape_{case['name']}"
        sub = points[:n_loop]

        def threaded():
            with workers.using_threads(threads):
                return mls.shape_functions(nodes, points, radius)

        # the neighbour search on its own: SciPy's compiled k-d tree only counting each point's neighbours
        # (no lists; the least any implementation built on it pays), and the library's search (padded lists)
        fs = {"efgm": lambda: mls.shape_functions(nodes, points, radius),
              "loop": lambda: loop_shape_functions(nodes, sub, radius),
              "kdtree_count": lambda: cKDTree(nodes).query_ball_point(points, radius, return_length=True),
              "search": lambda: mls.find_neighbours(nodes, points, radius)}
        if threads > 1:
            fs["threads"] = threaded
        timed = bench.time_interleaved(fs)
        sec, rep, (Phi, grads) = timed["efgm"]
        n, dim = nodes.shape
        bench.add(name, "efgm", n, n_points, Phi.nnz, "shape_functions", sec, rep)
        lsec, lrep, (lPhi, lgrads) = timed["loop"]
        bench.add(name, "loop", n, n_loop, lPhi.nnz, "shape_functions", lsec, lrep)
        Psub, gsub = mls.shape_functions(nodes, sub, radius)
        diff = max(abs(Psub - lPhi).max(), *(abs(a - b).max() * radius for a, b in zip(gsub, lgrads)))
        ksec, krep, kcount = timed["kdtree_count"]
        bench.add(name, "kdtree_count", n, n_points, int(kcount.sum()), "neighbour_search", ksec, krep)
        ssec, srep, found = timed["search"]
        bench.add(name, "efgm", n, n_points, int(found.mask.sum()), "neighbour_search", ssec, srep)
        out[case["name"]] = {"us_per_point": 1e6 * sec / n_points, "loop_us_per_point": 1e6 * lsec / n_loop,
                             "speedup_vs_loop": (lsec / n_loop) / (sec / n_points),
                             "mean_neighbours": Phi.nnz / n_points, "points": n_points, "nodes": n,
                             "loop_points": n_loop,
                             "max_abs_difference_vs_loop": float(diff),
                             "search_us_per_point": 1e6 * ssec / n_points,
                             "kdtree_count_us_per_point": 1e6 * ksec / n_points,
                             "kdtree_mean_neighbours": float(kcount.mean()),
                             "loop_over_kdtree_count": (lsec / n_loop) / (ksec / n_points)}
        if threads > 1:                      # the library's default on this machine: both cores
            tsec, trep, (tPhi, tgrads) = timed["threads"]
            bench.add(name, f"efgm_{threads}_threads", n, n_points, tPhi.nnz, "shape_functions", tsec, trep)
            same = all(np.array_equal(a.data, b.data) for a, b in zip([tPhi] + tgrads, [Phi] + grads))
            out[case["name"]].update(threads=threads, us_per_point_threads=1e6 * tsec / n_points,
                                     threads_speedup=sec / tsec, threads_bit_identical=bool(same))
    return out


# ----------------------------------------------------------------------------- assembly vs dolfinx
def efgm_model(spacing):
    return efgm.discretize(cantilever(spacing))


def bench_assembly(spacings, bench, threads=1):
    import fem_reference
    from fem_reference import compat
    out = {}
    for h in spacings:
        scene = cantilever(h)
        m = efgm.discretize(scene)
        qpts, qw = m.quadrature
        c = materials.stiffness_at(scene, qpts)
        case = f"assembly_h{h:g}"
        dofs = m.dofs
        s_shape, r1, (Phi, grads) = bench.time(lambda: m.shape(qpts), dofs)
        s_k, r2, K = bench.time(lambda: efgm.stiffness_matrix(grads, c, qw), dofs)
        s_both, r3, _ = bench.time(lambda: efgm.stiffness_matrix(m.shape(qpts)[1], c, qw), dofs)
        s_all, r4, _ = bench.time(lambda: efgm.discretize(scene), dofs)
        if threads > 1:                      # reported: the target compares one thread with dolfinx
            with workers.using_threads(threads):
                s_thr, r7, K_thr = bench.time(lambda: efgm.stiffness_matrix(m.shape(qpts)[1], c, qw), dofs)
            bench.add(case, f"efgm_{threads}_threads", m.n_nodes, dofs, K.nnz, "stiffness_with_shape", s_thr, r7)
        for phase, sec, rep in (("shape_functions", s_shape, r1), ("stiffness_from_gradients", s_k, r2),
                                ("stiffness_with_shape", s_both, r3), ("discretize_all", s_all, r4)):
            bench.add(case, "efgm", m.n_nodes, dofs, K.nnz, phase, sec, rep)
        fm = fem_reference.discretize(scene)
        f_k, r5, KF = bench.time(lambda: compat.assemble_matrix(fm.forms["K"]), fm.dofs)
        f_all, r6, _ = bench.time(lambda: fem_reference.discretize(scene), fm.dofs)
        bench.add(case, "fem", fm.n_nodes, fm.dofs, KF.nnz, "stiffness", f_k, r5)
        bench.add(case, "fem", fm.n_nodes, fm.dofs, KF.nnz, "discretize_all", f_all, r6)
        out[f"h={h:g}"] = {"efgm_dofs": dofs, "fem_dofs": fm.dofs, "efgm_quadrature_points": len(qw),
                           "fem_cells": fm.n_cells, "efgm_nnz": K.nnz, "fem_nnz": KF.nnz,
                           "efgm_stiffness_with_shape_s": s_both, "fem_stiffness_s": f_k,
                           "ratio_stiffness_with_shape": s_both / f_k, "ratio_stiffness_only": s_k / f_k,
                           "ratio_discretize_all": s_all / f_all}
        if threads > 1:
            out[f"h={h:g}"].update(threads=threads, ratio_stiffness_with_shape_threads=s_thr / f_k,
                                   threads_speedup=s_both / s_thr,
                                   threads_bit_identical=bool(np.array_equal(K.data, K_thr.data)
                                                              and np.array_equal(K.indices, K_thr.indices)))
    return out


# ----------------------------------------------------------------------------- linear solvers
def petsc_cg_gamg(A, b, rtol=1e-10):
    """Plain CG + GAMG (PETSc defaults, no near-null space); returns x or None on failure."""
    from meshfree.solvers.petsc import petsc_solve

    def configure(ksp, M, PETSc):
        ksp.setOperators(M)
        ksp.setType("cg")
        ksp.getPC().setType("gamg")
        ksp.setTolerances(rtol=rtol, atol=0.0, max_it=20000)

    return petsc_solve(A, b, configure, accept=lambda reason: reason > 0)


def solver_methods(A, b, splu_max, nodes):
    """The library's two paths (MUMPS; CG + GAMG with the rigid-body modes and SSOR-smoothed levels, as
    meshfree.efgm uses above AMG_MIN_NNZ), CG + GAMG with PETSc's defaults, and SuperLU when small."""
    import scipy.sparse.linalg as spla
    methods = {"mumps": lambda: solvers.mumps_solve(A, b), "cg_gamg_rigid": lambda: solvers.amg_cg_solve(A, b, nodes, 1e-10),
               "petsc_cg_gamg": lambda: petsc_cg_gamg(A, b)}
    if A.shape[0] <= splu_max:
        methods["splu"] = lambda: spla.splu(A.tocsc()).solve(b)
        methods["splu_mmd_symmetric"] = lambda: spla.splu(
            A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True)).solve(b)
    return methods


SOLVER_COLUMNS = ("mumps", "cg_gamg_rigid", "petsc_cg_gamg", "splu")


def bench_solvers(spacings, bench, splu_max):
    out = {}
    for h in spacings:
        m = efgm_model(h)
        A, b = m.system()
        case = f"solver_h{h:g}"
        res = {}
        for name, f in solver_methods(A, b, splu_max, m.nodes).items():
            sec, rep, x = bench.time(f, m.dofs)
            r = np.inf if x is None else float(np.linalg.norm(A @ x - b) / np.linalg.norm(b))
            bench.add(case, "efgm", m.n_nodes, m.dofs, A.nnz, f"solve_{name}", sec, rep)
            res[name] = {"seconds": sec, "relative_residual": r}
        out[f"h={h:g}"] = res
    return out


def bench_zero_energy_check(spacings, bench):
    """What the zero-energy check costs (:func:`meshfree.efgm.check_zero_energy`: two inverse-iteration
    steps with the direct solve's factorisation and the difference energy over K's entries): the solve
    phase of meshfree.solve on the cantilever with the check (default) and without
    (``solver.zero_energy_ratio = 0``), interleaved in one run; medians."""
    out = {}
    for h in spacings:
        scenes = {"checked": cantilever(h), "unchecked": cantilever(h).with_overrides(solver__zero_energy_ratio=0)}
        phase = {k: [] for k in scenes}

        def run(k):
            r = meshfree.solve(scenes[k])
            phase[k].append(r.stats["timings"]["solve"])
            return r
        timed = bench.time_interleaved({k: (lambda k=k: run(k)) for k in scenes})
        r = timed["checked"][2]
        sec = {k: float(np.median(v[1:])) for k, v in phase.items()}      # the warm-up run left out
        for k, v in sec.items():
            bench.add(f"zero_energy_check_h{h:g}", "efgm", r.stats["n_nodes"], r.stats["dofs"], r.stats["nnz"],
                      f"solve_{k}", v, len(phase[k]) - 1)
        out[f"h={h:g}"] = {"dofs": r.stats["dofs"], "solver": r.stats["solver"]["solver"],
                           "ratio": r.stats["zero_energy_ratio"], "solve_checked_s": sec["checked"],
                           "solve_unchecked_s": sec["unchecked"],
                           "overhead_percent": 100 * (sec["checked"] / sec["unchecked"] - 1)}
    return out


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


# ----------------------------------------------------------------------------- cost per DOF
WORKER = """
import json, sys, time
import numpy as np
import meshfree
from meshfree.results import reset_rss_high_water
def scene_at(h):
    return meshfree.Scene.from_toml({path!r}).with_overrides(spacing=h, **{overrides!r})
scene, small = scene_at({h!r}), scene_at({warm_h!r})
meshfree.solve(small)                          # warm-up at a small size: imports, first calls
try:                                           # PETSc's initialisation (~0.35 s), which a warm-up small enough
    from petsc4py import PETSc                 # for SuperLU (the 3D block at h = 0.5) skips
except ImportError:
    pass
def reference(n=3):                            # the small solve again: this process's speed of the moment
    out = []
    for _ in range(n):
        t = time.perf_counter()
        dofs = meshfree.solve(small).stats["dofs"]
        out.append(time.perf_counter() - t)
    return dofs, out
ref_dofs, ref = reference()
repeats = {reps}                               # solves after the first one at this size
runs, peak = [], None
reset_rss_high_water()
loaded = set(sys.modules)
for i in range(1 + repeats):
    t = time.perf_counter()
    r = meshfree.solve(scene)
    runs.append(dict(r.stats["timings"], total=time.perf_counter() - t))
    if i == 0:                                 # modules the first solve imported: one-time costs it paid
        first_imports = sorted(set(sys.modules) - loaded)
    stats = {{k: r.stats[k] for k in ("n_nodes", "dofs", "nnz", "n_quadrature", "solver")}}
    del r                                      # freed before the next solve: one solve's memory at a time
    if peak is None:
        # VmHWM: peak RSS of this process image (ru_maxrss would include the forking parent's peak)
        peak = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")][0] / 1024.0
after = reference()[1]                         # recorded only: after a large solve it can run slower
median = lambda rs: {{k: float(np.median([x[k] for x in rs])) for k in rs[0]}}
print(json.dumps({{"timings": median(runs[1:]), "timings_first": runs[0], **stats, "peak_rss_mb": peak,
                  "first_solve_imports": first_imports,
                  "repeats": len(runs) - 1, "reference": {{"dofs": ref_dofs, "total": float(np.median(ref)),
                                                         "total_after": float(np.median(after))}}}}))
"""


def bench_scaling(spacings, bench, scene=CANTILEVER, large_repeats=3, warmup_spacing=1.0, overrides=None, tag=""):
    """Cost per DOF of one EFGM solve of the scene file ``scene`` at each spacing, everything included,
    each size in its own process. Every process
    first solves the problem once at ``warmup_spacing`` (small) and imports petsc4py, so that one-time
    costs (imports, PETSc initialisation, first calls: ~1 s, 2x the discretize phase at 3e5 DOFs when
    timed cold) are not charged to any size; each record lists the modules its first timed solve
    imported (``first_solve_imports``, empty when the warm-up covered them). Then it solves at its size
    once ("first": a user's single solve, which touches fresh memory) and again, ``bench.repeats``
    times up to ``single_above_dofs`` DOFs and ``large_repeats`` times above ("repeated": the median; memory recycled within the process, as in a time loop or a sweep:
    a flatness figure rests on every size's median, not on one sample of the largest). Both are
    recorded at every size, so the two flatness figures each compare like with like. Each process also
    times the small solve 3 times before its runs (the reference: median), so that each size's cost can
    be divided by its own process's reference, a ratio measured in one process, which the host's speed
    drift between processes (minutes apart) does not move. It times it 3 times after them too
    (``total_after``, recorded, not used): after a 1.2e6-DOF solve the small one ran up to 30 % slower in
    the same process, which would flatter the large sizes. ``overrides`` (scene keys, e.g.
    ``{"solver__method": "cg"}``) apply to every solve of the process; ``tag`` marks its benchmark cases."""
    out = []
    scene = Path(scene) if Path(scene).is_absolute() else REPO / scene
    name = meshfree.Scene.from_toml(scene).name
    for h in spacings:
        at = meshfree.Scene.from_toml(scene).with_overrides(spacing=h)
        dofs = len(at.node_positions()) * at.dim
        reps = bench.repeats if dofs <= bench.single_above else large_repeats
        code = WORKER.format(path=str(scene), h=float(h), warm_h=float(warmup_spacing), reps=reps,
                             overrides=dict(overrides or {}))
        proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
        if proc.returncode != 0:
            out.append({"spacing": h, "error": proc.stderr.strip().splitlines()[-1:]})
            continue
        rec = json.loads(proc.stdout.strip().splitlines()[-1])
        case = f"scaling_{name}{tag}_h{h:g}"
        for suffix, key, n in (("", "timings", rec["repeats"]), ("_first", "timings_first", 1)):
            for phase, sec in rec[key].items():
                bench.add(case + suffix, "efgm", rec["n_nodes"], rec["dofs"], rec["nnz"], phase, sec, n)
        rec["spacing"] = h
        rec["us_per_dof"] = {k: 1e6 * v / rec["dofs"] for k, v in rec["timings"].items()}
        rec["us_per_dof_first"] = {k: 1e6 * v / rec["dofs"] for k, v in rec["timings_first"].items()}
        rec["reference_us_per_dof"] = 1e6 * rec["reference"]["total"] / rec["reference"]["dofs"]
        out.append(rec)
    return out


def bench_scaling_one_solver(scaling, spacings, bench, scene, warmup_spacing, method="cg"):
    """The 3D cost per DOF with one solver at every size: the sizes of ``scaling`` (a bench_scaling run
    with the default "auto" policy) whose solve did not run ``method`` again with ``solver.method`` =
    ``method`` (CG + aggregation, what "auto" picks from AMG_TRY_NNZ_3D nonzeros), the others as they
    were: the scaling of one algorithm, apart from the policy's switch of solver. Reported, not judged."""
    ran = {r["spacing"]: r for r in scaling if "error" not in r}
    redo = [h for h in spacings if h in ran and not ran[h]["solver"]["solver"].startswith(method)]
    again = {r["spacing"]: r for r in bench_scaling(redo, bench, scene, warmup_spacing=warmup_spacing,
                                                     overrides={"solver__method": method}, tag=f"_{method}")}
    return [again.get(h, ran.get(h)) for h in spacings if h in again or h in ran]


def flatness(scaling, key="us_per_dof"):
    """Spread of the total cost per DOF (``key``: repeated solves, or ``us_per_dof_first``) over the
    sizes: max / min and the +-% about their mid-range; the same for the cost per DOF divided by each
    process's reference cost per DOF (``normalised_*``)."""
    ok = [r for r in scaling if "error" not in r]
    if not ok:
        return None
    v = [r[key]["total"] for r in ok]
    rel = [r[key]["total"] / r["reference_us_per_dof"] for r in ok]
    lo, hi = min(v), max(v)
    return {"min_us_per_dof": lo, "max_us_per_dof": hi, "max_over_min": hi / lo,
            "plus_minus_percent": 100 * (hi - lo) / (hi + lo),
            "normalised_max_over_min": max(rel) / min(rel),
            "normalised_plus_minus_percent": 100 * (max(rel) - min(rel)) / (max(rel) + min(rel))}


MEMORY_PROBE = """
import json, time, numpy as np
n = {n}
def fill():
    a = np.empty(n)
    t = time.perf_counter()
    a.fill(1.0)
    return a, 8 * n / 1e9 / (time.perf_counter() - t)
a, f1 = fill()
b, f2 = fill()                 # more fresh memory while the first block is alive
del a, b
c, r1 = fill()                 # memory this process has just freed
del c
d, r2 = fill()
print(json.dumps({{"fresh_gb_per_s": min(f1, f2), "recycled_gb_per_s": float(np.median([r1, r2])), "gb": 8 * n / 1e9}}))
"""


def memory_touch(gib=1.0):
    """Write rates (GB/s) of this machine for memory new to a process and for memory it has just freed,
    measured in a fresh process: the cost a solve pays per byte of its peak on first touch. On a VM that
    hands freed memory back to its host (free page reporting), new memory can be 10x slower."""
    code = MEMORY_PROBE.format(n=int(gib * (1 << 30)) // 8)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- Kalman scene
def bench_kalman(bench):
    """State-space build (Eq. 21-25), one filter pass and one filter + RTS smoother pass (the Kalman study's
    run: one forward pass for both) of the 66-node Kalman scene, per backend."""
    import tomllib as _toml
    from meshfree.tracking import statespace
    from studies.kalman import grid as kg
    from studies.kalman import model as km
    kcfg = _toml.loads((REPO / "studies" / "kalman" / "config.toml").read_text())
    truth, _, _ = km.ground_truth(kcfg, REPO / "results" / "_cache", np.zeros((1, 2)))
    nodes = km.plate_nodes(kcfg)
    edge = km.edge_node_index(kcfg, nodes)
    sigma2 = kg.noise_variance(truth[:, edge, :], kcfg["measurement"]["snr_db"])
    y = kg.measurements(truth, edge, sigma2, kcfg["seed"])
    dt = float(km.frame_times(kcfg)[1])
    out = {}
    for method in ("efgm", "fem"):
        fm = km.FilterModel(kcfg, method, True)
        m = fm.model
        Kt = (m.K + m.Kb).tocsr()
        s_ss, rep, _ = bench.time(lambda: statespace.discretize(m.M, m.C, Kt, dt, process_noise=1.0))
        s_f, rep_f, _ = bench.time(lambda: fm.filter(y, kcfg, sigma2, 1e-3))
        s_fs, rep_fs, _ = bench.time(lambda: fm.run(y, kcfg, sigma2, 1e-3))
        size = (len(m.nodes), m.K.shape[0], m.K.nnz)
        bench.add("kalman_66_nodes", method, *size, "statespace", s_ss, rep)
        bench.add("kalman_66_nodes", method, *size, "filter", s_f, rep_f)
        bench.add("kalman_66_nodes", method, *size, "filter_and_smoother", s_fs, rep_fs)
        out[method] = {"statespace_s": s_ss, "filter_s": s_f, "filter_and_smoother_s": s_fs,
                       "dofs": int(m.K.shape[0])}
    return out


# ----------------------------------------------------------------------------- report
def ratio_table(summary):
    lines = ["", "Performance (EFGM vs per-point loop and vs dolfinx P1; same run)", ""]
    shape = summary["shape"]
    threads = max((s.get("threads", 1) for s in shape.values()), default=1)
    more = f"{f'{threads} threads':>12}" if threads > 1 else ""
    lines.append(f"{'shape functions':<22}{'us/point':>10}{'loop us/pt':>12}{'speed-up':>10}{'nbrs':>7}{more}"
                 f"{'search':>9}{'kd count':>10}{'loop/kd':>9}")
    for name, s in shape.items():
        extra = f"{s['us_per_point_threads']:>12.2f}" if "us_per_point_threads" in s else ""
        if "kdtree_count_us_per_point" in s:
            extra += (f"{s['search_us_per_point']:>9.2f}{s['kdtree_count_us_per_point']:>10.2f}"
                      f"{s['loop_over_kdtree_count']:>8.0f}x")
        lines.append(f"{name:<22}{s['us_per_point']:>10.2f}{s['loop_us_per_point']:>12.1f}"
                     f"{s['speedup_vs_loop']:>9.0f}x{s['mean_neighbours']:>7.1f}{extra}")
    if any("kdtree_count_us_per_point" in s for s in shape.values()):
        lines.append("  (search: meshfree.efgm.mls.find_neighbours alone; kd count: scipy cKDTree build + "
                     "query_ball_point(return_length=True), counts only, one thread)")
    asm_threads = max((a.get("threads", 1) for a in summary["assembly"].values()), default=1)
    more = f"{f'K+shape, {asm_threads} thr':>17}" if asm_threads > 1 else ""
    lines += ["", f"{'assembly (EFGM/FEM)':<22}{'dofs':>8}{'K+shape':>10}{'K only':>9}{'discretize':>12}{more}"]
    for name, a in summary["assembly"].items():
        extra = (f"{a['ratio_stiffness_with_shape_threads']:>16.1f}x"
                 if "ratio_stiffness_with_shape_threads" in a else "")
        lines.append(f"{name:<22}{a['efgm_dofs']:>8}{a['ratio_stiffness_with_shape']:>9.1f}x"
                     f"{a['ratio_stiffness_only']:>8.1f}x{a['ratio_discretize_all']:>11.1f}x{extra}")
    acc = summary["accuracy"]
    lines += ["", "time to accuracy (everything included; FEM: best of MUMPS direct and CG+GAMG)"]
    for norm in ("energy", "l2"):
        t = acc[f"{norm}_time_to_target"]
        lines.append(f"  {norm} <= {acc['targets'][norm]:g}: EFGM {time_text(t['efgm'])}, FEM {time_text(t['fem'])}, "
                     f"ratio {ratio_text(acc, norm)}")
    configs = {n: pr.get("efgm_config", "efgm") for n, pr in summary.get("problems", {}).items()}
    named = ", ".join(f"{n}: {c}" for n, c in configs.items() if c != "efgm")
    lines += ["", "other problems, time to accuracy (EFGM default" + (f", {named}" if named else "")
              + " vs dolfinx P1, best solver; * extrapolated)"]
    for name, pr in summary.get("problems", {}).items():
        cells = []
        for norm in ("energy", "l2"):
            t = pr[f"{norm}_time_to_target"]
            star = lambda d: "*" if d["extrapolated"] else ""
            sec = lambda d: "n/a" if d["seconds"] is None else f"{d['seconds']:.3g} s{star(d)}"
            cells.append(f"{norm} <= {pr['targets'][norm]:g}: EFGM {sec(t['efgm'])} / FEM {sec(t['fem'])} = "
                         + ratio_text(pr, norm))
        lines.append(f"  {name:<11}" + "; ".join(cells))
        common = []
        for norm in ("energy", "l2"):
            c = pr.get(f"{norm}_common")
            if c and c["ratio_efgm_over_fem"] is not None:
                t = c["time_to_target"]
                common.append(f"{norm} <= {c['target']:.3g}: EFGM {t['efgm']['seconds']:.3g} s / FEM "
                              f"{t['fem']['seconds']:.3g} s = {c['ratio_efgm_over_fem']:.3g}")
        if common:
            lines.append(f"  {'':<11}at the finest accuracy both reach: " + "; ".join(common))
    lines += ["", f"{'solvers (EFGM K+Kb)':<22}" + "".join(f"{k:>20}" for k in SOLVER_COLUMNS)]
    for name, s in summary["solvers"].items():
        lines.append(f"{name:<22}" + "".join(f"{s[k]['seconds']:>19.3f}s" if k in s else f"{'-':>20}"
                                             for k in SOLVER_COLUMNS))
    for key, title in (("scaling", "cost per DOF, 2D cantilever"), ("scaling_3d", "cost per DOF, 3D cantilever"),
                       ("scaling_3d_cg", "3D, CG at every size")):
        if key not in summary:
            continue
        lines += ["", f"{title:<28}{'nodes':>9}{'dofs':>9}{'us/dof total':>14}{'(first)':>9}{'(ref)':>8}"
                  f"{'discretize':>12}{'assemble':>10}{'solve':>8}{'peak MB':>9}  solver"]
        for r in summary[key]:
            if "error" in r:
                lines.append(f"  h={r['spacing']:<24g} failed: {r['error']}")
                continue
            u = r["us_per_dof"]
            lines.append(f"  h={r['spacing']:<24g}{r['n_nodes']:>9}{r['dofs']:>9}{u['total']:>14.1f}"
                         f"{r['us_per_dof_first']['total']:>9.1f}{r['reference_us_per_dof']:>8.1f}"
                         f"{u['discretize']:>12.1f}{u['assemble']:>10.1f}"
                         f"{u['solve']:>8.1f}{r['peak_rss_mb']:>9.0f}  {solver_label(r)}")
        for suffix, label in (("", "repeated solves"), ("_first", "first solve")):
            f = summary.get(f"{key}_flatness{suffix}")
            if f:
                lines.append(f"  spread, {label}: {f['min_us_per_dof']:.1f} to {f['max_us_per_dof']:.1f} us/dof, "
                             f"max/min {f['max_over_min']:.2f} (+-{f['plus_minus_percent']:.0f} %); divided by "
                             f"the process's reference solve: max/min {f['normalised_max_over_min']:.2f} "
                             f"(+-{f['normalised_plus_minus_percent']:.0f} %)")
    z = summary.get("zero_energy_check")
    if z:
        lines += ["", "zero-energy check (solve phase of meshfree.solve, cantilever): checked / unchecked"]
        for name, c in z.items():
            lines.append(f"  {name:<10}{c['dofs']:>8} dofs  {c['solve_checked_s']:.3f} s / {c['solve_unchecked_s']:.3f} s "
                         f"({c['overhead_percent']:+.0f} %; {c['solver']}, ratio {c['ratio']:.2g})")
    m = summary.get("memory_touch")
    if m:
        lines += ["", f"memory write rate of this machine: new to a process {m['fresh_gb_per_s']:.2f} GB/s, "
                      f"just freed by it {m['recycled_gb_per_s']:.2f} GB/s ({m['gb']:.1f} GB blocks)"]
    lines += ["", "Kalman 66-node scene: state-space build / one filter pass / one filter + RTS smoother pass"]
    for method, k in summary.get("kalman", {}).items():
        lines.append(f"  {method:<6}{k['statespace_s']:.3f} s / {k['filter_s']:.3f} s / "
                     f"{k['filter_and_smoother_s']:.3f} s ({k['dofs']} dofs)")
    return "\n".join(lines) + "\n"


def targets(summary):
    """The issue's targets against this run: rows (target, measured, met)."""
    rows = []
    shape = summary["shape"]
    # the issue's machine has 2 cores: judged on the library's default threads (both cores) when that
    # was timed, with the one-thread time beside; the loop ratio compares one thread with one thread
    for dim, limit in ((2, 3.0), (3, 15.0)):
        cases = {k: v for k, v in shape.items() if k.startswith(f"{dim}d")}
        best = {k: v.get("us_per_point_threads", v["us_per_point"]) for k, v in cases.items()}
        threads = max(v.get("threads", 1) for v in cases.values())
        how = f" ({threads} threads; 1 thread: " + ", ".join(f"{v['us_per_point']:.2f}" for v in cases.values()) + ")"
        rows.append((f"shape functions + gradients {dim}D <= {limit:g} us/point",
                     ", ".join(f"{k}: {v:.2f}" for k, v in best.items()) + (how if threads > 1 else ""),
                     max(best.values()) <= limit))
    low = min(v["speedup_vs_loop"] for v in shape.values())
    rows.append(("speed-up over the per-point loop >= 40x (both in one thread)",
                 ", ".join(f"{k}: {v['speedup_vs_loop']:.0f}x" for k, v in shape.items()), low >= 40))
    asm = summary["assembly"]
    worst = max(a["ratio_stiffness_with_shape"] for a in asm.values())
    rows.append(("K assembly (shape functions included) <= 50x dolfinx P1 at equal DOFs",
                 ", ".join(f"{k}: {a['ratio_stiffness_with_shape']:.1f}x" for k, a in asm.items()), worst <= 50))
    acc = summary["accuracy"]
    for norm, limit in (("energy", 0.02), ("l2", 0.05)):
        r = acc[f"{norm}_ratio_efgm_over_fem"]
        rows.append((f"cantilever time to {norm} error {acc['targets'][norm]:g}, EFGM/FEM <= {limit:g}",
                     ratio_text(acc, norm), r is not None and r <= limit))
    for name, pr in summary.get("problems", {}).items():
        ext = any(pr[f"{n}_time_to_target"][b]["extrapolated"] for n in ("energy", "l2") for b in ("efgm", "fem"))
        config = pr.get("efgm_config", "efgm")
        rows.append((f"{name}{'' if config == 'efgm' else f' (EFGM {config})'}: time to energy "
                     f"{pr['targets']['energy']:g} / L2 {pr['targets']['l2']:g}, EFGM/FEM (reported)", " / ".join(ratio_text(pr, n) for n in ("energy", "l2"))
                     + (" (some extrapolated)" if ext else "") + "; at the finest accuracy both reach: "
                     + " / ".join(common_text(pr, n) for n in ("energy", "l2")), None))
    for key, label, top in (("scaling", "2D", 1e6), ("scaling_3d", "3D", 1e5)):
        # judged on the repeated solves (medians); the first solves are one sample per size, which one
        # slow moment of the host moves by 2x at the small end: reported, not judged
        for suffix, how in (("", "repeated solves in one process"),
                            ("_first", "first solve in a fresh process, one sample per size: reported")):
            f = summary.get(f"{key}_flatness{suffix}")
            if not f:
                continue
            ok = [r for r in summary[key] if "error" not in r]
            lo, hi = ok[0]["n_nodes"], ok[-1]["n_nodes"]
            covered = lo <= 1.5e3 and hi >= 0.9 * top          # the target's range, 1e3 to `top` nodes
            rows.append((f"cost per DOF flat within +-30 % ({label}, 1e3 to 1e{int(np.log10(top))} nodes; {how})",
                         f"{f['min_us_per_dof']:.0f} to {f['max_us_per_dof']:.0f} us/DOF (+-{f['plus_minus_percent']:.0f} %; "
                         f"+-{f['normalised_plus_minus_percent']:.0f} % relative to each process's reference solve) "
                         f"over {lo} to {hi} nodes" + ("" if covered else ", short of the target's range"),
                         None if suffix else ((f["plus_minus_percent"] <= 30) if covered
                                              else (False if f["plus_minus_percent"] > 30 else None))))
    f = summary.get("scaling_3d_cg_flatness")
    if f:
        rows.append(("cost per DOF, 3D, CG + aggregation at every size (\"auto\" picks MUMPS below 4e6 nonzeros; "
                     "repeated solves; reported)",
                     f"{f['min_us_per_dof']:.0f} to {f['max_us_per_dof']:.0f} us/DOF "
                     f"(+-{f['plus_minus_percent']:.0f} %; +-{f['normalised_plus_minus_percent']:.0f} % relative to "
                     "each process's reference solve)", None))
    big = [r for r in summary.get("scaling", []) if "error" not in r and r["n_nodes"] >= 900_000]
    if big:
        rows.append(("1e6-node 2D solve fits in 16 GB", f"{big[-1]['n_nodes']} nodes: {big[-1]['peak_rss_mb'] / 1024:.1f} GB peak",
                     big[-1]["peak_rss_mb"] <= 16 * 1024))
    k = summary.get("kalman", {})
    if k:
        # judged on what the target names, a filter pass; the smoother's backward pass is reported beside
        worst = max(v["statespace_s"] + v["filter_s"] for v in k.values())
        rows.append(("Kalman 66-node scene: state space + one filter pass well under 1 s",
                     ", ".join(f"{m}: {v['statespace_s']:.2f} + {v['filter_s']:.2f} s (with the RTS smoother: "
                               f"{v['statespace_s']:.2f} + {v['filter_and_smoother_s']:.2f} s)" for m, v in k.items()),
                     worst < 0.5))
    return rows


def figure(summary, out):
    """Cost per DOF by phase against DOFs (2D, 3D) and error against wall time on every problem."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, key, title in ((axes[0], "scaling", "2D cantilever"), (axes[1], "scaling_3d", "3D cantilever")):
        ok = [r for r in summary.get(key, []) if "error" not in r]
        if not ok:
            continue
        d = np.array([r["dofs"] for r in ok], float)
        for phase, style in (("total", "k-o"), ("discretize", "C0--"), ("assemble", "C1--"), ("solve", "C2--")):
            ax.loglog(d, [r["us_per_dof"][phase] for r in ok], style, label=phase)
        ax.loglog(d, [r["us_per_dof_first"]["total"] for r in ok], "k:^", label="total, first solve")
        ax.set(xlabel="DOFs", ylabel="wall time per DOF (us)", title=f"EFGM cost per DOF, {title}")
        ax.legend(fontsize=8)
    ax = axes[2]
    allp = {"cantilever": summary["accuracy"], **summary.get("problems", {})}
    for i, (name, pr) in enumerate(allp.items()):
        runs = pd.DataFrame(pr["runs"])
        for backend, marker in (("efgm", "o-"), ("fem", "s--")):
            r = runs[runs.backend == backend].sort_values("seconds")
            ax.loglog(r.seconds, r.energy, marker, color=f"C{i}", ms=4,
                      label=f"{name} {'EFGM' if backend == 'efgm' else 'P1'}")
    ax.axhline(summary["accuracy"]["targets"]["energy"], color="0.5", lw=0.8)
    ax.set(xlabel="wall time, everything included (s)", ylabel="relative energy error",
           title="error against time (EFGM solid, dolfinx P1 dashed)")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    save_figure(fig, out / "performance")


def solver_label(run):
    """'mumps', or 'cg_gamg, 16 its' (and ' (CG failed)' on a fallback), from a scaling run's record."""
    sv = run["solver"]
    text = sv["solver"] + (f", {sv['iterations']} its" if sv["iterations"] else "")
    if not sv["fallback"]:
        return text
    spent = sv["fallback_iterations"]
    return text + (f" (CG failed after {spent} its)" if spent else " (CG failed)")


def growth_text(summary, key="scaling"):
    """The cost-per-DOF phases at the ends of each solver's range, from this run's scaling table
    (``key`` "scaling": 2D, "scaling_3d": 3D)."""
    runs = [r for r in summary.get(key, []) if "error" not in r]
    three_d = key == "scaling_3d"
    if not runs:
        return f"- (no {'3D' if three_d else '2D'} scaling runs)"
    rng = lambda rs, k: (f"{min(r['us_per_dof'][k] for r in rs):.0f}-{max(r['us_per_dof'][k] for r in rs):.0f}"
                         if len(rs) > 1 else f"{rs[0]['us_per_dof'][k]:.0f}")
    dofs = lambda rs: f"{min(r['dofs'] for r in rs):.1e} to {max(r['dofs'] for r in rs):.1e} DOFs"
    # grouped by the solver each run recorded (solve_linear's choice, fallbacks included)
    amg = [r for r in runs if r["solver"]["solver"].startswith("cg")]
    direct = [r for r in runs if not r["solver"]["solver"].startswith("cg")]
    if three_d:
        rule = (f"Direct (MUMPS) below {solvers.AMG_TRY_NNZ_3D:.1e} nonzeros, CG + geometric aggregation "
                f"(`meshfree.solvers.aggregation`, rigid-body near-null space) above; below {solvers.AMG_MIN_NNZ_3D:.1e} "
                f"the CG gives up for MUMPS when it projects more than {solvers.CG_GIVE_UP_ITERATIONS} iterations "
                f"(`meshfree.solvers.iterative.give_up_test`).")
    else:
        rule = (f"Direct (MUMPS) below {solvers.AMG_MIN_NNZ:.1e} nonzeros, CG + GAMG (rigid-body near-null space) "
                f"above.")
    lines = [f"- **{'3D' if three_d else 'Solve'}.** {rule} In us/DOF:"]
    for label, rs in (("direct", direct), ("CG + aggregation" if three_d else "CG + GAMG", amg)):
        if rs:
            its = sorted({r["solver"]["iterations"] for r in rs if r["solver"]["iterations"]})
            span = "" if not its else (f" ({its[0]} iterations)" if len(its) == 1
                                       else f" ({its[0]}-{its[-1]} iterations)")
            first = [r["us_per_dof_first"]["total"] for r in rs]
            lines.append(f"  {label}{span}, {dofs(rs)}: solve {rng(rs, 'solve')}, discretize {rng(rs, 'discretize')}, "
                         f"assemble {rng(rs, 'assemble')}, total {rng(rs, 'total')} (first solve "
                         + (f"{min(first):.0f}-{max(first):.0f})." if len(rs) > 1 else f"{first[0]:.0f})."))
    per_row = [r["nnz"] / r["dofs"] for r in runs]
    build = [1e3 * (r["us_per_dof"]["discretize"] + r["us_per_dof"]["assemble"]) / n for r, n in zip(runs, per_row)]
    solve = [1e3 * r["us_per_dof"]["solve"] / n for r, n in zip(runs, per_row)]
    lines.append(f"  Per nonzero of K (rows hold {min(per_row):.0f}-{max(per_row):.0f}, more as the boundary layer "
                 f"thins): discretize + assemble {min(build):.0f}-{max(build):.0f} ns (max/min "
                 f"{max(build) / min(build):.2f}), solve {min(solve):.0f}-{max(solve):.0f} ns (max/min "
                 f"{max(solve) / min(solve):.2f}).")
    return "\n".join(lines)


def loop_text(summary, target=40.0, per_point=((2, 3.0), (3, 15.0))):
    """Why the loop ratio falls from 2D to 3D, with this run's numbers (one thread). ``per_point``: the
    issue's per-point targets (us), which with ``target`` imply the loop cost the issue presumed."""
    by_dim = {}
    for name, v in summary["shape"].items():
        by_dim.setdefault(name[:2], []).append(v)
    if not {"2d", "3d"} <= set(by_dim):
        return ""
    loop = {d: max(v["loop_us_per_point"] for v in vs) for d, vs in by_dim.items()}
    ours = {d: max(v["us_per_point"] for v in vs) for d, vs in by_dim.items()}
    nbrs = {d: np.mean([v["mean_neighbours"] for v in vs]) for d, vs in by_dim.items()}
    return (f"Why the loop ratio falls in 3D: the loop's cost per point is mostly per-point call overhead (a "
            f"k-d tree query and small solves per point: {loop['2d']:.0f} us in 2D, {loop['3d']:.0f} us in 3D), "
            f"while the vectorised cost grows with the neighbours ({nbrs['2d']:.0f} -> {nbrs['3d']:.0f}; "
            f"{ours['2d']:.2f} -> {ours['3d']:.2f} us per point, one thread). {target:.0f}x in 3D needs "
            f"{loop['3d'] / target:.1f} us per point in one thread. The issue's per-point targets ("
            + ", ".join(f"{lim:g} us in {d}D" for d, lim in per_point)
            + f") taken with {target:.0f}x presume a loop of at least "
            + " and ".join(f"{lim * target:.0f} us per point in {d}D" for d, lim in per_point)
            + f"; this loop costs {loop['2d']:.0f} and {loop['3d']:.0f} us. In a phase split of the 3D scattered case "
            "(timers around each phase, 2026-12-22, one thread, 1e5 points, 20000 nodes, 12.8 us per point) the "
            "vectorised evaluation alone (weights, moment matrices, solves, gradients) took ~36 % (~4.6 us), the "
            "neighbour search (candidate runs 13 %, distances and sorted rows 31 %) ~44 % (~5.7 us), the chunks' "
            "gathers and scatters into CSR order ~16 %: the neighbour search alone uses the whole budget. Tried "
            "on the way there (same process, interleaved, 2026-12-22): per-candidate gathers with take on intp "
            "indices (kept: 1.09-1.13x) and running sums instead of repeats (kept: 1.04x), evaluation jobs of several search "
            "blocks so rows grouped by count pad less (kept: 1 thread 1.01-1.07x, 2 threads 1.07-1.19x); the "
            "padded arrays stored neighbour-major (0.77-1.04x) and the evaluation over stacked basis arrays with "
            "einsum (0.54-0.80x) were slower. A compiled per-point kernel comes closer but in one thread reaches it "
            "only on grid nodes: studies/performance/experiments/compiled_kernel.py (numba 0.56, not a dependency of the "
            "library; the same cell grid and chord cuts, the moments accumulated with the weights, fastmath, one "
            "thread), interleaved with the library and the loop in one process (2026-12-22, medians of 5), ran in "
            "its straightforward form (small arrays for the moment matrix; 6 runs) at 3.1-4.0 / 2.6-3.6 us per "
            "point in 2D (scattered / grid) and 12.8-15.1 / 10.1-10.6 us in 3D: 51-81x the loop in 2D, 15-21x in "
            "3D, where the library made 14-19x. With the 3D moment matrix, its factor and the right-hand sides "
            "in scalars (4 runs) it ran at 8.7-9.3 / 6.6-7.2 us: 23-32x (outputs then allocated by numba, in 4 KB "
            "pages). On both cores (the scalars kernel in "
            "two threads, each on half of the points, writing into one output NumPy allocates, which gets "
            "transparent huge pages; the same entries to the last bit), the experiment's command in the default "
            "environment (2026-12-22, medians of 5, 3 runs) gave 4.4-5.3 / 3.4-3.8 us per point in 3D, 42-46x / "
            "53-59x the loop (191-225 us per point in the same runs), with 6.3-8.3 / 4.0-4.2 us (25-32x / 48-50x) "
            "in one thread on the same outputs; in a slower host phase before (3 runs, medians of 7) two threads took 6.7-7.0 / "
            "4.4-5.3 us, 31-57x / 48-67x against a loop at 210-394 us. So 40x in 3D takes a compiled kernel on "
            "both cores, with little margin on scattered nodes; that is beyond the NumPy/SciPy core the issue "
            "asks for, and the 3D ratio is reported as missed." + kdtree_text(summary, target))


def kdtree_text(summary, target=40.0):
    """The bound SciPy's compiled k-d tree puts on the loop ratio, with this run's numbers."""
    cases = {k: v for k, v in summary["shape"].items() if "kdtree_count_us_per_point" in v}
    if not cases:
        return ""
    each = "; ".join(f"{k} {v['kdtree_count_us_per_point']:.2f} us ({v['loop_over_kdtree_count']:.0f}x the loop; "
                     f"the library's search alone {v['search_us_per_point']:.2f} us)" for k, v in cases.items())
    low = min(v["loop_over_kdtree_count"] for v in cases.values())
    verdict = (f"so no implementation whose neighbour search is SciPy's k-d tree can reach {target:.0f}x on "
               "every case" if low < target else
               f"so the k-d tree alone leaves room for {target:.0f}x on every case in this run")
    return (" Measured in this run: SciPy's compiled k-d tree (cKDTree build and query_ball_point with "
            f"return_length, one thread), only counting each point's neighbours (no lists, no shape functions): "
            f"{each}; the lowest is {low:.0f}x, {verdict}.")


def write_readme(out, summary, cfg):
    rows = targets(summary)
    mark = {True: "yes", False: "no", None: "-"}
    table = "\n".join(f"| {t} | {m} | {mark[ok]} |" for t, m, ok in rows)
    quick = " (quick mode: small sizes, not the targets' sizes)" if summary["quick"] else ""
    growth_2d = growth_text(summary)
    growth_3d = growth_text(summary, "scaling_3d")
    m = summary.get("memory_touch")
    memory_text = ("(not measured in this run)" if not m else
                   f"This machine writes memory new to a process at {m['fresh_gb_per_s']:.2f} GB/s and memory the "
                   f"process has just freed at {m['recycled_gb_per_s']:.1f} GB/s (this run, {m['gb']:.1f} GB blocks in a "
                   "fresh process). It is a Firecracker VM whose kernel hands freed memory back to the host "
                   "(virtio-balloon free page reporting), so memory a process has not recently used faults in "
                   "through the hypervisor.")
    loop_points = next(iter(summary["shape"].values())).get("loop_points", cfg["shape"]["baseline_points"])
    text = f"""# Performance benchmark{quick}

Generated by `python -m studies.performance` (`make bench`); configuration `studies/performance/config.toml`.
Every timing is the median over repeats in one process after a warm-up (runs above
{cfg['single_above_dofs']} DOFs are timed once, except the cost-per-DOF runs, described below); ratios compare numbers
measured in this run. The machine is shared: absolute times move by tens of percent between runs, ratios much less.

| Target | This run | Met |
|---|---|---|
{table}

The table the run prints (per size: cost per DOF by phase, peak memory, the solver that ran):

```text
{ratio_table(summary).strip()}
```

Files: `benchmark.csv` (tidy: case, backend, n_nodes, dofs, nnz, phase, seconds_median, repeats), `summary.json`
(everything above, with every run's errors), `performance.png/pdf` (cost per DOF by phase; error against time),
`provenance.json`.

What is measured:
- **Shape functions**: `meshfree.efgm.mls.shape_functions` (values and gradients, linear basis, cubic weight, circles)
  against `loop_shape_functions` in `study.py`, a per-point Python loop with the same formulas (k-d tree query,
  moment matrix, solves); the maximum difference between the two is in `summary.json`. The loop (on
  {loop_points} points), the vectorised evaluation, the threaded one and two timings of the neighbour
  search alone (the library's `find_neighbours`, and SciPy's k-d tree only counting) are timed
  interleaved, round by round (one warm-up each, then the median of each over the rounds), so that the host's
  drift moves their ratios less. Every comparison
  (the loop, dolfinx) runs EFGM in one thread; the shape functions are also timed with the library's
  default threads (`meshfree.efgm.mls.threads()`: `MESHFREE_THREADS`, else the cores, at most 4; here
  {summary.get('threads', 1)}), whose entries are the same to the last bit, and the issue's per-point targets
  (2 cores) are judged on that time. The calling thread finds each block's candidate runs (their
  count sizes the next block, as in one thread), worker threads do the rest of each job of blocks. The
  gain is modest and moves with the host: before the jobs of several blocks (2026-12-22, same process,
  medians of 5) 1.13-1.26x in 2D and 3D, with them 1.38x in 2D scattered (2.55 against 1.85 us per
  point). The limit is the GIL between NumPy calls, not the library's structure: two threads each
  evaluating half of the points on their own gained only 1.23-1.37x, where two processes ran side by
  side at full speed each. Splitting the points between this process and one worker process
  (forkserver, results through shared memory) measured 1.46x against 1.29x for two threads in the
  same run (2D scattered); the transfer of the results (page faults of fresh shared memory: ~0.05 of
  0.31 s) takes much of the gain, and worker processes bring start-up, fork-after-MPI and
  user-script import hazards, so the library keeps threads.
  {loop_text(summary)}
- **Assembly**: K of the cantilever with shape functions included, against dolfinx P1 `assemble_matrix` at equal DOFs,
  EFGM in one thread (the target); also with the default threads (reported: the "K+shape, N thr" column;
  `meshfree.efgm.stiffness_matrix` runs its blocks of 2^17 quadrature points in worker threads, scipy's sparse
  products releasing the GIL, and sums them in order, so K is the same to the last bit). Only sizes with
  more than one block gain from it (2026-12-17, same process, K from the gradients, medians of 3, one thread
  against two: 2D cantilever h = 0.0625 (1.3e6 points) 3.69 s against 1.75 s; 3D block h = 0.04 (5e5
  points) 17.2-18.9 s against 9.5 s; in fresh processes at the 3D size the peak memory rose from 3.8 to
  4.7 GB, at the 1e6-node 2D size from 5.1 to 5.4 GB, with two blocks in flight).
- **Time to accuracy**: everything included (nodes or meshing, shape functions, assembly, solve). dolfinx P1 on
  its fastest path: best of MUMPS and CG + GAMG (rigid-body near-null space). A target no run reaches is
  extrapolated from power-law fits of error and time against DOFs over the three finest runs (marked), to
  at most `max_extrapolation` ({MAX_EXTRAPOLATION:g}) times the finest run's DOFs. A target further out has
  no estimate; the ratio is then bounded by the finest run that missed it ("> x": EFGM's finest run alone
  took x times FEM's time to the target; "< x" the other way round).
  The other problems are those of `studies/tradeoff` (its spacings; P1 also its `p1_extra_spacings`; each
  backend also the finer spacings of this config's `[problems] efgm_extra_spacings` and `p1_extra_spacings`,
  so that the targets are measured where a few more solves reach them),
  EFGM in the trade-off configuration `[problems] efgm_configs` names (default `efgm`, the paper's
  defaults). The bimaterial runs `efgm_interface`: visibility and the symmetric Nitsche coupling of the
  two sides on the interface facets (`meshfree.efgm.interfaces.interface_terms`), since shape functions shared
  across the interface cannot bend there (energy error ~h^0.5: 0.091 at the finest spacing, where the
  coupled method reaches ~0.002; `studies/tradeoff`, tests/test_bimaterial.py). Its two materials are
  assembled one Gram product per material (`meshfree.efgm.assembly.MAX_MATERIAL_GROUPS`), its quadrature points'
  regions are found once, and point location in its gmsh mesh works on flat arrays: each step made
  the EFGM solve at 3164 DOFs faster, 1.22x, 1.08-1.17x and 1.08-1.18x (2026-12-22, medians of 7, the
  old and new code alternating); the bench's ratios were 0.44 / 1.28 before them, 0.29 / 0.64 with
  the first two (c3b0e14, a fast host phase) and 0.33 / 0.72 with all three and the assembly's blocks
  of q / 8 points (d442788, a slow phase; its L2 time extrapolated); with the finer spacing
  0.035 run (6cafb24) both are measured: 0.30 / 1.02 (EFGM reaches 8.0e-5 at 6326 DOFs in 0.55 s).
  Each is also compared at the finest accuracy both backends reach within their runs (the larger of
  the two smallest errors, per norm), a measured ratio with no extrapolation: on the 3D sphere neither
  backend reaches the fixed targets at the spacings run.
- **Cost per DOF**: each size in its own process, after a warm-up solve at a small spacing and the import of
  petsc4py (imports, PETSc initialisation; the 3D warm-up at h = 0.5 solves on SuperLU, so until 2026-12-22,
  when the worker began to import petsc4py itself, the first 3D solve at the smallest size paid PETSc's
  initialisation, ~0.3 s: at h = 0.25 0.46 s against 0.16 s, and the 3D first-solve spread, +-11 to +-14 %
  in the runs before, was flattered by it). The process solves at its size once, the **first solve** (what a user's single solve
  costs; peak RSS is taken after it), and then again: the **repeated solves** (median of
  {cfg['repeats']} up to {cfg['single_above_dofs']} DOFs, of {cfg['large_repeats']} above), whose memory the process has just freed.
  Both are reported at every size, and each flatness figure compares like with like; the target is judged
  on the repeated solves (medians), since a first solve is one sample, which one slow moment of this host
  can double at the small sizes (2026-12-13, one run: h = 0.8 at 62.7 us/DOF against 34-36 in the
  day's other two runs). The sizes run
  minutes apart, and this host's speed drifts by tens of percent over that time; so each process also
  times the small solve 3 times before its runs, and the spreads are also given for the cost per DOF
  divided by that reference, a ratio measured within one process. (The same small solve after the runs
  is recorded as `reference.total_after` but not used: after a large solve it ran up to 30 % slower.)
  In 3D the solver policy ("auto") picks MUMPS below 4e6 nonzeros, where MUMPS and CG + aggregation
  were measured to tie (the block at 1.6e6 nonzeros: 0.26 / 0.44 s on 2026-12-21 in one run, 0.32 /
  0.28 s in the next, one process each: the host decides), so the smallest size runs another algorithm
  than the rest; the row "3D, CG + aggregation at every size" solves those sizes again with
  `solver.method = "cg"` (the others are the same runs) to show the spread of one algorithm. It is
  reported, not judged: the target stays on what a user gets by default.
- **Kalman**: the 66-node anisotropic scene of `studies/kalman`, EFGM and P1 (132 DOFs, 264 states, 16
  frames): the state-space build (`meshfree.tracking.statespace.discretize`, Eq. 21-25), one filter pass
  (`meshfree.tracking.kalman.kalman_filter`, Joseph-form covariance updates) and the study's run, the filter and
  the RTS smoother from one forward pass (`meshfree.tracking.kalman.filter_and_smooth`; until 2026-12-21 the study
  ran the filter twice, once for each); medians of repeats. The target (state space and one filter
  pass) is judged on the first two; the smoother's backward pass is reported beside.

Where the cost per DOF grows (the cost-per-DOF tables above, `summary.json` and the figure):
{growth_2d}
  EFGM rows hold ~90 nonzeros in 2D (P1: ~14). The solver step is the spread: a direct solve at the small
  end, AMG at the large. CG + GAMG levels are smoothed by one symmetric SOR sweep; PETSc's default
  Chebyshev/Jacobi smoother took 22 iterations and 20-30 % more time (3e5 DOFs 8.9 s against 7.0 s,
  1.2e6 DOFs 31 s against 28 s, same process, 2026-12-12). Tried at 3e5 DOFs without gain: MUMPS
  orderings (METIS, SCOTCH, PORD, AMD) and block low-rank factorisation (13-17 s against 10 s for the
  Chebyshev-smoothed CG), other GAMG thresholds (0, 0.01, 0.05, 0.08), graph squaring, Chebyshev degrees
  and eigenvalue estimates, two SOR sweeps (14 iterations, slower), and GAMG built on K with weak entries
  dropped (132+ iterations). Other AMG packages, CG at 3e5 DOFs (2026-12-13, same process): GAMG 8.8 s,
  16 iterations; hypre BoomerAMG with HMIS coarsening and ext+i interpolation 9.7 s, 25; ML (smoothed
  aggregation, rigid-body modes, SSOR levels) 10.6-11.5 s, 29-33; BoomerAMG with nodal coarsening 56 s at
  7.5e4 DOFs. A forward SOR sweep before and a backward one after (a symmetric V-cycle at half the
  smoothing cost) takes 21-22 iterations and was within the noise of the symmetric sweeps at 3e5 and
  1.2e6 DOFs.
- **Fresh memory.** {memory_text}
  The first solve at a size pays that rate for its whole peak (2026-12-13: 1.2 GB at 3e5 DOFs, 5.5 GB at
  2e6); the repeated solves reuse what the first one freed. So the gap between the two totals grows with
  the size, and the repeated solves show the method's own scaling. Measured at 3e5 DOFs (2026-12-12, same process):
  `scipy`'s BSR transpose inside K's assembly runs at 4.5 ns per entry into recycled memory and 12-48 ns
  into new memory. To keep the peak low, the shape functions and K are written once, into buffers sized
  from the rows seen so far (`meshfree.efgm.mls.Appender`), and the PETSc matrix shares K's arrays: the
  1e6-node peak fell from 10.8 to 6.7 GB. Tried without gain (same process, first solves at 3e5 and
  1.2e6 DOFs): numpy without huge pages (`NUMPY_MADVISE_HUGEPAGE=0`: new memory faster, then assembly and
  solve slower from TLB misses; -19 % at 3e5, +6 % at 1.2e6), glibc without `mmap` (`MALLOC_MMAP_MAX_=0`),
  smaller quadrature blocks in the assembly (fewer page faults, more window overlap: same time).
{growth_3d}
  The 3D scene is the cantilever block of `examples/cantilever_3d.toml` (4 x 1 x 1, clamped by the penalty
  method, end traction), with grid nodes and 2 x 2 x 2 Gauss points on cells of size h (`scheme =
  "conforming"`): the paper's background cells put O(sqrt(n)) points on each node in 3D (184 per node at
  425 nodes, 443 at 2673). Dilation 2 gives ~550-650 nonzeros per row, so assembly dominates at the small
  sizes and the solve at the large ones. CG converges on the true residual (|b - A x| <= 1e-10 |b|).
  So the 3D spread has two causes, both visible per nonzero above: a row couples more nodes as h falls
  (441 nonzeros per row at h = 0.167, where the block is 6 nodes thick and the supports reach 2 h; 672 at
  h = 0.035), and the solve: CG + aggregation's iterations grow from 44 (h = 0.167, the CG row) to 65, and
  its cost per nonzero and iteration (setup included) from 2.3 to 3.2 ns once K outgrows the caches
  (6cafb24 bench). That puts the judged spread on the target's edge: max/min 1.73 (+-27 %, d442788),
  2.05 (+-34 %, 6cafb24), 2.31 and 2.10 (+-40 %, +-35 %) in two reruns of the 3D sizes alone
  (2026-12-22, `bench_scaling` with this config's spacings, one process per size as here) and 2.13
  (+-36 %, the bench after the worker's petsc4py import): the 3D flatness target is not met reliably.
  Without the smallest size (1225 nodes) the spread is +-12 to +-17 % in the same runs. 3D EFGM's GAMG aggregates without smoothing the prolongator and without squaring the
  graph (`meshfree.solvers.iterative.AMG_OPTIONS_3D`, for 3D rows of 200 nonzeros or more, so not for the P1
  reference): a 3D row already couples ~600 nodes, and the smoothed prolongator's
  extra product with K made the setup 35-45 % of setup + solve for no fewer iterations (2026-12-17, same
  process, setup + solve and iterations, smoothed against plain: 1.5e4 DOFs 6.6 s and 56 against 4.7 s and
  55; 5.6e4 DOFs 32.2 s and 62 against 22.6 s and 61; 2e5 DOFs 135 s and 65 against 92 s and 65; the
  shell at 1.3e4 DOFs 16.4 s and 246 against 14.5 s and 218). In 2D plain aggregation loses (7.5e4 DOFs: 57
  iterations against 15, 4.9 s against 2.6 s), so 2D keeps the smoothed one. A forward SOR sweep before
  and a backward one after, instead of symmetric sweeps, takes 77 iterations against 55 on the block at
  1.5e4 DOFs and 8 % more time. The 3D EFGM CG multiplies with an SBAIJ copy of K and smooths the
  finest level on a BAIJ copy (3 x 3 blocks: one column index per block, point-block SOR;
  `meshfree.solvers.iterative.petsc_block_copies`), while GAMG's setup keeps AIJ: at 5.6e4 DOFs a product took 35 ms
  in AIJ, 33 in BAIJ and 21 in SBAIJ, a symmetric SOR sweep 79 ms in AIJ and 41-56 in BAIJ, and the CG
  after the setup fell from 13.3 s to 7.8 s for the same 61 iterations; with the copies built from scipy's
  BSR form (0.8 s; PETSc's MatConvert took 3.5 s) setup + solve fell by about a quarter (20.2-21.4 s
  against 15.3-17.1 s; 2026-12-17, same process). In 2D (~90 nonzeros per row, 3e5 DOFs) the block copies
  bought nothing (CG 3.1-3.5 s against 3.1-4.1 s). The BAIJ copy leaves out the weak blocks,
  |K_IJ|_F < 1e-5 sqrt(|K_II|_F |K_JJ|_F) (`meshfree.solvers.iterative.SMOOTHER_DROP`, from 2026-12-18): 27 % of a 3D
  row's blocks lie at 1e-8 to 1e-6 (node pairs whose supports overlap only in a thin lens near both
  edges), the rest above 1e-4. CG and the residuals keep all of K, so the solution is K's; the smoother
  sweeps 27 % fewer blocks (5.6e4 DOFs: 32.5 against 43.4 ms a sweep) for the same iterations. Same
  process, setup + solve: 6.9 against 7.8 s at 5.6e4 DOFs (56 iterations, medians of 3), 28.3 against
  31.9 s at 2e5 (58), and on the scattered nodes of the shell at 3.2e4 DOFs 20.0 against 23.0 s (333).
  The coarse operators P^T K P are scipy products in node blocks from the same BSR form
  (`meshfree.solvers.iterative.galerkin_operators`: 3 x 6 blocks of the finest prolongator): 0.18 s against 0.76 s
  for PETSc's PtAP on AIJ at 5.6e4 DOFs. And the assembly sorts each product's 3 x 3 blocks by column
  (0.49 s) where the solve sorted K's CSR rows (0.89 s). With the two, the solve phase at 5.6e4 DOFs
  fell from 7.7-8.0 to 6.5 s and the assembly rose from 3.1 to 3.2-3.4 s (fresh processes, second
  solves, 2026-12-18).
  Also tried in 3D without gain (2026-12-17, same process): GAMG built on K with entries below theta sqrt(K_ii K_jj) dropped (5.6e4 DOFs: theta = 3e-4
  leaves 259 nonzeros per row, 83 iterations, 18.8 s against 21.5 s, and 1e-3 98 iterations, 21.0 s, the
  gain shrinking with the size; at 1.5e4 DOFs theta = 1e-3 took 75 against 55), and MUMPS's block
  low-rank factorisation as a CG preconditioner (5.6e4 DOFs, dropping tolerance 1e-4: 43.6 s, 8
  iterations; 1e-2: 42.6 s, 51; full rank 43.3 s). Nor other GAMG settings on the block copies
  (2026-12-17, same process, setup + solve): aggregation thresholds 0, 0.05, 0.1 and 0.2 at 5.6e4 DOFs took
  83, 63, 60 and 90 iterations, 16.2, 15.1, 15.1 and 31.9 s, against 61 and 13.5 s at 0.02; at 1.5e4 DOFs a
  W-cycle, 2 or 3 SOR sweeps on the coarse levels, and a larger coarsest level (1000 or 3000 equations, down
  to a two-level method with an exact coarse solve) all took 53-54 iterations against 55, within the noise
  in time (2.5-3.3 s against 2.8-3.3 s): the iteration count is set by the finest level's smoothing and
  aggregation, not by the coarse solve. GAMG's setup is mostly its graph step (`-log_view`: at 3.1e5
  DOFs 12.0 s of its 17.0 s, which collapses K's 3 x 3 blocks row by row; 2.0 s of 2.9 s at 5.6e4). So
  3D EFGM CG now takes a geometric aggregation instead (`meshfree.solvers.aggregation`, from 2026-12-17): the
  nodes are binned into cubes of 3 nearest-neighbour spacings (27 grid nodes), bins with fewer than half
  a full cube's nodes join their nodes' nearest aggregates, each aggregate's tentative prolongator is the
  QR factorisation of the rigid-body modes on its DOFs (plain aggregation), and PETSc's PCMG runs the
  levels with Galerkin coarse operators, the same SOR smoothing and block copies, and LU on the coarsest
  level; a rank-deficient aggregate (named) falls back to GAMG. Same process, setup + solve to the same
  true residual (`python -m studies.performance.aggregation_3d`): on the block 2.1 s and 51 iterations
  against GAMG's 2.4 s and 55 at 1.5e4 DOFs, 9.0 s and 56 against 11.3 s and 61 at 5.6e4, 40.1 s and 58
  against 47.6 s and 66 at 2e5, 67.2 s and 65 against 82.0 s and 80 at 3.1e5. Forming the coarse
  operators P^T K P in the library (`meshfree.solvers.iterative.aggregation_levels`) instead of PCMG's Galerkin step
  lets the finest level's residual, not only CG's product, run on the SBAIJ copy (PCMG's Galerkin step
  needs that operator in AIJ): 9.3 s against 10.5 s for the same 56 iterations at 5.6e4 DOFs (medians of
  3); through the library then 8.65 s against GAMG's 11.2 s (medians of 3) and 65.2 s against 93.5 s at
  3.1e5 DOFs (once). On the scattered gmsh
  nodes of the penalty-clamped sphere (3.2e4 DOFs) both crawl, 26.5 s and 348 against 27.0 s and 350
  (the give-up rule sends it to MUMPS). With the aggregation, Chebyshev/Jacobi levels on the SBAIJ copy
  took 104 (degree 2) and 80 (degree 3) iterations, 12.9 and 13.9 s against 9.0 s at 5.6e4 DOFs, and
  forward/backward SOR 72 against 51 at 1.5e4 DOFs (2.1 s against 2.0 s). Nor does the hierarchy set
  the growth of the iterations with the size (`python -m studies.performance.aggregation_3d --variants
  --spacing 0.1 0.0625`, 2026-12-22, same process, setup + solve once each, 1.5e4 / 5.6e4 DOFs): the
  default took 51 / 56 iterations (1.52 / 6.92 s), two levels with LU on the first coarse level 51 / 55
  (1.59 / 6.96 s), a W-cycle 51 / 56 (1.46 / 6.63 s), aggregates of 2 spacings (8 grid nodes, one level
  more) 50 / 55 (1.79 / 8.67 s), the finest prolongator smoothed (damped Jacobi, smoothed aggregation on
  the finest level) 50 / 55 (3.56 / 17.55 s); two SOR sweeps a level 36 / 39 (1.74 / 7.98 s), the same
  0.7 of the default's iterations at both sizes. The two-level method converges as fast as the whole
  hierarchy and a better coarse space buys nothing, so the growth is in what the finest level's smoothing
  leaves. Part of it is the clamp's penalty, alpha = 1e3 E / h, which stiffens with the refinement
  (same command with `--alpha-factor`, same run): at a fixed alpha = 1.6e7 (factor 1600 at h = 0.1,
  the default 1e3 at h = 0.0625) 53 / 56 iterations, at a fixed alpha = 1e7 (the default at h = 0.1,
  factor 625 at h = 0.0625) 51 / 54, at factor 100 on both 47 / 52: of the 5 more iterations from 1.5e4
  to 5.6e4 DOFs about 2 come from alpha growing as 1 / h, 3 from the size. The penalty is the paper's
  boundary condition, so the benchmark keeps it. The MUMPS orderings in 3D
  (2026-12-17, same process; this build has no METIS, and its default picks PORD): AMF factors the block
  18-34 % faster (1.5e4 DOFs 3.3 s against 5.0 s; 5.6e4 DOFs 32 s against 40 s, with 28 % more fill) but
  the shell 3-4 % slower and the 2D cantilever within the noise, so the default stays. On the block
  CG + GAMG converges in 40 iterations at 1.3e3 DOFs and 49 at 8e3
  (`tests/test_efgm_models.py`), the counts of the table above at 2e5-3e5 DOFs; it beat MUMPS at 5.6e4
  DOFs (2026-12-13, same process, 3.4e7 nonzeros: MUMPS 31 s and 3.0 GB peak, CG 22 s with the
  preconditioned-residual criterion, 43 iterations; at 1.5e4 DOFs Chebyshev/Jacobi levels took 117).
  Tried on the block at 5.6e4 DOFs without gain, all with smoothed aggregation (2026-12-17, same
  process, setup + solve 19-21 s for every variant): Chebyshev smoothing with SOR (1, 2, 3 steps: 49, 28, 21 iterations
  against 62), two SOR sweeps (44), GAMG thresholds 0 and -1 (66), a W-cycle (62); tolerance 1e-8
  instead of 1e-10 takes 50 iterations (-12 %) and moves the solution by 1e-11 relative. GAMG coarsens
  those 56355 DOFs to 648 in one step (aggregates of ~170 nodes: a node couples to ~200 others), but a
  finer coarse space does not help: threshold 0.1 (first coarse level 2004 DOFs) takes 75 iterations and
  29 s, threshold 0.2 (8148 DOFs) 92 and 91 s, no graph squaring alone (4470 DOFs) 60 and 39 s. So the
  iterations are not limited by the coarse grid's size; adding 3-12 near-null vectors relaxed from random
  by 10-30 SOR sweeps to the rigid-body modes (adaptive aggregation) takes 51-56 iterations against 56 at
  1.5e4 DOFs. Incomplete Cholesky helps on the block, not on the shell (2026-12-17, same process,
  setup + solve): ICC(0) as the levels' smoother (Chebyshev) takes 23, 31 and 36 iterations at 1.5e4,
  5.6e4 and 2e5 DOFs, 2.9, 15.4 and 67 s against 4.0, 19.9 and 82 s; CG with ICC(0) alone 67, 121 and
  251 iterations, 1.6, 10.5 and 76 s (and MUMPS 17 s at 5.6e4 in the benchmark run). On the shell at
  1.3e4 DOFs the same two take 729 and 1370 iterations, 26 and 19 s, against 12 s (246 iterations) for
  the SOR-smoothed GAMG and 4.2 s for MUMPS (same run; without the rigid-body near-null space GAMG
  takes 241). The shell is the cardiac-like geometry (a thick-walled closed surface), so
  the SOR-smoothed GAMG stays the one iterative method. With the geometric aggregation (2026-12-17,
  same process, setup + solve, ICC(0) on the finest level's SBAIJ copy, SOR below): Chebyshev/ICC takes
  17, 35 and 39 iterations at 1.5e4, 5.6e4 and 2e5 DOFs, 1.24-1.41 s against SOR's 1.83-2.28 s (51), 7.45-8.64 s
  against 8.73-9.51 s (56), and 39.0 s against 38.7 s (58): the factorisation (with the eigenvalue
  estimate, 0.5 s, 2.1-2.5 s and 10.9 s) eats the gain at the large end, and the preconditioned
  spectrum widens with the size (largest eigenvalue 2.6 at 1.5e4, 4.1 at 5.6e4), so a fixed damping
  (Richardson/ICC, 1.14 s and 18 iterations at 1.5e4) is indefinite from 5.6e4 DOFs on; not adopted.
  The spherical shell of `studies/tradeoff` (penalty on the outer surface) used to set the 3D
  direct/AMG threshold: no iterative solver beat MUMPS on it (1.3e4 DOFs, 2026-12-12: MUMPS 3.7 s; CG +
  GAMG 270 iterations, 19 s; BoomerAMG 274; SSOR 385; Jacobi 887), and 3D stayed direct up to 1.5e7
  nonzeros. The cause was a quadrature defect, not the solver: the shell's cells had equal cos(theta)
  widths, so the polar caps were ~sqrt(2 h r) long and under-integrated as h shrank (EFGM's L2 error
  also grew under refinement there, 0.018 at h = 0.38 to 0.044 at h = 0.2). With cells in bands of
  equal polar angle (2026-12-21, `python -m studies.performance.solver_3d`, 1.3e4 DOFs, same process):
  MUMPS 4.9 s; CG + GAMG 23 iterations, 2.3 s; Chebyshev/Jacobi levels 46, 4.3 s; BoomerAMG 23, 2.2 s;
  SSOR 31, 0.56 s; Jacobi 111, 0.90 s; so 3D EFGM now tries CG from 4e6 nonzeros (`meshfree.solvers.iterative.AMG_TRY_NNZ_3D`).
  Every shell or sphere measurement dated before 2026-12-21 in these notes was taken on the defective cells.
  The lowest modes of the shell's Jacobi-scaled matrix are still not smooth (the MLS field of the
  lowest eigenvectors has 0.13-0.17 times the RMS of their nodal values, a rigid translation 1.73), but
  they no longer slow multigrid: the scaled matrix's condition number is 328 at 4e3 DOFs.
"""
    atomic_write_text(out / "README.md", text)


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
    threads = mls.threads()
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
