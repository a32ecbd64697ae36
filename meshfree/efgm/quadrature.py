"""The volume quadrature of an EFGM model (Section II.B.4.b): the paper's background cells (m_c cells
per direction, n_Q = ceil(sqrt(m)) + 2 points per direction in a cell with m nodes; cells cut by the
boundary keep only their inside points), the conforming scheme, or the cells of a gmsh mesh; cut at the
region faces whenever the regions carry their own materials. Also the boundary rule's order and the
check that the quadrature has enough points for the DOFs.
"""

import numpy as np

from ..errors import NumericalError
from ..scene.materials import n_voigt
from ..scene.quadrature import cell_gauss, cut_edges, grid_cells


def domain_quadrature(scene, nodes):
    """Volume Gauss points and weights of a scene: the cells of a gmsh mesh (unless ``mesh_cells`` is false),
    else background cells (or the conforming scheme) cut at the region boxes' faces whenever
    :func:`cuts_at_regions`, so that every region's measure is integrated exactly and no point lies on a
    region boundary. Background cells on a gmsh mesh keep the Gauss points inside the mesh."""
    q = scene.discretization["efgm"]["quadrature"]
    h = scene.discretization["spacing"]
    if hasattr(scene.domain, "cell_quadrature") and q["mesh_cells"]:     # gmsh meshes integrate on their cells
        order = 3 if q["order"] == "paper" else q["order"]
        return scene.domain.cell_quadrature(order)
    planes = region_planes(scene) if cuts_at_regions(scene) else None
    if q["scheme"] == "conforming":
        order = 4 if q["order"] == "paper" else q["order"]
        if planes is None:
            return scene.domain.conforming_quadrature(h, order)
        return scene.domain.conforming_quadrature(h, order, planes=planes)
    return background_cells(scene.domain, nodes, q["cells"], q["order"], planes=planes)


def cuts_at_regions(scene):
    """True when the volume cells must be cut at the region boxes' faces: the regions carry their own
    materials (moduli or densities), or the interfaces are coupled. A cell straddling two materials would
    integrate both with one rule, and Gauss points on a face would all take one side (on a plate with the
    interface on a node column, 0.531 of the area went to the left half instead of 0.510)."""
    return scene.discretization["efgm"]["interface"] != "none" or len(scene.materials) > 1


def region_planes(scene):
    """Per axis, the coordinates of the region boxes' faces strictly inside the domain's bounding box
    (sorted): where the region of a point can change on an analytic geometry, whose regions are boxes
    in priority order."""
    lo, hi = scene.domain.bbox
    planes = [set() for _ in range(scene.dim)]
    for r in scene.regions:
        if r["box"] is not None:
            for k in range(scene.dim):
                planes[k].update(float(c) for c in r["box"][k] if lo[k] < c < hi[k])
    return [np.array(sorted(p)) for p in planes]


def check_quadrature_count(scene, n_nodes, n_points):
    """K = sum over the quadrature points of B^T D B w has rank at most n_voigt x n_points, so with fewer
    point-strains than DOFs beyond the rigid-body motions it has zero-energy modes for certain; raises
    NumericalError naming the quadrature keys. (A necessary condition only: one Gauss point per cell
    passes it on the 3D block at h = 0.25 and still leaves 19 such modes, which the solve's
    :func:`meshfree.efgm.backend.check_zero_energy` catches.)"""
    dim = scene.dim
    rank = n_voigt(dim) * n_points
    free = dim * n_nodes - (3 if dim == 2 else 6)
    if rank < free:
        q = scene.discretization["efgm"]["quadrature"]
        raise NumericalError(
            f"{n_points} quadrature points x {n_voigt(dim)} strains = {rank} < {free} DOFs beyond the rigid-body "
            f"motions: K has zero-energy modes (order {q['order']!r}, cells {q['cells']!r}); raise "
            "discretization.efgm.quadrature.order or .cells")


def boundary_order(scene):
    q = scene.discretization["efgm"]["quadrature"]
    if q["boundary_order"]:
        return q["boundary_order"]
    return 4 if q["order"] == "paper" else max(2, q["order"])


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
