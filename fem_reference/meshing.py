"""Meshes of the FEM reference.

* ``discretization.fem.mesh = "gmsh"`` (default): every geometry kind is built with the gmsh Python API
  (OpenCASCADE kernel, one thread): rectangle, annulus (disk minus disk), box, spherical shell (ball
  minus ball). Axis-aligned region boxes are fragmented into the domain, so that region interfaces are
  mesh edges/faces. The mesh size is ``discretization.spacing``; rectangles and boxes without regions
  are meshed transfinite (structured simplices, ``round(size / h)`` divisions per side, the same node
  set as the scene's grid). Named physical groups are created for every boundary (tags 1, 2, ... in
  the order of ``domain.boundary_names``) and region (tags 1, 2, ... in the order of
  ``scene.region_names``); boundary curves/surfaces are classified by checking that all their mesh
  nodes satisfy ``domain.on_boundary``. Gmsh-file geometries are meshed directly from their file
  (``.geo``: with the mesh sizes in the file; ``.msh``: as stored); their physical groups are kept
  by name, with one physical group per gmsh entity so that overlapping groups stay representable.
  The mesh geometry is always affine (P1), also for degree 2 spaces. The ``lv_ellipsoid`` phantom is
  meshed once, by the scene contract: its dolfinx mesh is made of exactly ``scene.domain.vertices`` and
  ``.cells`` (the EFGM nodes and cells, P1 on the same nodes), its boundary facets tagged from
  ``scene.domain.facets`` (:func:`domain_mesh`).
* ``discretization.fem.mesh = "nodes"``: a Delaunay triangulation/tetrahedralisation of exactly
  ``scene.node_positions()`` (qhull with joggle ``QJ``, after a small generic shear so that
  co-spherical grid nodes give a conforming triangulation); flat simplices on the hull and simplices
  whose centroid lies outside the domain (non-convex domains) are dropped, and the result is checked
  to be conforming (NumericalError otherwise, e.g. a Delaunay triangulation that does not respect a
  re-entrant boundary). For a gmsh geometry whose nodes are its mesh vertices, the file's simplices
  are used. Boundary facets are tagged by ``domain.on_boundary`` of all their vertices.

Nothing is cached on disk.
"""

import numpy as np
from scipy.spatial import Delaunay

from meshfree.errors import NumericalError, SceneError
from meshfree.scene.domain import divisions
from meshfree.scene.gmsh_files import gmsh_session, open_gmsh_file

from . import compat


class MeshData:
    """A dolfinx mesh with its tags: ``facet_tags`` (MeshTags), ``boundary_tags`` {boundary name:
    tuple of facet tag values}, ``cell_tags`` (gmsh physical tags or None), ``kind`` ("gmsh" or
    "nodes"; for "nodes" the geometry's input order is the scene's node order)."""

    def __init__(self, mesh, facet_tags, boundary_tags, cell_tags, kind):
        self.mesh = mesh
        self.facet_tags = facet_tags
        self.boundary_tags = boundary_tags
        self.cell_tags = cell_tags
        self.kind = kind


# geometry kinds whose domain is already a mesh built in this process (vertices, cells, named facets)
DOMAIN_MESH_KINDS = ("lv_ellipsoid",)


def build_mesh(scene):
    if scene.discretization["fem"]["mesh"] == "nodes":
        return nodes_mesh(scene)
    if scene.geometry["kind"] in DOMAIN_MESH_KINDS:
        return domain_mesh(scene)
    return gmsh_mesh(scene)


# ----------------------------------------------------------------------------- gmsh
def _occ_domain(gmsh, geo, dim):
    occ = gmsh.model.occ
    kind = geo["kind"]
    if kind == "rectangle":
        (x, y), (lx, ly) = geo["origin"], geo["size"]
        return [(2, occ.addRectangle(x, y, 0.0, lx, ly))]
    if kind == "box":
        (x, y, z), (lx, ly, lz) = geo["origin"], geo["size"]
        return [(3, occ.addBox(x, y, z, lx, ly, lz))]
    c = list(geo["center"]) + [0.0] * (3 - dim)
    ri, ro = geo["inner_radius"], geo["outer_radius"]
    if kind == "annulus":
        outer, inner = occ.addDisk(c[0], c[1], 0.0, ro, ro), occ.addDisk(c[0], c[1], 0.0, ri, ri)
    else:
        outer, inner = occ.addSphere(c[0], c[1], c[2], ro), occ.addSphere(c[0], c[1], c[2], ri)
    out, _ = occ.cut([(dim, outer)], [(dim, inner)])
    return out


def _fragment_regions(gmsh, domain_tags, scene):
    """Fragment the domain with the region boxes; keep only the pieces inside the domain."""
    occ = gmsh.model.occ
    dim = scene.dim
    tools = []
    for r in scene.regions:
        b = r["box"]
        if b is None:
            continue
        lo, size = b[:, 0], b[:, 1] - b[:, 0]
        if dim == 2:
            tools.append((2, occ.addRectangle(lo[0], lo[1], 0.0, size[0], size[1])))
        else:
            tools.append((3, occ.addBox(lo[0], lo[1], lo[2], size[0], size[1], size[2])))
    if not tools:
        return domain_tags
    _, out_map = occ.fragment(domain_tags, tools)
    inside = {dt for k in range(len(domain_tags)) for dt in out_map[k]}
    outside = {dt for m in out_map[len(domain_tags):] for dt in m} - inside
    if outside:
        occ.remove(sorted(outside), recursive=True)
    return sorted(inside)


def _transfinite(gmsh, dim, h):
    """Structured simplices on a rectangle/box: round(length / h) divisions on every edge."""
    for _, tag in gmsh.model.getEntities(1):
        xmin, ymin, zmin, xmax, ymax, zmax = gmsh.model.getBoundingBox(1, tag)
        length = max(xmax - xmin, ymax - ymin, zmax - zmin)
        gmsh.model.mesh.setTransfiniteCurve(tag, divisions(length, h) + 1)
    for _, tag in gmsh.model.getEntities(2):
        gmsh.model.mesh.setTransfiniteSurface(tag)
    if dim == 3:
        for _, tag in gmsh.model.getEntities(3):
            gmsh.model.mesh.setTransfiniteVolume(tag)


def _entity_nodes(gmsh, d, tag, dim):
    _, coords, _ = gmsh.model.mesh.getNodes(d, tag, includeBoundary=True)
    return np.asarray(coords, dtype=float).reshape(-1, 3)[:, :dim]


def _entity_centroids(gmsh, d, tag, dim):
    """Centroids (ne, dim) of the mesh elements of one gmsh entity."""
    ntags, coords, _ = gmsh.model.mesh.getNodes(d, tag, includeBoundary=True)
    ntags = np.asarray(ntags, dtype=np.int64)
    coords = np.asarray(coords, dtype=float).reshape(-1, 3)[:, :dim]
    lut = np.full(int(ntags.max()) + 1 if len(ntags) else 1, -1, dtype=np.int64)
    lut[ntags] = np.arange(len(ntags))
    types, _, nodes = gmsh.model.mesh.getElements(d, tag)
    out = []
    for t, n in zip(types, nodes):
        nn = gmsh.model.mesh.getElementProperties(t)[3]
        n = lut[np.asarray(n, dtype=np.int64).reshape(-1, nn)[:, :d + 1]]
        out.append(coords[n].mean(1))
    return np.concatenate(out) if out else np.zeros((0, dim))


def _scene_groups(gmsh, scene):
    """Named physical groups for the analytic geometries: boundaries and regions (partitions)."""
    dim = scene.dim
    domain = scene.domain
    names = list(domain.boundary_names)
    by_name = {n: [] for n in names}
    for _, tag in gmsh.model.getEntities(dim - 1):
        up, _ = gmsh.model.getAdjacencies(dim - 1, tag)
        pts = _entity_nodes(gmsh, dim - 1, tag, dim)
        for n in names:
            if len(pts) and np.all(domain.on_boundary(pts, n)):
                by_name[n].append(tag)
                break
        else:
            if len(up) == 1:
                raise NumericalError(f"gmsh boundary entity {tag} matches none of the boundaries {names}")
    boundary_tags = {}
    for k, n in enumerate(names):
        if by_name[n]:
            gmsh.model.addPhysicalGroup(dim - 1, by_name[n], k + 1)
            gmsh.model.setPhysicalName(dim - 1, k + 1, n)
            boundary_tags[n] = (k + 1,)
        else:
            boundary_tags[n] = ()
    regions = {}
    for _, tag in gmsh.model.getEntities(dim):
        labels = scene.region_index(_entity_centroids(gmsh, dim, tag, dim))
        regions.setdefault(int(np.bincount(labels).argmax()), []).append(tag)
    for k, ents in sorted(regions.items()):
        gmsh.model.addPhysicalGroup(dim, ents, k + 1)
        gmsh.model.setPhysicalName(dim, k + 1, scene.region_names[k])
    return boundary_tags


def _file_groups(gmsh, scene):
    """Gmsh-file geometries: one physical group per entity (tag = entity tag), names kept in Python."""
    dim = scene.dim
    named = {}
    for _, ptag in gmsh.model.getPhysicalGroups(dim - 1):
        name = gmsh.model.getPhysicalName(dim - 1, ptag) or str(ptag)
        named.setdefault(name, set()).update(int(e) for e in gmsh.model.getEntitiesForPhysicalGroup(dim - 1, ptag))
    gmsh.model.removePhysicalGroups()
    boundary_entities = sorted(set().union(*named.values())) if named else []
    for e in boundary_entities:
        gmsh.model.addPhysicalGroup(dim - 1, [e], e)
    for _, e in gmsh.model.getEntities(dim):
        gmsh.model.addPhysicalGroup(dim, [e], e)
    return {name: tuple(sorted(ents)) for name, ents in named.items()}


def gmsh_mesh(scene):
    dim = scene.dim
    geo = scene.geometry
    h = scene.discretization["spacing"]
    if geo["kind"] == "gmsh":
        with open_gmsh_file(geo["path"], dim, scene.source) as gmsh:
            boundary_tags = _file_groups(gmsh, scene)
            mesh, cell_tags, facet_tags = compat.model_to_mesh(gmsh.model, dim)
        return MeshData(mesh, facet_tags, boundary_tags, cell_tags, "gmsh")
    with gmsh_session("fem_reference") as gmsh:
        domain_tags = _occ_domain(gmsh, geo, dim)
        has_boxes = any(r["box"] is not None for r in scene.regions)
        domain_tags = _fragment_regions(gmsh, domain_tags, scene)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.option.setNumber("Mesh.MeshSizeMin", 0.0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.Algorithm", 6)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)
        if geo["kind"] in ("rectangle", "box") and not has_boxes:
            _transfinite(gmsh, dim, h)
        try:
            gmsh.model.mesh.generate(dim)
        except Exception as exc:
            raise NumericalError(f"gmsh failed to mesh the {geo['kind']} with h = {h}: {exc}") from None
        boundary_tags = _scene_groups(gmsh, scene)
        mesh, cell_tags, facet_tags = compat.model_to_mesh(gmsh.model, dim)
    return MeshData(mesh, facet_tags, boundary_tags, cell_tags, "gmsh")


# ----------------------------------------------------------------------------- scene nodes
_SHEAR = 0.01 * np.sqrt(np.array([2.0, 3.0, 5.0])) / np.array([1.0, 2.0, 3.0])
def delaunay_cells(scene, points):
    """Simplices (nc, dim+1) of a Delaunay triangulation of exactly ``points``."""
    dim = scene.dim
    h = scene.discretization["spacing"]
    # Grid nodes are co-spherical (8 corners of every brick): a Delaunay triangulation of them is not
    # unique, and qhull may return flat tetrahedra inside the domain whose removal would leave a
    # non-conforming mesh. A triangulation is invariant under linear maps, so triangulate the
    # points after a small generic shear (which breaks every co-sphericity of a lattice) and keep
    # the connectivity; only flat simplices on the convex hull (collinear/coplanar boundary nodes)
    # remain, and those can be dropped.
    shear = np.eye(dim)
    shear[np.triu_indices(dim, 1)] = _SHEAR[:dim * (dim - 1) // 2]
    tri = Delaunay(points @ shear.T, qhull_options="QJ")
    cells = np.asarray(tri.simplices, dtype=np.int64)
    corners = points[cells]
    vol = np.abs(np.linalg.det(corners[:, 1:] - corners[:, :1])) / (2.0 if dim == 2 else 6.0)
    keep = vol > 1e-10 * h ** dim
    keep &= scene.domain.contains(corners.mean(1))
    cells = cells[keep]
    _check_conforming(scene, points, cells)
    unused = np.setdiff1d(np.arange(len(points)), cells.ravel())
    if len(unused):
        i = int(unused[0])
        raise SceneError(f"{len(unused)} scene nodes belong to no simplex of the triangulation (e.g. node {i} at "
                         f"{np.array2string(points[i], precision=6)}; duplicate nodes?)",
                         key="discretization.nodes", source=scene.source)
    return cells


def _check_conforming(scene, points, cells):
    """Every facet belongs to at most two simplices, and a facet of only one lies on the domain
    boundary (all its vertices on one named boundary): otherwise the triangulation has a gap."""
    dim = scene.dim
    facets = np.sort(np.concatenate([cells[:, [j for j in range(dim + 1) if j != i]] for i in range(dim + 1)]), 1)
    uniq, counts = np.unique(facets, axis=0, return_counts=True)
    if np.any(counts > 2):
        raise NumericalError("the triangulation of the scene nodes is not a simplicial complex")
    single = uniq[counts == 1]
    x = points[single].reshape(-1, dim)
    on = np.zeros(len(single), dtype=bool)
    for name in scene.domain.boundary_names:
        on |= scene.domain.on_boundary(x, name).reshape(len(single), dim).all(1)
    if not np.all(on):
        i = int(np.nonzero(~on)[0][0])
        raise NumericalError(f"the triangulation of the scene nodes has an inner gap at the facet "
                             f"{np.array2string(points[single[i]], precision=6)}")


def _vertex_to_geometry(mesh):
    dim = mesh.topology.dim
    c2v = compat._as_2d(mesh.topology.connectivity(dim, 0).array, dim + 1)
    gdm = compat.geometry_dofmap(mesh)
    v2g = np.empty(mesh.topology.index_map(0).size_local + mesh.topology.index_map(0).num_ghosts, dtype=np.int64)
    v2g[c2v.ravel()] = gdm[:, :dim + 1].ravel()
    return v2g


def tag_boundary_facets(mesh, domain, names):
    """MeshTags of the exterior facets, value k+1 for the k-th boundary name whose ``on_boundary``
    holds at all vertices of the facet (first match); other exterior facets stay untagged."""
    dim = mesh.topology.dim
    fdim = dim - 1
    mesh.topology.create_connectivity(fdim, dim)
    mesh.topology.create_connectivity(fdim, 0)
    facets = np.asarray(compat.dolfinx.mesh.exterior_facet_indices(mesh.topology), dtype=np.int32)
    f2v = mesh.topology.connectivity(fdim, 0)
    verts = compat._as_2d(f2v.array, dim)[facets]
    x = mesh.geometry.x[:, :dim][_vertex_to_geometry(mesh)[verts]]      # (nf, dim, dim)
    values = np.zeros(len(facets), dtype=np.int32)
    for k in reversed(range(len(names))):
        on = domain.on_boundary(x.reshape(-1, dim), names[k]).reshape(len(facets), dim).all(1)
        values[on] = k + 1
    keep = values > 0
    return compat.meshtags(mesh, fdim, facets[keep], values[keep])


def tag_named_facets(mesh, named_facets, names):
    """MeshTags of the exterior facets of a mesh made from a vertex list (:func:`compat.create_mesh`): value
    k+1 where the facet's vertices, as indices of that list, are a facet of ``named_facets[names[k]]``
    ((nf, dim) vertex indices; the first name wins); other exterior facets stay untagged."""
    dim = mesh.topology.dim
    fdim = dim - 1
    mesh.topology.create_connectivity(fdim, dim)
    mesh.topology.create_connectivity(fdim, 0)
    facets = np.asarray(compat.dolfinx.mesh.exterior_facet_indices(mesh.topology), dtype=np.int32)
    verts = compat._as_2d(mesh.topology.connectivity(fdim, 0).array, dim)[facets]
    original = compat.input_global_indices(mesh)[_vertex_to_geometry(mesh)[verts]]      # (nf, dim)
    n = int(max(original.max(initial=0), max((int(np.max(f, initial=0)) for f in named_facets.values()),
                                             default=0))) + 1
    if n ** dim >= 2 ** 63:
        raise NumericalError(f"{n} vertices are too many to key the facets of the mesh")

    def keys(f):                        # one integer per facet, independent of the vertex order
        f = np.sort(np.asarray(f, dtype=np.int64), axis=1)
        return np.ravel_multi_index(f.T, (n,) * dim)
    mesh_keys = keys(original)
    values = np.zeros(len(facets), dtype=np.int32)
    for k in reversed(range(len(names))):
        values[np.isin(mesh_keys, keys(named_facets[names[k]]))] = k + 1
    keep = values > 0
    return compat.meshtags(mesh, fdim, facets[keep], values[keep])


def domain_mesh(scene):
    """The dolfinx mesh of a geometry that is a mesh (``vertices`` (n, dim), ``cells`` (nc, dim+1), ``facets``
    {boundary name: (nf, dim)}), with boundary tags 1, 2, ... in the order of ``boundary_names``. Its kind is
    "nodes" (input order = the scene's node order) when the scene's nodes are the vertices, else "gmsh"."""
    domain = scene.domain
    vertices = np.asarray(domain.vertices, dtype=float)
    mesh = compat.create_mesh(domain.cells, vertices)
    names = list(domain.boundary_names)
    facet_tags = tag_named_facets(mesh, domain.facets, names)
    boundary_tags = {n: (k + 1,) for k, n in enumerate(names)}
    nodes = scene.node_positions()
    kind = "nodes" if nodes.shape == vertices.shape and np.array_equal(nodes, vertices) else "gmsh"
    return MeshData(mesh, facet_tags, boundary_tags, None, kind)


def nodes_mesh(scene):
    points = np.asarray(scene.node_positions(), dtype=float)
    if not np.all(scene.domain.contains(points)):
        bad = int(np.nonzero(~scene.domain.contains(points))[0][0])
        raise SceneError(f"node {bad} {points[bad]} lies outside the domain", key="discretization.nodes",
                         source=scene.source)
    domain = scene.domain
    vertices = getattr(domain, "vertices", None)
    if vertices is not None and vertices.shape == points.shape and np.array_equal(vertices, points):
        cells = domain.cells          # gmsh geometry, nodes = its mesh vertices: use the file's simplices
    else:
        cells = delaunay_cells(scene, points)
    mesh = compat.create_mesh(cells, points)
    names = list(scene.domain.boundary_names)
    facet_tags = tag_boundary_facets(mesh, scene.domain, names)
    boundary_tags = {n: (k + 1,) for k, n in enumerate(names)}
    return MeshData(mesh, facet_tags, boundary_tags, None, "nodes")
