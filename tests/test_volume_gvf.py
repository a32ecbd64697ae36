"""Tests for meshfree.imaging.volume (3-D edge map, gradient vector flow, sampling, VTK files).

Conventions: volumes a[ix, iy, iz] on a Grid (spacing and origin in mm, origin = centre of voxel
(0, 0, 0)); points (m, 3) in mm; vector fields (3, nx, ny, nz) along physical x, y, z.
"""

import base64

import numpy as np
import pytest
from scipy.special import erf

from meshfree.imaging import gvf as G
from meshfree.imaging import volume as V

MRI = (1.27, 1.27, 4.86)          # anisotropic voxel spacing of a cine-MRI short-axis stack (mm)
R = 20.0                          # sphere radius (mm)
BLUR = 2.0                        # Gaussian blur of the sphere (mm)
CENTRE = np.array([0.3, -0.2, 1.1])


def _blurred_ball(points, centre, radius, sigma):
    """Exact intensity of the indicator of a ball (1 inside, 0 outside) convolved with a 3-D Gaussian."""
    r = np.maximum(np.linalg.norm(points - centre, axis=1), 1e-9)
    a = (r - radius) / (np.sqrt(2.0) * sigma)
    b = (r + radius) / (np.sqrt(2.0) * sigma)
    return (0.5 * (erf(-a) + erf(b))
            - sigma / (r * np.sqrt(2.0 * np.pi)) * (np.exp(-a * a) - np.exp(-b * b)))


def _sphere_directions(n):
    """n nearly uniform unit vectors (Fibonacci sphere), shape (n, 3)."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azim = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.column_stack([np.cos(azim) * np.sin(polar), np.sin(azim) * np.sin(polar), np.cos(polar)])


def _zero_crossings(values, radii):
    """Radii where ``values`` changes sign from positive to non-positive (linear interpolation)."""
    i = np.nonzero((values[:-1] > 0) & (values[1:] <= 0))[0]
    return radii[i] + values[i] / (values[i] - values[i + 1]) * (radii[i + 1] - radii[i])


@pytest.fixture(scope="module")
def sphere():
    """Blurred bright sphere (R = 20 mm) on a (1.27, 1.27, 4.86) mm grid reaching 25 mm beyond it."""
    grid = V.Grid.covering((-R, -R, -R), (R, R, R), MRI, margin=25.0)
    img = _blurred_ball(grid.points(), CENTRE, R, BLUR).reshape(grid.shape)
    f = V.edge_map(img, MRI, sigma_mm=1.0)
    w = V.gvf(f, MRI)                                   # default mu = 0.2
    return grid, img, f, w


# ----------------------------------------------------------------------------- grid
def test_grid_index_points_and_covering():
    grid = V.Grid((4, 3, 5), (0.5, 2.0, 3.0), (-1.0, 4.0, 10.0))
    pts = grid.points()
    assert pts.shape == (60, 3)
    idx = np.stack(np.meshgrid(np.arange(4), np.arange(3), np.arange(5), indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_allclose(grid.index(pts), idx, atol=1e-12)
    np.testing.assert_allclose(pts[1], [-1.0, 4.0, 13.0])          # C order: z index fastest

    lo, hi, margin = np.array([-3.0, 0.0, 2.0]), np.array([5.0, 1.0, 2.0]), 1.5
    cov = V.Grid.covering(lo, hi, MRI, margin)
    first = np.asarray(cov.origin)
    last = first + (np.asarray(cov.shape) - 1) * np.asarray(cov.spacing)
    assert np.all(first <= lo - margin) and np.all(last >= hi + margin)
    assert np.all(first > lo - margin - 0.5 * np.asarray(MRI))   # centred: < half a voxel over
    assert cov.shape == (10, 5, 2)                                 # ceil(11/1.27), ceil(4/1.27), ceil(3/4.86) + 1
    assert V.Grid.covering(lo, hi, MRI, margin) == cov


# ----------------------------------------------------------------------------- Laplacian
def test_laplacian_of_quadratics_constants_and_symmetry():
    grid = V.Grid((9, 7, 6), MRI, (-4.0, 2.5, -12.0))
    lap = V.neumann_laplacian(grid.shape, grid.spacing)
    x, y, z = grid.points().T
    inner = np.zeros(grid.shape, bool)
    inner[1:-1, 1:-1, 1:-1] = True
    inner_x = np.zeros(grid.shape, bool)
    inner_x[1:-1] = True

    lx = (lap @ (x * x)).reshape(grid.shape)
    np.testing.assert_allclose(lx[inner_x], 2.0, atol=1e-10)        # x² varies along x only
    q = x * x + 3 * y * y - 2 * z * z + x * y - y * z + 5 * x
    lq = (lap @ q).reshape(grid.shape)
    np.testing.assert_allclose(lq[inner], 2.0 + 6.0 - 4.0, atol=1e-10)

    assert np.abs(lap @ np.ones(lap.shape[0])).max() < 1e-12
    assert abs(lap - lap.T).max() == 0.0
    d = lap.diagonal().reshape(grid.shape)
    h2 = np.asarray(MRI) ** -2
    assert d[0, 0, 0] == pytest.approx(-h2.sum())                  # corner: -1/h² per axis
    assert d[4, 3, 2] == pytest.approx(-2 * h2.sum())


def test_laplacian_matches_the_2d_module_on_slices():
    shape2 = (6, 5)
    lap3 = V.neumann_laplacian(shape2 + (3,), (1.0, 1.0, 2.0))
    lap2 = G.neumann_laplacian(shape2)
    a = np.random.default_rng(3).random(shape2)
    vol = np.repeat(a[:, :, None], 3, axis=2)                       # constant along z
    out = (lap3 @ vol.ravel()).reshape(vol.shape)
    for k in range(3):
        np.testing.assert_allclose(out[:, :, k], (lap2 @ a.ravel()).reshape(shape2), atol=1e-13)


# ----------------------------------------------------------------------------- edge map
def test_edge_map_of_a_ramp_in_z_is_constant_inside():
    grid = V.Grid((8, 9, 12), MRI)
    z = grid.points()[:, 2].reshape(grid.shape)
    f = V.edge_map(0.3 * z + 2.0, MRI, sigma_mm=1.0)
    inside = f[:, :, 2:-2]
    np.testing.assert_allclose(inside, 1.0, atol=1e-10)
    assert f.min() >= 0.0 and f.max() == pytest.approx(1.0)
    assert np.all(V.edge_map(np.full((4, 4, 4), 7.0), MRI) == 0.0)


def test_edge_map_of_a_blurred_sphere_peaks_at_the_radius(sphere):
    grid, _img, f, _w = sphere
    radii = np.arange(5.0, 35.0, 0.01)
    for d, tol in [((1, 0, 0), MRI[0]), ((0, -1, 0), MRI[1]), ((0.6, 0.8, 0), MRI[0]),
                   ((0, 0, 1), MRI[2]), ((0, 0, -1), MRI[2])]:
        vals = V.sample(f, CENTRE + radii[:, None] * np.asarray(d, float), grid)
        assert abs(radii[np.argmax(vals)] - R) <= tol, d


# ----------------------------------------------------------------------------- GVF
def test_gvf_of_a_linear_edge_map_is_its_physical_gradient():
    grid = V.Grid((6, 5, 4), MRI, (1.0, -2.0, 3.0))
    slope = np.array([0.02, -0.05, 0.01])                            # per mm
    f = (grid.points() @ slope).reshape(grid.shape)
    w = V.gvf(f, MRI)
    for k in range(3):
        np.testing.assert_allclose(w[k], slope[k], rtol=1e-9, atol=0)
    assert np.all(V.gvf(np.ones(grid.shape), MRI) == 0.0)


def test_gvf_points_to_the_sphere_from_inside_and_outside(sphere):
    grid, _img, f, w = sphere
    wn = V.normalize(w)
    assert np.sqrt((wn ** 2).sum(0)).max() == pytest.approx(1.0)
    u = _sphere_directions(1000)
    for radius, sign in [(10.0, 1.0), (30.0, -1.0)]:              # inside: outwards; outside: inwards
        ws = V.sample(wn, CENTRE + radius * u, grid)
        radial = (ws * u).sum(1)
        cos = sign * radial / np.linalg.norm(ws, axis=1)
        assert np.mean(sign * radial > 0) >= 0.99, radius
        assert cos.mean() > 0.9, radius

    # Capture range: 10 mm outside the edge |∇f| is negligible but |w| is not.  On 4.86 mm slices the
    # z stencils reach two voxels (9.7 mm) beyond the edge, so near the poles (|u_z| > 0.77 here)
    # ∇f is not yet negligible at r = 30 mm; everywhere else it is.
    grad_f = np.stack(np.gradient(f, *MRI))
    gmax = np.sqrt((grad_f ** 2).sum(0)).max()
    p30 = CENTRE + 30.0 * u
    g30 = np.linalg.norm(V.sample(grad_f, p30, grid), axis=1) / gmax
    w30 = np.linalg.norm(V.sample(wn, p30, grid), axis=1)
    far = g30 < 1e-3
    assert np.all(far[np.abs(u[:, 2]) < 0.7]) and far.mean() > 0.7
    assert w30[far].min() > 0.1                                      # measured 0.30


def test_gvf_zero_crossing_at_the_surface(sphere):
    """Radial GVF changes sign at the surface: within one in-plane voxel of R in-plane.

    Along z the 4.86 mm slices resolve the edge map poorly (the z edge is two voxels wide and ``b``
    there is ~100 times smaller than in-plane), so diffusion pulls the zero crossing inwards: with the
    default mu = 0.2 it lies about 5.5 mm inside the pole (measured), within two z-voxels; mu = 0.05
    brings it within one z-voxel (about 2.5 mm inside).
    """
    grid, _img, f, w = sphere
    radii = np.arange(10.0, 30.0, 0.01)

    def crossing(field, d):
        d = np.asarray(d, float) / np.linalg.norm(d)
        rad = V.sample(field, CENTRE + radii[:, None] * d, grid) @ d
        z = _zero_crossings(rad, radii)
        assert z.size == 1, (d, z)
        return z[0]

    w_small_mu = V.gvf(f, MRI, mu=0.05)
    for field in (w, w_small_mu):
        for d in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0.6, -0.8, 0)]:
            assert abs(crossing(field, d) - R) <= MRI[0], d
    for d in [(0, 0, 1), (0, 0, -1)]:
        assert abs(crossing(w_small_mu, d) - R) <= MRI[2], d
        assert abs(crossing(w, d) - R) <= 2 * MRI[2], d


def test_gvf_residual_of_the_linear_system(sphere):
    grid, _img, f, w = sphere
    grad_f = np.stack(np.gradient(f, *MRI))
    b = (grad_f ** 2).sum(0).ravel()
    mu = 0.2
    lap = V.neumann_laplacian(grid.shape, MRI)
    for k in range(3):
        rhs = b * grad_f[k].ravel()
        res = b * w[k].ravel() - mu * (lap @ w[k].ravel()) - rhs
        assert np.linalg.norm(res) / np.linalg.norm(rhs) < 1e-6, k


def test_gvf_reports_non_convergence(sphere):
    _grid, _img, f, _w = sphere
    with pytest.raises(G.GVFError, match="component x.*residual"):
        V.gvf(f, MRI, maxiter=1)


def test_normalize_keeps_zero_and_scales_to_unit_maximum():
    w = np.zeros((3, 2, 3, 2))
    assert np.all(V.normalize(w) == 0.0)
    w[:, 1, 2, 0] = (3.0, 0.0, 4.0)
    w[:, 0, 0, 1] = (1.0, 1.0, 0.0)
    n = V.normalize(w)
    np.testing.assert_allclose(n[:, 1, 2, 0], (0.6, 0.0, 0.8))
    np.testing.assert_allclose(n[:, 0, 0, 1], (0.2, 0.2, 0.0))


# ----------------------------------------------------------------------------- sampling
def test_trilinear_sampling_reproduces_linear_fields():
    grid = V.Grid((7, 6, 5), MRI, (-3.0, 10.0, 40.0))
    a = np.array([[0.7, -1.3, 0.4], [0.1, 0.2, -0.9], [-2.0, 0.5, 1.1]])
    c = np.array([3.0, -1.0, 0.25])
    pts = grid.points()
    field = (pts @ a.T + c).T.reshape((3,) + grid.shape)
    rng = np.random.default_rng(11)
    lo = np.asarray(grid.origin)
    hi = lo + (np.asarray(grid.shape) - 1) * np.asarray(grid.spacing)
    q = lo + (hi - lo) * rng.random((500, 3))
    exact = q @ a.T + c
    assert np.abs(V.sample(field, q, grid) - exact).max() < 1e-12 * np.abs(exact).max()
    scalar = V.sample(field[1], q, grid)
    assert scalar.shape == (500,)
    assert np.abs(scalar - exact[:, 1]).max() < 1e-12 * np.abs(exact).max()
    with pytest.raises(G.GVFError):
        V.sample(field, np.array([[0.0, np.nan, 41.0]]), grid)


# ----------------------------------------------------------------------------- noise
@pytest.mark.parametrize("snr_db", [10.0, 20.0, 30.0])
def test_noise_at_the_requested_snr(snr_db):
    tissue = 120.0
    clean = np.full((64, 64, 64), tissue)
    sigma = V.noise_sigma(tissue, snr_db)
    assert sigma == pytest.approx(tissue / 10 ** (snr_db / 20))
    noisy = V.add_noise(clean, sigma, np.random.default_rng(2024))
    measured = 20 * np.log10(tissue / np.std(noisy - clean))
    assert abs(measured - snr_db) < 0.1


# ----------------------------------------------------------------------------- VTK files
def test_vti_round_trip(tmp_path):
    grid = V.Grid((5, 4, 3), MRI, (-31.75, 12.5, -7.29))
    img = np.random.default_rng(5).normal(100.0, 20.0, grid.shape)
    path = V.write_vti(tmp_path / "volume.vti", img, grid, name="intensity")
    text = path.read_text(encoding="ascii")
    assert text.startswith("<?xml") or text.startswith("<VTKFile")
    assert '<VTKFile type="ImageData" version="0.1" byte_order="LittleEndian">' in text
    assert 'WholeExtent="0 4 0 3 0 2"' in text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["volume.vti"]    # no temporary left

    back, grid2 = V.read_vti(path)
    assert grid2 == grid
    np.testing.assert_array_equal(back, img.astype(np.float32).astype(float))

    payload = text.split('format="binary">')[1].split("<")[0].strip()
    raw = base64.b64decode(payload)
    assert np.frombuffer(raw[:4], "<u4")[0] == 4 * img.size
    values = np.frombuffer(raw[4:], "<f4")
    assert values[1] == np.float32(img[1, 0, 0])                           # x fastest
    assert values[5] == np.float32(img[0, 1, 0])


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("call", [
    lambda img: V.edge_map(img, MRI),
    lambda img: V.gvf(img, MRI),
    lambda img: V.add_noise(img, 1.0, np.random.default_rng(0)),
])
def test_nan_image_is_rejected(call):
    img = np.zeros((4, 4, 4))
    img[1, 2, 3] = np.nan
    with pytest.raises(G.GVFError, match="NaN"):
        call(img)


@pytest.mark.parametrize("call", [
    lambda: V.edge_map(np.zeros((4, 4, 4)), (1.27, 0.0, 4.86)),
    lambda: V.gvf(np.zeros((4, 4, 4)), (1.27, 1.27, 0.0)),
    lambda: V.neumann_laplacian((4, 4, 4), (0.0, 1.0, 1.0)),
    lambda: V.Grid((4, 4, 4), (1.0, -1.0, 1.0)),
    lambda: V.edge_map(np.zeros((4, 4)), MRI),
    lambda: V.edge_map(np.zeros((4, 1, 4)), MRI),
    lambda: V.edge_map(np.zeros((4, 4, 4)), MRI, sigma_mm=-1.0),
    lambda: V.gvf(np.zeros((4, 4, 4)), MRI, mu=-0.2),
    lambda: V.add_noise(np.zeros((4, 4, 4)), -1.0, np.random.default_rng(0)),
])
def test_bad_input_is_rejected(call):
    with pytest.raises(G.GVFError):
        call()
