"""Gauss rules: 1D Gauss-Legendre, tensor rules on boxes, collapsed rules on simplices, and grids of
cells (edges cut at given planes). The EFGM background cells built from them are in
:mod:`meshfree.efgm.quadrature`.
"""

import numpy as np

import itertools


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
