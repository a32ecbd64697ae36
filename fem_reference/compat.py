"""Every dolfinx-version difference of the FEM reference lives here (tested: 0.5.2 on Debian 12,
0.9.0 on Debian 13). No other module looks at the dolfinx version.

============================  ===============================  ===================================
what                          dolfinx 0.5                      dolfinx >= 0.7 (0.9)
============================  ===============================  ===================================
function spaces               FunctionSpace / VectorFunction-  fem.functionspace(mesh,
                              Space / TensorFunctionSpace      (family, degree, shape))
coordinate element            ufl.VectorElement                basix.ufl.element(..., shape=)
form compilation options      jit_params=                      jit_options=
bounding-box tree             geometry.BoundingBoxTree(m, d)   geometry.bb_tree(m, d)
point collisions              compute_collisions(tree, x)      compute_collisions_points(tree, x)
dofmap / geometry dofmap      AdjacencyList (.array)           2D numpy array
gmsh conversion               io.gmshio.model_to_mesh -> tuple same (0.10: MeshData object)
XDMF meshtags                 write_meshtags(tags)             write_meshtags(tags, geometry)
============================  ===============================  ===================================

Vectors are always read and written through ``Function.x.array`` (never ``u.vector`` /
``u.x.petsc_vec``), matrices through ``dolfinx.fem.petsc.assemble_matrix`` + ``getValuesCSR``.
"""

import logging
from contextlib import contextmanager

import numpy as np
import scipy.sparse as sp

import basix
import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import dolfinx.geometry
import dolfinx.io
import dolfinx.mesh
import ufl
from mpi4py import MPI

try:                                    # dolfinx <= 0.9
    from dolfinx.io import gmshio as _gmshio
except ImportError:                     # dolfinx >= 0.10
    from dolfinx.io import gmsh as _gmshio

DOLFINX_VERSION = tuple(int(p) for p in dolfinx.__version__.split(".")[:2] if p.isdigit())
COMM = MPI.COMM_SELF          # the reference backend is serial by design

_HAS_FUNCTIONSPACE = hasattr(dolfinx.fem, "functionspace")
_HAS_BB_TREE = hasattr(dolfinx.geometry, "bb_tree")

BASIX_CELL = {2: basix.CellType.triangle, 3: basix.CellType.tetrahedron}
UFL_CELL = {2: "triangle", 3: "tetrahedron"}


# ----------------------------------------------------------------------------- meshes
def coordinate_domain(dim):
    """ufl.Mesh of a P1 (affine) simplex mesh in dimension dim."""
    if DOLFINX_VERSION < (0, 7):
        return ufl.Mesh(ufl.VectorElement("Lagrange", UFL_CELL[dim], 1))
    import basix.ufl
    return ufl.Mesh(basix.ufl.element("Lagrange", UFL_CELL[dim], 1, shape=(dim,)))


def create_mesh(cells, points):
    """Serial dolfinx mesh of linear simplices from cells (nc, dim+1) and points (n, dim)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    dim = points.shape[1]
    cells = np.ascontiguousarray(cells, dtype=np.int64)
    return dolfinx.mesh.create_mesh(COMM, cells, points, coordinate_domain(dim))


def model_to_mesh(gmsh_model, dim):
    """(mesh, cell_tags, facet_tags) from the current gmsh model (physical groups only)."""
    out = _gmshio.model_to_mesh(gmsh_model, COMM, 0, gdim=dim)
    if hasattr(out, "mesh"):                       # dolfinx >= 0.10: MeshData
        return out.mesh, out.cell_tags, out.facet_tags
    return out[0], out[1], out[2]


def _as_2d(adj, width):
    if isinstance(adj, np.ndarray):
        return adj.reshape(-1, width) if adj.ndim == 1 else adj
    return np.asarray(adj.array).reshape(-1, width)


def geometry_dofmap(mesh):
    """(n_cells, nodes per cell) geometry node indices of every cell."""
    dim = mesh.topology.dim
    return _as_2d(mesh.geometry.dofmap, dim + 1).astype(np.int64)


def cell_dofs(V):
    """(n_cells, dofs per cell) block (node) indices of a function space's dofmap."""
    dm = V.dofmap
    width = dm.cell_dofs(0).size
    return _as_2d(dm.list, width).astype(np.int64)


def input_global_indices(mesh):
    """Original (input) index of every geometry node."""
    return np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)


def num_cells(mesh):
    return mesh.topology.index_map(mesh.topology.dim).size_local


def meshtags(mesh, dim, entities, values):
    entities = np.asarray(entities, dtype=np.int32)
    order = np.argsort(entities, kind="stable")
    return dolfinx.mesh.meshtags(mesh, dim, entities[order], np.asarray(values, dtype=np.int32)[order])


def tag_arrays(tags):
    """(indices, values) of a MeshTags object."""
    return np.asarray(tags.indices), np.asarray(tags.values)


# ----------------------------------------------------------------------------- spaces and forms
def function_space(mesh, family, degree, shape=None):
    """Scalar (shape None), vector (shape=(n,)) or tensor (shape=(m, n)) Lagrange/DG space."""
    with _quiet_jit():
        return _function_space(mesh, family, degree, shape)


def _function_space(mesh, family, degree, shape):
    if _HAS_FUNCTIONSPACE:
        return dolfinx.fem.functionspace(mesh, (family, degree) if shape is None else (family, degree, tuple(shape)))
    if shape is None:
        return dolfinx.fem.FunctionSpace(mesh, (family, degree))
    if len(shape) == 1:
        return dolfinx.fem.VectorFunctionSpace(mesh, (family, degree), dim=shape[0])
    return dolfinx.fem.TensorFunctionSpace(mesh, (family, degree), shape=tuple(shape))


@contextmanager
def _quiet_jit():
    """The JIT compiler (cffi/setuptools) logs at INFO on the root logger; library code is quiet."""
    previous = logging.root.manager.disable
    logging.disable(logging.INFO)
    try:
        yield
    finally:
        logging.disable(previous)


def form(ufl_form, jit_options=None):
    """dolfinx.fem.form; jit_options is passed as jit_params (0.5) or jit_options (>= 0.6)."""
    kwargs = {}
    if jit_options:
        kwargs["jit_options" if DOLFINX_VERSION >= (0, 6) else "jit_params"] = dict(jit_options)
    with _quiet_jit():
        return dolfinx.fem.form(ufl_form, **kwargs)


def assemble_matrix(compiled_form):
    """Assembled bilinear form as scipy CSR (no boundary conditions)."""
    A = dolfinx.fem.petsc.assemble_matrix(compiled_form)
    A.assemble()
    indptr, indices, data = A.getValuesCSR()
    shape = A.getSize()
    A.destroy()
    return sp.csr_matrix((data.copy(), indices.copy(), indptr.copy()), shape=shape)


def assemble_vector(compiled_form):
    """Assembled linear form as a numpy array (serial: no ghost exchange needed)."""
    b = dolfinx.fem.assemble_vector(compiled_form)
    return np.array(b.array, dtype=float)


def interpolate(function, callback):
    """function.interpolate(callback) with callback(x (3, n)) -> (value_size, n)."""
    function.interpolate(callback)


# ----------------------------------------------------------------------------- point location
def bb_tree(mesh, dim):
    if _HAS_BB_TREE:
        return dolfinx.geometry.bb_tree(mesh, dim)
    return dolfinx.geometry.BoundingBoxTree(mesh, dim)


def colliding_cells(mesh, tree, points3):
    """First cell containing each point (-1 if none); points3 (m, 3)."""
    if hasattr(dolfinx.geometry, "compute_collisions_points"):
        candidates = dolfinx.geometry.compute_collisions_points(tree, points3)
    else:
        candidates = dolfinx.geometry.compute_collisions(tree, points3)
    hits = dolfinx.geometry.compute_colliding_cells(mesh, candidates, points3)
    offsets, array = np.asarray(hits.offsets), np.asarray(hits.array)
    counts = np.diff(offsets)
    out = np.full(len(points3), -1, dtype=np.int64)
    have = counts > 0
    out[have] = array[offsets[:-1][have]]
    return out


def closest_cells(mesh, tree, points3):
    """Closest cell to each point and the distance to it."""
    dim = mesh.topology.dim
    cells = np.arange(num_cells(mesh), dtype=np.int32)
    mid_tree = dolfinx.geometry.create_midpoint_tree(mesh, dim, cells)
    closest = np.asarray(dolfinx.geometry.compute_closest_entity(tree, mid_tree, mesh, points3), dtype=np.int32)
    d2 = np.asarray(dolfinx.geometry.squared_distance(mesh, dim, closest, points3))
    return closest.astype(np.int64), np.sqrt(np.maximum(d2, 0.0))


# ----------------------------------------------------------------------------- elements
def lagrange_element(dim, degree):
    """The basix Lagrange element whose basis dolfinx uses on simplices (P1/P2: variant-independent)."""
    return basix.create_element(basix.ElementFamily.P, BASIX_CELL[dim], degree, basix.LagrangeVariant.equispaced)


def quadrature_size(dim, degree):
    """Number of points of the default basix rule of the given degree on the reference simplex."""
    points, _ = basix.make_quadrature(BASIX_CELL[dim], degree)
    return len(points)


# ----------------------------------------------------------------------------- output
def write_xdmf(path, mesh, functions, cell_tags=None):
    with dolfinx.io.XDMFFile(COMM, str(path), "w") as xdmf:
        xdmf.write_mesh(mesh)
        if cell_tags is not None:
            if DOLFINX_VERSION >= (0, 7):
                xdmf.write_meshtags(cell_tags, mesh.geometry)
            else:
                xdmf.write_meshtags(cell_tags)
        for f in functions:
            xdmf.write_function(f)
