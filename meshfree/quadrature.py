"""Gauss rules: 1D Gauss-Legendre, tensor rules on boxes, collapsed rules on simplices, and the
EFGM background-cell quadrature of Section II.B.4.b (m_c cells per direction, n_Q = ceil(sqrt(m)) + 2
points per direction in a cell with m nodes; cells cut by the boundary keep only their inside points).
"""

import itertools

import numpy as np


def gauss_legendre(n):
    """Points and weights (n,), (n,) of the n-point Gauss-Legendre rule on [0, 1]."""
    x, w = np.polynomial.legendre.leggauss(int(n))
    return 0.5 * (x + 1.0), 0.5 * w


def tensor_rule(n, dim):
    """n**dim-point tensor Gauss rule on the unit cube: points (q, dim), weights (q,)."""
    x, w = gauss_legendre(n)
    pts = np.array(list(itertools.product(x, repeat=dim)))
    wts = np.prod(np.array(list(itertools.product(w, repeat=dim))), axis=1)
    return pts, wts


def simplex_rule(n, dim):
    """Collapsed (Duffy) tensor Gauss rule on the reference simplex, exact for degree 2n - 2 - (dim - 1).

    Returns barycentric-free reference points (q, dim) in {x_i >= 0, sum x_i <= 1} and weights (q,).
    """
    pts, wts = tensor_rule(n, dim)
    if dim == 2:
        u, v = pts[:, 0], pts[:, 1]
        x = u
        y = v * (1 - u)
        return np.stack([x, y], 1), wts * (1 - u)
    u, v, s = pts[:, 0], pts[:, 1], pts[:, 2]
    x = u
    y = v * (1 - u)
    z = s * (1 - u) * (1 - v)
    return np.stack([x, y, z], 1), wts * (1 - u) ** 2 * (1 - v)


def cut_edges(edges, planes):
    """Sorted cell edges along one axis with the coordinates ``planes`` inside them added, so that no
    cell straddles a plane; an edge within 1e-9 of a cell's width of a plane is moved onto it instead
    (no sliver cells)."""
    edges = np.array(edges, dtype=float)
    width = float(np.min(np.diff(edges))) if len(edges) > 1 else 0.0
    extra = []
    for p in planes:
        if not edges[0] < p < edges[-1]:
            continue
        near = int(np.argmin(np.abs(edges - p)))
        if abs(edges[near] - p) <= 1e-9 * width:
            edges[near] = p
        else:
            extra.append(p)
    return np.sort(np.concatenate([edges, extra])) if extra else edges


def piecewise_edges(lo, hi, h, planes=()):
    """Cell edges on [lo, hi]: cut at the ``planes`` inside it, each piece divided into cells of about h
    (at least one); the cuts are edges exactly."""
    cuts = np.unique(np.concatenate([[lo, hi], [p for p in planes if lo < p < hi]]))
    pieces = [np.linspace(a, b, max(1, int(round((b - a) / h))) + 1)[:-1] for a, b in zip(cuts[:-1], cuts[1:])]
    return np.concatenate(pieces + [[hi]])


def grid_cells(edges):
    """The cells of the tensor grid of per-axis ``edges`` in C order: lower corners and sizes (c, dim)."""
    lo = np.stack(np.meshgrid(*[e[:-1] for e in edges], indexing="ij"), -1).reshape(-1, len(edges))
    size = np.stack(np.meshgrid(*[np.diff(e) for e in edges], indexing="ij"), -1).reshape(-1, len(edges))
    return lo, size


def cell_gauss(cell_lo, cell_size, n):
    """The n-point-per-direction tensor Gauss rule on every box cell (lower corners, sizes (c, d)):
    points (c n^d, d), weights (c n^d,), cell by cell."""
    d = cell_lo.shape[1]
    ref, rw = tensor_rule(n, d)
    pts = (cell_lo[:, None, :] + ref[None] * cell_size[:, None, :]).reshape(-1, d)
    return pts, (rw[None, :] * np.prod(cell_size, axis=1)[:, None]).reshape(-1)


def background_cells(domain, nodes, cells="paper", order="paper", planes=None):
    """Background-cell Gauss quadrature over ``domain``.

    cells: 'paper' (about n_t cells in 2D, n_t**1.5 in 3D, i.e. m_c = sqrt(n_t) per direction on a
    square/cube, split in proportion to the extents otherwise), 'paper_literal' (m_c = ceil(sqrt(n_t))
    in every direction whatever the aspect ratio), an int, or one int per direction.
    order: 'paper' (n_Q = ceil(sqrt(m)) + 2, m = nodes in the cell) or a fixed number per direction.
    Returns points (q, dim), weights (q,). Cells partly outside keep only the inside points.
    ``planes`` (one list of coordinates per axis, e.g. the faces of material regions): the cells that
    straddle one are cut in two there (:func:`cut_edges`), each part with its own node count and rule.
    """
    lo, hi = domain.bbox
    dim = len(lo)
    n_t = len(nodes)
    if cells == "paper":
        # m_c = sqrt(n_t) per direction on a square domain, i.e. about n_t cells in all (2D); on an
        # elongated domain the same total is split in proportion to the extents so cells stay square.
        total = n_t if dim == 2 else n_t ** 1.5
        ext = hi - lo
        counts = np.maximum(1, np.round(ext * (total / np.prod(ext)) ** (1 / dim))).astype(int)
    elif cells == "paper_literal":
        counts = np.full(dim, int(np.ceil(np.sqrt(n_t))))
    elif isinstance(cells, int):
        counts = np.full(dim, cells)
    else:
        counts = np.asarray(cells, dtype=int)
    size = (hi - lo) / counts
    if planes is not None and any(len(p) for p in planes):
        return _cut_background_cells(domain, nodes, lo, size, counts, order, planes)
    idx = np.floor((nodes - lo) / size).astype(int)
    idx = np.clip(idx, 0, counts - 1)
    flat = np.ravel_multi_index(idx.T, counts)
    per_cell = np.bincount(flat, minlength=int(np.prod(counts)))
    corners = np.array(np.unravel_index(np.arange(per_cell.size), counts)).T * size + lo
    return _cell_rules(domain, corners, np.broadcast_to(size, corners.shape), per_cell, order)


def _cut_background_cells(domain, nodes, lo, size, counts, order, planes):
    """:func:`background_cells` on the uniform cells (lo, size, counts) cut at ``planes``."""
    dim = len(lo)
    edges = [cut_edges(np.arange(counts[k] + 1) * size[k] + lo[k], planes[k]) for k in range(dim)]
    counts = np.array([len(e) - 1 for e in edges])
    idx = np.stack([np.clip(np.searchsorted(edges[k], nodes[:, k], side="right") - 1, 0, counts[k] - 1)
                    for k in range(dim)], 1)
    per_cell = np.bincount(np.ravel_multi_index(idx.T, counts), minlength=int(np.prod(counts)))
    return _cell_rules(domain, *grid_cells(edges), per_cell, order)


def _cell_rules(domain, cell_lo, cell_size, per_cell, order):
    """Tensor Gauss rules on the cells (lower corners, sizes (c, dim)) holding ``per_cell`` nodes each:
    n_Q = ceil(sqrt(m)) + 2 points per direction ('paper') or ``order``; the points inside the domain."""
    n_q = np.ceil(np.sqrt(per_cell)).astype(int) + 2 if order == "paper" else np.full(per_cell.shape, int(order))
    all_pts, all_w = [], []
    for nq in np.unique(n_q):
        sel = np.nonzero(n_q == nq)[0]
        pts, w = cell_gauss(cell_lo[sel], cell_size[sel], nq)
        all_pts.append(pts)
        all_w.append(w)
    pts, w = np.concatenate(all_pts), np.concatenate(all_w)
    inside = domain.contains(pts)
    return pts[inside], w[inside]
