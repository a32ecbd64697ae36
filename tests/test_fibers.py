"""Fibre fitting primitives: axial representation and EFGM visibility."""

import numpy as np

from meshfree import fibers


def test_axial_representation():
    a = np.array([-45.0, 45.0, 89.0, 0.0])
    assert np.allclose(fibers.angle_from_doubled(fibers.doubled_angle(a + 180.0)), a, atol=1e-12)
    assert np.allclose(fibers.axial_difference([89.0, -89.0, 10.0], [-89.0, 89.0, 190.0]), [2.0, 2.0, 0.0])
    assert fibers.axial_difference(0.0, 90.0) == 90.0


def grid(nx, ny):
    x, y = np.meshgrid(np.linspace(0, 2, nx), np.linspace(0, 1, ny), indexing="ij")
    return np.column_stack([x.ravel(), y.ravel()])


def test_visibility_reproduces_piecewise_constant_field_exactly():
    nodes = grid(4, 2)                                  # the paper's 8 nodes
    labels = (nodes[:, 0] > 1.0).astype(int)
    pts = np.random.default_rng(0).random((500, 2)) * [2, 1]
    plab = (pts[:, 0] > 1.0).astype(int)
    # 0 / 60 deg rather than the paper's -45 / +45: doubled-angle vectors of orthogonal fibres are
    # antiparallel, so a blend of them can only flip between the two angles (see the study README)
    truth = np.where(plab == 0, 0.0, 60.0)
    Phi = fibers.efgm_fibre_interpolation(nodes, pts, node_labels=labels, point_labels=plab)
    fit = fibers.fit_orientations(Phi, np.where(labels == 0, 0.0, 60.0))
    assert fibers.axial_difference(fit, truth).max() < 1e-9
    # without visibility the two materials blend near the interface
    Phi = fibers.efgm_fibre_interpolation(nodes, pts)
    fit = fibers.fit_orientations(Phi, np.where(labels == 0, 0.0, 60.0))
    assert fibers.axial_difference(fit, truth).max() > 10.0


def test_linear_basis_reproduces_linear_doubled_angle_components():
    nodes = grid(8, 5)
    pts = np.random.default_rng(1).random((300, 2)) * [2, 1]
    Phi = fibers.efgm_fibre_interpolation(nodes, pts)
    v_nodes = np.column_stack([0.3 + 0.1 * nodes[:, 0], 0.2 - 0.1 * nodes[:, 1]])
    v_pts = np.column_stack([0.3 + 0.1 * pts[:, 0], 0.2 - 0.1 * pts[:, 1]])
    assert np.abs(Phi @ v_nodes - v_pts).max() < 1e-10


def test_p1_per_material_is_exact_for_fields_linear_on_each_side_and_extrapolates_outside_its_mesh():
    """The fibre study's FEM baseline with the material information of visibility: one P1 mesh per material.
    The paper's 8 nodes leave the strip between x = 2/3 and the interface x = 1 outside the left mesh, where
    the point is extrapolated linearly from the nearest triangle."""
    from studies.fiber_fitting.study import per_material_p1
    nodes = grid(4, 2)
    labels = (nodes[:, 0] > 1.0).astype(int)
    pts = np.random.default_rng(2).random((400, 2)) * [2, 1]
    plab = (pts[:, 0] > 1.0).astype(int)
    Phi = per_material_p1(nodes, labels, pts, plab)
    assert Phi.shape == (400, 8) and np.allclose(Phi.sum(1), 1.0)
    assert np.all(Phi[plab == 0][:, labels == 1].toarray() == 0)           # a point uses its own material only
    f = [lambda p: 0.3 + 0.1 * p[:, 0] - 0.2 * p[:, 1], lambda p: -1.0 + 0.5 * p[:, 1] + 0.2 * p[:, 0]]
    nodal = np.where(labels == 0, f[0](nodes), f[1](nodes))
    exact = np.where(plab == 0, f[0](pts), f[1](pts))
    assert np.abs(Phi @ nodal - exact).max() < 1e-12
    assert ((pts[:, 0] > 2 / 3) & (plab == 0)).any()                      # extrapolated points were tested
