"""Geometric aggregation for 3D EFGM CG, against GAMG, on the cantilever block (grid nodes).

    python -m studies.performance.aggregation_3d [--spacing 0.0625] [--box 3]

A prototype of a multigrid preconditioner that skips GAMG's graph building: at 3.1e5 DOFs that step
(``PCGAMGCreateG``, which collapses K's 3 x 3 blocks row by row) took 12.0 s of GAMG's 17.0 s setup
(PETSc ``-log_view``, 2026-12-17). Here the aggregates come from the node grid instead: boxes of
``box`` x ``box`` x ``box`` nodes, each with its tentative prolongator from the QR factorisation of its
six rigid-body modes (the R factors are the coarse near-null space); the coarse nodes (6 DOFs each) are
aggregated the same way in box coordinates until fewer than ``coarse_dofs`` remain. PETSc's PCMG runs
the hierarchy with Galerkin coarse operators, the SOR levels of ``meshfree.efgm.AMG_OPTIONS``, LU on
the coarsest level, and the same block copies as the library's 3D CG (SBAIJ for CG's products, BAIJ
on the finest level).

Measured (2026-12-17, same process, setup + solve, iterations to a true residual of 1e-10; GAMG is
``meshfree.efgm._amg_cg_solve``): medians of 3 interleaved, 1.5e4 DOFs 2.0 s and 51 iterations against
2.3 s and 55, 5.6e4 DOFs 9.7 s and 57 against 11.3 s and 61; once each (the prototype), 3.1e5 DOFs
77.7 s and 65 against 93.8 s and 80. Boxes of 2 and 4 took 56 and 63 iterations at 5.6e4 DOFs (12.8 s,
10.3 s). Grid nodes only (the benchmark's block): scattered or
curved node sets (the shell) need another aggregation. Diagnostic only, not part of ``make bench``.
"""

import argparse
import time

import numpy as np
import scipy.sparse as sp

import meshfree
from meshfree import efgm

from .study import REPO

BLOCK = REPO / "examples" / "cantilever_3d.toml"


def grid_indices(nodes):
    """Integer grid coordinates (n, 3) of nodes on a tensor grid (each axis' distinct coordinates)."""
    return np.stack([np.unique(np.round(nodes[:, d], 12), return_inverse=True)[1] for d in range(nodes.shape[1])], 1)


def box_aggregates(ijk, box):
    """Aggregate of each point with integer coordinates ijk (n, dim): boxes of ``box`` points per axis,
    ``round(extent / box)`` boxes per axis, so a trailing layer thinner than half a box joins the previous
    one. Returns (aggregate ids 0..n_agg-1, box coordinates of each aggregate (n_agg, dim))."""
    cells = []
    for d in range(ijk.shape[1]):
        top = int(ijk[:, d].max()) + 1
        nb = max(int(round(top / box)), 1)
        cells.append(np.minimum(ijk[:, d] * nb // top, nb - 1))
    cells = np.stack(cells, 1)
    key = np.ravel_multi_index(tuple(cells.T), tuple(cells.max(axis=0) + 1))
    _, first, agg = np.unique(key, return_index=True, return_inverse=True)
    return agg, cells[first]


def tentative_prolongator(agg, B, dofs_per_node):
    """Tentative prolongator of smoothed aggregation: per aggregate, the QR factorisation of the
    near-null space B (n_nodes * dofs_per_node, k) restricted to its DOFs, P = blockdiag(Q_a); the R
    factors stacked are the coarse near-null space (n_agg * k, k), so P @ B_coarse = B. QRs are batched
    over aggregates of equal size. Raises ValueError for an aggregate with fewer DOFs than k."""
    k = B.shape[1]
    n_agg = int(agg.max()) + 1
    counts = np.bincount(agg, minlength=n_agg)
    if counts.min() * dofs_per_node < k:
        raise ValueError(f"an aggregate has {counts.min() * dofs_per_node} DOFs, fewer than the {k} modes")
    order = np.argsort(agg, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    rows, cols, vals = [], [], []
    B_coarse = np.zeros((n_agg * k, k))
    for size in np.unique(counts):
        ids = np.flatnonzero(counts == size)
        members = order[starts[ids][:, None] + np.arange(size)]                  # (m, size) nodes
        dofs = (members[:, :, None] * dofs_per_node + np.arange(dofs_per_node)).reshape(len(ids), -1)
        Q, R = np.linalg.qr(B[dofs])                                             # (m, size*dpn, k), (m, k, k)
        coarse = ids[:, None] * k + np.arange(k)                                  # (m, k)
        rows.append(np.repeat(dofs, k, axis=1).ravel())
        cols.append(np.tile(coarse, (1, dofs.shape[1])).ravel())
        vals.append(Q.ravel())
        B_coarse[coarse.ravel()] = R.reshape(-1, k)
    P = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(B.shape[0], n_agg * k))
    return P, B_coarse


def geometric_hierarchy(nodes, box=3, coarse_dofs=1500, max_levels=8):
    """Prolongators (fine to coarse) of the box aggregation of grid ``nodes`` (3D, 3 DOFs per node), with the
    rigid-body modes as near-null space."""
    ijk, B, dpn = grid_indices(nodes), efgm.rigid_body_modes(nodes).T.copy(), nodes.shape[1]
    prolongators = []
    while len(prolongators) < max_levels:
        agg, ijk = box_aggregates(ijk, box)
        P, B = tentative_prolongator(agg, B, dpn)
        prolongators.append(P)
        dpn = B.shape[1]
        if P.shape[1] < coarse_dofs:
            break
    return prolongators


def geometric_configure(nodes, tol, A, box=3, prefix="geoagg_", max_it=2000):
    """A ``configure`` for ``meshfree.efgm._petsc_solve``: CG + PCMG on the box aggregation of ``nodes``."""
    def configure(ksp, M, PETSc):
        prolongators = geometric_hierarchy(nodes, box)
        M.setBlockSize(3)
        M.setOption(PETSc.Mat.Option.SPD, True)
        opts = PETSc.Options()
        options = {**efgm.amg_options(A, 3), "pc_mg_galerkin": "both", "mg_coarse_pc_type": "lu"}
        for key in ("pc_gamg_threshold", "pc_gamg_agg_nsmooths", "pc_gamg_square_graph"):
            options.pop(key, None)
        for key, value in options.items():
            opts[f"{prefix}{key}"] = value
        ksp.setOptionsPrefix(prefix)
        ksp.setOperators(M)
        ksp.setType("cg")
        pc = ksp.getPC()
        pc.setType("mg")
        pc.setMGLevels(len(prolongators) + 1)
        for level, P in enumerate(reversed(prolongators)):      # PETSc level 0 is the coarsest
            Pm = efgm.petsc_aij(P)
            pc.setMGInterpolation(level + 1, Pm)
            Pm.destroy()
        ksp.setTolerances(rtol=tol, atol=0.0, max_it=max_it)
        ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        ksp.setFromOptions()
        ksp.setUp()                           # Galerkin products on AIJ; then CG and the finest level on block copies
        efgm._block_fine_level(ksp, A, M, PETSc)

    return configure


def compare(spacing, box=3, tol=1e-10, repeats=3):
    """Setup + solve time (median of ``repeats``, the two methods interleaved after one warm-up solve) and
    iterations of the geometric aggregation and of GAMG (the library's 3D CG) on the block at ``spacing``,
    and the two solutions' difference."""
    model = efgm.discretize(meshfree.Scene.from_toml(BLOCK).with_overrides(spacing=spacing))
    A, b = model.system()
    A = A.tocsr()
    out = {"dofs": A.shape[0], "nnz": A.nnz}
    runs = {"geometric": lambda r: efgm._petsc_solve(A, b, geometric_configure(model.nodes, tol, A, box),
                                                     accept=lambda reason: reason > 0, report=r),
            "gamg": lambda r: efgm._amg_cg_solve(A, b, model.nodes, tol, report=r)}
    efgm._amg_cg_solve(A, b, model.nodes, tol)                        # warm-up: PETSc initialisation
    seconds = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            report = {}
            t = time.perf_counter()
            x = run(report)
            seconds[name].append(time.perf_counter() - t)
            out[name] = {"iterations": report.get("iterations"), "x": x}
    for name in runs:
        out[name]["seconds"] = float(np.median(seconds[name]))
    g, a = out["geometric"]["x"], out["gamg"]["x"]
    out["difference"] = (float(np.linalg.norm(g - a) / np.linalg.norm(a)) if g is not None and a is not None
                         else float("nan"))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m studies.performance.aggregation_3d")
    parser.add_argument("--spacing", type=float, default=0.0625)
    parser.add_argument("--box", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    out = compare(args.spacing, args.box, repeats=args.repeats)
    print(f"block h={args.spacing}: {out['dofs']} DOFs, {out['nnz']} nonzeros")
    for name in ("geometric", "gamg"):
        r = out[name]
        print(f"  {name:10s} {r['seconds']:7.2f} s (median of {args.repeats})  {r['iterations']} iterations")
    print(f"  |x_geometric - x_gamg| / |x_gamg| = {out['difference']:.1e}")
    return 0


if __name__ == "__main__":
    main()
