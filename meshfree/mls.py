"""Moving least squares (MLS) shape functions of the element-free Galerkin method (Section II.A.2).

phi_I(x) = p(x)^T A(x)^-1 w_I(x) p(x_I),  A(x) = sum_I w_I(x) p(x_I) p(x_I)^T,

with the basis shifted to the evaluation point and scaled by the local support size,
p(y) = p((y - x) / s), so the moment matrix stays well conditioned at any coordinate offset or scale.
Because the shift is a fixed linear change of basis, derivatives are taken with the centre frozen and
then evaluated at y = x, where p(0) = e_0 and dp/dx_k = e_{k+1} / s.

All evaluation is batched: neighbours are padded to a fixed width ``n_neighbours`` with a mask and the
moment matrices are solved as one (n_points, n_basis, n_basis) stack; there is no Python loop over
points. Array axes are always (n_points, n_neighbours, ...).
"""

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .errors import SingularMomentError, SceneError

BASES = ("linear", "quadratic")
WEIGHTS = ("cubic", "quartic")
SUPPORTS = ("circle", "rectangle")


def n_basis(dim, basis):
    return dim + 1 if basis == "linear" else (dim + 1) * (dim + 2) // 2


def weight_function(r, kind="cubic"):
    """Weight w(r) and dw/dr for normalised distance r >= 0 (zero for r >= 1)."""
    r = np.asarray(r, dtype=float)
    w = np.zeros_like(r)
    dw = np.zeros_like(r)
    if kind == "cubic":
        a = r <= 0.5
        b = (r > 0.5) & (r < 1.0)
        ra, rb = r[a], r[b]
        w[a] = 2 / 3 - 4 * ra ** 2 + 4 * ra ** 3
        dw[a] = -8 * ra + 12 * ra ** 2
        w[b] = 4 / 3 - 4 * rb + 4 * rb ** 2 - 4 / 3 * rb ** 3
        dw[b] = -4 + 8 * rb - 4 * rb ** 2
    elif kind == "quartic":
        a = r < 1.0
        ra = r[a]
        w[a] = 1 - 6 * ra ** 2 + 8 * ra ** 3 - 3 * ra ** 4
        dw[a] = -12 * ra + 24 * ra ** 2 - 12 * ra ** 3
    else:
        raise SceneError(f"unknown weight {kind!r}", key="discretization.efgm.weight")
    return w, dw


def _basis_values(xi, basis):
    """Basis p(xi) for xi (..., dim) -> (..., n_basis): [1, xi_k, xi_j xi_k (j <= k)]."""
    dim = xi.shape[-1]
    cols = [np.ones(xi.shape[:-1])] + [xi[..., k] for k in range(dim)]
    if basis == "quadratic":
        cols += [xi[..., j] * xi[..., k] for j in range(dim) for k in range(j, dim)]
    return np.stack(cols, axis=-1)


class Neighbours:
    """Padded neighbour lists of evaluation points.

    index (n_points, n_neighbours) node indices (0 where padded), mask (n_points, n_neighbours) bool,
    count (n_points,).
    """

    def __init__(self, index, mask):
        self.index, self.mask = index, mask
        self.count = mask.sum(axis=1)


def find_neighbours(nodes, points, radius, support="circle", tree=None, point_labels=None, node_bits=None):
    """Nodes whose support covers each point: circle |x - x_I| < d_I or, for rectangles, every
    |x_k - x_Ik| < d_Ik. With ``point_labels`` (n_points,) and ``node_bits`` (n_nodes,) integer bitmasks,
    only nodes visible to the point's material are kept (node_bits >> label & 1) - the paper's visibility.
    """
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    dim = nodes.shape[1]
    radius = _radius_array(radius, len(nodes), dim, support)
    reach = radius.max() * (np.sqrt(dim) if support == "rectangle" else 1.0)
    tree = cKDTree(nodes) if tree is None else tree
    lists = tree.query_ball_point(points, reach * (1 + 1e-12))
    counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(points))
    cols = np.fromiter((i for x in lists for i in x), dtype=np.int64, count=int(counts.sum()))
    rows = np.repeat(np.arange(len(points)), counts)
    diff = points[rows] - nodes[cols]
    if support == "circle":
        keep = np.einsum("ij,ij->i", diff, diff) < radius[cols, 0] ** 2
    else:
        keep = np.all(np.abs(diff) < radius[cols], axis=1)
    if point_labels is not None:
        keep &= ((node_bits[cols] >> point_labels[rows]) & 1).astype(bool)
    rows, cols = rows[keep], cols[keep]
    order = np.lexsort((cols, rows))
    rows, cols = rows[order], cols[order]
    counts = np.bincount(rows, minlength=len(points))
    width = max(int(counts.max()) if len(counts) else 0, 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(rows)) - start[rows]
    index = np.zeros((len(points), width), dtype=np.int64)
    mask = np.zeros((len(points), width), dtype=bool)
    index[rows, slot] = cols
    mask[rows, slot] = True
    return Neighbours(index, mask)


def _radius_array(radius, n, dim, support):
    """Support sizes as (n_nodes, 1) for circles or (n_nodes, dim) for rectangles."""
    r = np.asarray(radius, dtype=float)
    width = 1 if support == "circle" else dim
    if r.ndim == 0:
        r = np.full((n, width), float(r))
    elif r.ndim == 1 and r.shape[0] == n:
        r = np.repeat(r[:, None], width, axis=1)
    elif r.shape != (n, width):
        raise SceneError(f"radius must be a scalar, ({n},) or ({n}, {width}) for {support} supports; "
                         f"got shape {r.shape}", key="radius")
    if np.any(~np.isfinite(r)) or np.any(r <= 0):
        raise SceneError("support radii must be positive and finite", key="radius")
    return r


def _weights(nodes, points, nb, radius, weight, support, derivatives):
    """Weights (n_points, n_nbr) and their x-derivatives (dim, n_points, n_nbr)."""
    dim = nodes.shape[1]
    diff = points[:, None, :] - nodes[nb.index]            # x - x_I, (m, k, dim)
    rad = radius[nb.index]                                 # (m, k, 1 or dim)
    if support == "circle":
        dist = np.sqrt(np.einsum("mkd,mkd->mk", diff, diff))
        r = dist / rad[..., 0]
        w, dw = weight_function(r, weight)
        w = np.where(nb.mask, w, 0.0)
        if not derivatives:
            return w, None
        with np.errstate(invalid="ignore", divide="ignore"):
            factor = np.where(dist > 0, dw / (dist * rad[..., 0]), 0.0)
        factor = np.where(nb.mask, factor, 0.0)
        return w, np.moveaxis(factor[..., None] * diff, -1, 0)
    r = np.abs(diff) / rad
    wk, dwk = weight_function(r, weight)                   # (m, k, dim)
    w = np.where(nb.mask, np.prod(wk, axis=-1), 0.0)
    if not derivatives:
        return w, None
    dws = []
    for k in range(dim):
        others = np.prod(np.delete(wk, k, axis=-1), axis=-1) if dim > 1 else 1.0
        dws.append(np.where(nb.mask, dwk[..., k] * np.sign(diff[..., k]) / rad[..., k] * others, 0.0))
    return w, np.stack(dws)


def moment_condition(nodes, points, radius, basis="linear", weight="cubic", support="circle",
                     neighbours=None, **nbkw):
    """Condition number (n_points,) of the scaled moment matrix at each point (inf if singular)."""
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    dim = nodes.shape[1]
    rad = _radius_array(radius, len(nodes), dim, support)
    nb = neighbours or find_neighbours(nodes, points, rad, support, **nbkw)
    A, _, _, _ = _moments(nodes, points, nb, rad, basis, weight, support, derivatives=False)
    with np.errstate(all="ignore"):
        s = np.linalg.svd(A, compute_uv=False)
        cond = np.where(s[:, -1] > 0, s[:, 0] / np.where(s[:, -1] > 0, s[:, -1], 1), np.inf)
    cond[nb.count < n_basis(dim, basis)] = np.inf
    return cond, nb


def _moments(nodes, points, nb, rad, basis, weight, support, derivatives):
    scale = np.where(nb.mask, rad[nb.index].max(axis=-1), 0).max(axis=1)   # (m,) local support size
    scale = np.where(scale > 0, scale, 1.0)
    xi = (nodes[nb.index] - points[:, None, :]) / scale[:, None, None]
    P = _basis_values(xi, basis)                                             # (m, k, nb)
    w, dw = _weights(nodes, points, nb, rad, weight, support, derivatives)
    A = np.einsum("mk,mka,mkb->mab", w, P, P)
    return A, P, (w, dw), scale


def shape_functions(nodes, points, radius, basis="linear", weight="cubic", support="circle", *,
                    derivatives=True, condition_limit=1e12, neighbours=None, point_labels=None,
                    node_bits=None, tree=None):
    """MLS shape functions and gradients at ``points``.

    nodes (n_nodes, dim), points (n_points, dim); radius scalar or (n_nodes,) (circle) or
    (n_nodes, dim) (rectangle, half-widths). Returns ``(Phi, [dPhi_dx, dPhi_dy(, dPhi_dz)])`` as
    scipy.sparse CSR of shape (n_points, n_nodes) (the list is None when derivatives=False).
    Raises SingularMomentError naming the first point whose moment matrix has fewer neighbours than
    basis terms or a condition number above ``condition_limit``.
    """
    if basis not in BASES:
        raise SceneError(f"unknown basis {basis!r}", key="discretization.efgm.basis")
    if support not in SUPPORTS:
        raise SceneError(f"unknown support {support!r}", key="discretization.efgm.support")
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    dim = nodes.shape[1]
    rad = _radius_array(radius, len(nodes), dim, support)
    nb = neighbours or find_neighbours(nodes, points, rad, support, tree=tree,
                                       point_labels=point_labels, node_bits=node_bits)
    A, P, (w, dw), scale = _moments(nodes, points, nb, rad, basis, weight, support, derivatives)
    nbas = P.shape[-1]
    with np.errstate(all="ignore"):
        sv = np.linalg.svd(A, compute_uv=False)
        cond = sv[:, 0] / sv[:, -1]
    bad = ~np.isfinite(cond) | (cond > condition_limit) | (nb.count < nbas)
    if np.any(bad):
        i = int(np.nonzero(bad)[0][0])
        raise SingularMomentError(
            f"moment matrix singular or ill-conditioned (cond={cond[i]:.3g}) at point {i} "
            f"{np.array2string(points[i], precision=6)} with {int(nb.count[i])} neighbours "
            f"(basis needs {nbas}; {int(bad.sum())} such points): enlarge the support (dilation) or enable adaptive",
            point=points[i], n_neighbours=int(nb.count[i]))
    e0 = np.zeros((len(points), nbas, 1))
    e0[:, 0] = 1.0
    gamma = np.linalg.solve(A, e0)[..., 0]                                   # (m, nb)
    Pg = np.einsum("mka,ma->mk", P, gamma)
    phi = w * Pg
    rows = np.broadcast_to(np.arange(len(points))[:, None], nb.index.shape)[nb.mask]
    cols = nb.index[nb.mask]
    shape = (len(points), len(nodes))
    Phi = sp.csr_matrix((phi[nb.mask], (rows, cols)), shape=shape)
    if not derivatives:
        return Phi, None
    grads = []
    for k in range(dim):
        dA = np.einsum("mk,mka,mkb->mab", dw[k], P, P)
        rhs = -np.einsum("mab,mb->ma", dA, gamma)
        rhs[:, 1 + k] += 1.0 / scale
        dgamma = np.linalg.solve(A, rhs[..., None])[..., 0]
        dphi = dw[k] * Pg + w * np.einsum("mka,ma->mk", P, dgamma)
        grads.append(sp.csr_matrix((dphi[nb.mask], (rows, cols)), shape=shape))
    return Phi, grads


def local_spacing(nodes):
    """Local node spacing (n_nodes,): distance to the (2 dim)-th nearest other node (h on a regular grid)."""
    nodes = np.asarray(nodes, dtype=float)
    k = min(2 * nodes.shape[1] + 1, len(nodes))
    dist, _ = cKDTree(nodes).query(nodes, k=k)
    return dist[:, -1]


def adaptive_radii(nodes, points, radius, basis="linear", weight="cubic", support="circle", *, adaptive=True,
                   min_neighbours=0, condition_limit=1e10, growth_factor=1.2, max_growth_steps=12,
                   point_labels=None, node_bits=None):
    """Grow node supports until the moment matrix is invertible and well conditioned at every point.

    radius: initial (n_nodes,) sizes. Each round, the supports of the 2 x n_basis nodes nearest to every
    failing point (fewer than max(n_basis, min_neighbours) neighbours or cond > condition_limit) grow by
    ``growth_factor``. Returns (n_nodes,) for circles or (n_nodes, dim) for rectangles. Raises
    SingularMomentError naming the first failing point when ``adaptive`` is False or the growth is
    exhausted.
    """
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    dim = nodes.shape[1]
    radius = np.array(radius, dtype=float)
    if radius.ndim == 0:
        radius = np.full(len(nodes), float(radius))
    if support == "rectangle" and radius.ndim == 1:
        radius = np.repeat(radius[:, None], dim, axis=1)
    need = max(n_basis(dim, basis), min_neighbours)
    tree = cKDTree(nodes)
    for step in range(max_growth_steps + 1):
        cond, nb = moment_condition(nodes, points, radius, basis, weight, support, tree=tree,
                                    point_labels=point_labels, node_bits=node_bits)
        bad = (cond > condition_limit) | (nb.count < need)
        if not np.any(bad):
            return radius
        i = int(np.nonzero(bad)[0][0])
        if not adaptive or step == max_growth_steps:
            why = "adaptive growth exhausted" if adaptive else "adaptive = false"
            raise SingularMomentError(
                f"support too small: moment matrix singular or cond={cond[i]:.3g} > condition_limit at point "
                f"{i} {np.array2string(points[i], precision=6)} with {int(nb.count[i])} neighbours "
                f"(needs {need}; {why}); increase dilation", point=points[i], n_neighbours=int(nb.count[i]))
        k = min(len(nodes), 2 * need)
        if point_labels is None:
            _, near = tree.query(points[bad], k=k)
            grow = np.unique(near)
        else:  # grow the nearest nodes the failing points can see
            _, near = tree.query(points[bad], k=min(len(nodes), 4 * k))
            near = np.atleast_2d(near)
            visible = ((node_bits[near] >> point_labels[bad][:, None]) & 1).astype(bool)
            rank = np.cumsum(visible, axis=1)
            grow = np.unique(near[visible & (rank <= k)])
            if grow.size == 0:
                grow = np.unique(near)
        radius[grow] = radius[grow] * growth_factor
    return radius
