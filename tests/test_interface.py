"""Material interfaces in EFGM: visibility (each side sees its own nodes) plus a symmetric Nitsche
coupling of the two sides on the mesh facets between regions (``discretization.efgm.interface =
"nitsche"``, :func:`meshfree.efgm.interface_terms`).

- the interface quadrature of a gmsh mesh: its measure and normals, in 2D and 3D;
- an interface patch test: a piecewise-linear field with a kink at a straight interface (uniaxial stress
  across two layers, u_y = 0) is reproduced to quadrature accuracy by the coupled method, and not
  without the coupling;
- the scene's one-line errors.
Convergence on the bimaterial disc is in tests/test_bimaterial.py.
"""

import os

import numpy as np
import pytest

try:
    import gmsh  # noqa: F401
except ImportError:
    if os.environ.get("CI", "").lower() == "true":
        raise
    pytest.skip("gmsh is not installed", allow_module_level=True)

import meshfree
from meshfree.efgm import interface_quadrature
from meshfree.errors import SceneError
from meshfree.gmsh_geometry import GmshGeometry
from meshfree.materials import isotropic_3d

LAYERS_GEO = """// [0, 2] x [0, 1] in two layers split at x = 1, mesh size h
h = {h};
Point(1) = {{0, 0, 0, h}}; Point(2) = {{1, 0, 0, h}}; Point(3) = {{2, 0, 0, h}};
Point(4) = {{2, 1, 0, h}}; Point(5) = {{1, 1, 0, h}}; Point(6) = {{0, 1, 0, h}};
Line(1) = {{1, 2}}; Line(2) = {{2, 3}}; Line(3) = {{3, 4}}; Line(4) = {{4, 5}}; Line(5) = {{5, 6}};
Line(6) = {{6, 1}}; Line(7) = {{2, 5}};
Curve Loop(1) = {{1, 7, 5, 6}}; Plane Surface(1) = {{1}};
Curve Loop(2) = {{2, 3, 4, -7}}; Plane Surface(2) = {{2}};
Physical Curve("bottom") = {{1, 2}}; Physical Curve("top") = {{4, 5}};
Physical Curve("left") = {{6}}; Physical Curve("right") = {{3}};
Physical Surface("soft") = {{1}}; Physical Surface("stiff") = {{2}};
"""

SLABS_GEO = """SetFactory("OpenCASCADE");
Box(1) = {0, 0, 0, 0.5, 1, 0.5};
Box(2) = {0.5, 0, 0, 0.5, 1, 0.5};
BooleanFragments{ Volume{1}; Delete; }{ Volume{2}; Delete; }
Mesh.MeshSizeMax = 0.25;
Physical Surface("skin") = Surface{:};
Physical Volume("a") = {1};
Physical Volume("b") = {2};
"""

LAYERS_3D_GEO = """SetFactory("OpenCASCADE");
Box(1) = {0, 0, 0, 0.5, 0.5, 0.5};
Box(2) = {0.5, 0, 0, 0.5, 0.5, 0.5};
BooleanFragments{ Volume{1}; Delete; }{ Volume{2}; Delete; }
Mesh.MeshSizeMax = 0.125;
e = 1e-6;
Physical Surface("xmin") = Surface In BoundingBox{-e, -e, -e, e, 1, 1};
Physical Surface("xmax") = Surface In BoundingBox{1-e, -e, -e, 1+e, 1, 1};
Physical Surface("ymin") = Surface In BoundingBox{-e, -e, -e, 1+e, e, 1};
Physical Surface("ymax") = Surface In BoundingBox{-e, 0.5-e, -e, 1+e, 0.5+e, 1};
Physical Surface("zmin") = Surface In BoundingBox{-e, -e, -e, 1+e, 1, e};
Physical Surface("zmax") = Surface In BoundingBox{-e, -e, 0.5-e, 1+e, 1, 0.5+e};
Physical Volume("soft") = {1};
Physical Volume("stiff") = {2};
"""

E = {"soft": 1.0, "stiff": 10.0}
NU = {"soft": 0.25, "stiff": 0.3}
S = 0.01                                      # sigma_xx across both layers


@pytest.fixture(scope="module")
def layers_geo(tmp_path_factory):
    path = tmp_path_factory.mktemp("layers") / "layers.geo"
    path.write_text(LAYERS_GEO.format(h=0.2))
    return path


def layers_scene(path, **efgm):
    return meshfree.Scene.from_dict({
        "name": "layers", "dim": 2, "plane": "strain",
        "geometry": {"kind": "gmsh", "file": str(path)},
        "regions": [{"name": "soft"}, {"name": "stiff"}],
        "materials": [{"region": k, "model": "isotropic", "E": E[k], "nu": NU[k]} for k in ("soft", "stiff")],
        "loads": [{"kind": "traction", "boundary": "right", "value": [S, 0.0]}],
        "constraints": [{"boundary": "left", "components": [0]}, {"boundary": "bottom", "components": [1]},
                        {"boundary": "top", "components": [1]}],
        "discretization": {"spacing": 0.2, "efgm": efgm}})


def layers_exact(x, split=1.0):
    """u of stress sigma_xx = S with the other displacements 0 (u_y = 0, and u_z = 0 in 3D): eps_xx =
    S / (lambda + 2 mu) in each layer (plane strain in 2D), the soft layer below x = split."""
    m = {k: isotropic_3d(E[k], NU[k])[0, 0] for k in E}
    ux = np.where(x[:, 0] < split, S * x[:, 0] / m["soft"], S * split / m["soft"] + S * (x[:, 0] - split) / m["stiff"])
    return np.concatenate([ux[:, None], np.zeros((len(x), x.shape[1] - 1))], 1)


def test_interface_quadrature_2d(layers_geo):
    """The facets between the layers: total length 1 (the line x = 1), unit normals (1, 0) from the
    first region (soft, x < 1) to the second, points on x = 1, sides (0, 1)."""
    sc = layers_scene(layers_geo, visibility=True, interface="nitsche")
    pts, w, n, sides = interface_quadrature(sc)
    assert w.sum() == pytest.approx(1.0, rel=1e-12)
    assert np.allclose(pts[:, 0], 1.0, atol=1e-12) and np.ptp(pts[:, 1]) > 0.9
    assert np.allclose(n, [1.0, 0.0], atol=1e-12)
    assert np.all(sides == [0, 1])


def test_interface_quadrature_3d(tmp_path):
    """Two slabs of a 1 x 1 x 0.5 box split at x = 0.5: area 0.5, normals (1, 0, 0) from a to b; cell
    labels that do not differ give no facets."""
    path = tmp_path / "slabs.geo"
    path.write_text(SLABS_GEO)
    dom = GmshGeometry(path, 3)
    labels = np.zeros(len(dom.cells), dtype=np.int64)
    labels[dom.region_cells["b"]] = 1
    pts, w, n, sides = dom.interface_quadrature(labels, 3)
    assert w.sum() == pytest.approx(0.5, rel=1e-12)
    assert np.allclose(pts[:, 0], 0.5, atol=1e-12)
    assert np.allclose(n, [1.0, 0.0, 0.0], atol=1e-12) and np.all(sides == [0, 1])
    pts, w, n, sides = dom.interface_quadrature(np.zeros(len(dom.cells), dtype=np.int64), 3)
    assert len(pts) == len(w) == len(n) == len(sides) == 0


def patch_error(scene, n=400, split=1.0):
    r = meshfree.solve(scene)
    x = scene.domain.sample_points(n)
    ex = layers_exact(x, split)
    return np.abs(r.displacement(x) - ex).max() / np.abs(ex).max()


def test_interface_patch_test(layers_geo):
    """The kinked field is in each side's MLS space (linear on each side, continuous at the shared
    interface nodes), and the Nitsche terms and penalties vanish on it: the coupled solve reproduces
    it up to the quadrature error of the rational shape functions, and the error falls when the rule is
    refined (measured 2.5e-4 with the paper's order 3 on the cells, 4.0e-5 with order 6). Without the
    coupling the error is O(1e-2): smooth shape functions across the interface 0.043, visibility alone
    (no coupling of the two sides' approximations) 0.013."""
    coupled = patch_error(layers_scene(layers_geo, visibility=True, interface="nitsche"))
    fine = patch_error(layers_scene(layers_geo, visibility=True, interface="nitsche", quadrature={"order": 6}))
    plain = patch_error(layers_scene(layers_geo))
    seen = patch_error(layers_scene(layers_geo, visibility=True))
    assert coupled < 1e-3 and fine < 1e-4 and fine < coupled / 3
    assert plain > 50 * coupled and seen > 20 * coupled


def test_interface_patch_test_3d(tmp_path):
    """The same in 3D: two slabs of a 1 x 0.5 x 0.5 box split at x = 0.5, u_x = 0 on xmin, traction S on
    xmax, u_y = 0 on ymin/ymax, u_z = 0 on zmin/zmax; tetrahedra of size 0.125 (1269 DOFs). Measured
    max relative error 4.8e-4 coupled, 0.029 with shared shape functions (and 0.18 with visibility
    alone)."""
    path = tmp_path / "slabs.geo"
    path.write_text(LAYERS_3D_GEO)

    def scene(**efgm):
        return meshfree.Scene.from_dict({
            "name": "slabs", "dim": 3, "geometry": {"kind": "gmsh", "file": str(path)},
            "regions": [{"name": "soft"}, {"name": "stiff"}],
            "materials": [{"region": k, "model": "isotropic", "E": E[k], "nu": NU[k]} for k in ("soft", "stiff")],
            "loads": [{"kind": "traction", "boundary": "xmax", "value": [S, 0.0, 0.0]}],
            "constraints": [{"boundary": "xmin", "components": [0]}]
            + [{"boundary": b, "components": [k]} for b, k in (("ymin", 1), ("ymax", 1), ("zmin", 2), ("zmax", 2))],
            "discretization": {"spacing": 0.125, "efgm": efgm}})

    coupled = patch_error(scene(visibility=True, interface="nitsche"), split=0.5)
    plain = patch_error(scene(), split=0.5)
    assert coupled < 2e-3 and plain > 20 * coupled


@pytest.mark.parametrize("efgm,geometry,message", [
    ({"interface": "nitsche"}, None, "needs visibility = true"),
    ({"interface": "mortar", "visibility": True}, None, "must be one of"),
    ({"interface": "nitsche", "visibility": True, "interface_beta": -1.0}, None, "must be a positive number"),
    ({"interface": "nitsche", "visibility": True}, "rectangle", "needs a gmsh geometry"),
])
def test_interface_errors_name_the_key(layers_geo, efgm, geometry, message):
    """Bad interface settings: a SceneError naming discretization.efgm.interface(_beta)."""
    with pytest.raises(SceneError) as info:
        if geometry is None:
            layers_scene(layers_geo, **efgm)
        else:
            meshfree.Scene.from_dict({
                "name": "plate", "dim": 2, "geometry": {"kind": "rectangle", "origin": [0, 0], "size": [2, 1]},
                "regions": [{"name": "left", "box": [[0, 1], [0, 1]]}],
                "materials": [{"region": "left", "model": "isotropic", "E": 1.0, "nu": 0.3},
                              {"model": "isotropic", "E": 10.0, "nu": 0.3}],
                "discretization": {"spacing": 0.25, "efgm": efgm}})
    assert info.value.key.startswith("discretization.efgm.interface")
    assert message in str(info.value)
