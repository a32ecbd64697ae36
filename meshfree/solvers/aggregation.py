"""Geometric aggregation multigrid for EFGM elasticity: aggregates from node positions, not from K's graph.

PETSc's GAMG builds its aggregates from the graph of K. For 3D EFGM rows (450-700 nonzeros) that graph
step (``PCGAMGCreateG``, which collapses K's 3 x 3 blocks row by row) took 12.0 s of GAMG's 17.0 s setup
at 3.1e5 DOFs (PETSc ``-log_view``, 2026-12-17), and its greedy aggregates of the wide graph are large
and ragged. Here the nodes are binned instead: cubes of ``box`` node spacings (27 nodes on a grid),
aggregates below ``min_fraction`` of a full cube's node count merged into the aggregate of their nearest
node outside such small aggregates. Each aggregate's tentative prolongator is the QR factorisation of the
near-null space (the rigid-body modes) on its DOFs, as in plain (unsmoothed) aggregation; the R factors
are the next level's near-null space, and the coarse nodes (the aggregates' centroids) are binned the same
way with ``box`` times the width, until fewer than ``coarse_dofs`` DOFs remain.

The hierarchy is independent of the solver library: :func:`hierarchy` returns scipy prolongators, and
:mod:`meshfree.solvers.iterative` runs them with PETSc's PCMG (Galerkin coarse operators, SOR smoothing, LU on the
coarsest level). Library code: no output.
"""

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..errors import NumericalError


BOX = 3                  # aggregate width in local node spacings (27 grid nodes in 3D)
MIN_FRACTION = 0.5       # aggregates with fewer than MIN_FRACTION * BOX**dim members are merged
COARSE_DOFS = 1500       # stop coarsening below this many DOFs (LU on the coarsest level)
MAX_LEVELS = 8
RANK_TOL = 1e-8          # |R_jj| below RANK_TOL * max_i |R_ii| of an aggregate: rank-deficient aggregate


def spacing(points):
    """Median distance to the nearest other point: the spacing h of a regular grid, boundary nodes
    included (the (2 dim)-th nearest, as in mls.local_spacing, is sqrt(2) h at faces and edges, which are
    most of the nodes of a thin block)."""
    points = np.asarray(points, dtype=float)
    if len(points) < 2:
        return 1.0
    dist, _ = cKDTree(points).query(points, k=2)
    h = float(np.median(dist[:, 1]))
    return h if h > 0 else 1.0


def aggregate(points, width, min_size, box=BOX):
    """Aggregate id of each point (n, dim): cubic bins of side ``width`` anchored half a spacing
    (width / box) below the points' minimum, so a grid of spacing width / box falls into whole boxes; bins
    with fewer than ``min_size`` points join the aggregate of their points' nearest point in a bin that is
    not small (each point separately). Returns (ids 0..n_agg-1 in order of first bin, n_agg)."""
    points = np.asarray(points, dtype=float)
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    lo = points.min(axis=0) - 0.5 * width / box
    cells = np.floor((points - lo) / width).astype(np.int64)
    key = np.ravel_multi_index(tuple(cells.T), tuple(cells.max(axis=0) + 1))
    _, ids = np.unique(key, return_inverse=True)
    counts = np.bincount(ids)
    small = counts[ids] < min_size
    if small.all():
        return np.zeros(n, dtype=np.int64), 1
    if small.any():
        big = np.flatnonzero(~small)
        _, nearest = cKDTree(points[big]).query(points[small])
        ids = ids.copy()
        ids[small] = ids[big[nearest]]
        _, ids = np.unique(ids, return_inverse=True)
    return ids.astype(np.int64), int(ids.max()) + 1


def tentative_prolongator(ids, n_agg, B, dofs_per_node):
    """Plain-aggregation prolongator: per aggregate, the QR factorisation of the near-null space B
    (n_points * dofs_per_node, k) restricted to its DOFs; P = blockdiag(Q_a) (CSR), and the stacked R
    factors are the coarse near-null space (n_agg * k, k), so P @ B_coarse = B and P^T P = I. The QRs are
    batched over aggregates of equal size. Raises NumericalError for a rank-deficient aggregate (fewer
    DOFs than k, or nodes on a line)."""
    k = B.shape[1]
    counts = np.bincount(ids, minlength=n_agg)
    order = np.argsort(ids, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    rows, cols, vals = [], [], []
    B_coarse = np.zeros((n_agg * k, k))
    for size in np.unique(counts):
        agg = np.flatnonzero(counts == size)
        if size * dofs_per_node < k:
            raise NumericalError(f"aggregation: aggregate {int(agg[0])} has {size * dofs_per_node} DOFs, "
                                 f"fewer than the {k} near-null-space modes")
        members = order[starts[agg][:, None] + np.arange(size)]                  # (m, size)
        dofs = (members[:, :, None] * dofs_per_node + np.arange(dofs_per_node)).reshape(len(agg), -1)
        Q, R = np.linalg.qr(B[dofs])                                             # (m, size * dpn, k), (m, k, k)
        diag = np.abs(np.diagonal(R, axis1=1, axis2=2))
        bad = diag.min(axis=1) <= RANK_TOL * diag.max(axis=1)
        if bad.any():
            raise NumericalError(f"aggregation: aggregate {int(agg[bad][0])} ({size} points) is rank-deficient "
                                 f"for the {k} near-null-space modes (points on a line?)")
        coarse = agg[:, None] * k + np.arange(k)                                  # (m, k)
        rows.append(np.repeat(dofs, k, axis=1).ravel())
        cols.append(np.tile(coarse, (1, dofs.shape[1])).ravel())
        vals.append(Q.ravel())
        B_coarse[coarse.ravel()] = R.reshape(-1, k)
    P = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(B.shape[0], n_agg * k))
    return P, B_coarse


def hierarchy(nodes, B, box=BOX, min_fraction=MIN_FRACTION, coarse_dofs=COARSE_DOFS, max_levels=MAX_LEVELS):
    """Prolongators (finest first, CSR) of the geometric aggregation of ``nodes`` (n, dim) with near-null
    space B (n * dofs_per_node, k), node-major DOFs: at least one level (a one-level PCMG would be SOR
    alone), then more while the coarsest has more than coarse_dofs DOFs. Raises NumericalError for a
    rank-deficient aggregate or nodes that do not coarsen."""
    points = np.asarray(nodes, dtype=float)
    dim = points.shape[1]
    dpn = B.shape[0] // max(len(points), 1)
    width = box * spacing(points)
    min_size = max(int(np.ceil(min_fraction * box ** dim)), 1)
    prolongators = []
    while len(prolongators) < max_levels and (not prolongators or B.shape[0] > coarse_dofs):
        ids, n_agg = aggregate(points, width, min_size, box)
        if n_agg == len(points):                                  # nothing merges: coarsening stalled
            break
        P, B = tentative_prolongator(ids, n_agg, B, dpn)
        prolongators.append(P)
        counts = np.bincount(ids, minlength=n_agg).astype(float)
        points = np.stack([np.bincount(ids, weights=points[:, d], minlength=n_agg) for d in range(dim)], 1)
        points /= counts[:, None]
        dpn, width = B.shape[1], width * box
    if not prolongators:
        raise NumericalError(f"aggregation: {len(points)} nodes do not coarsen (one node per aggregate)")
    return prolongators
