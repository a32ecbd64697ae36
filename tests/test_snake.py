"""Elastic-body snake: geometry checks, rigid-body invariance, and convergence onto a ring edge."""

import numpy as np

import meshfree
from meshfree import gvf, images, snake


def test_polygon_checks():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    bowtie = np.array([[0, 0], [1, 1], [1, 0], [0, 1]], float)
    assert not snake.polygon_self_intersects(square)
    assert snake.polygon_self_intersects(bowtie)
    assert snake.polygons_cross(square, square + 0.5)
    assert not snake.polygons_cross(square, 0.25 * square + 0.3)


def annulus_model(h=4.0):
    scene = meshfree.Scene.from_dict({
        "name": "snake", "dim": 2, "plane": "stress",
        "geometry": {"kind": "annulus", "center": [64.0, 64.0], "inner_radius": 14.0, "outer_radius": 42.0},
        "materials": [{"model": "isotropic", "E": 0.2, "nu": 0.3}],
        "discretization": {"spacing": h}})
    model = meshfree.discretize(scene)
    pts, w = [], []
    for b in ("inner", "outer"):
        p, ww, _, _ = scene.domain.boundary_quadrature(b, h, 2)
        pts.append(p)
        w.append(ww)
    return scene, model, (np.concatenate(pts), np.concatenate(w))


def test_rigid_motions_cost_no_energy_and_zero_force_stays_put():
    scene, model, boundary = annulus_model()
    x = model.nodes - 64.0
    for rigid in (np.tile([1.0, 0.0], (len(x), 1)), np.column_stack([-x[:, 1], x[:, 0]])):
        U = rigid.reshape(-1)            # linear fields: nodal parameters reproduce them exactly
        assert np.abs(model.K @ U).max() < 1e-10 * abs(model.K).max() * np.abs(U).max()
    body = snake.ElasticSnake(model, boundary, tau=0.2)
    run = body.evolve(np.zeros((128, 128)), np.zeros((128, 128)), max_iterations=5, tol=1e-12)
    assert run.converged and np.abs(run.U).max() == 0.0
    jac = body.jacobian_determinants(run.U, scene.domain.sample_points(100))
    assert np.abs(jac - 1).max() < 1e-12


def test_snake_reaches_ring_edges():
    scene, model, boundary = annulus_model()
    img = images.annulus_image((128, 128), (64.0, 64.0), 20.0, 36.0, 1.5)
    gx, gy = gvf.gvf(gvf.edge_map(img, 2.0), 0.2)
    m = np.hypot(gx, gy).max()
    body = snake.ElasticSnake(model, boundary, tau=0.2)
    run = body.evolve(gx / m, gy / m, max_iterations=1500, tol=0.01)
    assert run.converged and run.failure is None
    th = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    e = np.column_stack([np.cos(th), np.sin(th)])
    for r0, r_true in ((14.0, 20.0), (42.0, 36.0)):
        r = np.linalg.norm(body.positions(run.U, 64.0 + r0 * e) - 64.0, axis=1)
        # the elastic body resists thinning, so a residual of a pixel or so remains (measured ~0.7 px)
        assert np.abs(r - r_true).mean() < 1.5


def test_divergence_is_reported():
    _, model, boundary = annulus_model()
    body = snake.ElasticSnake(model, boundary, tau=0.2, force_scale=1e4)
    run = body.evolve(np.ones((128, 128)), np.zeros((128, 128)), max_iterations=50, tol=0.0)
    assert run.failure is not None and "diverged" in run.failure
