"""Tests of the dolfinx FEM reference backend (fem_reference) and of its agreement with EFGM.

Every test asserts numbers. Without dolfinx the module is skipped, except in CI (CI=true), where a
missing dolfinx is an error.
"""

import os

import numpy as np
import pytest

try:
    import dolfinx  # noqa: F401
except ImportError:
    if os.environ.get("CI", "").lower() == "true":
        raise
    pytest.skip("dolfinx is not installed", allow_module_level=True)

import fem_reference
import meshfree
from meshfree.errors import SceneError
from meshfree.exact import error_norms, timoshenko_cantilever
from meshfree.scene.expressions import VectorField
from meshfree.scene.geometry import Annulus, Box
from meshfree.results import PHASES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CANTILEVER = os.path.join(ROOT, "examples", "cantilever.toml")

GRAD = np.array([[1e-3, 2e-3, -1e-3], [0.5e-3, -2e-3, 1e-3], [3e-3, 1e-3, 2e-3]])
BOUNDARIES = {"rectangle": ["left", "right", "bottom", "top"], "annulus": ["inner", "outer"],
              "box": ["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"], "spherical_shell": ["inner", "outer"]}


def linear_field(dim):
    """Expressions of u = GRAD x + b and its constant Voigt strain."""
    g = GRAD[:dim, :dim]
    expr = [" + ".join(f"({float(g[i, j])!r})*{'xyz'[j]}" for j in range(dim)) + f" + {0.1 * (i + 1)!r}" for i in range(dim)]
    e = 0.5 * (g + g.T)
    voigt = (np.array([e[0, 0], e[1, 1], 2 * e[0, 1]]) if dim == 2 else
             np.array([e[0, 0], e[1, 1], e[2, 2], 2 * e[0, 1], 2 * e[1, 2], 2 * e[2, 0]]))
    return expr, voigt


def scene(geometry, materials, dim, spacing, method="dirichlet", **extra):
    expr, _ = linear_field(dim)
    d = {"name": "t", "dim": dim, "geometry": geometry, "materials": materials,
         "constraints": [{"boundary": b, "value": expr, "method": method} for b in BOUNDARIES[geometry["kind"]]],
         "discretization": {"spacing": spacing}}
    d.update(extra)
    return meshfree.Scene.from_dict(d)


RECT = {"kind": "rectangle", "origin": [0.0, 0.0], "size": [2.0, 1.0]}
BOX = {"kind": "box", "origin": [0.0, 0.0, 0.0], "size": [1.0, 0.5, 0.5]}
SHELL = {"kind": "spherical_shell", "center": [0.0, 0.0, 0.0], "inner_radius": 0.5, "outer_radius": 1.0}
ISO = [{"model": "isotropic", "E": 100.0, "nu": 0.3, "density": 2.0}]
TI3 = [{"model": "transversely_isotropic", "E_fiber": 300.0, "E_cross": 50.0, "nu": 0.25, "fiber": [30.0, 20.0],
        "density": 2.0}]
INCLUSION = [{"name": "inc", "box": [[0.5, 1.3], [0.2, 0.7]]}]
TWO_MATERIALS = [{"model": "isotropic", "E": 100.0, "nu": 0.3, "density": 2.0},
                 {"region": "inc", "model": "transversely_isotropic", "E_fiber": 300.0, "E_cross": 50.0,
                  "nu": 0.25, "fiber_angle": 30.0, "density": 5.0}]


# ----------------------------------------------------------------------------- exactness
@pytest.mark.parametrize("geometry, materials, dim, degree", [
    (RECT, ISO, 2, 1), (RECT, ISO, 2, 2), (BOX, TI3, 3, 1), (SHELL, ISO, 3, 1)])
def test_linear_field_reproduced_with_exact_energy(geometry, materials, dim, degree):
    """A linear field imposed by Dirichlet conditions on every boundary is the exact solution of a
    homogeneous body: the FEM solution equals it at every dof node (1e-12) and U^T K U / 2 equals
    |Omega_h| eps.c.eps / 2 (1e-12 relative), with c from the shared material law."""
    sc = scene(geometry, materials, dim, 0.25)
    r = fem_reference.solve(sc, degree=degree)
    expr, eps = linear_field(dim)
    exact = VectorField(expr, dim, {})(r.model.nodes, 0.0)
    assert np.max(np.abs(r.U.reshape(-1, dim) - exact)) <= 1e-12 * np.max(np.abs(exact))
    c = sc.materials["all"].stiffness(np.zeros((1, dim)))
    vol = np.sum(np.abs(np.linalg.det(r.model._J))) / (2 if dim == 2 else 6)
    if geometry["kind"] != "spherical_shell":
        assert vol == pytest.approx(sc.domain.measure, rel=1e-13)
    energy = 0.5 * vol * eps @ c @ eps
    assert r.strain_energy() == pytest.approx(energy, rel=1e-12)


def test_region_boxes_are_conforming_and_energy_exact():
    """Region boxes are fragmented into the gmsh mesh: the cells of each region have exactly the
    region's area, so the energy of a linear field (nodal values) is sum_k |Omega_k| eps.c_k.eps / 2
    to 1e-12 with an isotropic matrix and a transversely isotropic inclusion."""
    sc = scene(RECT, TWO_MATERIALS, 2, 0.2, regions=INCLUSION)
    model = fem_reference.discretize(sc)
    expr, eps = linear_field(2)
    U = VectorField(expr, 2, {})(model.nodes, 0.0).reshape(-1)
    vol = np.abs(np.linalg.det(model._J)) / 2
    inc = model.cell_region == 0
    assert vol[inc].sum() == pytest.approx(0.8 * 0.5, rel=1e-13)
    c_all = sc.materials["all"].stiffness(None)
    c_inc = sc.materials["inc"].stiffness(None)
    energy = 0.5 * (0.4 * eps @ c_inc @ eps + 1.6 * eps @ c_all @ eps)
    assert 0.5 * U @ (model.K @ U) == pytest.approx(energy, rel=1e-12)


@pytest.mark.parametrize("geometry, dim", [(RECT, 2), (BOX, 3)])
def test_mass_matrix_sums_to_total_mass(geometry, dim):
    """One component block of M sums to int rho dx (= sum_k rho_k |Omega_k|) to 1e-12; C = l1 M + l2 K."""
    if dim == 2:
        sc = scene(geometry, TWO_MATERIALS, dim, 0.2, regions=INCLUSION, dynamics={"rayleigh": [0.1, 0.01]})
        mass = 5.0 * 0.4 + 2.0 * 1.6
    else:
        sc = scene(geometry, ISO, dim, 0.25, dynamics={"rayleigh": [0.1, 0.01]})
        mass = 2.0 * 0.25
    model = fem_reference.discretize(sc)
    for k in range(dim):
        assert model.M[k::dim, k::dim].sum() == pytest.approx(mass, rel=1e-12)
    assert abs(model.M[0::dim, 1::dim]).sum() == 0.0
    assert abs(model.C - (0.1 * model.M + 0.01 * model.K)).max() <= 1e-14 * abs(model.K).max()
    assert fem_reference.discretize(scene(geometry, ISO, dim, 0.5)).M is None


def test_loads_integrate_exactly():
    """The parabolic end shear of the cantilever sums to P = 1000 (interpolated exactly in P2); a
    region body force sums to b |Omega_region|; time-dependent loads are re-evaluated by load_vector(t)."""
    sc = meshfree.Scene.from_toml(CANTILEVER)
    model = fem_reference.discretize(sc, spacing=2.0, constraints=_clamp("dirichlet"))
    assert model.f[1::2].sum() == pytest.approx(1000.0, rel=1e-12)
    assert abs(model.f[0::2].sum()) < 1e-9
    loads = [{"kind": "body_force", "region": "inc", "value": ["3.0*t", "-2.0"]},
             {"kind": "pressure", "boundary": "top", "value": 4.0}]
    sc2 = scene(RECT, TWO_MATERIALS, 2, 0.2, regions=INCLUSION, loads=loads)
    m2 = fem_reference.discretize(sc2)
    assert m2.f[1::2].sum() == pytest.approx(-2.0 * 0.4 - 4.0 * 2.0, rel=1e-12)
    assert abs(m2.f[0::2].sum()) < 1e-12
    f2 = m2.load_vector(2.0)
    assert f2[0::2].sum() == pytest.approx(6.0 * 0.4, rel=1e-12)


# ----------------------------------------------------------------------------- convergence
def _clamp(method, exact=True, **kw):
    sc = meshfree.Scene.from_toml(CANTILEVER)
    if exact:
        return [dict(c, method=method, **kw) for c in sc.raw["constraints"]]
    return [{"boundary": "left", "value": [0.0, 0.0], "method": method, **kw}]


def _rate(h, e):
    return np.polyfit(np.log(h), np.log(e), 1)[0]


@pytest.fixture(scope="module")
def cantilever():
    sc = meshfree.Scene.from_toml(CANTILEVER)
    u_ex, s_ex = timoshenko_cantilever()
    c = sc.materials["all"].stiffness(None)
    S = np.linalg.inv(c)
    q, w = Box([0.0, -6.0], [48.0, 12.0]).conforming_quadrature(0.5, 4)
    return dict(scene=sc, u=u_ex, eps=lambda p: s_ex(p) @ S.T, c=c, q=q, w=w)


def test_cantilever_p1_rates(cantilever):
    """Timoshenko cantilever, exact displacement imposed (Dirichlet) at x = 0, structured gmsh meshes
    h = 2, 1, 0.5: P1 rates 1.0 +- 0.1 (energy) and 2.0 +- 0.15 (L2); at h = 0.5 the relative
    errors are below 0.085 (energy) and 0.0065 (L2) (measured 0.0768 and 0.00569)."""
    ct = cantilever
    hs = np.array([2.0, 1.0, 0.5])
    errs = [error_norms(fem_reference.solve(ct["scene"], spacing=h, constraints=_clamp("dirichlet")),
                        ct["u"], ct["eps"], ct["c"], ct["q"], ct["w"]) for h in hs]
    energy = np.array([e["energy"] for e in errs])
    l2 = np.array([e["l2"] for e in errs])
    assert _rate(hs, energy) == pytest.approx(1.0, abs=0.1)
    assert _rate(hs, l2) == pytest.approx(2.0, abs=0.15)
    assert energy[-1] < 0.085 and l2[-1] < 0.0065


def lame(E, nu, p, a, b):
    """Thick cylinder (plane strain) under internal pressure p, outer surface free:
    u = (A + B / r^2) (x, y), i.e. u_r = A r + B / r with A = (1+nu)(1-2nu) p a^2 / (E (b^2 - a^2)),
    B = (1+nu) p a^2 b^2 / (E (b^2 - a^2)). Returns A, B, u(points), Voigt strain(points)."""
    A = (1 + nu) * (1 - 2 * nu) * p * a * a / (E * (b * b - a * a))
    B = (1 + nu) * p * a * a * b * b / (E * (b * b - a * a))

    def u(x):
        r2 = np.sum(x ** 2, 1)
        return (A + B / r2)[:, None] * x

    def eps(x):
        r2 = np.sum(x ** 2, 1)
        g = (A + B / r2)[:, None, None] * np.eye(2) - 2 * B * x[:, :, None] * x[:, None, :] / r2[:, None, None] ** 2
        return np.stack([g[:, 0, 0], g[:, 1, 1], g[:, 0, 1] + g[:, 1, 0]], 1)

    return A, B, u, eps


def test_lame_annulus_p1_rates():
    """Annulus 1 < r < 2 (plane strain) with internal pressure 10 and the exact Lame displacement
    imposed on the outer circle (which removes the rigid modes): unstructured gmsh meshes h = 0.4,
    0.2, 0.1: P1 rates 1.0 +- 0.1 (energy) and 2.0 +- 0.15 (L2); at h = 0.1 the relative errors are
    below 0.08 (energy) and 0.0017 (L2) (measured 0.0707 and 0.00149)."""
    E, nu, p, a, b = 1000.0, 0.3, 10.0, 1.0, 2.0
    A, B, u_ex, eps_ex = lame(E, nu, p, a, b)
    sc = meshfree.Scene.from_dict({
        "name": "lame", "dim": 2, "plane": "strain", "constants": {"A": A, "B": B},
        "geometry": {"kind": "annulus", "center": [0.0, 0.0], "inner_radius": a, "outer_radius": b},
        "materials": [{"model": "isotropic", "E": E, "nu": nu}],
        "loads": [{"kind": "pressure", "boundary": "inner", "value": p}],
        "constraints": [{"boundary": "outer", "value": ["(A + B/(x*x + y*y))*x", "(A + B/(x*x + y*y))*y"]}],
        "discretization": {"spacing": 0.2}})
    c = sc.materials["all"].stiffness(None)
    q, w = Annulus([0.0, 0.0], a, b).conforming_quadrature(0.05, 4)
    hs = np.array([0.4, 0.2, 0.1])
    errs = [error_norms(fem_reference.solve(sc, spacing=h), u_ex, eps_ex, c, q, w) for h in hs]
    energy = np.array([e["energy"] for e in errs])
    l2 = np.array([e["l2"] for e in errs])
    assert _rate(hs, energy) == pytest.approx(1.0, abs=0.1)
    assert _rate(hs, l2) == pytest.approx(2.0, abs=0.15)
    assert energy[-1] < 0.08 and l2[-1] < 0.0017


# ----------------------------------------------------------------------------- cross-backend
def test_cross_backend_cantilever(cantilever):
    """EFGM (penalty and Lagrange constraints) vs FEM (Dirichlet) on the cantilever, h = 1 and 0.5.
    Bound: at h = 0.5, max_i |u_efgm(x_i) - u_fem(x_i)| over a 13 x 4 grid of points is below
    max_i |u_efgm - u_exact| + max_i |u_fem - u_exact| (the two backends' own errors). Since that bound
    also follows from the triangle inequality, the test further asserts that the difference is
    below 1% of the largest displacement, and that it shrinks at least 3x from h = 1 to h = 0.5
    (P1 rate 2: both backends converge to the same field)."""
    ct = cantilever
    pts = Box([0.0, -6.0], [48.0, 12.0]).grid_nodes(4.0)
    exact = ct["u"](pts)
    for method in ("penalty", "lagrange"):
        diffs = []
        for h in (1.0, 0.5):
            re = meshfree.solve(ct["scene"], spacing=h, constraints=_clamp(method))
            rf = fem_reference.solve(ct["scene"], spacing=h, constraints=_clamp("dirichlet"))
            ue, uf = re.displacement(pts), rf.displacement(pts)
            diffs.append(np.max(np.abs(ue - uf)))
        assert diffs[-1] <= np.max(np.abs(ue - exact)) + np.max(np.abs(uf - exact))
        assert diffs[-1] < 0.01 * np.max(np.abs(exact))
        assert diffs[0] / diffs[1] > 3.0


def test_penalty_and_nitsche_agree_with_dirichlet():
    """Cantilever clamped (u = 0 at x = 0), h = 1. Penalty: the difference to the Dirichlet solution
    is the penalty error, O(1/alpha): max |u_pen - u_dir| / max |u_dir| <= 0.2 / alpha_factor
    (measured 0.070 / alpha_factor) and it drops 8-12x per decade of alpha_factor. Nitsche (beta = 100)
    agrees with Dirichlet within the Dirichlet solution's own discretisation error (2e-4 at h = 1)."""
    sc = meshfree.Scene.from_toml(CANTILEVER)
    pts = Box([0.0, -6.0], [48.0, 12.0]).grid_nodes(4.0)
    ud = fem_reference.solve(sc, spacing=1.0, constraints=_clamp("dirichlet", exact=False)).displacement(pts)
    scale = np.max(np.abs(ud))
    rel = []
    for af in (1e3, 1e4):
        up = fem_reference.solve(sc, spacing=1.0, constraints=_clamp("penalty", exact=False, alpha_factor=af))
        rel.append(np.max(np.abs(up.displacement(pts) - ud)) / scale)
        assert rel[-1] <= 0.2 / af
    assert 8.0 < rel[0] / rel[1] < 12.0
    # Nitsche with the exact clamp values, compared to the exact solution's error
    u_ex, _ = timoshenko_cantilever()
    rd = fem_reference.solve(sc, spacing=1.0, constraints=_clamp("dirichlet"))
    rn = fem_reference.solve(sc, spacing=1.0, constraints=_clamp("nitsche"))
    err_d = np.max(np.abs(rd.displacement(pts) - u_ex(pts)))
    assert np.max(np.abs(rn.displacement(pts) - rd.displacement(pts))) < err_d
    assert np.max(np.abs(rn.displacement(pts) - u_ex(pts))) < 1.5 * err_d


def test_anisotropic_energy_cross_backend():
    """Transversely isotropic cantilever (E_fiber 3e7, E_cross 1e7, nu 0.3, fibre at 30 degrees),
    clamped at x = 0, parabolic shear at x = L. Bound: |W_fem(h) - W_efgm(h)| at h = 0.5 is below the
    sum of the two backends' discretisation errors, each estimated by Roache's two-grid GCI
    (safety factor 3, energy rate 2): GCI = 3 |W(h) - W(2h)| / (2^2 - 1) = |W(h) - W(2h)|.
    Both backends must also get closer to each other under refinement."""
    sc = meshfree.Scene.from_toml(CANTILEVER)
    aniso = [{"model": "transversely_isotropic", "E_fiber": 3e7, "E_cross": 1e7, "nu": 0.3, "fiber_angle": 30.0}]
    W = {"fem": [], "efgm": []}
    for h in (1.0, 0.5):
        W["fem"].append(fem_reference.solve(sc, spacing=h, materials=aniso,
                                            constraints=_clamp("dirichlet", exact=False)).strain_energy())
        W["efgm"].append(meshfree.solve(sc, spacing=h, materials=aniso,
                                        constraints=_clamp("penalty", exact=False)).strain_energy())
    gci = {k: abs(v[1] - v[0]) for k, v in W.items()}
    diff = [abs(W["fem"][i] - W["efgm"][i]) for i in range(2)]
    assert diff[1] <= gci["fem"] + gci["efgm"]
    assert diff[1] < diff[0]
    assert diff[1] / W["efgm"][1] < 0.01


# ----------------------------------------------------------------------------- operators and maps
@pytest.mark.parametrize("degree, mesh", [(1, "gmsh"), (2, "gmsh"), (1, "nodes"), (2, "nodes")])
def test_interpolation_matches_dolfinx_eval(degree, mesh):
    """interpolation(points) @ U equals dolfinx's Function.eval to 1e-12 (relative) at random points,
    dof nodes and corners; gradient(points) matches central differences of the field to 1e-6."""
    sc = meshfree.Scene.from_toml(CANTILEVER)
    r = fem_reference.solve(sc, spacing=3.0, degree=degree, constraints=_clamp("dirichlet"),
                            discretization__fem__mesh=mesh)
    m = r.model
    pts = np.concatenate([sc.domain.sample_points(200), m.nodes[::5], [[0.0, -6.0], [48.0, 6.0]]])
    cells = m.locate(pts)
    ref = m.function(r.U).eval(np.c_[pts, np.zeros(len(pts))], cells.astype(np.int32))
    assert np.max(np.abs(r.displacement(pts) - ref)) <= 1e-12 * np.max(np.abs(ref))
    inner = sc.domain.sample_points(40)
    d = 1e-5
    fd = np.stack([(r.displacement(inner + d * e) - r.displacement(inner - d * e)) / (2 * d) for e in np.eye(2)], 2)
    g = r.displacement_gradient(inner)
    assert np.max(np.abs(g - fd)) <= 1e-6 * np.max(np.abs(g))
    assert m.interpolation(pts).shape == (len(pts), m.n_nodes)


@pytest.mark.parametrize("geometry, nodes, dim", [
    (RECT, "jittered", 2), ({"kind": "annulus", "center": [0.3, -0.2], "inner_radius": 0.4, "outer_radius": 1.0}, "grid", 2),
    (BOX, "grid", 3), (SHELL, "grid", 3)])
def test_nodes_mesh_shares_the_scene_nodes(geometry, nodes, dim):
    """mesh = "nodes": the dof nodes are exactly a permutation of scene.node_positions(), with
    nodes[input_node_index[i]] == scene node i bit for bit; the P1 solution at scene node i is
    U.reshape(n, dim)[input_node_index[i]]; no simplex of a non-convex domain lies in the hole; the
    triangulation is conforming even for co-spherical grid nodes (the linear patch test is exact to
    1e-12, which a gap between simplices would break)."""
    sc = scene(geometry, ISO, dim, 0.2 if dim == 2 else 0.25)
    sc = sc.with_overrides(nodes=nodes, discretization__fem__mesh="nodes")
    scene_nodes = sc.node_positions()
    r = fem_reference.solve(sc)
    m = r.model
    idx = m.input_node_index
    assert m.n_nodes == len(scene_nodes)
    assert np.array_equal(np.sort(idx), np.arange(len(scene_nodes)))
    assert np.array_equal(m.nodes[idx], scene_nodes)
    U = r.U.reshape(-1, dim)
    assert np.max(np.abs(r.displacement(scene_nodes) - U[idx])) <= 1e-12 * np.max(np.abs(U))
    expr, _ = linear_field(dim)
    exact = VectorField(expr, dim, {})(scene_nodes, 0.0)
    assert np.max(np.abs(U[idx] - exact)) <= 1e-12 * np.max(np.abs(exact))
    vol = np.abs(np.linalg.det(m._J)) / (2 if dim == 2 else 6)
    assert np.all(sc.domain.contains(m.midpoints))
    assert vol.sum() <= sc.domain.measure * (1 + 1e-12)
    assert vol.sum() > (0.95 if dim == 2 else 0.98) * sc.domain.measure


def test_stats_schema_and_system_consistency(tmp_path):
    """stats has the backend-neutral keys and phases; P1 uses one quadrature point per cell for K;
    system() reproduces the solution of solve(); Lagrange constraints are refused with a SceneError;
    write_xdmf writes the mesh and the displacement."""
    sc = meshfree.Scene.from_toml(CANTILEVER)
    r = fem_reference.solve(sc, spacing=4.0, constraints=_clamp("dirichlet"))
    s = r.stats
    for key in ("backend", "n_nodes", "dofs", "n_quadrature", "nnz", "timings", "peak_rss_mb", "solution_norm",
                "solver"):
        assert key in s
    assert s["backend"] == "fem" and tuple(s["timings"]) == PHASES
    e = meshfree.solve(sc, spacing=4.0).stats["solver"]                    # one record for both backends
    assert set(s["solver"]) == set(e) == {"requested", "solver", "iterations", "fallback", "fallback_iterations",
                                             "relative_residual"}
    assert s["solver"]["requested"] == "direct" and s["solver"]["iterations"] == 0
    assert s["solver"]["relative_residual"] < 1e-12
    assert s["dofs"] == 2 * s["n_nodes"] == r.U.size
    assert s["n_quadrature"] == s["n_cells"] and s["nnz"] == r.model.K.nnz
    assert s["solution_norm"] == pytest.approx(np.linalg.norm(r.U), rel=1e-15)
    A, b = r.model.system()
    import scipy.sparse.linalg as spla
    assert np.max(np.abs(spla.spsolve(A.tocsc(), b) - r.U)) <= 1e-10 * np.max(np.abs(r.U))
    assert np.array_equal(r.U[r.model.dirichlet_dofs], r.model.dirichlet_values)
    with pytest.raises(SceneError, match="constraints"):
        fem_reference.discretize(sc, spacing=4.0, constraints=_clamp("lagrange"))
    path = tmp_path / "u.xdmf"
    fem_reference.write_xdmf(r, path)
    assert path.stat().st_size > 0 and (tmp_path / "u.h5").stat().st_size > 0


def test_gmsh_file_scene_patch(tmp_path):
    """A gmsh-kind scene (rectangle .geo with physical groups) is meshed from its file: with Dirichlet
    data of a linear field on all named boundaries the FEM solution is that field to 1e-12."""
    geo = tmp_path / "plate.geo"
    geo.write_text(
        "h = 0.3;\nPoint(1) = {0, 0, 0, h}; Point(2) = {2, 0, 0, h}; Point(3) = {2, 1, 0, h}; Point(4) = {0, 1, 0, h};\n"
        "Line(1) = {1, 2}; Line(2) = {2, 3}; Line(3) = {3, 4}; Line(4) = {4, 1};\n"
        "Curve Loop(1) = {1, 2, 3, 4}; Plane Surface(1) = {1};\n"
        'Physical Curve("bottom") = {1}; Physical Curve("right") = {2}; Physical Curve("top") = {3};\n'
        'Physical Curve("left") = {4}; Physical Curve("sides") = {2, 4};\nPhysical Surface("plate") = {1};\n')
    expr, _ = linear_field(2)
    sc = meshfree.Scene.from_dict({
        "name": "g", "dim": 2, "geometry": {"kind": "gmsh", "file": str(geo)},
        "materials": [{"model": "isotropic", "E": 100.0, "nu": 0.3}],
        "constraints": [{"boundary": b, "value": expr} for b in ("bottom", "top", "sides")],
        "discretization": {"spacing": 0.3}})
    r = fem_reference.solve(sc)
    exact = VectorField(expr, 2, {})(r.model.nodes, 0.0)
    assert r.model.n_nodes == len(sc.domain.vertices)
    assert np.max(np.abs(r.U.reshape(-1, 2) - exact)) <= 1e-12 * np.max(np.abs(exact))


def test_symmetrised_keeps_the_sparsity_pattern():
    """(K + K^T) / 2 keeps the entries that cancel to exactly 0.0 (scipy's sum drops them, and which cancel
    hangs on the last bit of the rounding), on equal and on different patterns; the P2
    stiffness matrix then stores dolfinx's whole pattern, exactly symmetric."""
    import scipy.sparse as sp
    from fem_reference import compat
    from fem_reference.model import symmetrised
    K = sp.csr_matrix(np.array([[2.0, 1.0, 0.0], [-1.0, 3.0, 4.0], [0.0, -4.0, 5.0]]))
    S = symmetrised(K)
    assert S.nnz == K.nnz == 7 and np.count_nonzero(S.data == 0.0) == 4
    assert np.array_equal(S.toarray(), np.diag([2.0, 3.0, 5.0]))
    U = sp.csr_matrix(np.array([[1.0, 2.0], [0.0, 1.0]]))          # patterns differ: their union
    SU = symmetrised(U)
    assert SU.nnz == 4 and np.array_equal(SU.toarray(), [[1.0, 1.0], [1.0, 1.0]])
    model = fem_reference.discretize(meshfree.Scene.from_toml(CANTILEVER), spacing=2.0, degree=2)
    raw = compat.assemble_matrix(model.forms["K"])
    assert model.K.nnz == raw.nnz and abs(model.K - model.K.T).max() == 0.0
    assert abs(model.K - 0.5 * (raw + raw.T)).max() == 0.0
