"""Material interfaces under visibility: their Gauss points (mesh facets between two regions, or the
faces of box regions) and the symmetric Nitsche terms that couple the two sides (Annavarapu et al. 2012).
"""

import numpy as np
import scipy.sparse as sp

from ..scene.materials import stiffness_at
from ..scene.quadrature import cell_gauss, grid_cells, piecewise_edges
from .operators import material_operator, strain_operator, traction_operator, vector_operator
from .quadrature import boundary_order, region_planes


def interface_quadrature(scene):
    """Gauss points on the material interfaces of a scene with ``interface`` coupling: (points, weights,
    normals, sides), sides (q, 2) the region indices of the two sides, normals from sides[:, 0] to
    sides[:, 1]; None without coupling. The interfaces are the mesh facets between cells of two regions
    (each cell's region is that of its centroid)."""
    if scene.discretization["efgm"]["interface"] == "none":
        return None
    dom = scene.domain
    if not hasattr(dom, "interface_quadrature"):           # an analytic rectangle or box with box regions
        return box_interface_quadrature(scene, boundary_order(scene))
    labels = scene.region_index(dom.vertices[dom.cells].mean(axis=1))
    return dom.interface_quadrature(labels, boundary_order(scene))


def interface_terms(scene, model, quadrature):
    """Symmetric Nitsche coupling of the two sides of each material interface (visibility makes the
    approximation discontinuous there), added to K^b:
    - int {sigma(u) n} . [v] - int {sigma(v) n} . [u] + int beta [u] . [v], with [u] = u_a - u_b the jump
    from side a to side b (n points from a to b) and the weighted average {sigma n} = g_a sigma_a n +
    g_b sigma_b n, g_a = E_b / (E_a + E_b), g_b = E_a / (E_a + E_b), beta = interface_beta 2 E_a E_b /
    (E_a + E_b) / h (the harmonic mean of the sides' moduli, E = the material's largest Young's
    modulus). These weights keep the stabilisation needed for coercivity bounded by the softer side
    whatever the contrast (Annavarapu et al. 2012). Consistent: the exact solution satisfies it, so the
    method converges at the smooth rate where a shared continuous MLS approximation cannot bend at the
    interface (its energy error then falls as h^(1/2))."""
    pts, w, normals, sides = quadrature
    dim, e = scene.dim, scene.discretization["efgm"]
    modulus = np.array([scene.materials[name].E_max if name in scene.materials else np.nan
                        for name in scene.region_names])
    N, T, E = [], [], []
    for k in range(2):
        Phi, grads = model.shape(pts, labels=sides[:, k])
        c = stiffness_at(scene, pts, sides[:, k])
        N.append(vector_operator(Phi, dim))
        T.append(traction_operator(normals, dim) @ material_operator(c, np.ones(len(pts))) @ strain_operator(grads))
        E.append(modulus[sides[:, k]])
    ga, gb = E[1] / (E[0] + E[1]), E[0] / (E[0] + E[1])
    beta = e["interface_beta"] * 2.0 * E[0] * E[1] / (E[0] + E[1]) / scene.discretization["spacing"]

    def per_row(v):                                                    # rows are component-major
        return sp.diags(np.tile(v, dim))

    jump = N[0] - N[1]
    average = per_row(ga) @ T[0] + per_row(gb) @ T[1]
    cross = jump.T @ per_row(w) @ average
    return (jump.T @ per_row(w * beta) @ jump - cross - cross.T).tocsr()


def box_interface_quadrature(scene, order):
    """Gauss points on the interfaces between the box regions of an analytic rectangle or box, in the
    layout of :func:`interface_quadrature`: on every plane of :func:`region_planes`, the tiles of the
    grid cut at all the planes (and divided to about h) whose two sides lie in different regions (the
    region is constant on each side of a tile, since it changes only at the planes)."""
    dim, h = scene.dim, scene.discretization["spacing"]
    lo, hi = scene.domain.bbox
    planes = region_planes(scene)
    eps = 1e-6 * h
    per_tile = order ** (dim - 1)
    out = [[] for _ in range(4)]
    for k in range(dim):
        others = [a for a in range(dim) if a != k]
        tile_lo, tile_size = grid_cells([piecewise_edges(lo[a], hi[a], h, planes[a]) for a in others])
        for c in planes[k]:
            centre = np.empty((len(tile_lo), dim))
            centre[:, others] = tile_lo + 0.5 * tile_size
            centre[:, k] = c
            below, above = centre.copy(), centre.copy()
            below[:, k] -= eps
            above[:, k] += eps
            la, lb = scene.region_index(below), scene.region_index(above)
            keep = (la != lb) & scene.domain.contains(below) & scene.domain.contains(above)
            if not keep.any():
                continue
            q, weights = cell_gauss(tile_lo[keep], tile_size[keep], order)
            pts = np.empty((len(q), dim))
            pts[:, others] = q
            pts[:, k] = c
            normal = np.zeros((int(keep.sum()), dim))
            normal[:, k] = np.where(la[keep] < lb[keep], 1.0, -1.0)       # from the smaller label's side
            sides = np.sort(np.stack([la[keep], lb[keep]], 1), axis=1)
            found = (pts, weights, np.repeat(normal, per_tile, axis=0), np.repeat(sides, per_tile, axis=0))
            for lst, arr in zip(out, found):
                lst.append(arr)
    if not out[0]:
        return np.zeros((0, dim)), np.zeros(0), np.zeros((0, dim)), np.zeros((0, 2), dtype=np.int64)
    return tuple(np.concatenate(lst) for lst in out)


def has_nitsche(scene):
    """True if the scene's EFGM system has symmetric Nitsche terms (constraints or material interfaces)."""
    return (any(c["method"] == "nitsche" for c in scene.constraints)
            or scene.discretization["efgm"]["interface"] == "nitsche")
