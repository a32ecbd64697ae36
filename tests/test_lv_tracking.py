"""Tests of the LV tracking study's parts: the active fibre stress load (both backends), the ground truth
(waveforms, superposition, calibration, cavity volume, inverse map), the image renderer (partial volume,
noise level), the 3D elastic body (Jacobians, a rigid translation) and the model-free baseline.

The truth is the quick configuration's (a 6 mm P2 mesh, a few seconds). Without gmsh the module is skipped,
except in CI (CI=true), where it is an error.
"""

import os
import tomllib

import numpy as np
import pytest

try:
    import gmsh  # noqa: F401
except ImportError:
    if os.environ.get("CI", "").lower() == "true":
        raise
    pytest.skip("gmsh is not installed", allow_module_level=True)

import meshfree
from meshfree.fibers import active_stress_load
from meshfree.imaging import snake, volume
from meshfree.scene.lv import cap_volume
from studies.lv_tracking import images, tracking
from studies.lv_tracking import truth as truth_module
from studies.output import REPO

CONFIG = REPO / "studies" / "lv_tracking" / "config.toml"


@pytest.fixture(scope="module")
def cfg():
    return tomllib.loads(CONFIG.read_text())


@pytest.fixture(scope="module")
def truth(cfg, tmp_path_factory):
    return truth_module.compute(cfg, True, tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def grid(cfg, truth):
    return images.image_grid(cfg, truth)


@pytest.mark.parametrize("method", ["efgm", "fem_p1"])
def test_the_active_stress_load_does_the_work_of_the_stress_on_any_linear_field(cfg, method):
    """For a linear displacement u = A x, b_a . U = -int T f.(A f) dx exactly (both backends reproduce linear
    fields): checked with the phantom's helix fibres and T = 1 kPa, to 1e-9 relative."""
    scene = tracking.body_scene(cfg, True)
    model = meshfree.backend(method).discretize(scene)
    geo = scene.domain
    pts, w = geo.cell_quadrature(2)
    f = geo.fiber_directions(pts)
    b = active_stress_load(model, pts, w, f)
    A = np.array([[0.3, -0.1, 0.2], [0.05, -0.2, 0.1], [0.0, 0.15, 0.4]])
    nodes = np.asarray(model.nodes)
    U = (nodes @ A.T).ravel()
    expected = -np.sum(w * np.einsum("qi,ij,qj->q", f, A, f))
    assert b @ U == pytest.approx(expected, rel=1e-9)
    # a rigid translation does no work: the load is self-balanced
    assert abs(b.reshape(-1, 3).sum(0)).max() < 1e-9 * abs(b).max() * len(nodes)


def test_the_waveforms_peak_at_one_and_vanish_in_diastole(cfg):
    t = np.linspace(0, 450, 451)
    p, a = truth_module.waveforms(cfg, t)
    tw, delay = cfg["truth"]["twitch"], cfg["truth"]["pressure_delay"]
    assert a.max() == pytest.approx(1.0) and t[np.argmax(a)] == pytest.approx(tw / 2)
    assert p.max() == pytest.approx(1.0, abs=1e-4) and t[np.argmax(p)] == pytest.approx(delay + (tw - delay) / 2, abs=1)
    assert np.all(a[t >= tw] == 0) and np.all(p[t <= delay] == 0) and np.all(p[t >= tw] == 0)
    assert np.all((a >= 0) & (p >= 0))
    times = truth_module.frame_times(cfg, False)
    assert len(times) == 50 and times[1] == pytest.approx(9.0) and times[-1] == pytest.approx(441.0)


def test_the_truth_is_calibrated_and_starts_at_the_phantom(cfg, truth):
    """Frame 1 has no displacement; at the peak of the tension the mean mid-wall circumferential strain is
    the configured target (1e-9); the cavity volume of frame 1 is the analytic endocardial cap's within 3 %
    (the flat facets of the 6 mm mesh are chords of the curved cavity: 2.2 % below; 0.4 % at 2.5 mm)."""
    assert np.abs(truth.vertex_displacement(0)).max() == 0.0
    st = truth.stats
    assert st["peak_strain"]["circumferential"] == pytest.approx(cfg["truth"]["target_circumferential"], rel=1e-9)
    assert st["peak_strain"]["longitudinal"] < 0 < st["peak_strain"]["radial"]     # shortens and thickens
    g = truth.geometry
    exact = cap_volume(g.endo_axes[0], g.endo_axes[1], g.base_z)
    assert exact * 0.97 < st["cavity_volume"][0] < exact
    assert 0.2 < st["ejection_fraction"] < 0.7


def test_the_calibrated_strain_is_measured_from_the_motion_itself(cfg, truth):
    """Independently of the calibration's algebra: central differences (0.05 mm) of the truth's displacement at
    the mid-wall points at the peak of the tension, projected on the cardiac frame, give a mean circumferential
    strain equal to the target within 3 % (trilinear grid field against the P2 model's own gradients)."""
    g = truth.geometry
    pts = truth_module.midwall_points(g)[::7]
    k = int(np.argmax(truth.tension))
    h = 0.05
    grad = np.stack([(truth.displacement(k, pts + h * e) - truth.displacement(k, pts - h * e)) / (2 * h)
                     for e in np.eye(3)], axis=2)                         # (m, component, derivative)
    eps = 0.5 * (grad + grad.transpose(0, 2, 1))
    c = g.cardiac_frame(pts)[:, :, 0]
    e_cc = np.einsum("mi,mij,mj->m", c, eps, c).mean()
    assert e_cc == pytest.approx(cfg["truth"]["target_circumferential"], rel=0.03)


def test_the_inverse_map_inverts_the_motion(truth):
    """X + u(X) = x to 1e-5 mm at points of the deformed wall at the frame of the largest motion."""
    k = int(np.argmax([np.abs(truth.vertex_displacement(i)).max() for i in range(truth.frames)]))
    rng = np.random.default_rng(0)
    X0 = truth.geometry.vertices[rng.choice(len(truth.geometry.vertices), 200, replace=False)]
    x = X0 + truth.displacement(k, X0)
    X, step = truth.inverse(x, k, tol=1e-9)
    assert np.abs(X + truth.displacement(k, X) - x).max() < 1e-5
    assert np.abs(X - X0).max() < 1e-5


def test_the_image_has_the_shells_volume_and_the_stated_noise(cfg, truth, grid):
    """Partial volume: the summed intensity of frame 1 times the voxel volume is the analytic shell's volume
    within 1 %; the noise sd is contrast / 10^(SNR / 20) within 2 %."""
    clean = images.render(cfg, truth, grid, 0)
    assert clean.min() >= 0 and clean.max() <= 1
    volume_mm3 = clean.sum() * np.prod(grid.spacing)
    assert volume_mm3 == pytest.approx(truth.geometry.analytic_volume, rel=0.01)
    # at the peak of the tension: the rendered volume is the deformed mesh's (the model changes the wall's
    # volume by about -12 %: linear, nu = 0.47, a hydrostatic part in the active stress)
    k = int(np.argmax(truth.tension))
    peak = images.render(cfg, truth, grid, k)
    g = truth.geometry
    x = (g.vertices + truth.vertex_displacement(k))[g.cells]
    deformed = np.abs(np.einsum("ci,ci->c", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]))).sum() / 6
    ratio = deformed / g.measure
    assert ratio < 0.97
    assert peak.sum() / clean.sum() == pytest.approx(ratio, rel=0.03)     # 1.6 %: the P2 field against linear tets
    assert np.abs(peak - clean).max() == pytest.approx(1.0)            # the wall has moved by voxels
    noisy, sigma = images.noisy(cfg, clean, 5.0, np.random.default_rng(1))
    assert sigma == pytest.approx(1.0 / 10 ** 0.25)
    assert np.std(noisy - clean) == pytest.approx(sigma, rel=0.02)


def test_the_threshold_baseline_finds_the_clean_wall_within_half_a_voxel(cfg, truth, grid):
    clean = images.render(cfg, truth, grid, 0)
    v, t = tracking.threshold_surface(cfg, clean, grid)
    tv, tt = truth.surface(0)
    z_max = truth.geometry.base_z - cfg["score"]["base_margin"]
    sc = tracking.score(cfg, v, t, tv, tt, z_max)
    assert sc["node_error_mean"] < 0.5 * grid.spacing[0] and sc["msd"] < 0.5 * grid.spacing[0]


def test_the_score_of_a_surface_against_itself_is_zero_and_of_an_offset_one_the_offset(cfg, truth):
    """Zero against itself; moved 0.3 mm along its vertex normals, 0.3 mm within 5 % (node error and the
    symmetric distance; the offset surface's facets are not exactly parallel to the originals)."""
    tv, tt = truth.surface(0)
    z_max = truth.geometry.base_z - cfg["score"]["base_margin"]
    assert tracking.score(cfg, tv, tt, tv, tt, z_max)["msd"] < 1e-9
    a, b, c = tv[tt[:, 0]], tv[tt[:, 1]], tv[tt[:, 2]]
    n_f = np.cross(b - a, c - a)
    n_v = np.zeros_like(tv)
    for i in range(3):
        np.add.at(n_v, tt[:, i], n_f)
    n_v /= np.maximum(np.linalg.norm(n_v, axis=1), 1e-300)[:, None]
    offset = tracking.score(cfg, tv + 0.3 * n_v, tt, tv, tt, z_max)
    assert offset["node_error_mean"] == pytest.approx(0.3, rel=0.05)
    assert offset["msd"] == pytest.approx(0.3, rel=0.05)


def test_the_3d_elastic_body_measures_folds_and_translates_rigidly(cfg):
    """det(I + grad u) of a linear field is det(I + A) at every point (both backends); under a uniform unit force
    on the epicardium the nodal displacements of a free body sum to n tau |epi| after n steps (both backends:
    translations are in K's null space and the shape functions sum to 1)."""
    scene = tracking.body_scene(cfg, True)
    geo = scene.domain
    pts, w, _, _ = geo.boundary_quadrature("epi", None, 2)
    A = np.array([[0.2, 0.1, 0.0], [-0.1, -0.3, 0.05], [0.0, 0.2, 0.1]])
    for method in ("efgm", "fem_p1"):
        model = meshfree.backend(method).discretize(scene)
        body = snake.ElasticSnake(model, (pts, w), tau=1e-3)
        U = (np.asarray(model.nodes) @ A.T).ravel()
        centroids = geo.vertices[geo.cells].mean(1)
        assert np.allclose(body.jacobian_determinants(U, centroids), np.linalg.det(np.eye(3) + A), rtol=1e-8)
        run = body.evolve_in(lambda x: np.tile([0.0, 0.0, 1.0], (len(x), 1)), max_iterations=5, tol=0.0)
        total = run.U.reshape(-1, 3).sum(0)
        assert total[2] == pytest.approx(5 * 1e-3 * w.sum(), rel=1e-8)
        assert np.abs(total[:2]).max() < 1e-8 * total[2]


def test_volume_gvf_warm_start_gives_the_same_field(grid):
    """Starting the CG solves from a nearby field changes the GVF by less than the solver tolerance allows."""
    x = grid.points()
    r = np.linalg.norm(x - np.array([0.0, 0.0, -20.0]), axis=1).reshape(grid.shape)
    image = (r < 25).astype(float)
    f = volume.edge_map(image, grid.spacing, 1.5)
    w0 = volume.gvf(f, grid.spacing, 0.2, tol=1e-10)
    w1 = volume.gvf(f, grid.spacing, 0.2, tol=1e-10, x0=0.9 * w0)
    assert np.abs(w1 - w0).max() < 1e-6 * np.abs(w0).max()
    with pytest.raises(meshfree.imaging.gvf.GVFError):
        volume.gvf(f, grid.spacing, 0.2, x0=np.zeros((3, 2, 2, 2)))


def test_background_cells_on_the_mesh_are_the_papers_rule_and_conforming_is_refused(cfg):
    """mesh_cells = false integrates a gmsh mesh on the paper's background cells: every point inside the mesh,
    about n_t^1.5 cells over the bounding box, the weights summing to the shell's volume within 3 % (cells cut
    by the curved wall keep only their inside points); the conforming scheme on a mesh is its cells."""
    from meshfree.efgm.quadrature import domain_quadrature
    from studies.lv_tracking import quadrature
    scene = quadrature.phantom_scene(cfg, True, "paper")
    geo = scene.domain
    pts, w = domain_quadrature(scene, geo.vertices)
    assert geo.contains(pts).all()
    assert w.sum() == pytest.approx(geo.measure, rel=0.03)
    mesh_pts, mesh_w = domain_quadrature(quadrature.phantom_scene(cfg, True, 2), geo.vertices)
    assert len(mesh_pts) == 8 * len(geo.cells) and mesh_w.sum() == pytest.approx(geo.measure, rel=1e-12)
    raw = dict(scene.raw)
    raw["discretization"] = {"efgm": {"quadrature": {"scheme": "conforming", "mesh_cells": False, "order": 2}}}
    conf_pts, conf_w = domain_quadrature(meshfree.Scene.from_dict(raw), geo.vertices)
    assert np.array_equal(conf_pts, mesh_pts) and np.array_equal(conf_w, mesh_w)


def test_a_tracked_sequence_is_reproducible_and_scored(cfg, truth, grid):
    """Two runs of the same (SNR, seed) on the first three frames give identical rows; the bodies start within
    half an in-plane voxel of the wall and do not fail."""
    import copy
    short = copy.copy(truth)
    short.times = truth.times[:3]
    clean = [images.render(cfg, truth, grid, k) for k in range(3)]
    a = tracking.run_sequence(cfg, True, short, clean, grid, 10.0, 0)
    b = tracking.run_sequence(cfg, True, short, clean, grid, 10.0, 0)
    assert a[0] == b[0]
    assert [f["frame"] for f in a[1]] == [0, 0]
    first = {r["method"]: r for r in a[0] if r["frame"] == 1}
    assert first["efgm"]["msd"] < 0.5 * grid.spacing[0] and first["fem_p1"]["msd"] < 0.5 * grid.spacing[0]


def test_the_exported_sequence_is_the_trackers_noise_draw(cfg, truth, grid, tmp_path):
    """studies.lv_tracking.export writes every frame's noisy and clean volume; frame 2's noisy volume is the
    second draw of the sequence's generator (what the trackers see), to float32 rounding."""
    import copy
    from studies.lv_tracking import export
    short = copy.copy(truth)
    short.times = truth.times[:3]
    clean = [images.render(cfg, truth, grid, k) for k in range(3)]
    paths = export.export(cfg, short, clean, grid, 10.0, 1, tmp_path)
    assert [p.name for p in paths] == ["noisy_001.vti", "noisy_002.vti", "noisy_003.vti"]
    rng = tracking.noise_rng(cfg, 10.0, 1)
    expected = [images.noisy(cfg, clean[k], 10.0, rng)[0] for k in range(2)][1]
    got, g = volume.read_vti(tmp_path / "noisy_002.vti")
    assert got.shape == expected.shape and np.max(np.abs(got - expected)) < 1e-5
    assert np.allclose(g.spacing, grid.spacing) and np.allclose(g.origin, grid.origin)
    assert (tmp_path / "noisy.pvd").read_text().count("<DataSet") == 3
    assert (tmp_path / "clean_003.vti").exists()
