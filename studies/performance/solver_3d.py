"""Iterative solvers against MUMPS on the spherical shell of `studies/tradeoff` (3D EFGM).

    python -m studies.performance.solver_3d [--spacing 0.2] [--eigen-spacing 0.3]

Builds K + K^b of the shell (penalty on the outer surface, alpha = 1e3 E/h, the scene default) and
prints, for MUMPS and for CG with several preconditioners (GAMG with the rigid-body near-null space and
SSOR-smoothed levels as in `meshfree.efgm`, the same with PETSc's Chebyshev/Jacobi smoother and with a
wider Chebyshev interval, hypre BoomerAMG, Jacobi, SSOR), the solve time and the iteration count. With ``--eigen-spacing`` it also
computes the spectrum of the Jacobi-scaled matrix at that (coarse) spacing and, for the lowest
eigenvectors, the ratio of the MLS field's RMS at the quadrature points to the RMS of the nodal vector
(sqrt(3) for a rigid translation): a small ratio means a nodal oscillation the MLS approximation
smooths away - a low-energy mode that is not smooth. Such modes were blamed for the shell's slow
multigrid convergence (200-300 iterations) until its polar quadrature cells were fixed (2026-12-21): the
modes remain (ratios 0.13-0.17 at h = 0.3), CG + GAMG now takes 23 iterations at h = 0.2, 2.3 s against
4.9 s for MUMPS. Diagnostic only (not part of ``make bench``); run time about 1 minute.
"""

import argparse
import time
import tomllib

import numpy as np

from meshfree import efgm, solvers

from studies.tradeoff import problems
from .study import REPO

CHEB_JACOBI = {"pc_gamg_threshold": 0.02, "mg_levels_ksp_type": "chebyshev", "mg_levels_pc_type": "jacobi"}
VARIANTS = {                                   # label: (PETSc PC type, options)
    "gamg": ("gamg", None),                    # meshfree.solvers.iterative.amg_options(A, 3): SSOR-smoothed levels, plain aggregation
    "gamg_cheb_jacobi": ("gamg", CHEB_JACOBI),
    "gamg_cheb_wide_6": ("gamg", {**CHEB_JACOBI, "mg_levels_ksp_max_it": 6,
                                  "mg_levels_ksp_chebyshev_esteig": "0,0.01,0,1.1"}),
    "boomeramg": ("hypre", {"pc_hypre_type": "boomeramg", "pc_hypre_boomeramg_strong_threshold": 0.7}),
    "jacobi": ("jacobi", {}),
    "ssor": ("sor", {"pc_sor_symmetric": None}),
}


def shell_system(h):
    cfg = tomllib.loads((REPO / "studies" / "tradeoff" / "config.toml").read_text())
    model = efgm.discretize(problems.build("sphere", cfg, REPO / "results" / "_cache" / "tradeoff").scene(h))
    A, b = model.system()
    return model, A.tocsr(), b


def cg_run(A, b, nodes, pc_type, options, tol=1e-10, max_it=3000):
    """CG with one preconditioner variant (meshfree.solvers.iterative.cg_configure, without the stall rule: every
    variant runs to convergence or max_it): (x, seconds, iterations, reason);
    the options are removed from PETSc's database afterwards, so variants do not leak into each other."""
    from petsc4py import PETSc
    report = {}
    t = time.perf_counter()
    configure = solvers.cg_configure(nodes, tol, options, pc_type, "solver3d_", max_it, stall_window=0)
    x = solvers.petsc_solve(A, b, configure, accept=lambda reason: True, report=report)
    seconds = time.perf_counter() - t
    opts = PETSc.Options()
    for key in options:
        opts.delValue(f"solver3d_{key}")
    return x, seconds, report["iterations"], report["reason"]


def eigen_diagnosis(h, n_low=6):
    import scipy.linalg as sl
    model, A, _ = shell_system(h)
    A = A.toarray()
    d = np.sqrt(np.diag(A))
    lam, V = sl.eigh(A / d[:, None] / d[None, :])
    qpts, qw = model.quadrature
    Phi = model.interpolation(qpts)
    n = model.n_nodes

    def field_ratio(v):
        u = (v / d).reshape(n, 3)
        f = Phi @ u
        return float(np.sqrt((qw[:, None] * f * f).sum() / qw.sum()) / np.sqrt((u * u).mean()))

    low = max(int(0.05 * len(lam)), n_low)
    ratios = np.array([field_ratio(V[:, k]) for k in range(low)])
    out = {"dofs": len(lam), "condition": float(lam[-1] / lam[0]),
           "translation_ratio": field_ratio(d * np.tile([1.0, 0.0, 0.0], n)),
           "lowest_ratios": ratios[:n_low].tolist(), "median_low_ratio": float(np.median(ratios)),
           "highest_ratio": field_ratio(V[:, -1])}
    print(f"eigen h={h}: {out['dofs']} DOFs, Jacobi-scaled condition number {out['condition']:.3g}")
    print(f"  field/nodal RMS ratio: rigid translation {out['translation_ratio']:.2f}; lowest {n_low} eigenvectors "
          + ", ".join(f"{r:.2f}" for r in out["lowest_ratios"]) + f"; median over the lowest 5 % "
          f"{out['median_low_ratio']:.2f}, highest eigenvector {out['highest_ratio']:.2f}")
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m studies.performance.solver_3d")
    parser.add_argument("--spacing", type=float, default=0.2)
    parser.add_argument("--eigen-spacing", type=float, default=0.3, help="0 skips the eigen diagnosis")
    args = parser.parse_args(argv)
    model, A, b = shell_system(args.spacing)
    print(f"shell h={args.spacing}: {A.shape[0]} DOFs, {A.nnz} nonzeros ({A.nnz / A.shape[0]:.0f} per row)")
    t = time.perf_counter()
    x_direct, _ = solvers.solve_linear(A, b, method="direct")
    out = {"dofs": A.shape[0], "nnz": A.nnz, "direct_seconds": time.perf_counter() - t, "cg": {}}
    print(f"  {'mumps':21s} {out['direct_seconds']:7.2f} s")
    for label, (pc_type, options) in VARIANTS.items():
        x, seconds, its, reason = cg_run(A, b, model.nodes, pc_type, solvers.amg_options(A, 3) if options is None else options)
        diff = np.linalg.norm(x - x_direct) / np.linalg.norm(x_direct) if reason > 0 else float("nan")
        out["cg"][label] = {"seconds": seconds, "iterations": its, "reason": reason, "difference": diff}
        print(f"  cg + {label:16s} {seconds:7.2f} s  {its:5d} iterations  (reason {reason}, |x - x_direct| / |x| {diff:.1e})")
    if args.eigen_spacing > 0:
        out["eigen"] = eigen_diagnosis(args.eigen_spacing)
    return out


if __name__ == "__main__":
    main()
