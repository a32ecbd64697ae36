"""Geometry kinds: measures, boundary quadrature (length/area and normals), node sets inside."""

import numpy as np
import pytest

from meshfree.scene.geometry import Annulus, Box, SphericalShell
from meshfree.efgm.quadrature import background_cells
from meshfree.scene.quadrature import simplex_rule


@pytest.mark.parametrize("geo,boundaries", [
    (Box([1.0, -2.0], [3.0, 2.0]), {"left": 2.0, "right": 2.0, "bottom": 3.0, "top": 3.0}),
    (Box([0.0, 0.0, 0.0], [1.0, 2.0, 3.0]), {"xmin": 6.0, "xmax": 6.0, "ymin": 3.0, "ymax": 3.0, "zmin": 2.0, "zmax": 2.0}),
    (Annulus([0.5, 0.5], 1.0, 2.0), {"inner": 2 * np.pi, "outer": 4 * np.pi}),
    (SphericalShell([0.0, 0.0, 1.0], 1.0, 1.5), {"inner": 4 * np.pi, "outer": 9 * np.pi}),
])
def test_boundary_measures_normals_and_nodes(geo, boundaries):
    for name, length in boundaries.items():
        pts, w, n, seg = geo.boundary_quadrature(name, 0.2, 4)
        assert abs(w.sum() - length) < 1e-12 * length
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
        assert np.all(geo.on_boundary(pts, name))
        # outward: stepping along the normal leaves the domain
        assert not np.any(geo.contains(pts + 1e-6 * n))
        assert len(np.unique(seg)) == seg.max() + 1
    nodes = geo.grid_nodes(0.25)
    assert np.all(geo.contains(nodes))
    pts, w = geo.conforming_quadrature(0.25, 3)
    assert abs(w.sum() - geo.measure) < 1e-12 * geo.measure
    assert np.all(geo.contains(pts))


@pytest.mark.parametrize("h", [0.3, 0.1, 0.03])
def test_sphere_cells_stay_about_h_wide_at_the_poles(h):
    """Every boundary cell of the spherical shell, polar caps included, lies within h of its centre
    (cells of equal cos(theta) were ~sqrt(2 h r) long there: 0.63 at r = 2, h = 0.1), and the volume
    rule of the same cells integrates r^2 and z^2 exactly."""
    geo = SphericalShell([0.0, 0.0, 0.0], 1.0, 2.0)
    for name in ("inner", "outer"):
        pts, w, _, seg = geo.boundary_quadrature(name, h, 3)
        centre = np.stack([np.bincount(seg, pts[:, k]) / np.bincount(seg) for k in range(3)], 1)
        assert np.linalg.norm(pts - centre[seg], axis=1).max() < h
    pts, w = geo.conforming_quadrature(h, 3)
    r2, z = (pts ** 2).sum(axis=1), pts[:, 2]
    assert abs(np.sum(w * r2) - 4 * np.pi * (2 ** 5 - 1) / 5) < 1e-12 * 4 * np.pi * 31 / 5
    assert abs(np.sum(w * z ** 2) - 4 * np.pi * (2 ** 5 - 1) / 15) < 1e-12 * 4 * np.pi * 31 / 15


def test_background_cells_cut_by_curved_boundary_converge():
    geo = Annulus([0.0, 0.0], 1.0, 2.0)
    errs = []
    for h in (0.2, 0.1, 0.05):
        _, w = background_cells(geo, geo.grid_nodes(h))
        errs.append(abs(w.sum() - geo.measure) / geo.measure)
    assert errs[-1] < 2e-3 and errs[-1] < errs[0]


def test_simplex_rule_exactness():
    for dim, vol in ((2, 0.5), (3, 1 / 6)):
        pts, w = simplex_rule(4, dim)
        assert abs(w.sum() - vol) < 1e-14
        # integral of x^2 over the reference simplex: 2/(dim+2)! * ... = 1/12 (2D), 1/60 (3D)
        assert abs(np.sum(w * pts[:, 0] ** 2) - (1 / 12 if dim == 2 else 1 / 60)) < 1e-14
