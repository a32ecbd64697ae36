"""Stress, von Mises and the ParaView output of a solution, on both backends.

Stress and von Mises are checked against closed forms: a linear displacement (patch test: constant
strain, exact on both backends) in plane strain, plane stress and 3D, and the Timoshenko cantilever's
bending stress. The VTU holds triangles or tetrahedra with the fields at their vertices.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scenes import cantilever, patch_scene, with_constraint_method, optional_fem

import meshfree

ROOT = Path(__file__).resolve().parent.parent
fem_reference = optional_fem()
needs_fem = pytest.mark.skipif(fem_reference is None, reason="dolfinx is not installed")
BACKENDS = [pytest.param("efgm", id="efgm"), pytest.param("fem", id="fem", marks=needs_fem)]

GRAD = {2: np.array([[1e-3, 2e-3], [-1e-3, 5e-4]]),
        3: np.array([[1e-3, 2e-3, -1e-3], [-1e-3, 5e-4, 2e-3], [3e-4, -1e-3, 1e-3]])}


def _solve(backend, scene):
    return meshfree.solve(scene) if backend == "efgm" else fem_reference.solve(scene)


def _patch(backend, dim, plane="strain"):
    scene = patch_scene(dim, method="lagrange" if backend == "efgm" else "dirichlet", spacing=0.25)
    if dim == 2 and plane != "strain":
        scene = meshfree.Scene.from_dict(dict(scene.raw, plane=plane))
    return scene


def _exact_stress(dim, plane, E=1.0, nu=0.3):
    eps = 0.5 * (GRAD[dim] + GRAD[dim].T)
    lam, mu = E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))
    if dim == 2 and plane == "stress":
        lam = 2 * lam * mu / (lam + 2 * mu)
    s = lam * np.trace(eps) * np.eye(dim) + 2 * mu * eps
    s3 = np.zeros((3, 3))
    s3[:dim, :dim] = s
    if dim == 2 and plane == "strain":
        s3[2, 2] = nu * (s[0, 0] + s[1, 1])
    return s, s3


# relative: FEM reproduces the linear field to round-off; EFGM to its quadrature accuracy (measured 1.2e-3 of
# the largest stress at h = 0.25 with the default cells, the level of tests/test_patch.py)
PATCH_TOLERANCE = {"efgm": 3e-3, "fem": 1e-9}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dim,plane", [(2, "strain"), (2, "stress"), (3, None)])
def test_stress_and_von_mises_of_a_linear_field_are_exact(backend, dim, plane):
    result = _solve(backend, _patch(backend, dim, plane or "strain"))
    lo, hi = (np.zeros(dim), np.array([2.0, 1.0][:dim] if dim == 2 else [1.0, 1.0, 1.0]))
    points = lo + (hi - lo) * np.random.default_rng(0).uniform(0.05, 0.95, size=(20, dim))
    s, s3 = _exact_stress(dim, plane)
    tol = PATCH_TOLERANCE[backend]
    np.testing.assert_allclose(result.stress(points), np.broadcast_to(s, (20, dim, dim)), rtol=0,
                               atol=tol * np.abs(s).max())
    dev = s3 - np.trace(s3) / 3 * np.eye(3)
    np.testing.assert_allclose(result.von_mises(points), np.sqrt(1.5 * np.sum(dev * dev)), rtol=tol)


SHEAR_AT_AXIS = 1000 / (2 * 144) * 36   # P / (2 I) D^2 / 4


@pytest.mark.parametrize("backend,degree,tolerance", [("efgm", None, 0.03), pytest.param("fem", 2, 0.03, marks=needs_fem)])
def test_cantilever_bending_stress(backend, degree, tolerance):
    """sigma_xx = -P (L - x) y / I (Timoshenko & Goodier, the end load P upwards): -983 at (24, 5.9); the
    shear sigma_xy = P / (2 I) (D^2 / 4 - y^2) = 125 at (24, 0); von Mises at (24, 5.9), where the shear
    nearly vanishes: ~983."""
    scene = cantilever(spacing=1.0) if degree is None else cantilever(spacing=1.0, degree=degree)
    result = _solve(backend, scene)
    s = result.stress([[24.0, 5.9], [24.0, 0.0]])
    assert s[0, 0, 0] == pytest.approx(-1000 * 5.9 / 6, rel=tolerance)       # the load points up: y > 0 shortens
    assert s[1, 0, 1] == pytest.approx(SHEAR_AT_AXIS, rel=tolerance)
    assert result.von_mises([24.0, 5.9])[0] == pytest.approx(1000 * 5.9 / 6, rel=tolerance)


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_point_or_many(backend):
    result = _solve(backend, cantilever(spacing=4.0))
    one = result.displacement([48.0, 0.0])
    many = result.displacement([[48.0, 0.0], [24.0, 0.0]])
    assert one.shape == (1, 2) and many.shape == (2, 2) and np.array_equal(one[0], many[0])
    assert result.strain([24.0, 0.0]).shape == (1, 2, 2)
    with pytest.raises(ValueError, match=r"points must have shape \(2,\) or \(m, 2\)"):
        result.displacement([1.0, 2.0, 3.0])


@pytest.mark.parametrize("backend,match", [("efgm", "lies outside the domain"),
                                           pytest.param("fem", "lies outside the FEM mesh", marks=needs_fem)])
def test_a_point_outside_the_domain_is_named(backend, match):
    result = _solve(backend, cantilever(spacing=4.0))
    with pytest.raises(ValueError, match=match):
        result.displacement([100.0, 50.0])


def test_fibre_direction_and_region_in_the_point_data():
    raw = dict(cantilever(spacing=4.0).raw)
    raw["regions"] = [{"name": "left", "box": [[0.0, 24.0], [-6.0, 6.0]]}]
    raw["materials"] = [{"region": "left", "model": "transversely_isotropic", "E_fiber": 3e7, "E_cross": 1e7,
                         "nu": 0.3, "fiber_angle": 30.0}, {"model": "isotropic", "E": 3e7, "nu": 0.3}]
    result = meshfree.solve(meshfree.Scene.from_dict(raw))
    mesh = result.to_meshio()
    pts = mesh.points[:, :2]
    left = pts[:, 0] < 23.0
    right = pts[:, 0] > 25.0
    np.testing.assert_allclose(mesh.point_data["fibre"][left],
                               np.broadcast_to([np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0], (left.sum(), 3)), atol=1e-12)
    assert np.all(mesh.point_data["fibre"][right] == 0.0)
    assert set(mesh.point_data["region"][left]) == {0} and set(mesh.point_data["region"][right]) == {1}
    assert {k: list(v) for k, v in mesh.field_data.items()} == {"left": [0, 2], "all": [1, 2]}


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_display_mesh_covers_the_domain(backend):
    """Triangles (tetrahedra) whose areas (volumes) sum to the domain's: 48 x 12, the unit cube."""
    for scene, measure in ((cantilever(spacing=4.0), 576.0), (patch_scene(3, method="penalty", spacing=0.5), 1.0)):
        if backend == "fem":
            scene = with_constraint_method(scene, "dirichlet")
        mesh = _solve(backend, scene).to_meshio()
        dim = scene.dim
        cells = mesh.cells[0]
        assert cells.type == ("triangle" if dim == 2 else "tetra")
        x = mesh.points[:, :dim][cells.data]
        vol = np.abs(np.linalg.det(x[:, 1:] - x[:, :1])) / (2 if dim == 2 else 6)
        assert vol.sum() == pytest.approx(measure, rel=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_cli_writes_cells_and_stress(backend, tmp_path):
    import meshio
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "meshfree.cli", "solve", "examples/cantilever.toml", "--out", str(out),
                        "--backend", backend, "--set", "spacing=2.0"], capture_output=True, text=True, cwd=ROOT,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert "175 nodes, 350 dofs" in p.stdout and "max |u| at the nodes" in p.stdout and "solver " in p.stdout
    mesh = meshio.read(out / "displacement.vtu")
    assert mesh.cells[0].type == "triangle" and len(mesh.cells[0].data) == 288
    assert {"displacement", "strain", "stress", "von_mises", "region", "fibre"} <= set(mesh.point_data)
    # the largest bending stress lies at the clamped corners: 2000 in theory, within 15 % at h = 2
    assert 1700 < mesh.point_data["von_mises"].max() < 2300
