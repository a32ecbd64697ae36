"""Tests of the left-ventricle phantom (geometry kind lv_ellipsoid, meshfree.scene.lv): the mesh against the
analytic shell, its boundary names, determinism, the transmural coordinate, the cardiac frame and the helix
fibres, the scene keys, and a pressure-loaded ventricle solved by EFGM, P1 and P2 on the same nodes.

Without gmsh the module is skipped, except in CI (CI=true), where it is an error.
"""

import math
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
from meshfree.scene.lv import LVGeometry, cap_volume, shell_volume

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "lv_phantom.toml"
COARSE = 6.0                     # mm: 564 vertices at scale 2.5


@pytest.fixture(scope="module")
def default():
    return LVGeometry()


@pytest.fixture(scope="module")
def coarse():
    return LVGeometry(mesh_size=COARSE)


def ellipsoid_residual(x, axes):
    """rho^2 / a^2 + z^2 / b^2 - 1 at points x (n, 3)."""
    a, b = axes
    return (x[:, 0] ** 2 + x[:, 1] ** 2) / a ** 2 + x[:, 2] ** 2 / b ** 2 - 1.0


def facet_vertices(geo, name):
    return geo.vertices[np.unique(geo.facets[name])]


def test_cap_volume_is_the_closed_form_of_the_prolate_cap():
    """The whole ellipsoid 4/3 pi a^2 b, its lower half 2/3 pi a^2 b, nothing below the apex; the default shell
    (scale 2.5) 50542.7 mm^3."""
    assert cap_volume(3.0, 5.0, 5.0) == pytest.approx(4 / 3 * math.pi * 9 * 5, rel=1e-14)
    assert cap_volume(3.0, 5.0, 0.0) == pytest.approx(2 / 3 * math.pi * 9 * 5, rel=1e-14)
    assert cap_volume(3.0, 5.0, -5.0) == pytest.approx(0.0, abs=1e-12)
    assert shell_volume((17.5, 42.5), (25.0, 50.0), 12.5) == pytest.approx(50542.724, rel=1e-7)


def test_the_default_mesh_has_the_papers_size_and_the_shells_volume(default):
    """The default mesh: within 10 % of the paper's 1746 nodes (1776 with gmsh 4.8), named boundaries endo, epi
    and base and one region; its volume within 0.5 % of the analytic shell's (-0.12 % measured: the flat facets
    are chords of the curved surfaces)."""
    assert abs(len(default.vertices) / 1746 - 1) < 0.10, len(default.vertices)
    assert default.boundary_names == ("endo", "epi", "base")
    assert default.region_names == ("myocardium",)
    assert default.mesh_size == pytest.approx(3.65)
    assert abs(default.measure / default.analytic_volume - 1) < 5e-3, default.measure / default.analytic_volume
    assert default.measure < default.analytic_volume


def test_a_coarse_mesh_still_has_the_shells_volume(coarse):
    """At mesh_size 6 mm (564 vertices): within 1 % of the analytic volume (-0.37 % measured)."""
    assert abs(coarse.measure / coarse.analytic_volume - 1) < 1e-2


def test_boundary_facets_lie_on_their_surfaces_and_cover_the_boundary(coarse):
    """The vertices of the endo facets lie on the endocardial ellipsoid (|rho^2/a^2 + z^2/b^2 - 1| < 1e-6: the
    OCC surfaces are the dilated spheres' splines), of the epi facets on the epicardial one, of the base facets
    on z = base_z (1e-9 mm); every facet of one cell only is in exactly one group."""
    assert np.abs(ellipsoid_residual(facet_vertices(coarse, "endo"), coarse.endo_axes)).max() < 1e-6
    assert np.abs(ellipsoid_residual(facet_vertices(coarse, "epi"), coarse.epi_axes)).max() < 1e-6
    assert np.abs(facet_vertices(coarse, "base")[:, 2] - coarse.base_z).max() < 1e-9
    # the base rim only: base facets are not on the ellipsoids, curved-surface facets not on the base plane
    assert np.abs(coarse.vertices[coarse.facets["base"]].mean(1)[:, 2] - coarse.base_z).max() < 1e-9
    assert (coarse.vertices[coarse.facets["epi"]].mean(1)[:, 2] < coarse.base_z - 1e-3).all()
    local = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    faces, counts = np.unique(np.sort(coarse.cells[:, local].reshape(-1, 3), 1), axis=0, return_counts=True)
    exterior = {tuple(f) for f in faces[counts == 1]}
    named = [tuple(f) for name in coarse.boundary_names for f in np.sort(coarse.facets[name], 1)]
    assert len(named) == len(set(named)) == len(exterior)
    assert set(named) == exterior


def test_two_loads_give_identical_meshes(coarse):
    again = LVGeometry(mesh_size=COARSE)
    assert np.array_equal(again.vertices, coarse.vertices)
    assert np.array_equal(again.cells, coarse.cells)
    assert all(np.array_equal(again.facets[n], coarse.facets[n]) for n in coarse.boundary_names)


def test_the_transmural_coordinate_is_0_on_endo_1_on_epi_and_inverts_the_interpolation(coarse):
    """t = 0 on the endo vertices and 1 on the epi vertices to 2e-6 (the mesh's surface accuracy, see above; 9e-7
    measured); a point built on the ellipsoid of axes interpolated at t gives t back to 1e-12; t grows outwards."""
    assert np.abs(coarse.transmural_coordinate(facet_vertices(coarse, "endo"))).max() < 2e-6
    assert np.abs(coarse.transmural_coordinate(facet_vertices(coarse, "epi")) - 1).max() < 2e-6
    rng = np.random.default_rng(3)
    t = rng.uniform(-0.2, 1.3, 500)
    theta, phi = rng.uniform(0.05, np.pi - 0.05, 500), rng.uniform(-np.pi, np.pi, 500)
    (a0, b0), (a1, b1) = coarse.endo_axes, coarse.epi_axes
    a, b = a0 + t * (a1 - a0), b0 + t * (b1 - b0)
    x = np.stack([a * np.sin(theta) * np.cos(phi), a * np.sin(theta) * np.sin(phi), b * np.cos(theta)], 1)
    assert np.abs(coarse.transmural_coordinate(x) - t).max() < 1e-12
    ray = np.outer(np.linspace(18.0, 24.0, 50), [np.cos(0.3), 0.0, np.sin(0.3)]) - [0.0, 0.0, 1.0]
    assert np.all(np.diff(coarse.transmural_coordinate(ray)) > 0)


def test_the_cardiac_frame_is_orthonormal_and_oriented(coarse):
    """Columns c, l, r orthonormal to 1e-12 and right-handed (det +1); r . outward normal > 0 on the epicardium
    (< 0 on the endocardium, whose outward normal points into the cavity); l . e_z > 0 off the long axis; c along
    e_phi (c . e_phi = 1 to 1e-12)."""
    q, _ = coarse.cell_quadrature(2)
    frame = coarse.cardiac_frame(q)
    assert np.abs(np.einsum("nki,nkj->nij", frame, frame) - np.eye(3)).max() < 1e-12
    assert np.abs(np.linalg.det(frame) - 1).max() < 1e-12
    for name, sign in (("epi", 1), ("endo", -1)):
        normals, _ = coarse.facet_normals(name)
        centroids = coarse.vertices[coarse.facets[name]].mean(1)
        r = coarse.cardiac_frame(centroids)[:, :, 2]
        assert (sign * np.einsum("ni,ni->n", r, normals) > 0.9).all(), name
    rho = np.hypot(q[:, 0], q[:, 1])
    assert rho.min() > 1e-3                      # no quadrature point on the long axis
    assert (frame[:, 2, 1] > 0).all()
    e_phi = np.stack([-q[:, 1], q[:, 0], np.zeros(len(q))], 1) / rho[:, None]
    assert np.abs(np.einsum("ni,ni->n", frame[:, :, 0], e_phi) - 1).max() < 1e-12
    apex = coarse.cardiac_frame(np.array([[0.0, 0.0, -coarse.endo_axes[1]], [0.0, 0.0, -coarse.epi_axes[1]]]))
    assert np.all(np.isfinite(apex)) and np.abs(apex[:, 2, 2] + 1).max() < 1e-12     # r = -e_z at the apex


def test_helix_angles_are_the_configured_ones_and_turn_through_the_wall(coarse):
    """Measured from the fibre directions: +60 degrees at the endo vertices and -60 at the epi vertices within
    1 degree (2e-5 degrees measured); monotone in t and of opposite signs on the two sides of the midwall; unit fibres
    whose (azimuth, elevation) give them back through the material's rotation."""
    for name, angle in (("endo", 60.0), ("epi", -60.0)):
        x = facet_vertices(coarse, name)
        measured = coarse.measured_helix_angle(x, coarse.fiber_directions(x))
        assert np.abs(measured - angle).max() < 1.0, name
    q, _ = coarse.cell_quadrature(2)
    t = coarse.transmural_coordinate(q)
    measured = coarse.measured_helix_angle(q, coarse.fiber_directions(q))
    order = np.argsort(t)
    assert np.all(np.diff(measured[order]) <= 1e-9)
    assert (measured[t < 0.45] > 0).all() and (measured[t > 0.55] < 0).all()
    f = coarse.fiber_directions(q)
    assert np.abs(np.linalg.norm(f, axis=1) - 1).max() < 1e-12
    from meshfree.scene.materials import fiber_rotation
    ang = np.deg2rad(coarse.fiber_angles(q))
    assert np.abs(fiber_rotation(ang[:, 0], ang[:, 1])[:, :, 0] - f).max() < 1e-12


def lv_scene(mesh_size=COARSE, **material):
    raw = meshfree.Scene.read_toml(EXAMPLE)
    raw["geometry"]["mesh_size"] = mesh_size
    raw["materials"][0].update(material)
    return meshfree.Scene.from_dict(raw, source=str(EXAMPLE))


def test_a_helix_material_gives_the_fibres_of_its_keys():
    """fiber = "helix" with helix_endo 45 / helix_epi -30: the material's fibres at the endo and epi vertices
    have those helix angles (1e-4 degrees); the spacing is the mesh's median edge."""
    scene = lv_scene(helix_endo=45.0, helix_epi=-30.0)
    dom = scene.domain
    mat = scene.materials["all"]
    for name, angle in (("endo", 45.0), ("epi", -30.0)):
        x = facet_vertices(dom, name)
        assert np.abs(dom.measured_helix_angle(x, mat.fiber_directions(x)) - angle).max() < 1e-4, name
    c = mat.stiffness(dom.vertices[:10])
    assert c.shape == (10, 6, 6) and np.allclose(c, np.transpose(c, (0, 2, 1)))
    x = dom.vertices[dom.cells]
    edges = np.linalg.norm(x[:, [0, 0, 0, 1, 1, 2]] - x[:, [1, 2, 3, 2, 3, 3]], axis=2)
    assert scene.discretization["spacing"] == pytest.approx(np.median(edges))


@pytest.mark.parametrize("change, key", [
    ({"geometry": {"kind": "box", "origin": [0.0] * 3, "size": [1.0] * 3}}, "materials[0].fiber"),
    ({"materials": [{"model": "transversely_isotropic", "E_fiber": 2.0, "E_cross": 1.0, "nu": 0.3,
                     "fiber": [0.0, 0.0], "helix_endo": 30.0}]}, "materials[0].helix_endo"),
    ({"materials": [{"model": "transversely_isotropic", "E_fiber": 2.0, "E_cross": 1.0, "nu": 0.3,
                     "fiber": "helix", "helix_epi": -120.0}]}, "materials[0].helix_epi"),
    ({"geometry": {"kind": "lv_ellipsoid", "epi": [6.0, 20.0]}}, "geometry.epi"),
    ({"geometry": {"kind": "lv_ellipsoid", "endo": [7.0]}}, "geometry.endo"),
    ({"geometry": {"kind": "lv_ellipsoid", "base_z": 18.0}}, "geometry.base_z"),
    ({"geometry": {"kind": "lv_ellipsoid", "mesh_size": 0.05}}, "geometry.mesh_size"),
    ({"geometry": {"kind": "lv_ellipsoid", "mesh_size": 60.0}}, "geometry.mesh_size"),
    ({"geometry": {"kind": "lv_ellipsoid", "radius": 1.0}}, "geometry.radius"),
    ({"discretization": {"spacing": 40.0}}, "discretization.spacing"),
])
def test_malformed_lv_scenes_name_the_key(change, key):
    """One-line SceneErrors naming the key: helix fibres off an lv_ellipsoid, helix keys without helix fibres or
    beyond 90 degrees, an epicardium inside the endocardium, a base plane above the cavity, a mesh of ~7e8
    vertices or longer than the ventricle, unknown keys, a spacing that does not describe the mesh."""
    raw = meshfree.Scene.read_toml(EXAMPLE)
    raw["geometry"]["mesh_size"] = 8.0
    raw.update(change)
    if change.get("geometry", {}).get("kind") == "box":
        raw["loads"] = []
        raw["constraints"] = [{"boundary": "xmin"}]
    with pytest.raises(SceneError) as info:
        meshfree.Scene.from_dict(raw)
    assert f"[{key}]" in str(info.value) and "\n" not in str(info.value), str(info.value)


def endo_measures(scene, result):
    """Cavity volume change (mm^3, first order: -integral of u . n over the endocardium, n the wall's outward
    normal) and mean |u| on the endocardium (mm), with the Gauss points of the scene's endo facets."""
    pts, w, n, _ = scene.domain.boundary_quadrature("endo", None, 3)
    u = result.displacement(pts)
    return -np.sum(w * np.einsum("ij,ij->i", u, n)), np.sum(w * np.linalg.norm(u, axis=1)) / np.sum(w)


def test_efgm_p1_and_p2_agree_on_the_pressure_loaded_ventricle():
    """examples/lv_phantom.toml (default mesh, 1776 nodes; 1 kPa on the endocardium, base clamped in all three
    components: EFGM by penalty, FEM by strong Dirichlet): EFGM and P1 run on the same nodes (the P1 nodes are
    the EFGM nodes, the same DOFs); the cavity volume change of EFGM lies within 2 % of P2's on the same mesh
    (-0.5 % measured; a P2 solve at mesh_size 2.5 gives 1595 mm^3, 1.5 % above EFGM's 1572), the mean
    endocardial displacement within 3 % (-1.1 %); P1 locks at nu = 0.47: 5-15 % below (-8.4 %)."""
    import fem_reference
    scene = meshfree.Scene.from_toml(EXAMPLE)
    efgm = meshfree.solve(scene)
    p1 = fem_reference.solve(scene)
    p2 = fem_reference.solve(scene, degree=2)
    nodes = scene.node_positions()
    assert efgm.stats["n_nodes"] == p1.stats["n_nodes"] == len(nodes) == len(scene.domain.vertices)
    assert efgm.stats["dofs"] == p1.stats["dofs"] == 3 * len(nodes)
    assert np.array_equal(efgm.model.nodes, nodes)
    assert np.abs(p1.model.nodes[p1.model.input_node_index] - nodes).max() < 1e-12
    dv, du = {}, {}
    for name, result in (("efgm", efgm), ("p1", p1), ("p2", p2)):
        dv[name], du[name] = endo_measures(scene, result)
    assert dv["p2"] == pytest.approx(1580.0, rel=0.02)
    assert abs(dv["efgm"] / dv["p2"] - 1) < 0.02, dv
    assert abs(du["efgm"] / du["p2"] - 1) < 0.03, du
    assert 0.85 < dv["p1"] / dv["p2"] < 0.95, dv
    # the base is held: the displacement on the base facets' vertices is zero (FEM) or nearly (penalty)
    base = facet_vertices(scene.domain, "base")
    assert np.abs(p1.displacement(base)).max() < 1e-12
    assert np.abs(efgm.displacement(base)).max() < 0.02 * np.abs(efgm.displacement(scene.domain.vertices)).max()


def test_the_fem_mesh_is_the_scenes_mesh_with_its_boundary_tags():
    """fem_reference.meshing builds the dolfinx mesh from the scene's vertices and cells (P1 and P2) and tags
    as many facets per boundary as the scene has."""
    import fem_reference
    from fem_reference import compat
    scene = lv_scene()
    for degree in (1, 2):
        model = fem_reference.discretize(scene, degree=degree)
        idx, val = compat.tag_arrays(model.facet_tags)
        for name, tags in model.boundary_tags.items():
            assert np.isin(val, tags).sum() == len(scene.domain.facets[name]), (degree, name)
        assert model.n_cells == len(scene.domain.cells)
    assert model.n_nodes > len(scene.domain.vertices)           # P2: the edge midpoints too
