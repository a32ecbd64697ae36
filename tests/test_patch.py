"""Patch tests: a linear displacement field prescribed on the boundary must be reproduced inside.

EFGM shape functions reproduce linear fields exactly, so the only error source is quadrature: MLS
shape functions are rational, and Gauss rules on background cells that do not align with the
supports integrate them only approximately (NOTES.md: ~1e-4). The tolerances below are therefore
quadrature tolerances, and a second assertion shows the error falls when the rule is refined, which
is what distinguishes a quadrature error from an implementation error.
"""

import numpy as np
import pytest

from scenes import linear_field, patch_scene

import meshfree


def patch_error(scene):
    r = meshfree.solve(scene)
    X = scene.domain.sample_points(300)
    ex = linear_field(X, scene.dim)
    return np.abs(r.displacement(X) - ex).max() / np.abs(ex).max(), r


@pytest.mark.parametrize("method", ["lagrange", "nitsche", "penalty"])
def test_patch_2d_regular_paper_quadrature(method):
    err, _ = patch_error(patch_scene(2, method))
    assert err < 2e-4        # measured 5e-5 with the paper's background cells


@pytest.mark.parametrize("method", ["lagrange", "penalty"])
def test_patch_2d_irregular_nodes(method):
    err, _ = patch_error(patch_scene(2, method, jitter=0.3))
    assert err < 3e-3        # measured 7e-4: jittered nodes misalign supports and cells further


def test_patch_error_is_quadrature_error():
    coarse, _ = patch_error(patch_scene(2, "lagrange", quadrature={"order": 3}))
    fine, _ = patch_error(patch_scene(2, "lagrange", quadrature={"order": 8}))
    assert fine < coarse / 5
    assert fine < 1e-5


def test_patch_2d_strain_is_constant():
    _, r = patch_error(patch_scene(2, "lagrange", quadrature={"scheme": "conforming"}))
    X = r.model.scene.domain.sample_points(200)
    eps = r.strain(X)
    exact = np.array([[1e-3, 0.5 * (2e-3 - 1e-3)], [0.5 * (2e-3 - 1e-3), 5e-4]])
    assert np.abs(eps - exact).max() < 1e-3 * np.abs(exact).max() * 10


def test_patch_anisotropic_material():
    mat = {"model": "transversely_isotropic", "E_fiber": 75.0, "E_cross": 25.0, "nu": 0.47, "fiber_angle": 30.0}
    err, _ = patch_error(patch_scene(2, "lagrange", material=mat))
    assert err < 5e-4


@pytest.mark.parametrize("method,scheme,tol", [("lagrange", "background", 2e-4), ("penalty", "background", 2e-4),
                                               ("lagrange", "conforming", 2e-5)])
def test_patch_3d(method, scheme, tol):
    err, _ = patch_error(patch_scene(3, method, quadrature={"scheme": scheme}))
    assert err < tol         # measured 3.6e-5 / 1.8e-5 (background), 2.4e-6 (conforming)
