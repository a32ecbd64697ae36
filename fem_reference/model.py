"""dolfinx FEM backend of the scene contract (the reference the EFGM backend is compared with).

``discretize(scene)`` meshes the scene (:mod:`fem_reference.meshing`), builds the vector Lagrange space
of degree ``discretization.fem.degree`` (P1 default, P2 allowed), the material matrix of the shared law
(:meth:`meshfree.scene.materials.Material.stiffness` via :func:`meshfree.scene.materials.stiffness_at`) at the cell
midpoints as a DG0 tensor coefficient, and assembles (as scipy CSR, through petsc4py)

* ``K`` = int eps_v(v) . C eps_v(u) dx in Voigt notation (engineering shear, the order of
  :mod:`meshfree.scene.materials`), quadrature degree 2(p-1) (exact: C is constant per cell);
* ``f``: tractions, pressures (t = -p n) and body forces; expression values are interpolated into a
  Lagrange space of degree p+1 (exact for the cantilever's parabolic shear);
* constraints: ``method`` None or "dirichlet" -> strong Dirichlet (``dirichlet_dofs``,
  ``dirichlet_values``: nodal values at the dof coordinates); "penalty" -> ``Kb``, ``Rb`` with
  alpha or alpha_factor * E_max / h (h = discretization.spacing, as in the EFGM backend); "nitsche" ->
  symmetric Nitsche with beta * E_max / h; "lagrange" is not supported by the FEM reference
  (SceneError);
* ``M`` = int rho u.v dx and ``C`` = l1 M + l2 K only when the scene has ``[dynamics]``.

DOF layout: node-major interleaved, dof = node * dim + component (dolfinx's blocked space), with
``nodes`` (= ``dof_coordinates``) the coordinates of the dof nodes in that order. With
``discretization.fem.mesh = "nodes"`` the dof nodes are a permutation of ``scene.node_positions()``:
``nodes[input_node_index[i]] == scene.node_positions()[i]`` exactly.
"""

import numpy as np
import scipy.sparse as sp
import ufl

from meshfree.scene.materials import n_voigt, stiffness_at
from meshfree.solvers import check_rigid_body_modes, solve_linear
from meshfree.trust import solve_warnings
from meshfree.errors import SceneError
from meshfree.results import PhaseTimer, Result, peak_rss_mb

from . import compat
from .meshing import build_mesh


def symmetrised(K):
    """(K + K^T) / 2 as CSR on the union of the two sparsity patterns, explicit zeros kept. scipy's sum
    drops the entries that cancel to exactly 0.0, and which ones do hangs on the last bit of the rounding:
    the P2 stiffness matrices of the trade-off study counted 0.1-0.3 % fewer nonzeros on this machine
    (re-provisioned 2026-12-22, the same package versions) than in the committed results made before
    (cantilever h = 2: 27416 against 27454). Here the stored pattern, and so the reported nnz, is
    dolfinx's sparsity pattern (27460) whatever the rounding."""
    K = sp.csr_matrix(K)
    K.sort_indices()
    T = K.T.tocsr()
    T.sort_indices()
    if np.array_equal(K.indptr, T.indptr) and np.array_equal(K.indices, T.indices):
        S = K.copy()
        S.data = 0.5 * (K.data + T.data)
        return S
    Kc, Tc = K.tocoo(), T.tocoo()
    S = sp.coo_matrix((0.5 * np.concatenate([Kc.data, Tc.data]),
                       (np.concatenate([Kc.row, Tc.row]), np.concatenate([Kc.col, Tc.col]))), shape=K.shape)
    return S.tocsr()                  # duplicates summed, zeros kept


# ----------------------------------------------------------------------------- Voigt helpers
def eps_voigt(u, dim):
    """Engineering strain in the Voigt order of meshfree.scene.materials."""
    if dim == 2:
        return ufl.as_vector([u[0].dx(0), u[1].dx(1), u[0].dx(1) + u[1].dx(0)])
    return ufl.as_vector([u[0].dx(0), u[1].dx(1), u[2].dx(2),
                          u[0].dx(1) + u[1].dx(0), u[1].dx(2) + u[2].dx(1), u[2].dx(0) + u[0].dx(2)])


def voigt_to_tensor(s, dim):
    if dim == 2:
        return ufl.as_matrix([[s[0], s[2]], [s[2], s[1]]])
    return ufl.as_matrix([[s[0], s[3], s[5]], [s[3], s[1], s[4]], [s[5], s[4], s[2]]])


class _FieldFunction:
    """A scene VectorField interpolated into a dolfinx Function (re-evaluable at another time)."""

    def __init__(self, field, space, dim):
        self.field = field
        self.dim = dim
        self.function = compat.dolfinx.fem.Function(space)

    def update(self, t):
        dim = self.dim
        gdim = self.function.function_space.mesh.geometry.dim

        def values(x):
            v = np.asarray(self.field(np.ascontiguousarray(x[:gdim].T), t), dtype=float).T
            return v[0] if dim == 1 else v
        compat.interpolate(self.function, values)
        return self.function


# ----------------------------------------------------------------------------- model
class FEMModel:
    """Discretised FEM model of a scene.

    Attributes: ``mesh`` (dolfinx), ``V`` (vector Lagrange space), ``nodes`` / ``dof_coordinates``
    (n, dim) in dof-node order, ``input_node_index`` (mesh = "nodes": scene node i -> dof node; else
    None), ``K``, ``f``, ``Kb``, ``Rb`` (penalty/Nitsche; zero if none), ``dirichlet_dofs``,
    ``dirichlet_values``, ``M``, ``C`` (None for static scenes), ``G = g = None`` (no multipliers),
    ``facet_tags``, ``boundary_tags`` {name: facet tag values}, ``cell_tags`` (gmsh physical tags),
    ``region_tags`` (cell value k+1 = scene.region_names[k]), ``stats``.
    """

    backend = "fem"

    def __init__(self, scene, mesh_data, timer):
        self.scene = scene
        self.dim = scene.dim
        self.degree = scene.discretization["fem"]["degree"]
        self.mesh_data = mesh_data
        self.mesh = mesh_data.mesh
        self.facet_tags = mesh_data.facet_tags
        self.boundary_tags = mesh_data.boundary_tags
        self.cell_tags = mesh_data.cell_tags
        self.timer = timer
        self.K = self.f = self.M = self.C = self.G = self.g = None
        self._tree = None

    # ------------------------------------------------------------------ sizes
    @property
    def n_nodes(self):
        return len(self.nodes)

    @property
    def dofs(self):
        return self.n_nodes * self.dim

    @property
    def dof_coordinates(self):
        return self.nodes

    # ------------------------------------------------------------------ setup
    def _build_space(self):
        dim, mesh = self.dim, self.mesh
        tdim = mesh.topology.dim
        self.V = compat.function_space(mesh, "Lagrange", self.degree, shape=(dim,))
        self.n_cells = compat.num_cells(mesh)
        self.cell_dofs = compat.cell_dofs(self.V)                     # (nc, ndofs) node indices
        gdm = compat.geometry_dofmap(mesh)
        self.geometry_nodes = gdm
        x = mesh.geometry.x[:, :dim]
        nodes = np.array(self.V.tabulate_dof_coordinates()[:, :dim], dtype=float)
        g2d = np.empty(len(x), dtype=np.int64)
        g2d[gdm.ravel()] = self.cell_dofs[:, :tdim + 1].ravel()       # vertex dofs come first (basix order)
        nodes[g2d] = x                                                 # exact vertex coordinates
        self.nodes = nodes
        self.geometry_to_dof = g2d
        self.input_node_index = None
        if self.mesh_data.kind == "nodes":
            igi = compat.input_global_indices(mesh)
            index = np.full(len(x), -1, dtype=np.int64)
            index[igi] = g2d
            self.input_node_index = index
        # affine maps of the cells
        corners = x[gdm[:, :tdim + 1]]
        self._x0 = corners[:, 0]
        self._J = (corners[:, 1:] - corners[:, :1]).transpose(0, 2, 1)
        self._Jinv = np.linalg.inv(self._J)
        self.midpoints = corners.mean(1)
        self.element = compat.lagrange_element(dim, self.degree)
        # regions (material, body forces) by cell midpoint
        labels = self.scene.region_index(self.midpoints)
        self.cell_region = labels
        self.region_tags = compat.meshtags(mesh, tdim, np.arange(self.n_cells), labels + 1)
        mesh.topology.create_connectivity(tdim - 1, tdim)

    def _cell_coefficients(self):
        dim, mesh = self.dim, self.mesh
        nv = n_voigt(dim)
        c = np.asarray(stiffness_at(self.scene, self.midpoints), dtype=float)
        c = np.broadcast_to(c, (self.n_cells, nv, nv))
        T = compat.function_space(mesh, "DG", 0, shape=(nv, nv))
        self.Cfun = compat.dolfinx.fem.Function(T)
        dofs = compat.cell_dofs(T)[:, 0]
        arr = self.Cfun.x.array.reshape(-1, nv * nv)
        arr[dofs] = c.reshape(self.n_cells, nv * nv)
        self.rho = None
        if self.scene.is_dynamic:
            R = compat.function_space(mesh, "DG", 0)
            self.rho = compat.dolfinx.fem.Function(R)
            self.rho.x.array[compat.cell_dofs(R)[:, 0]] = self.scene.density_at(self.midpoints)

    def _facets(self, name):
        idx, val = compat.tag_arrays(self.facet_tags)
        tags = self.boundary_tags.get(name, ())
        return np.sort(idx[np.isin(val, tags)]).astype(np.int32)

    def _build_forms(self):
        scene, dim, mesh, p = self.scene, self.dim, self.mesh, self.degree
        V = self.V
        u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
        C = self.Cfun
        dx = ufl.Measure("dx", domain=mesh, metadata={"quadrature_degree": 2 * (p - 1)})
        self.forms = {"K": compat.form(ufl.inner(ufl.dot(C, eps_voigt(u, dim)), eps_voigt(v, dim)) * dx)}
        self.n_quadrature = self.n_cells * compat.quadrature_size(dim, 2 * (p - 1))
        if self.rho is not None:
            dxm = ufl.Measure("dx", domain=mesh, metadata={"quadrature_degree": 2 * p})
            self.forms["M"] = compat.form(self.rho * ufl.inner(u, v) * dxm)
        Q = compat.function_space(mesh, "Lagrange", p + 1, shape=(dim,))
        Q1 = compat.function_space(mesh, "Lagrange", p + 1)
        ds = ufl.Measure("ds", domain=mesh, subdomain_data=self.facet_tags)
        dxr = ufl.Measure("dx", domain=mesh, subdomain_data=self.region_tags)
        n = ufl.FacetNormal(mesh)
        h = scene.discretization["spacing"]
        # loads
        self._load_fields = []
        L = None
        for load in scene.loads:
            if load["kind"] == "body_force":
                ff = _FieldFunction(load["field"], Q, dim)
                measure = dxr if load["region"] is None else dxr(scene.region_names.index(load["region"]) + 1)
                term = ufl.inner(ff.function, v) * measure
            else:
                tags = self.boundary_tags.get(load["boundary"], ())
                if not tags:
                    continue
                if load["kind"] == "pressure":
                    ff = _FieldFunction(load["field"], Q1, 1)
                    term = -ff.function * ufl.inner(n, v) * ds(tags)
                else:
                    ff = _FieldFunction(load["field"], Q, dim)
                    term = ufl.inner(ff.function, v) * ds(tags)
            self._load_fields.append(ff)
            L = term if L is None else L + term
        self.forms["f"] = compat.form(L) if L is not None else None
        # constraints
        a_b, L_b = None, None
        self._constraint_fields = []
        self._dirichlet = []
        for i, c in enumerate(scene.constraints):
            method = c["method"] or "dirichlet"
            if method == "lagrange":
                raise SceneError("Lagrange multipliers are not supported by the FEM reference; use dirichlet "
                                 "(the default), penalty or nitsche", key=f"constraints[{i}].method",
                                 source=scene.source)
            if method == "dirichlet":
                self._dirichlet.append(c)
                continue
            tags = self.boundary_tags.get(c["boundary"], ())
            if not tags:
                continue
            mask = np.zeros((dim, dim))
            mask[c["components"], c["components"]] = 1.0
            P = ufl.as_matrix(mask.tolist())
            ff = _FieldFunction(c["field"], Q, dim)
            self._constraint_fields.append(ff)
            ubar = ff.function
            if method == "penalty":
                alpha = c["alpha"] if c["alpha"] is not None else c["alpha_factor"] * scene.E_max / h
                a_t = alpha * ufl.inner(ufl.dot(P, u), v) * ds(tags)
                L_t = alpha * ufl.inner(ufl.dot(P, ubar), v) * ds(tags)
            else:  # nitsche
                beta = c["beta"] * scene.E_max / h

                def traction(w):
                    return ufl.dot(voigt_to_tensor(ufl.dot(C, eps_voigt(w, dim)), dim), n)
                a_t = (-ufl.inner(v, ufl.dot(P, traction(u))) - ufl.inner(traction(v), ufl.dot(P, u))
                       + beta * ufl.inner(ufl.dot(P, u), v)) * ds(tags)
                L_t = (-ufl.inner(traction(v), ufl.dot(P, ubar)) + beta * ufl.inner(ufl.dot(P, ubar), v)) * ds(tags)
            a_b = a_t if a_b is None else a_b + a_t
            L_b = L_t if L_b is None else L_b + L_t
        self.forms["Kb"] = compat.form(a_b) if a_b is not None else None
        self.forms["Rb"] = compat.form(L_b) if L_b is not None else None

    def _dirichlet_data(self):
        dim = self.dim
        fdim = self.mesh.topology.dim - 1
        values = {}
        for c in self._dirichlet:
            facets = self._facets(c["boundary"])
            if not len(facets):
                continue
            nodes = np.asarray(compat.dolfinx.fem.locate_dofs_topological(self.V, fdim, facets), dtype=np.int64)
            val = np.asarray(c["field"](self.nodes[nodes], 0.0), dtype=float)
            for k in c["components"]:
                values.update(zip((nodes * dim + k).tolist(), val[:, k].tolist()))
        dofs = np.array(sorted(values), dtype=np.int64)
        self.dirichlet_dofs = dofs
        self.dirichlet_values = np.array([values[d] for d in dofs.tolist()], dtype=float)

    def _assemble(self):
        n = self.dofs
        self.K = symmetrised(compat.assemble_matrix(self.forms["K"]))
        self.f = self.load_vector(0.0)
        self.Kb = compat.assemble_matrix(self.forms["Kb"]) if self.forms["Kb"] is not None else sp.csr_matrix((n, n))
        if self.forms["Rb"] is not None:
            for ff in self._constraint_fields:
                ff.update(0.0)
            self.Rb = compat.assemble_vector(self.forms["Rb"])
        else:
            self.Rb = np.zeros(n)
        self._dirichlet_data()
        if "M" in self.forms:
            self.M = compat.assemble_matrix(self.forms["M"])
            l1, l2 = self.scene.dynamics["rayleigh"]
            self.C = (l1 * self.M + l2 * self.K).tocsr()

    # ------------------------------------------------------------------ public
    def load_vector(self, t=0.0):
        """External force vector (dofs,) at time t (loads may depend on t)."""
        if self.forms["f"] is None:
            return np.zeros(self.dofs)
        for ff in self._load_fields:
            ff.update(t)
        return compat.assemble_vector(self.forms["f"])

    def system(self):
        """(A, b) of the static problem, consistent with :func:`solve`: A = K + Kb, b = f + Rb, then the
        Dirichlet dofs eliminated symmetrically (rows/columns zeroed, unit diagonal, lifting
        b -= A g, b[D] = g) so that the solution of A U = b is the full vector U."""
        A = (self.K + self.Kb).tocsr()
        b = self.f + self.Rb
        D = self.dirichlet_dofs
        if not len(D):
            return A, b
        g = np.zeros(self.dofs)
        g[D] = self.dirichlet_values
        free = np.ones(self.dofs)
        free[D] = 0.0
        Pf = sp.diags(free)
        b = free * (b - A @ g) + g
        A = (Pf @ A @ Pf + sp.diags(1.0 - free)).tocsr()
        A.eliminate_zeros()
        return A, b

    def function(self, U=None, name="displacement"):
        """A dolfinx Function of V holding U (dofs,)."""
        u = compat.dolfinx.fem.Function(self.V, name=name)
        if U is not None:
            u.x.array[:] = np.asarray(U, dtype=float)
        return u

    def locate(self, points):
        """Cell of each point (m,): a cell containing it (dolfinx bounding-box tree + collision test),
        or for points slightly outside the mesh (curved boundaries) the closest cell, within
        discretization.spacing; farther points raise ValueError."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        if self._tree is None:
            self._tree = compat.bb_tree(self.mesh, self.mesh.topology.dim)
        p3 = np.zeros((len(points), 3))
        p3[:, :self.dim] = points
        cells = compat.colliding_cells(self.mesh, self._tree, p3)
        miss = np.nonzero(cells < 0)[0]
        if len(miss):
            closest, dist = compat.closest_cells(self.mesh, self._tree, p3[miss])
            far = dist > self.scene.discretization["spacing"]
            if np.any(far):
                i = int(miss[np.nonzero(far)[0][0]])
                raise ValueError(f"point {points[i]} lies outside the FEM mesh")
            cells[miss] = closest
        return cells

    def display_mesh(self):
        """(points, cells) shown in ParaView: the mesh's vertices and its linear cells (for P2 the vertex
        mesh; the fields are evaluated at its vertices)."""
        x = np.asarray(self.mesh.geometry.x)[:, :self.dim]
        return x, compat.geometry_dofmap(self.mesh)

    def _reference(self, points):
        points = np.atleast_2d(np.asarray(points, dtype=float))
        cells = self.locate(points)
        X = np.einsum("mij,mj->mi", self._Jinv[cells], points - self._x0[cells])
        return cells, X

    def interpolation(self, points):
        """CSR (m, n_nodes): displacement at points = Phi @ U.reshape(n_nodes, dim)."""
        cells, X = self._reference(points)
        phi = self.element.tabulate(0, X)[0, :, :, 0]
        return self._csr(cells, phi)

    def gradient(self, points):
        """List of dim CSR (m, n_nodes): d/dx_k of the field at points."""
        cells, X = self._reference(points)
        tab = self.element.tabulate(1, X)[1:, :, :, 0]                 # (dim, m, ndofs) reference
        phys = np.einsum("mjk,jmn->kmn", self._Jinv[cells], tab)
        return [self._csr(cells, phys[k]) for k in range(self.dim)]

    def _csr(self, cells, values):
        m, nd = values.shape
        rows = np.repeat(np.arange(m), nd)
        cols = self.cell_dofs[cells].ravel()
        return sp.csr_matrix((values.ravel(), (rows, cols)), shape=(m, self.n_nodes))


def estimate(scene):
    """Sizes and memory (MB) of the FEM discretisation of ``scene`` before it is assembled (``mfbench
    check``): the mesh is built; dofs from its vertices (and edges for P2); nonzeros: the node pairs that
    share a cell; memory counts K three times (K, K + K^b and the solver's copy), not the direct solve's
    fill."""
    mesh = build_mesh(scene).mesh
    dim, degree = scene.dim, scene.discretization["fem"]["degree"]
    cells = compat.geometry_dofmap(mesh)
    n_nodes = int(len(mesh.geometry.x))
    nodes_of_cell = cells
    if degree == 2:                            # the edge midpoints are nodes too
        pairs = [(i, j) for i in range(dim + 1) for j in range(i + 1, dim + 1)]
        edges = np.sort(cells[:, pairs].reshape(-1, 2), axis=1)
        _, edge_id = np.unique(edges, axis=0, return_inverse=True)
        nodes_of_cell = np.hstack([cells, n_nodes + np.reshape(edge_id, (len(cells), len(pairs)))])
        n_nodes += int(edge_id.max()) + 1
    incidence = sp.csr_matrix((np.ones(nodes_of_cell.size), (np.repeat(np.arange(len(cells)), nodes_of_cell.shape[1]),
                                                             nodes_of_cell.ravel())), shape=(len(cells), n_nodes))
    nnz = int((incidence.T @ incidence).nnz) * dim * dim      # nodes sharing a cell, times the dim x dim blocks
    return {"backend": "fem", "n_nodes": n_nodes, "dofs": n_nodes * dim, "n_cells": int(len(cells)),
            "nnz": nnz, "memory_mb": 3 * nnz * 12 / 2 ** 20, "degree": degree}


def discretize(scene, **overrides):
    """Build the FEM model of ``scene`` (see the module docstring). Returns :class:`FEMModel`."""
    scene = scene.with_overrides(**overrides)
    timer = PhaseTimer()
    with timer.phase("geometry"):
        mesh_data = build_mesh(scene)
    model = FEMModel(scene, mesh_data, timer)
    with timer.phase("discretize"):
        model._build_space()
        model._cell_coefficients()
        model._build_forms()
    with timer.phase("assemble"):
        model._assemble()
    model.stats = {"backend": "fem", "n_nodes": model.n_nodes, "dofs": model.dofs,
                   "n_quadrature": int(model.n_quadrature), "nnz": int(model.K.nnz),
                   "n_cells": int(model.n_cells), "degree": model.degree, "mesh": mesh_data.kind,
                   "timings": timer.timings}
    return model


def solve(scene, **overrides):
    """Static FEM solve of ``scene``: returns :class:`meshfree.results.Result`."""
    scene = scene.with_overrides(**overrides)
    scene.check_static()
    model = discretize(scene)
    timer = model.timer
    with timer.phase("solve"):
        D = model.dirichlet_dofs                     # strong Dirichlet dofs act as constraint rows
        check_rigid_body_modes(model.K + model.Kb, model.nodes,
                               sp.csr_matrix((np.ones(len(D)), (np.arange(len(D)), D)), shape=(len(D), model.dofs)))
        A, b = model.system()
        ran = {}
        U, _ = solve_linear(A, b, None, None, model.scene.solver["method"], model.scene.solver["tolerance"],
                            nodes=model.nodes, info=ran)
    with timer.phase("post"):
        stats = dict(model.stats)
        stats["solution_norm"] = float(np.linalg.norm(U))
        stats["solver"] = ran
        stats["peak_rss_mb"] = peak_rss_mb()
        stats["warnings"] = solve_warnings(model.scene, "fem")
    return Result(model, U, stats)


def write_xdmf(result, path):
    """Write the mesh, the region tags and the displacement (P1, interpolated if degree 2) to XDMF."""
    model = result.model
    u = model.function(result.U)
    if model.degree != 1:
        u1 = compat.dolfinx.fem.Function(compat.function_space(model.mesh, "Lagrange", 1, shape=(model.dim,)),
                                         name="displacement")
        u1.interpolate(u)
        u = u1
    model.region_tags.name = "regions"
    compat.write_xdmf(path, model.mesh, [u], cell_tags=model.region_tags)
