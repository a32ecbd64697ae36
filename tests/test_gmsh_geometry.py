"""Tests of the gmsh geometry kind (meshfree.scene.gmsh_files.GmshGeometry) and of EFGM on it.

Without the gmsh module the tests are skipped, except in CI (CI=true), where it is an error.
"""

import os
from pathlib import Path

import numpy as np
import pytest

try:
    import gmsh  # noqa: F401
except ImportError:
    if os.environ.get("CI", "").lower() == "true":
        raise
    pytest.skip("gmsh is not installed", allow_module_level=True)

import meshfree
from meshfree.errors import SceneError
from meshfree.scene.expressions import VectorField
from meshfree.scene.gmsh_files import GmshGeometry, gmsh_session

RECT_GEO = """// 2 x 1 rectangle with named boundaries and one named surface
h = 0.25;
Point(1) = {0, 0, 0, h}; Point(2) = {2, 0, 0, h}; Point(3) = {2, 1, 0, h}; Point(4) = {0, 1, 0, h};
Line(1) = {1, 2}; Line(2) = {2, 3}; Line(3) = {3, 4}; Line(4) = {4, 1};
Curve Loop(1) = {1, 2, 3, 4}; Plane Surface(1) = {1};
Physical Curve("bottom") = {1}; Physical Curve("right") = {2};
Physical Curve("top") = {3}; Physical Curve("left") = {4};
Physical Surface("plate") = {1};
"""

BOX_GEO = """SetFactory("OpenCASCADE");
Box(1) = {0, 0, 0, 1, 0.5, 0.25};
Mesh.MeshSizeMax = 0.2;
Physical Surface("skin") = {1, 2, 3, 4, 5, 6};
Physical Surface("xmin") = {1};
Physical Volume("solid") = {1};
"""


@pytest.fixture(scope="module")
def rect_geo(tmp_path_factory):
    path = tmp_path_factory.mktemp("geo") / "rect.geo"
    path.write_text(RECT_GEO)
    return path


@pytest.fixture(scope="module")
def rect(rect_geo):
    return GmshGeometry(rect_geo, 2)


def test_rectangle_measure_contains_and_names(rect):
    """Area 2 to 1e-12; named groups by name; inside/outside/boundary points; bit-reproducible mesh."""
    assert rect.dim == 2
    assert set(rect.boundary_names) == {"bottom", "right", "top", "left"}
    assert rect.region_names == ("plate",)
    assert rect.measure == pytest.approx(2.0, rel=1e-12)
    lo, hi = rect.bbox
    assert np.allclose(lo, [0, 0], atol=1e-15) and np.allclose(hi, [2, 1], atol=1e-15)
    pts = np.array([[1.0, 0.5], [0.0, 0.0], [2.0, 1.0], [1.3, 1.0], [2.01, 0.5], [-1e-3, 0.5], [1.0, 1.5]])
    assert rect.contains(pts).tolist() == [True, True, True, True, False, False, False]
    assert rect.in_region(pts, "plate").tolist() == [True, True, True, True, False, False, False]
    assert rect.on_boundary(pts, "top").tolist() == [False, False, True, True, False, False, False]
    assert rect.on_boundary(pts, "left").tolist() == [False, True, False, False, False, False, False]
    again = GmshGeometry(rect.path, 2)
    assert np.array_equal(again.vertices, rect.vertices) and np.array_equal(again.cells, rect.cells)
    assert np.array_equal(rect.grid_nodes(123.0), rect.vertices)
    with pytest.raises(SceneError):
        rect.in_region(pts, "nope")


def brute_force_barycentric(g, pts):
    """Barycentric coordinates of every point in every cell (m, cells, dim + 1), by dense solves."""
    corners = g.vertices[g.cells]                                # (c, d + 1, d)
    J = (corners[:, 1:] - corners[:, :1]).transpose(0, 2, 1)
    lam = np.einsum("cij,mcj->mci", np.linalg.inv(J), pts[:, None, :] - corners[None, :, 0])
    return np.concatenate([1.0 - lam.sum(-1, keepdims=True), lam], -1)


@pytest.mark.parametrize("dim", [2, 3])
def test_point_location_against_brute_force(rect, tmp_path, dim):
    """locate: a found cell contains the point (barycentric coordinates >= -1e-9, from dense solves over
    all cells); a point not found lies in no cell (all cells' minimum coordinate < 0); vertices and
    facet midpoints (points on shared facets) are found."""
    if dim == 2:
        g = rect
    else:
        path = tmp_path / "box.geo"
        path.write_text(BOX_GEO)
        g = GmshGeometry(path, 3)
    rng = np.random.default_rng(7)
    lo, hi = g.bbox
    pts = np.concatenate([lo - 0.1 + (hi - lo + 0.2) * rng.random((400, dim)), g.vertices,
                          g.vertices[g.cells[:, :2]].mean(1)])
    cells = g.locate(pts)
    lam = brute_force_barycentric(g, pts)
    found = cells >= 0
    assert np.all(lam[np.flatnonzero(found), cells[found]].min(-1) >= -1e-9)
    assert np.all(lam[~found].min(-1).max(-1) < 0.0)
    assert found[400:].all() and 0 < found[:400].sum() < 400


def test_rectangle_boundary_quadrature(rect):
    """Boundary weights sum to the side lengths and the perimeter 6 to 1e-12; normals are the outward
    axis vectors; one segment per facet; divergence theorem sum w x.n = dim |Omega| to 1e-12."""
    lengths = {"bottom": 2.0, "top": 2.0, "left": 1.0, "right": 1.0}
    normals = {"bottom": [0, -1], "top": [0, 1], "left": [-1, 0], "right": [1, 0]}
    total, flux = 0.0, 0.0
    for name in rect.boundary_names:
        p, w, n, seg = rect.boundary_quadrature(name, 0.1, 3)
        assert w.sum() == pytest.approx(lengths[name], rel=1e-12)
        assert np.allclose(n, normals[name], atol=1e-14)
        assert np.all(rect.on_boundary(p, name))
        assert seg.max() + 1 == len(rect.facets[name]) and len(p) == 3 * len(rect.facets[name])
        total += w.sum()
        flux += np.sum(w * np.sum(p * n, 1))
    assert total == pytest.approx(6.0, rel=1e-12)
    assert flux == pytest.approx(2 * rect.measure, rel=1e-12)


def test_cell_quadrature_is_exact_for_polynomials(rect):
    """Collapsed Gauss on the mesh triangles (4 points per direction: exact for degree 5):
    int 1 = 2, int x = 2, int x^2 y^3 = (8/3)(1/4) to 1e-12."""
    q, w = rect.cell_quadrature(4)
    assert w.sum() == pytest.approx(2.0, rel=1e-12)
    assert np.sum(w * q[:, 0]) == pytest.approx(2.0, rel=1e-12)
    assert np.sum(w * q[:, 0] ** 2 * q[:, 1] ** 3) == pytest.approx(8 / 3 / 4, rel=1e-12)
    assert np.all(rect.contains(q))


def test_msh_file_round_trip(rect_geo, tmp_path):
    """A .msh written by gmsh from the .geo gives the same mesh and groups."""
    msh = tmp_path / "rect.msh"
    with gmsh_session() as g:
        g.open(str(rect_geo))
        g.model.mesh.generate(2)
        g.write(str(msh))
    a, b = GmshGeometry(rect_geo, 2), GmshGeometry(msh, 2)
    assert set(a.boundary_names) == set(b.boundary_names) and a.region_names == b.region_names
    assert np.allclose(np.sort(a.vertices, 0), np.sort(b.vertices, 0), atol=1e-15)
    assert b.measure == pytest.approx(2.0, rel=1e-12)


def test_box_geo_3d(tmp_path):
    """OCC box 1 x 0.5 x 0.25: volume, surface area 1.75 of the group "skin", xmin area 0.125,
    outward normals (divergence theorem: sum w x.n = 3 |Omega|) to 1e-12."""
    path = tmp_path / "box.geo"
    path.write_text(BOX_GEO)
    g = GmshGeometry(path, 3)
    assert g.measure == pytest.approx(0.125, rel=1e-12)
    p, w, n, _ = g.boundary_quadrature("skin", 0.1, 2)
    assert w.sum() == pytest.approx(2 * (0.5 + 0.25 + 0.125), rel=1e-12)
    assert np.sum(w * np.sum(p * n, 1)) == pytest.approx(3 * 0.125, rel=1e-12)
    p, w, n, _ = g.boundary_quadrature("xmin", 0.1, 2)
    assert w.sum() == pytest.approx(0.125, rel=1e-12) and np.allclose(n, [-1, 0, 0], atol=1e-14)
    assert g.contains(np.array([[0.5, 0.25, 0.1], [0.5, 0.25, 0.3]])).tolist() == [True, False]
    assert g.on_boundary(np.array([[0.0, 0.2, 0.1], [0.1, 0.2, 0.1]]), "xmin").tolist() == [True, False]


def test_errors_name_the_file(tmp_path):
    """Unreadable files and files without boundary groups raise SceneError with key geometry.file."""
    bad = tmp_path / "bad.geo"
    bad.write_text("this is not gmsh {{{\n")
    with pytest.raises(SceneError) as info:
        GmshGeometry(bad, 2, source="scene.toml")
    assert info.value.key == "geometry.file" and "scene.toml" in str(info.value)
    nogroups = tmp_path / "nogroups.geo"
    nogroups.write_text("\n".join(line for line in RECT_GEO.splitlines() if "Physical" not in line) + "\n")
    with pytest.raises(SceneError, match="physical groups") as info:
        GmshGeometry(nogroups, 2)
    assert info.value.key == "geometry.file"
    with pytest.raises(SceneError) as info:
        GmshGeometry(tmp_path / "missing.msh", 2)
    assert info.value.key == "geometry.file"


def test_efgm_patch_test_on_gmsh_scene(rect_geo):
    """meshfree.solve (EFGM, linear basis, penalty alpha_factor 1e4 on all four named boundaries) on a
    gmsh-kind scene reproduces a linear displacement field: max relative error at 300 interior points
    below 1e-4 (limited by the penalty and by the quadrature of the rational MLS shape functions;
    measured ~1e-5); the region given by the physical surface is recognised."""
    expr = ["0.001*x + 0.002*y + 0.01", "-0.0005*x + 0.001*y - 0.02"]
    sc = meshfree.Scene.from_dict({
        "name": "gmsh_patch", "dim": 2, "plane": "stress",
        "geometry": {"kind": "gmsh", "file": str(rect_geo)},
        "regions": [{"name": "plate"}],
        "materials": [{"region": "plate", "model": "isotropic", "E": 1000.0, "nu": 0.3}],
        "constraints": [{"boundary": b, "value": expr, "alpha_factor": 1e4} for b in ("left", "right", "top", "bottom")],
        "discretization": {"spacing": 0.25}})
    assert np.all(sc.region_index(sc.domain.sample_points(50)) == 0)
    r = meshfree.solve(sc)
    assert r.stats["n_nodes"] == len(sc.domain.vertices)
    pts = sc.domain.sample_points(300)
    exact = VectorField(expr, 2, {})(pts, 0.0)
    assert np.max(np.abs(r.displacement(pts) - exact)) < 1e-4 * np.max(np.abs(exact))


def test_a_region_missing_from_the_gmsh_file_is_named_with_the_known_ones(tmp_path):
    """Used to say '[regions[0].box] missing key'; now names the region and the file's physical groups."""
    import shutil
    import meshfree
    ex = Path(__file__).resolve().parents[1] / "examples"
    shutil.copy(ex / "two_layers.geo", tmp_path / "two_layers.geo")
    text = (ex / "two_layers.toml").read_text()
    assert 'name = "soft"' in text
    (tmp_path / "s.toml").write_text(text.replace('name = "soft"', 'name = "sfot"', 1))
    with pytest.raises(meshfree.SceneError) as err:
        meshfree.Scene.from_toml(tmp_path / "s.toml")
    msg = str(err.value)
    assert "[regions[0].name] no physical group 'sfot'" in msg and "'soft', 'stiff'" in msg, msg
