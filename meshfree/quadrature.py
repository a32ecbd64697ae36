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


def background_cells(domain, nodes, cells="paper", order="paper"):
    """Background-cell Gauss quadrature over ``domain``.

    cells: 'paper' (about n_t cells in 2D, n_t**1.5 in 3D, i.e. m_c = sqrt(n_t) per direction on a
    square/cube, split in proportion to the extents otherwise), 'paper_literal' (m_c = ceil(sqrt(n_t))
    in every direction whatever the aspect ratio), an int, or one int per direction.
    order: 'paper' (n_Q = ceil(sqrt(m)) + 2, m = nodes in the cell) or a fixed number per direction.
    Returns points (q, dim), weights (q,). Cells partly outside keep only the inside points.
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
    idx = np.floor((nodes - lo) / size).astype(int)
    idx = np.clip(idx, 0, counts - 1)
    flat = np.ravel_multi_index(idx.T, counts)
    per_cell = np.bincount(flat, minlength=int(np.prod(counts)))
    if order == "paper":
        n_q = np.ceil(np.sqrt(per_cell)).astype(int) + 2
    else:
        n_q = np.full(per_cell.shape, int(order))
    all_pts, all_w = [], []
    corners = np.array(np.unravel_index(np.arange(per_cell.size), counts)).T * size + lo
    for nq in np.unique(n_q):
        sel = np.nonzero(n_q == nq)[0]
        ref, rw = tensor_rule(nq, dim)
        pts = corners[sel, None, :] + ref[None, :, :] * size
        w = np.broadcast_to(rw * np.prod(size), (len(sel), len(rw)))
        all_pts.append(pts.reshape(-1, dim))
        all_w.append(w.reshape(-1))
    pts = np.concatenate(all_pts)
    w = np.concatenate(all_w)
    inside = domain.contains(pts)
    return pts[inside], w[inside]
