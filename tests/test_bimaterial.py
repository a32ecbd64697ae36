"""Bimaterial disc (weak discontinuity): the exact solution of meshfree.exact.bimaterial_disc and the
``bimaterial`` problem of the trade-off study (studies/tradeoff/problems.py, parameters of
studies/tradeoff/config.toml: a = 1, b = 2, E1 = 10, nu1 = 0.3, E2 = 1, nu2 = 0.25, delta = 0.01, plane
strain, quarter disc with symmetry conditions, u = delta (x, y) on r = b).

Both backends run on the same gmsh mesh, whose interface conforms to r = a (a polygon inscribed in it).
FEM P1 is optimal there (energy rate 1). EFGM with its default settings (linear basis, cubic spline,
circular supports, dilation 2, no visibility criterion) has smooth shape functions across the
interface, so it cannot represent the kink of u: the energy error converges at about h^0.5. With
visibility and the Nitsche coupling of the two sides (``interface = "nitsche"``) it converges at the
smooth rate again, and beats FEM P1 on the same nodes.
Every test asserts numbers; the measured values are in the comments.
"""

import os
import tomllib

import numpy as np
import pytest

try:
    import gmsh  # noqa: F401
except ImportError:
    if os.environ.get("CI", "").lower() == "true":
        raise
    pytest.skip("gmsh is not installed", allow_module_level=True)

import meshfree
from meshfree.scene.materials import stiffness_at
from meshfree.exact import bimaterial_coefficients, bimaterial_disc, error_norms
from meshfree.scene.materials import isotropic_3d, reduce_2d
from studies.tradeoff import problems

CONFIG = tomllib.loads((problems.REPO / "studies" / "tradeoff" / "config.toml").read_text())
P = CONFIG["problems"]["bimaterial"]
ARGS = (P["a"], P["b"], P["E1"], P["nu1"], P["E2"], P["nu2"], P["delta"])
SPACINGS = [0.2, 0.1, 0.05]


def on_circle(r, n=17):
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + 0.1
    return r * np.stack([np.cos(t), np.sin(t)], 1)


def stress(strain, stiffness, pts, phase=None):
    return np.einsum("qab,qb->qa", stiffness(pts, phase), strain(pts, phase))


def traction(s, n):
    """Traction (q, 2) of Voigt stresses s (q, 3) on unit normals n (q, 2)."""
    return np.stack([s[:, 0] * n[:, 0] + s[:, 2] * n[:, 1], s[:, 2] * n[:, 0] + s[:, 1] * n[:, 1]], 1)


# ----------------------------------------------------------------------------- exact solution
def test_exact_solution_interface_and_boundary_conditions():
    a, b, E1, nu1, E2, nu2, delta = ARGS
    u, strain, stiffness = bimaterial_disc(*ARGS)
    pa = on_circle(a)
    n = pa / a
    # u continuous at r = a (both formulas evaluated on the interface)
    ui, um = u(pa, 0), u(pa, 1)
    assert np.max(np.abs(ui - um)) <= 1e-12 * np.max(np.abs(um))
    # traction continuous at r = a: sigma_rr and sigma_rt (= 0) from each side
    ti, tm = traction(stress(strain, stiffness, pa, 0), n), traction(stress(strain, stiffness, pa, 1), n)
    scale = np.max(np.abs(tm))
    assert np.max(np.abs(ti - tm)) <= 1e-12 * scale
    s_rr = np.sum(tm * n, 1)
    lam2, mu2 = E2 * nu2 / ((1 + nu2) * (1 - 2 * nu2)), E2 / (2 * (1 + nu2))
    A1, A2, B2 = bimaterial_coefficients(*ARGS)
    assert np.allclose(s_rr, 2 * (lam2 + mu2) * A2 - 2 * mu2 * B2 / a ** 2, rtol=1e-12, atol=0)
    assert np.max(np.abs(ti - s_rr[:, None] * n)) <= 1e-12 * scale        # purely radial
    # the strain really jumps (a weak discontinuity, not a homogeneous disc)
    assert np.max(np.abs(strain(pa, 0) - strain(pa, 1))) > 0.5 * np.max(np.abs(strain(pa, 0)))
    # boundary condition u = delta (x, y) on r = b, by radius (the matrix)
    pb = on_circle(b)
    assert np.max(np.abs(u(pb) - delta * pb)) <= 1e-12 * delta * b
    # symmetry lines of the quarter: u_y = 0 and sigma_xy = 0 on y = 0, u_x = 0 and sigma_xy = 0 on x = 0
    s = np.linspace(0.05, b, 40)
    xa, ya = np.stack([s, 0 * s], 1), np.stack([0 * s, s], 1)
    assert np.max(np.abs(u(xa)[:, 1])) == 0.0 and np.max(np.abs(u(ya)[:, 0])) == 0.0
    assert np.max(np.abs(strain(xa)[:, 2])) <= 1e-15 and np.max(np.abs(strain(ya)[:, 2])) <= 1e-15
    # the 3x3 solve against the closed form derived by hand: B2 = a^2 (A1 - A2) from the continuity of
    # u_r, then (lam1 + mu1 + mu2) A1 = (lam2 + 2 mu2) A2 from that of sigma_rr, then u_r(b) = delta b:
    # A2 = delta b^2 (lam1 + mu1 + mu2) / ((lam2 + mu2) a^2 + (lam1 + mu1) (b^2 - a^2) + mu2 b^2)
    lam1, mu1 = E1 * nu1 / ((1 + nu1) * (1 - 2 * nu1)), E1 / (2 * (1 + nu1))
    A2_hand = delta * b ** 2 * (lam1 + mu1 + mu2) / ((lam2 + mu2) * a ** 2 + (lam1 + mu1) * (b ** 2 - a ** 2)
                                                     + mu2 * b ** 2)
    A1_hand = (lam2 + 2 * mu2) / (lam1 + mu1 + mu2) * A2_hand
    assert A2 == pytest.approx(A2_hand, rel=1e-12) and A1 == pytest.approx(A1_hand, rel=1e-12)
    assert B2 == pytest.approx(a ** 2 * (A1_hand - A2_hand), rel=1e-12)
    # equal materials: the homogeneous solution u = delta x
    assert bimaterial_coefficients(a, b, E2, nu2, E2, nu2, delta) == pytest.approx((delta, delta, 0.0), abs=1e-15)


def test_exact_solution_kinematics_equilibrium_and_material():
    a, b, E1, nu1, E2, nu2, delta = ARGS
    u, strain, stiffness = bimaterial_disc(*ARGS)
    rng = np.random.default_rng(3)
    r = np.concatenate([rng.uniform(0.1, 0.95 * a, 30), rng.uniform(1.05 * a, b, 30)])
    t = rng.uniform(0.0, 2 * np.pi, 60)
    pts = r[:, None] * np.stack([np.cos(t), np.sin(t)], 1)
    phase = (r >= a).astype(int)
    # the strain is the symmetric gradient of u (central differences, step 1e-5)
    d = 1e-5
    grad = np.stack([(u(pts + d * e) - u(pts - d * e)) / (2 * d) for e in np.eye(2)], 2)   # (q, i, j) = du_i/dx_j
    fd = np.stack([grad[:, 0, 0], grad[:, 1, 1], grad[:, 0, 1] + grad[:, 1, 0]], 1)
    assert np.max(np.abs(fd - strain(pts))) <= 1e-9 * delta
    # equilibrium div sigma = 0 in each phase (central differences of the stress, step 1e-4)
    d = 1e-4
    ds = [(stress(strain, stiffness, pts + d * e, phase) - stress(strain, stiffness, pts - d * e, phase)) / (2 * d)
          for e in np.eye(2)]
    div = np.stack([ds[0][:, 0] + ds[1][:, 2], ds[0][:, 2] + ds[1][:, 1]], 1)
    sigma_scale = np.max(np.abs(stress(strain, stiffness, pts)))
    assert np.max(np.abs(div)) <= 1e-7 * sigma_scale / a
    # the material per point is the scene's plane-strain law of each phase
    c = stiffness(pts)
    assert np.allclose(c[r < a], reduce_2d(isotropic_3d(E1, nu1), "strain"), rtol=1e-14, atol=0)
    assert np.allclose(c[r >= a], reduce_2d(isotropic_3d(E2, nu2), "strain"), rtol=1e-14, atol=0)
    # the origin is regular (inclusion: u = A1 x)
    assert np.all(np.isfinite(strain(np.zeros((1, 2))))) and np.all(u(np.zeros((1, 2))) == 0.0)
    with pytest.raises(ValueError):
        u(pts, 2)


class _Field:
    """A stand-in result: displacement u(p) + (x y, x) and its strain."""

    def __init__(self, u):
        self.u = u

    def displacement(self, p):
        return self.u(p) + np.stack([1e-3 * p[:, 0] * p[:, 1], 2e-3 * p[:, 0]], 1)

    def strain(self, p):
        g = np.zeros((len(p), 2, 2))
        g[:, 0, 0] = 1e-3 * p[:, 1]
        g[:, 0, 1] = g[:, 1, 0] = 0.5 * (1e-3 * p[:, 0] + 2e-3)
        eps = bimaterial_disc(*ARGS)[1](p)
        g[:, 0, 0] += eps[:, 0]
        g[:, 1, 1] += eps[:, 1]
        g[:, 0, 1] += 0.5 * eps[:, 2]
        g[:, 1, 0] += 0.5 * eps[:, 2]
        return g


def test_error_norms_material_per_point():
    """error_norms takes one c (as before), a (q, nv, nv) array, or a callable; the same numbers."""
    u, strain, stiffness = bimaterial_disc(*ARGS)
    pts, w = problems.quarter_disc_quadrature(P["a"], P["b"], 0.2, 4)
    res = _Field(u)
    c2 = reduce_2d(isotropic_3d(P["E2"], P["nu2"]), "strain")
    one = error_norms(res, u, strain, c2, pts, w)
    many = error_norms(res, u, strain, np.broadcast_to(c2, (len(w), 3, 3)), pts, w)
    assert many == pytest.approx(one, rel=1e-14)
    assert error_norms(res, u, strain, lambda p: c2, pts, w) == pytest.approx(one, rel=1e-14)
    piecewise = error_norms(res, u, strain, stiffness, pts, w)
    assert piecewise == pytest.approx(error_norms(res, u, strain, stiffness(pts), pts, w), rel=1e-14)
    assert piecewise["energy_abs"] > one["energy_abs"]        # the stiff inclusion weighs more
    assert piecewise["l2"] == one["l2"] and 0 < one["l2"] < 1


# ----------------------------------------------------------------------------- the study problem
@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    return problems.build("bimaterial", CONFIG, tmp_path_factory.mktemp("bimaterial"))


def test_scene_conforms_to_the_interface(problem):
    a = P["a"]
    sc = problem.scene(0.2)
    dom = sc.domain
    assert sc.region_names == ["inclusion", "matrix", "all"] and set(dom.boundary_names) == {"bottom", "left", "outer"}
    assert dom.measure == pytest.approx(np.pi * P["b"] ** 2 / 4, rel=5e-3)   # inscribed polygon
    r = np.hypot(*dom.vertices.T)
    inc = dom.vertices[dom.cells[dom.region_cells["inclusion"]]]           # (cells, 3, 2) corners
    mat = dom.vertices[dom.cells[dom.region_cells["matrix"]]]
    assert len(dom.region_cells["inclusion"]) + len(dom.region_cells["matrix"]) == len(dom.cells)
    assert np.hypot(inc[..., 0], inc[..., 1]).max() <= a * (1 + 1e-9)      # no cell crosses r = a
    assert np.hypot(mat[..., 0], mat[..., 1]).min() >= a * (1 - 1e-9)
    assert np.sum(np.abs(r - a) < 1e-9) >= 8                                 # interface nodes
    # the error measure uses the materials the backends assemble (efgm.stiffness_at, by mesh region)
    pts, w = problem.quadrature(sc)
    assert w.sum() == pytest.approx(dom.measure, rel=1e-12)
    assert np.array_equal(problem.c(pts), stiffness_at(sc, pts))
    assert np.all(sc.region_index(pts) < 2)                                  # every point in a region


def sweep(problem, solve, overrides=None):
    out = []
    for h in SPACINGS:
        sc = problem.scene(h).with_overrides(**(overrides or {}))
        pts, w = problem.quadrature(sc)
        res = solve(sc)
        out.append(error_norms(res, problem.u, problem.strain, problem.c, pts, w) | {"dofs": res.stats["dofs"]})
    return out


def rate(errors, key):
    return np.polyfit(np.log(SPACINGS), np.log([e[key] for e in errors]), 1)[0]


@pytest.fixture(scope="module")
def efgm_sweep(problem):
    return sweep(problem, meshfree.solve)


@pytest.fixture(scope="module")
def fem_sweep(problem):
    try:
        import fem_reference
    except ImportError:
        if os.environ.get("CI", "").lower() == "true":
            raise
        pytest.skip("dolfinx is not installed")
    return sweep(problem, fem_reference.solve, {"degree": 1})


def test_fem_p1_is_optimal_on_the_conforming_mesh(fem_sweep):
    energy = [e["energy"] for e in fem_sweep]
    # measured: energy 0.0408, 0.0195, 0.0100 at h = 0.2, 0.1, 0.05 (rate 1.01); L2 rate 2.0
    assert rate(fem_sweep, "energy") == pytest.approx(1.0, abs=0.1)
    assert rate(fem_sweep, "l2") == pytest.approx(2.0, abs=0.15)
    assert energy[-1] < 0.012


def test_efgm_default_converges_at_half_order(efgm_sweep):
    energy = [e["energy"] for e in efgm_sweep]
    assert all(e1 < e0 for e0, e1 in zip(energy, energy[1:]))
    # measured: energy 0.178, 0.128, 0.0906 at h = 0.2, 0.1, 0.05 (rate 0.49: the kink at r = a
    # limits smooth MLS shape functions to h^0.5, whatever the basis); L2 rate 0.92
    assert rate(efgm_sweep, "energy") == pytest.approx(0.49, abs=0.15)
    assert rate(efgm_sweep, "l2") == pytest.approx(0.92, abs=0.15)
    assert energy[-1] < 0.1


def test_efgm_error_exceeds_fem_at_the_interface(efgm_sweep, fem_sweep):
    """Same nodes (the mesh vertices), same DOFs: EFGM's energy error is several times FEM P1's."""
    for e, f in zip(efgm_sweep, fem_sweep):
        assert e["dofs"] == f["dofs"]
    ratio = [e["energy"] / f["energy"] for e, f in zip(efgm_sweep, fem_sweep)]
    # measured 4.4, 6.6, 9.0 at h = 0.2, 0.1, 0.05: the gap grows like h^-0.5
    assert ratio[0] > 3 and ratio[-1] > 6 and ratio[-1] > ratio[0]


COUPLED = {"visibility": True, "interface": "nitsche"}


@pytest.fixture(scope="module")
def coupled_sweep(problem):
    return sweep(problem, meshfree.solve, COUPLED)


def test_efgm_with_interface_coupling_converges_at_the_smooth_rate(coupled_sweep, efgm_sweep):
    """Visibility + symmetric Nitsche on the interface facets (interface_beta 10): measured energy
    0.0177, 0.00594, 0.00220 at h = 0.2, 0.1, 0.05 (rate 1.50, like the annulus's 1.8 on smooth
    solutions, far from the 0.49 of shared shape functions); L2 0.0026, 0.00063, 0.00016 (rate 2.0)."""
    energy = [e["energy"] for e in coupled_sweep]
    assert 1.3 < rate(coupled_sweep, "energy") < 2.0
    assert 1.7 < rate(coupled_sweep, "l2") < 2.5
    assert energy[-1] < 0.003
    for c, e in zip(coupled_sweep, efgm_sweep):
        assert c["dofs"] == e["dofs"] and c["energy"] < e["energy"] / 8     # measured 10x to 41x


def test_efgm_with_interface_coupling_beats_fem_on_the_same_nodes(coupled_sweep, fem_sweep):
    """Same nodes (the mesh vertices), same DOFs: measured energy ratio EFGM / P1 0.43, 0.30, 0.22."""
    ratio = [c["energy"] / f["energy"] for c, f in zip(coupled_sweep, fem_sweep)]
    assert all(r < 0.6 for r in ratio) and ratio[-1] < 0.3


def test_visibility_alone_does_not_couple_the_sides(problem, coupled_sweep):
    """Visibility without the coupling: the two sides' approximations meet only through the shared
    interface nodes, which MLS does not interpolate; measured energy 0.084, 0.024, 0.016 (erratic:
    0.042 at h = 0.07), 4 to 7 times the coupled error."""
    alone = sweep(problem, meshfree.solve, {"visibility": True})
    for a, c in zip(alone, coupled_sweep):
        assert a["energy"] > 3 * c["energy"]
