"""Fields of a static solution at points, and the mesh that shows them (ParaView), for either backend.

Stress follows the material law of the region each point lies in (:func:`meshfree.scene.materials.stiffness_at`,
the one both backends assemble with). 2D fields are padded to 3D for display: plane strain has
sigma_zz = c[zz] . eps (eps_zz = 0), plane stress has sigma_zz = 0 (eps_zz is not shown, 0 in the
padded strain); von Mises uses the full 3D stress.

The display mesh is each backend model's ``display_mesh()``: the FEM mesh's vertices and cells; for EFGM
the gmsh mesh when the scene has one, else a Delaunay triangulation (tetrahedralisation) of the nodes with
the simplices outside the domain dropped, used only for display.
"""

import numpy as np

from .scene.materials import VOIGT_3D, stiffness_at

PLANE = [0, 1, 3]                         # xx, yy, xy in the 3D Voigt order


def as_points(points, dim):
    """(m, dim) float points from one point (dim,) or many (m, dim); ValueError naming the shape otherwise."""
    p = np.asarray(points, dtype=float)
    if p.ndim == 1 and p.shape[0] == dim:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != dim:
        raise ValueError(f"points must have shape ({dim},) or (m, {dim}), got {np.shape(points)}")
    return p


def displacement_gradient(gradients, U):
    """Displacement gradients (m, d, d), [k, i, j] = du_i / dx_j, from a model's gradient matrices at m points
    (``model.gradient(points)``: d matrices (m, nodes), one per derivative direction) and its unknowns U
    (nodes * d,) or (nodes, d), node-major. Either backend."""
    G = list(gradients)
    u = np.asarray(U).reshape(-1, len(G))
    return np.stack([g @ u for g in G], axis=2)


def frame_strains(frame, grad):
    """Small-strain normal components (m, 3) along the three columns of ``frame`` (m, 3, 3):
    e_a = a^T sym(grad) a, with ``grad`` (m, 3, 3), grad[k, i, j] = du_i / dx_j (for an LV's
    ``cardiac_frame``: circumferential, longitudinal, radial). ValueError naming the shapes otherwise."""
    f = np.asarray(frame, dtype=float)
    g = np.asarray(grad, dtype=float)
    if f.ndim != 3 or f.shape[1:] != (3, 3) or g.shape != f.shape:
        raise ValueError(f"frame and grad must both be (m, 3, 3), not {f.shape} and {g.shape}")
    strain = 0.5 * (g + np.swapaxes(g, 1, 2))
    return np.einsum("mik,mij,mjk->mk", f, strain, f)         # e[m, k] = f[:, k]^T strain f[:, k]


def _voigt(eps):
    """Engineering Voigt strains (m, 3 or 6) of tensor strains (m, d, d)."""
    d = eps.shape[1]
    if d == 2:
        return np.stack([eps[:, 0, 0], eps[:, 1, 1], 2 * eps[:, 0, 1]], 1)
    return np.stack([eps[:, i, j] * (1 if i == j else 2) for i, j in VOIGT_3D], 1)


def _tensor(v, d):
    """Symmetric tensors (m, d, d) of Voigt stresses (m, 3 or 6)."""
    out = np.zeros((len(v), d, d))
    pairs = ((0, 0), (1, 1), (0, 1)) if d == 2 else VOIGT_3D
    for a, (i, j) in enumerate(pairs):
        out[:, i, j] = out[:, j, i] = v[:, a]
    return out


def _per_point(c, m):
    c = np.asarray(c, dtype=float)
    return np.broadcast_to(c, (m,) + c.shape[-2:]) if c.ndim == 2 else c


def stress(result, points):
    """Cauchy stress tensors (m, dim, dim) at points."""
    scene = result.model.scene
    p = as_points(points, result.dim)
    c = _per_point(stiffness_at(scene, p), len(p))
    return _tensor(np.einsum("mab,mb->ma", c, _voigt(result.strain(p))), result.dim)


def stress_3d(result, points):
    """Stress tensors padded to (m, 3, 3): sigma_zz of plane strain from the 3D law, 0 in plane stress."""
    scene = result.model.scene
    p = as_points(points, result.dim)
    s = stress(result, p)
    if result.dim == 3:
        return s
    out = np.zeros((len(p), 3, 3))
    out[:, :2, :2] = s
    if scene.plane == "strain":
        labels = scene.region_index(p)
        eps = _voigt(result.strain(p))
        for k in np.unique(labels):
            mask = labels == k
            c3 = _per_point(scene.materials[scene.region_names[k]].stiffness_3d(p[mask]), int(mask.sum()))
            out[mask, 2, 2] = np.einsum("mb,mb->m", c3[:, 2, PLANE], eps[mask])
    return out


def von_mises(result, points):
    """Von Mises equivalent stress (m,) at points, from the 3D stress (:func:`stress_3d`)."""
    s = stress_3d(result, points)
    dev = s - np.trace(s, axis1=1, axis2=2)[:, None, None] * np.eye(3) / 3.0
    return np.sqrt(1.5 * np.einsum("mij,mij->m", dev, dev))


def _pad(v, width=3):
    v = np.asarray(v, dtype=float)
    return v if v.shape[1] == width else np.column_stack([v, np.zeros((len(v), width - v.shape[1]))])


def point_data(result, points):
    """The fields shown in ParaView at points: displacement (m, 3), strain and stress (m, 9, full
    tensors), von_mises (m,), region (m, index into the scene's region names), fibre (m, 3: the unit fibre
    direction, zero where the material is isotropic)."""
    scene = result.model.scene
    p = as_points(points, result.dim)
    eps = result.strain(p)
    eps3 = np.zeros((len(p), 3, 3))
    eps3[:, :result.dim, :result.dim] = eps
    s3 = stress_3d(result, p)
    dev = s3 - np.trace(s3, axis1=1, axis2=2)[:, None, None] * np.eye(3) / 3.0
    labels = scene.region_index(p)
    fibre = np.zeros((len(p), 3))
    for k in np.unique(labels):
        mask = labels == k
        f = scene.materials[scene.region_names[k]].fiber_directions(p[mask])
        if f is not None:
            fibre[mask] = f
    return {"displacement": _pad(result.displacement(p)), "strain": eps3.reshape(-1, 9),
            "stress": s3.reshape(-1, 9), "von_mises": np.sqrt(1.5 * np.einsum("mij,mij->m", dev, dev)),
            "region": labels.astype(np.int32), "fibre": fibre}


def to_meshio(result):
    """A meshio.Mesh of the solution: the model's display mesh (triangles or tetrahedra) with
    :func:`point_data` at its vertices; ``field_data`` names the regions (name -> [index, dim])."""
    import meshio
    points, cells = result.model.display_mesh()
    points = as_points(points, result.dim) if len(points) else np.zeros((0, result.dim))
    kind = "triangle" if result.dim == 2 else "tetra"
    scene = result.model.scene
    return meshio.Mesh(_pad(points), [(kind, np.asarray(cells, dtype=np.int64))],
                       point_data=point_data(result, points),
                       field_data={str(n): np.array([k, result.dim]) for k, n in enumerate(scene.region_names)})


def delaunay_display_cells(domain, nodes):
    """Simplices of a Delaunay triangulation of ``nodes`` whose centroids lie in ``domain`` (display only)."""
    from scipy.spatial import Delaunay
    nodes = np.asarray(nodes, dtype=float)
    tri = Delaunay(nodes, qhull_options="Qbb Qc Qz Q12" if nodes.shape[1] > 2 else "Qbb Qc Qz")
    simplices = tri.simplices
    keep = domain.contains(nodes[simplices].mean(axis=1))
    vol = np.abs(np.linalg.det(nodes[simplices[:, 1:]] - nodes[simplices[:, :1]]))
    keep &= vol > 1e-12 * np.max(vol, initial=0.0)
    return simplices[keep]
