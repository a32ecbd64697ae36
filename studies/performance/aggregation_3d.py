"""Geometric aggregation (the library's 3D EFGM CG preconditioner) against GAMG, same process.

    python -m studies.performance.aggregation_3d [--problem block|sphere] [--spacing 0.0625] [--repeats 3]

Both run through ``meshfree.efgm._amg_cg_solve`` with the same CG (true residual 1e-10) and the same block
copies of K (SBAIJ for CG's products, BAIJ on the finest level); only the hierarchy differs:
``preconditioner="aggregation"`` (:mod:`meshfree.aggregation`: cubes of 3 node spacings, the QR of the
rigid-body modes per aggregate, PCMG with Galerkin coarse operators and LU on the coarsest level) or
``"gamg"`` (PETSc's GAMG with ``meshfree.efgm.AMG_OPTIONS_3D``). ``block`` is the clamped cantilever of
``examples/cantilever_3d.toml`` (grid nodes), ``sphere`` the thick shell of the trade-off study
(scattered nodes of a curved domain, outer surface penalty-clamped). Diagnostic; not part of ``make bench``.
The measurements behind the library's choice are in results/performance/README.md.
"""

import argparse
import time
import tomllib

import numpy as np

import meshfree
from meshfree import efgm

from .study import REPO

BLOCK = REPO / "examples" / "cantilever_3d.toml"
METHODS = ("aggregation", "gamg")


def problem_scene(problem, spacing):
    """The scene of ``problem`` ("block" or "sphere") at ``spacing``."""
    if problem == "block":
        return meshfree.Scene.from_toml(BLOCK).with_overrides(spacing=spacing)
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
    efgm._amg_cg_solve(A, b, model.nodes, tol, preconditioner="gamg")            # warm-up: PETSc initialisation
    seconds = {name: [] for name in METHODS}
    for _ in range(repeats):
        for name in METHODS:
            report = {}
            t = time.perf_counter()
            x = efgm._amg_cg_solve(A, b, model.nodes, tol, report=report, preconditioner=name)
            seconds[name].append(time.perf_counter() - t)
            out[name] = {"iterations": report.get("iterations"), "ran": report.get("preconditioner"), "x": x}
    for name in METHODS:
        out[name]["seconds"] = float(np.median(seconds[name]))
    g, a = out["aggregation"]["x"], out["gamg"]["x"]
    out["difference"] = (float(np.linalg.norm(g - a) / np.linalg.norm(a)) if g is not None and a is not None
                         else float("nan"))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m studies.performance.aggregation_3d")
    parser.add_argument("--problem", choices=("block", "sphere"), default="block")
    parser.add_argument("--spacing", type=float, default=0.0625)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    out = compare(args.problem, args.spacing, repeats=args.repeats)
    print(f"{args.problem} h={args.spacing}: {out['dofs']} DOFs, {out['nnz']} nonzeros")
    for name in METHODS:
        r = out[name]
        print(f"  {name:12s} {r['seconds']:7.2f} s (median of {args.repeats})  {r['iterations']} iterations")
    print(f"  |x_aggregation - x_gamg| / |x_gamg| = {out['difference']:.1e}")
    return 0


if __name__ == "__main__":
    main()
