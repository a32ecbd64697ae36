"""Geometric aggregation (the library's 3D EFGM CG preconditioner) against GAMG, same process.

    python -m studies.performance.aggregation_3d [--problem block|sphere] [--spacing 0.0625] [--repeats 3]
    python -m studies.performance.aggregation_3d --variants [--spacing 0.1 0.0625]

Both run through ``meshfree.solvers.iterative.amg_cg_solve`` with the same CG (true residual 1e-10) and the same block
copies of K (SBAIJ for CG's products, BAIJ on the finest level); only the hierarchy differs:
``preconditioner="aggregation"`` (:mod:`meshfree.solvers.aggregation`: cubes of 3 node spacings, the QR of the
rigid-body modes per aggregate, PCMG with Galerkin coarse operators and LU on the coarsest level) or
``"gamg"`` (PETSc's GAMG with ``meshfree.solvers.iterative.AMG_OPTIONS_3D``). ``block`` is the clamped cantilever of
``examples/cantilever_3d.toml`` (grid nodes), ``sphere`` the thick shell of the trade-off study
(scattered nodes of a curved domain, outer surface penalty-clamped). ``--variants`` runs the aggregation
alone under variants of its hierarchy, smoother and cycle (:data:`VARIANTS`) to see what sets its
iterations (``--alpha-factor``: the block's penalty factor).
Diagnostic; not part of ``make bench``.
The measurements behind the library's choice are in results/performance/README.md.
"""

import argparse
import time
import tomllib

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import meshfree
from meshfree import efgm, solvers
from meshfree.solvers import aggregation

from .study import REPO

BLOCK = REPO / "examples" / "cantilever_3d.toml"
METHODS = ("aggregation", "gamg")


def problem_scene(problem, spacing, alpha_factor=None):
    """The scene of ``problem`` ("block" or "sphere") at ``spacing``; ``alpha_factor`` (block only): the
    clamp's penalty factor instead of the scene's (alpha = alpha_factor E / h)."""
    if problem == "block":
        scene = meshfree.Scene.from_toml(BLOCK).with_overrides(spacing=spacing)
        if alpha_factor is not None:
            (clamp,) = scene.constraints
            clamp["alpha_factor"] = float(alpha_factor)
        return scene
    if alpha_factor is not None:
        raise ValueError("--alpha-factor: only for --problem block")
    from studies.tradeoff import problems
    cfg = tomllib.loads((REPO / "studies" / "tradeoff" / "config.toml").read_text())
    return problems.sphere(cfg).scene(spacing)


def compare(problem, spacing, tol=1e-10, repeats=3):
    """Setup + solve time (median of ``repeats``, the methods interleaved after one warm-up solve) and
    iterations of each preconditioner, and their solutions' difference |x_agg - x_gamg| / |x_gamg|."""
    model = efgm.discretize(problem_scene(problem, spacing))
    A, b = model.system()
    A = A.tocsr()
    out = {"dofs": A.shape[0], "nnz": A.nnz}
    solvers.amg_cg_solve(A, b, model.nodes, tol, preconditioner="gamg")            # warm-up: PETSc initialisation
    seconds = {name: [] for name in METHODS}
    for _ in range(repeats):
        for name in METHODS:
            report = {}
            t = time.perf_counter()
            x = solvers.amg_cg_solve(A, b, model.nodes, tol, report=report, preconditioner=name)
            seconds[name].append(time.perf_counter() - t)
            out[name] = {"iterations": report.get("iterations"), "ran": report.get("preconditioner"), "x": x}
    for name in METHODS:
        out[name]["seconds"] = float(np.median(seconds[name]))
    g, a = out["aggregation"]["x"], out["gamg"]["x"]
    out["difference"] = (float(np.linalg.norm(g - a) / np.linalg.norm(a)) if g is not None and a is not None
                         else float("nan"))
    return out


# name: (keyword arguments of meshfree.solvers.aggregation.hierarchy, PETSc options over the library's, whether the
# finest prolongator is smoothed: smoothed aggregation on the finest level, see smoothed_prolongator)
VARIANTS = {
    "default": ({}, {}, False),
    "two levels (LU on the first coarse level)": ({"max_levels": 1}, {}, False),
    "W-cycle": ({}, {"pc_mg_cycle_type": "w"}, False),
    "aggregates of 2 spacings": ({"box": 2}, {}, False),
    "two SOR sweeps a level": ({}, {"mg_levels_ksp_max_it": 2}, False),
    "smoothed finest prolongator": ({}, {}, True),
}


def smoothed_prolongator(P, A, omega=4.0 / 3.0):
    """The damped-Jacobi smoothed prolongator (I - w D^-1 A) P of smoothed aggregation, w = omega / rho,
    rho the largest eigenvalue of D^-1/2 A D^-1/2 (Lanczos, 1e-3)."""
    s = sp.diags(1.0 / np.sqrt(A.diagonal()))
    rho = float(spla.eigsh(s @ A @ s, k=1, which="LA", tol=1e-3, return_eigenvectors=False)[0])
    return sp.csr_matrix(P - (omega / rho) * (s @ (s @ (A @ P))))


def variants(problem, spacing, tol=1e-10, alpha_factor=None):
    """Setup + solve time (once each, after one warm-up solve), iterations and coarse sizes of the
    aggregation CG under each of VARIANTS, through the library's own CG set-up
    (:func:`meshfree.solvers.iterative.cg_configure`, block copies of K, the same true-residual test); each variant has
    its own options prefix, since PETSc's options outlive the solve."""
    model = efgm.discretize(problem_scene(problem, spacing, alpha_factor))
    A, b = model.system()
    A = A.tocsr()
    solvers.amg_cg_solve(A, b, model.nodes, tol)                                   # warm-up
    modes = solvers.rigid_body_modes(model.nodes)
    base = {k: v for k, v in solvers.amg_options(A, model.nodes.shape[1]).items() if not k.startswith("pc_gamg_")}
    out = {"dofs": A.shape[0], "nnz": A.nnz, "variants": {}}
    for i, (name, (hierarchy_kw, extra, smooth)) in enumerate(VARIANTS.items()):
        report = {}
        t = time.perf_counter()
        prolongators = aggregation.hierarchy(model.nodes, modes.T.copy(), **hierarchy_kw)
        if smooth:
            prolongators[0] = smoothed_prolongator(prolongators[0], A)
        configure = solvers.cg_configure(model.nodes, tol, {**base, **extra}, pc_type="aggregation", blocks=A,
                                      prefix=f"mfbench_variant{i}_", prolongators=prolongators, modes=modes)
        x = solvers.petsc_solve(A, b, configure, accept=lambda reason: reason > 0, report=report)
        out["variants"][name] = {"seconds": time.perf_counter() - t, "iterations": report.get("iterations"),
                                 "converged": x is not None, "coarse_dofs": [P.shape[1] for P in prolongators]}
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m studies.performance.aggregation_3d")
    parser.add_argument("--problem", choices=("block", "sphere"), default="block")
    parser.add_argument("--spacing", type=float, nargs="+", default=[0.0625])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--variants", action="store_true", help="the aggregation under VARIANTS")
    parser.add_argument("--alpha-factor", type=float, default=None,
                        help="with --variants on the block: the clamp's penalty factor (scene: 1e3)")
    args = parser.parse_args(argv)
    if args.alpha_factor is not None and not (args.variants and args.problem == "block"):
        parser.error("--alpha-factor: only with --variants on --problem block")
    if args.variants:
        for spacing in args.spacing:
            out = variants(args.problem, spacing, alpha_factor=args.alpha_factor)
            factor = "" if args.alpha_factor is None else f", alpha_factor {args.alpha_factor:g}"
            print(f"{args.problem} h={spacing}{factor}: {out['dofs']} DOFs, {out['nnz']} nonzeros")
            for name, r in out["variants"].items():
                print(f"  {name:44s} {r['seconds']:7.2f} s  {r['iterations']} iterations"
                      f"{'' if r['converged'] else ' (not converged)'}  coarse DOFs {r['coarse_dofs']}")
        return 0
    for spacing in args.spacing:
        out = compare(args.problem, spacing, repeats=args.repeats)
        print(f"{args.problem} h={spacing}: {out['dofs']} DOFs, {out['nnz']} nonzeros")
        for name in METHODS:
            r = out[name]
            print(f"  {name:12s} {r['seconds']:7.2f} s (median of {args.repeats})  {r['iterations']} iterations")
        print(f"  |x_aggregation - x_gamg| / |x_gamg| = {out['difference']:.1e}")
    return 0


if __name__ == "__main__":
    main()
