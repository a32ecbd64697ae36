"""Material interfaces in EFGM: visibility (each side sees its own nodes) plus a symmetric Nitsche
coupling of the two sides on the mesh facets between regions (``discretization.efgm.interface =
"nitsche"``, :func:`meshfree.efgm.interfaces.interface_terms`).

- the interface quadrature of a gmsh mesh: its measure and normals, in 2D and 3D;
- an interface patch test: a piecewise-linear field with a kink at a straight interface (uniaxial stress
  across two layers, u_y = 0) is reproduced to quadrature accuracy by the coupled method, and not
  without the coupling;
- the scene's one-line errors.
Convergence on the bimaterial disc is in tests/test_bimaterial.py.
"""

import os
import subprocess
import sys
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
from meshfree.efgm.interfaces import interface_quadrature
from meshfree.errors import SceneError
from meshfree.scene.gmsh_files import GmshGeometry
from meshfree.scene.materials import isotropic_3d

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


ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "two_layers.toml"     # its moduli, S and constraints are those above


def layers_scene(**overrides):
    """The example (visibility + Nitsche interface coupling) with scene overrides."""
    return meshfree.Scene.from_toml(EXAMPLE).with_overrides(**overrides)


def layers_exact(x, split=1.0):
    """u of stress sigma_xx = S with the other displacements 0 (u_y = 0, and u_z = 0 in 3D): eps_xx =
    S / (lambda + 2 mu) in each layer (plane strain in 2D), the soft layer below x = split."""
    m = {k: isotropic_3d(E[k], NU[k])[0, 0] for k in E}
    ux = np.where(x[:, 0] < split, S * x[:, 0] / m["soft"], S * split / m["soft"] + S * (x[:, 0] - split) / m["stiff"])
    return np.concatenate([ux[:, None], np.zeros((len(x), x.shape[1] - 1))], 1)


def test_interface_quadrature_2d():
    """The facets between the layers: total length 1 (the line x = 1), unit normals (1, 0) from the
    first region (soft, x < 1) to the second, points on x = 1, sides (0, 1)."""
    sc = layers_scene()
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


def test_interface_patch_test():
    """The kinked field is in each side's MLS space (linear on each side, continuous at the shared
    interface nodes), and the Nitsche terms and penalties vanish on it: the coupled solve reproduces
    it up to the quadrature error of the rational shape functions, and the error falls when the rule is
    refined (measured 2.5e-4 with the paper's order 3 on the cells, 4.0e-5 with order 6). Without the
    coupling the error is O(1e-2): smooth shape functions across the interface 0.043, visibility alone
    (no coupling of the two sides' approximations) 0.013."""
    coupled = patch_error(layers_scene())
    fine = patch_error(layers_scene(quadrature_order=6))
    plain = patch_error(layers_scene(visibility=False, interface="none"))
    seen = patch_error(layers_scene(interface="none"))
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


@pytest.mark.parametrize("overrides,message", [
    ({"visibility": False}, "needs visibility = true"),
    ({"interface": "mortar"}, "must be one of"),
    ({"interface_beta": -1.0}, "must be a positive number"),
])
def test_interface_errors_name_the_key(overrides, message):
    """Bad interface settings: a SceneError naming discretization.efgm.interface(_beta)."""
    with pytest.raises(SceneError) as info:
        layers_scene(**overrides)
    assert info.value.key.startswith("discretization.efgm.interface") and message in str(info.value)


def plate_scene(dim=2, h=0.25, split=1.0, interface="nitsche", scheme="background", **efgm):
    """The layers of the patch test on an analytic rectangle [0, 2] x [0, 1] (or box [0, 1] x [0, 0.5]^2,
    split = 0.5) with a box region "soft" below x = split and the stiff rest ("all"): u_x = 0 on the
    left, traction S on the right, u_y (u_z) = 0 on the other sides."""
    if dim == 2:
        geo = {"kind": "rectangle", "origin": [0.0, 0.0], "size": [2.0, 1.0]}
        box, names = [[0.0, split], [0.0, 1.0]], ("left", "right", ("bottom", 1), ("top", 1))
    else:
        geo = {"kind": "box", "origin": [0.0, 0.0, 0.0], "size": [1.0, 0.5, 0.5]}
        box = [[0.0, split], [0.0, 0.5], [0.0, 0.5]]
        names = ("xmin", "xmax", ("ymin", 1), ("ymax", 1), ("zmin", 2), ("zmax", 2))
    value = [S] + [0.0] * (dim - 1)
    return meshfree.Scene.from_dict({
        "name": "plate", "dim": dim, **({"plane": "strain"} if dim == 2 else {}), "geometry": geo,
        "regions": [{"name": "soft", "box": box}],
        "materials": [{"region": "soft", "model": "isotropic", "E": E["soft"], "nu": NU["soft"]},
                      {"model": "isotropic", "E": E["stiff"], "nu": NU["stiff"]}],
        "loads": [{"kind": "traction", "boundary": names[1], "value": value}],
        "constraints": [{"boundary": names[0], "components": [0]}]
        + [{"boundary": b, "components": [k]} for b, k in names[2:]],
        "discretization": {"spacing": h, "efgm": dict({"visibility": interface != "none", "interface": interface,
                                                       "quadrature": {"scheme": scheme}}, **efgm)}})


@pytest.mark.parametrize("dim, h", [(2, 0.3), (3, 0.15)])
def test_box_region_interface_quadrature_and_cut_cells(dim, h):
    """On an analytic rectangle / box with a box region, the interface is the region's face inside the
    domain: x = split, measure 1 (2D) or 0.25 (3D), normals +x from "soft" (region 0) to the rest
    (region 1 = "all"). The volume cells are cut there (h = 0.3 and 0.15 do not divide the split), so
    the weights on each side sum to each side's measure to rounding, for the background (paper) and the
    conforming schemes."""
    split = 1.0 if dim == 2 else 0.5
    for scheme in ("background", "conforming"):
        sc = plate_scene(dim, h, split, scheme=scheme)
        pts, w, n, sides = interface_quadrature(sc)
        assert w.sum() == pytest.approx(1.0 if dim == 2 else 0.25, rel=1e-12)
        assert np.allclose(pts[:, 0], split, atol=1e-14) and np.all(sides == [0, 1])
        assert np.allclose(n, np.eye(dim)[0], atol=0)
        from meshfree.efgm import domain_quadrature
        q, qw = domain_quadrature(sc, sc.node_positions())
        side = 1.0 if dim == 2 else 0.125
        assert qw[q[:, 0] < split].sum() == pytest.approx(side, rel=1e-12), scheme
        assert qw[q[:, 0] > split].sum() == pytest.approx(side, rel=1e-12), scheme


@pytest.mark.parametrize("dim, h, bound", [(2, 0.25, 1e-3), (2, 0.3, 1e-3), (3, 0.125, 2e-3)])
def test_box_region_interface_patch_test(dim, h, bound):
    """The kinked field across a box region's face is reproduced by visibility + Nitsche on an analytic
    geometry as on the gmsh layers (measured 2.6e-4 at h = 0.25 and 3.5e-4 at h = 0.3, where no node
    lies on the interface; 3D 6.0e-5 at h = 0.125), and not without the coupling (shared shape
    functions: 1.3e-2 to 6.2e-2)."""
    split = 1.0 if dim == 2 else 0.5
    coupled = patch_error(plate_scene(dim, h, split), split=split)
    plain = patch_error(plate_scene(dim, h, split, interface="none"), split=split)
    assert coupled < bound and plain > 20 * coupled, (coupled, plain)


def test_box_region_interface_needs_the_cut_cells(monkeypatch):
    """At h = 0.25 the paper's background cells straddle x = 1: with the interface rule but uncut cells
    the patch error is 3.5e-2 (measured), against 2.6e-4 with the cells cut at the plane."""
    from meshfree.efgm import backend
    from meshfree.efgm.quadrature import background_cells
    cut = patch_error(plate_scene(2, 0.25))
    monkeypatch.setattr(backend, "domain_quadrature",
                        lambda scene, nodes: background_cells(scene.domain, nodes, "paper", "paper"))
    uncut = patch_error(plate_scene(2, 0.25))
    assert cut < 1e-3 and uncut > 30 * cut, (cut, uncut)


def test_interface_needs_box_regions_on_a_rectangle_or_box():
    """An analytic geometry other than a rectangle / box (here an annulus with a box region): SceneError
    naming discretization.efgm.interface."""
    with pytest.raises(SceneError) as info:
        meshfree.Scene.from_dict({
            "name": "ring", "dim": 2, "geometry": {"kind": "annulus", "center": [0, 0], "inner_radius": 1.0,
                                                   "outer_radius": 2.0},
            "regions": [{"name": "right", "box": [[0, 3], [-3, 3]]}],
            "materials": [{"region": "right", "model": "isotropic", "E": 1.0, "nu": 0.3},
                          {"model": "isotropic", "E": 10.0, "nu": 0.3}],
            "discretization": {"spacing": 0.25, "efgm": {"visibility": True, "interface": "nitsche"}}})
    assert info.value.key == "discretization.efgm.interface" and "rectangle / box" in str(info.value)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "meshfree.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def test_cli_solves_the_example_and_names_a_bad_interface_key(tmp_path):
    """``mfbench solve examples/two_layers.toml``: nodal displacements (EFGM parameters interpolated at
    the nodes) within 1e-3 of the kinked exact field (a .geo given relative to a scene given by a relative
    path once meshed to nothing: the child gmsh process ran in the file's folder); a copy without visibility: exit 2, one line naming
    the key and the file, no output directory."""
    import meshio
    out = tmp_path / "run"
    p = run_cli("solve", "examples/two_layers.toml", "--out", str(out))      # a relative path (cwd: the repo)
    assert p.returncode == 0, p.stderr
    mesh = meshio.read(out / "displacement.vtu")
    ex = layers_exact(mesh.points[:, :2])
    assert np.abs(mesh.point_data["displacement"][:, :2] - ex).max() < 1e-3 * np.abs(ex).max()
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.read_text().replace("visibility = true", "visibility = false")
                   .replace('file = "two_layers.geo"', f'file = "{EXAMPLE.parent / "two_layers.geo"}"'))
    p = run_cli("solve", str(bad), "--out", str(tmp_path / "bad_run"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "discretization.efgm.interface" in p.stderr and "bad.toml" in p.stderr
    assert not (tmp_path / "bad_run").exists()


def test_cli_solves_the_box_layers_example(tmp_path):
    """``mfbench solve examples/two_layers_box.toml`` (the layers on an analytic rectangle, no gmsh):
    nodal displacements within 1e-3 of the kinked exact field (measured 3.0e-4)."""
    import meshio
    p = run_cli("solve", "examples/two_layers_box.toml", "--out", str(tmp_path / "run"))
    assert p.returncode == 0, p.stderr
    mesh = meshio.read(tmp_path / "run" / "displacement.vtu")
    ex = layers_exact(mesh.points[:, :2])
    assert np.abs(mesh.point_data["displacement"][:, :2] - ex).max() < 1e-3 * np.abs(ex).max()


def test_fem_reference_is_exact_on_the_layers():
    """The dolfinx P1 reference on the same mesh (its vertices are the EFGM nodes) holds the kinked
    field in its space: error at rounding level (measured 4e-14)."""
    try:
        import fem_reference
    except ImportError:
        if os.environ.get("CI", "").lower() == "true":
            raise
        pytest.skip("dolfinx is not installed")
    sc = layers_scene()
    r = fem_reference.solve(sc)
    x = sc.domain.sample_points(400)
    ex = layers_exact(x)
    assert np.abs(r.displacement(x) - ex).max() < 1e-10 * np.abs(ex).max()
