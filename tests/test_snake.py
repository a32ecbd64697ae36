"""Elastic-body snake: geometry checks, rigid-body invariance, and convergence onto a ring edge."""

import numpy as np
import pytest

import meshfree
from meshfree.imaging import gvf, images, snake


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


# ----------------------------------------------------------------------------- hole pressure (balloon force)
def pressure_body(backend, h, p):
    scene = meshfree.Scene.from_dict({
        "name": "snake", "dim": 2, "plane": "stress",
        "geometry": {"kind": "annulus", "center": [64.0, 64.0], "inner_radius": 14.0, "outer_radius": 42.0},
        "materials": [{"model": "isotropic", "E": 0.2, "nu": 0.3}],
        "discretization": {"spacing": h, "fem": {"mesh": "nodes", "degree": 1}}})
    model = backend.discretize(scene)
    pts, w, normals, pressure = [], [], [], []
    for b in ("inner", "outer"):
        q, ww, nn, _ = scene.domain.boundary_quadrature(b, h, 2)
        pts.append(q)
        w.append(ww)
        normals.append(nn)
        pressure.append(np.full(len(q), p if b == "inner" else 0.0))
    return model, snake.ElasticSnake(model, (np.concatenate(pts), np.concatenate(w)), 0.2,
                                     pressure=(np.concatenate(normals), np.concatenate(pressure)))


def test_pressure_is_a_follower_load():
    """-p cof(I + grad u) N: -p N at rest, scaled by 1 + eps under a uniform dilation u = eps (x - c) (cof F =
    (1 + eps) I), unchanged by a translation; zero on the outer boundary; no net force on the reference body."""
    model, body = pressure_body(meshfree, 4.0, 0.1)
    on, N = body.pressure[0], body.pressure[1]
    t0 = body.pressure_force(np.zeros(model.K.shape[0]))
    assert np.allclose(t0[on], -0.1 * N, atol=1e-15) and np.abs(np.delete(t0, on, axis=0)).max() == 0
    eps = 0.3
    dilation = (eps * (model.nodes - 64.0)).reshape(-1)       # linear: EFGM nodal parameters reproduce it
    assert np.allclose(body.pressure_force(dilation), (1 + eps) * t0, atol=1e-12)
    assert np.allclose(body.pressure_force(np.tile([2.0, -1.0], len(model.nodes))), t0, atol=1e-12)
    assert np.abs((body.weights[:, None] * t0).sum(axis=0)).max() < 1e-12


@pytest.mark.parametrize("backend_name", ["efgm", "fem"])
def test_hole_pressure_inflates_the_thick_cylinder_as_lame_says(backend_name):
    """Static response to a small hole pressure p (plane stress, a = 14, b = 42, E = 0.2, nu = 0.3). Lame: a dead
    pressure moves the hole by u_a = p a C / E, C = (b^2 + a^2) / (b^2 - a^2) + nu; the follower load adds
    p u_a / a per reference length, so u_a = p a C / (E - p C) (unbounded at p = E / C, 0.129 here), and the
    outer boundary moves by 2 p (1 + u_a / a) a^2 b / (E (b^2 - a^2)). Solved with the rigid motions removed."""
    import scipy.sparse as sps
    import scipy.sparse.linalg as spl
    backend = meshfree if backend_name == "efgm" else pytest.importorskip("fem_reference")
    a, b, E, nu, p = 14.0, 42.0, 0.2, 0.3, 0.02
    model, body = pressure_body(backend, 2.0, p)
    x = model.nodes - 64.0
    rigid = np.column_stack([np.tile([1.0, 0.0], len(x)), np.tile([0.0, 1.0], len(x)),
                             np.column_stack([-x[:, 1], x[:, 0]]).ravel()])
    lu = spl.splu(sps.bmat([[model.K, sps.csr_matrix(rigid)], [sps.csr_matrix(rigid.T), None]]).tocsc())
    th = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    e = np.column_stack([np.cos(th), np.sin(th)])
    radial = lambda U, r: np.linalg.norm(body.positions(U, 64.0 + r * e) - 64.0, axis=1) - r
    U = np.zeros(model.K.shape[0])
    for it in range(40):                                      # fixed point: contraction p C / E = 0.155
        F = (body.Phi.T @ (body.weights[:, None] * body.pressure_force(U))).reshape(-1)
        U = lu.solve(np.concatenate([F, np.zeros(3)]))[:len(F)]
        if it == 0:
            dead = radial(U, a).mean()
    C = (b * b + a * a) / (b * b - a * a) + nu
    u_a = p * a * C / (E - p * C)
    u_b = 2 * p * (1 + u_a / a) * a * a * b / (E * (b * b - a * a))
    # measured at h = 2: EFGM within 0.4 %, P1 within 1.7 % (both converge with h)
    assert dead == pytest.approx(p * a * C / E, rel=0.025)
    assert radial(U, a).mean() == pytest.approx(u_a, rel=0.025)
    assert radial(U, b).mean() == pytest.approx(u_b, rel=0.025)
    assert radial(U, a).mean() / dead == pytest.approx(E / (E - p * C), rel=0.005)
    assert radial(U, a).std() < 0.01 * u_a                    # axisymmetric


# ----------------------------------------------------------------------------- the study's scores, failures, verdict
@pytest.fixture(scope="module")
def study_cfg():
    import tomllib
    from studies.output import REPO
    return tomllib.loads((REPO / "studies" / "snake" / "config.toml").read_text())


def test_a_ring_whose_hole_collapsed_is_a_failure_and_scores_badly(study_cfg):
    """The true circle ring (20, 36 px): scored against itself it is perfect; with its inner contour shrunk to a
    stub on the true inner edge it keeps a perfect one-directional score but fails the area, perimeter and hole
    checks, and Dice is that of the filled disc, 2 |ring| / (|ring| + |disc|) = 2 (36^2 - 20^2) / (2 36^2 - 20^2)."""
    from studies.snake import study
    clean, tin, tout = study.target_geometry(study_cfg, "circle")
    mask = study.ring_mask(clean.shape, tin, tout)
    scores, rows, reasons = study.score_ring(study_cfg, tin, tout, tin, tout, mask)
    assert scores["mean_dist"] < 1e-9 and scores["hausdorff"] < 1e-9 and scores["dice"] == 1.0 and not reasons
    arc = tin[:41]                            # 10 degrees of the true inner contour, back 0.01 px closer to the centre
    back = 64.0 + (arc[-2:0:-1] - 64.0) * (1 - 0.01 / 20)
    stub = np.vstack([arc, back])
    scores, rows, reasons = study.score_ring(study_cfg, stub, tout, tin, tout, mask)
    assert scores["mean_dist_to_truth"] < 1e-3                # the old score: as good as perfect
    assert scores["mean_dist"] > 5 and scores["hausdorff"] > 35
    assert scores["dice"] == pytest.approx(2 * (36 ** 2 - 20 ** 2) / (2 * 36 ** 2 - 20 ** 2), abs=0.01)
    text = "; ".join(reasons)
    assert "inner area" in text and "inner perimeter" in text and "does not enclose the hole" in text
    assert not scores["hole_enclosed"]


def test_no_motion_baseline_is_degenerate_only_when_far_off(study_cfg):
    from studies.snake import study
    rows = {r["deformation"]: r for r in study.baseline_rows(study_cfg, ["circle"], [4.0, 16.0])}
    assert rows[4.0]["degenerate"] == "" and rows[4.0]["mean_dist"] == pytest.approx(4.0, rel=1e-3)
    assert "inner area" in rows[16.0]["degenerate"] and rows[16.0]["mean_dist"] == pytest.approx(16.0, rel=1e-3)
    assert rows[16.0]["inner_area_ratio"] == pytest.approx((4 / 20) ** 2, rel=1e-3)


def test_noise_draws_and_runs_are_reproducible(study_cfg):
    from studies.snake import study
    a = study.noisy_image(study_cfg, "circle", 5.0, 0)[0]
    assert np.array_equal(a, study.noisy_image(study_cfg, "circle", 5.0, 0)[0])
    assert not np.array_equal(a, study.noisy_image(study_cfg, "circle", 5.0, 1)[0])
    first = study.image_task(study_cfg, "circle", 5.0, 0, [4.0], ["gvf"], False)
    second = study.image_task(study_cfg, "circle", 5.0, 0, [4.0], ["gvf"], False)
    assert first[0] == second[0] and first[1] == second[1]


def test_t_interval_and_mcnemar():
    from studies.snake import cells
    mean, half = cells.t_interval([1.0, 2.0, 3.0, 4.0, 5.0], 0.95)
    assert mean == 3.0 and half == pytest.approx(2.7764451 * np.sqrt(2.5) / np.sqrt(5), rel=1e-6)
    assert cells.mcnemar([False] * 8, [True] * 8) == (8, 0, pytest.approx(2 * 0.5 ** 8))
    assert cells.mcnemar([True, False], [True, False])[2] == 1.0


def synthetic_runs(efgm_offset):
    """Two covered cells (5 dB, d = 8 and 16) and one not covered (d = 4), 5 draws: FEM's distance is 1 + draw / 100,
    EFGM's that minus efgm_offset[cell]."""
    import pandas as pd
    rows = []
    for d, off in zip((4.0, 8.0, 16.0), efgm_offset):
        for k in range(5):
            for m, v in (("efgm", 1 + k / 100 - off + 0.001 * (k % 2)), ("fem_p1", 1 + k / 100)):
                rows.append({"variant": "gvf", "target": "circle", "noise_db": "5.0", "deformation": d, "seed": k,
                             "method": m, "mean_dist": v, "hausdorff": 2 * v, "dice": 0.9, "failed": False,
                             "folded": False, "degenerate": False})
    return pd.DataFrame(rows)


# the graded rule of studies.verdicts: two wins -> holds; two ties -> undecided; a win and a tie (ties left
# out) -> holds; two losses -> does not hold
@pytest.mark.parametrize("offsets, word", [((0.0, 0.5, 0.5), "holds"), ((0.5, 0.0, 0.0), "undecided"),
                                            ((0.0, 0.5, 0.0), "holds"), ((0.0, -0.5, -0.5), "does not hold"),
                                            ((0.0, 0.5, -0.5), "mixed")])
def test_verdict_rule(offsets, word):
    from studies.snake import cells
    runs = synthetic_runs(offsets)
    paired = cells.paired_table(runs, 0.95)
    got, det = cells.verdict(paired, runs, {"noise_db": 5.0, "min_deformation": 8.0, "confidence": 0.95}, "gvf")
    assert got == word and det["cells"] == 2 and det["pairs"] == 10


def test_failing_significantly_more_often_costs_one_band():
    from studies.snake import cells
    runs = synthetic_runs((0.0, 0.5, 0.5))
    efgm = runs.method == "efgm"
    runs.loc[efgm & (runs.deformation >= 8), "failed"] = True       # EFGM fails in all 10 covered pairs, FEM in none
    paired = cells.paired_table(runs, 0.95)
    got, det = cells.verdict(paired, runs, {"noise_db": 5.0, "min_deformation": 8.0, "confidence": 0.95}, "gvf")
    assert det["failures"] == "FEM fails less" and det["mcnemar_p"] < 0.01
    assert got == "mostly holds"
