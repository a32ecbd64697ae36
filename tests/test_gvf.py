"""Tests for meshfree.imaging.gvf (gradient vector flow, snake) and meshfree.imaging.images.

Conventions: images (rows, cols); points (n, 2) as (x, y) = (column, row).
"""

import numpy as np
import pytest

from meshfree.imaging import gvf as G
from meshfree.imaging import images as I


def _plain_gradient(f):
    fy, fx = np.gradient(f)
    return fx, fy


def _circle(center, radius, n):
    t = 2 * np.pi * np.arange(n) / n
    return np.column_stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)])


@pytest.fixture(scope="module")
def disk():
    """Blurred disk, radius 12 about (32, 32) in a 64 x 64 image, with f and its GVF."""
    img = I.annulus_image((64, 64), (32.0, 32.0), 0.0, 12.0, blur_sigma=1.5)
    f = G.edge_map(img, sigma=1.0)
    gx, gy = G.gvf(f, mu=0.2)
    return img, f, gx, gy


# ----------------------------------------------------------------------------- GVF solvers
def test_steady_and_explicit_gvf_agree():
    img = I.annulus_image((32, 32), (15.3, 16.7), 4.0, 9.0, blur_sigma=1.0,
                          ellipse=(1.2, 0.8), angle=0.4)
    f = G.edge_map(img, sigma=1.0)
    fx, fy = _plain_gradient(f)
    scale = np.hypot(fx, fy).max()
    sx, sy = G.gvf(f, 0.2, method="steady")
    ex, ey = G.gvf(f, 0.2, method="explicit", dt=1.0, iterations=20000, tol=1e-13)
    diff = max(np.abs(sx - ex).max(), np.abs(sy - ey).max())
    assert diff < 1e-3 * scale
    # and the steady field satisfies the discrete Euler-Lagrange equation
    b = fx ** 2 + fy ** 2
    L = G.neumann_laplacian(f.shape)
    for w, fw in ((sx, fx), (sy, fy)):
        res = 0.2 * (L @ w.ravel()) - b.ravel() * (w - fw).ravel()
        assert np.abs(res).max() < 1e-12
    # the paper's 80 explicit iterations are a (looser) approximation of the same field
    px, py = G.gvf(f, 0.2, method="explicit")
    assert max(np.abs(sx - px).max(), np.abs(sy - py).max()) < 0.5 * scale


def test_neumann_laplacian_matches_replicate_stencil():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((7, 5))
    L = G.neumann_laplacian(a.shape)
    p = np.pad(a, 1, mode="edge")
    ref = p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4 * a
    assert np.allclose((L @ a.ravel()).reshape(a.shape), ref, atol=1e-14)
    assert np.abs(L @ np.ones(a.size)).max() == 0.0


def test_cfl_violation_raises():
    f = G.edge_map(I.annulus_image((16, 16), (8, 8), 0, 4, 1.0), 1.0)
    G.gvf(f, 0.2, method="explicit", dt=1.0, iterations=2)       # r = 0.2: fine
    with pytest.raises(G.GVFError, match="eq. 16"):
        G.gvf(f, 0.2, method="explicit", dt=1.3, iterations=2)   # r = 0.26
    with pytest.raises(G.GVFError, match="eq. 16"):
        G.gvf(f, 0.5, method="explicit", dt=1.0)                 # r = 0.5
    # r = 1/4 exactly: stable only without the reaction term b = |∇f|^2 ...
    G.gvf(np.zeros((16, 16)), 0.2, method="explicit", dt=1.25, iterations=2)
    # ... and rejected when b > 0 (it would diverge: checkerboard factor -1 - dt b).
    # Here the true limit (2 / lambda_max) is dt ~ 1.18, so dt = 1.2 < 1/(4 mu) diverges too.
    for dt in (1.25, 1.2):
        with pytest.raises(G.GVFError, match="reaction"):
            G.gvf(f, 0.2, method="explicit", dt=dt, iterations=2)
    assert issubclass(G.GVFError, ValueError)


def test_nan_and_bad_input_raise():
    img = np.zeros((16, 16))
    img[5, 5] = np.nan
    with pytest.raises(G.GVFError):
        G.edge_map(img, 1.0)
    with pytest.raises(G.GVFError):
        G.gvf(img)
    with pytest.raises(G.GVFError):
        G.gvf(img, method="explicit")
    with pytest.raises(G.GVFError):
        G.gvf(np.zeros((16, 16)), mu=0.0)
    with pytest.raises(G.GVFError):
        G.gvf(np.zeros((16, 16)), method="multigrid")


def test_constant_image_gives_zero_field():
    f = G.edge_map(np.full((10, 12), 3.0), 1.0)
    assert f.shape == (10, 12) and np.all(f == 0)
    for method in ("steady", "explicit"):
        gx, gy = G.gvf(f, method=method)
        assert np.all(gx == 0) and np.all(gy == 0)


def test_edge_map_range(disk):
    _, f, _, _ = disk
    assert f.min() >= 0.0 and f.max() == pytest.approx(1.0)


# ----------------------------------------------------------------------------- GVF field on a disk
@pytest.mark.parametrize("radius, sign", [(2, +1), (4, +1), (8, +1), (10, +1),
                                          (14, -1), (18, -1), (24, -1), (28, -1)])
def test_gvf_points_towards_disk_edge(disk, radius, sign):
    """Edge at r = 12: GVF radial component > 0 inside, < 0 outside (16 angles)."""
    _, f, gx, gy = disk
    th = 2 * np.pi * np.arange(16) / 16
    pts = _circle((32.0, 32.0), radius, 16)
    w = G.sample(gx, gy, pts)
    radial = w[:, 0] * np.cos(th) + w[:, 1] * np.sin(th)
    fx, fy = _plain_gradient(f)
    scale = np.hypot(fx, fy).max()
    assert np.all(sign * radial > 0.05 * scale)
    # mostly radial: direction within ~25 degrees of +-e_r
    assert np.all(sign * radial > 0.9 * np.hypot(w[:, 0], w[:, 1]))


def test_gvf_capture_range_beyond_plain_gradient(disk):
    """12-16 px from the edge the plain gradient vanishes; the GVF does not."""
    _, f, gx, gy = disk
    fx, fy = _plain_gradient(f)
    scale = np.hypot(fx, fy).max()
    for radius, sign in ((24, -1), (28, -1), (2, +1)):
        pts = _circle((32.0, 32.0), radius, 16)
        g = G.sample(fx, fy, pts)
        w = G.sample(gx, gy, pts)
        assert np.abs(g).max() < 1e-6 * scale                     # ∇f ≈ 0 here
        assert np.hypot(w[:, 0], w[:, 1]).min() > 0.05 * scale   # GVF still strong
        th = 2 * np.pi * np.arange(16) / 16
        assert np.all(sign * (w[:, 0] * np.cos(th) + w[:, 1] * np.sin(th)) > 0)


# ----------------------------------------------------------------------------- U-shape concavity
@pytest.fixture(scope="module")
def u_shape():
    img = I.u_shape_image((64, 64), blur_sigma=1.0)
    f = G.edge_map(img, sigma=1.0)
    gx, gy = G.gvf(f, mu=0.2)
    return img, f, gx, gy


def test_u_shape_geometry(u_shape):
    img = u_shape[0]
    bottom = I.u_shape_concavity_bottom()
    assert np.allclose(bottom, (32.0, 42.0))
    assert img[38, 32] < 0.01 and img[46, 32] > 0.99      # slot above, floor below
    assert img[30, 20] > 0.99 and img[30, 44] > 0.99      # the two walls
    assert img[5, 5] < 0.01


@pytest.mark.parametrize("alpha, beta", [(0.6, 0.0), (0.2, 0.05)])
def test_gvf_snake_enters_concavity_gradient_snake_does_not(u_shape, alpha, beta):
    """Xu & Prince (1998) U-shape experiment.

    A 160-point circle of radius 28 about (32, 32) surrounds the U.  With the
    normalised GVF as force the snake reaches the concavity floor at
    (x, y) = (32, 42) to within 2 px; with the normalised plain gradient ∇f it
    stops at the slot entrance and its closest point to (32, 42) stays more
    than 6 px away (it is the outer bottom edge, ≈ 8.5 px).
    """
    _, f, gx, gy = u_shape
    bottom = I.u_shape_concavity_bottom()
    p0 = _circle((32.0, 32.0), 28.0, 160)
    kw = dict(alpha=alpha, beta=beta, tau=1.0, iterations=500, tol=1e-3, resample_every=5)

    p_gvf, n_gvf, _ = G.evolve_closed_contour(p0, *G.normalize(gx, gy), **kw)
    p_grad, _, _ = G.evolve_closed_contour(p0, *G.normalize(*_plain_gradient(f)), **kw)

    d_gvf = np.hypot(*(p_gvf - bottom).T).min()
    d_grad = np.hypot(*(p_grad - bottom).T).min()
    assert d_gvf < 2.0
    assert d_grad > 6.0
    # the GVF snake has no point left across the slot entrance (y < 30 between the walls)
    in_slot = (p_gvf[:, 0] > 29) & (p_gvf[:, 0] < 35)
    assert np.all(p_gvf[in_slot, 1] > 30)
    assert n_gvf <= 500


# ----------------------------------------------------------------------------- snake internals
def test_snake_eigenvalues_match_dense_pentadiagonal():
    n, alpha, beta, tau = 12, 0.3, 0.07, 0.8
    row = np.zeros(n)
    row[[0, 1, 2, -1, -2]] = [2 * alpha + 6 * beta, -alpha - 4 * beta, beta,
                              -alpha - 4 * beta, beta]
    A = np.array([np.roll(row, i) for i in range(n)])
    M = np.eye(n) + tau * A
    lam = np.sort(np.linalg.eigvalsh(M))
    assert np.allclose(lam, np.sort(G.snake_eigenvalues(n, alpha, beta, tau)), atol=1e-12)


def test_snake_step_is_semi_implicit_solve():
    """One step equals the dense solve of (I + tau A) X1 = X0 + tau F(X0)."""
    n, alpha, beta, tau = 20, 0.4, 0.1, 0.7
    rng = np.random.default_rng(3)
    fxa, fya = rng.standard_normal((2, 30, 30)) * 0.2
    x0 = _circle((15.0, 14.0), 8.0, n) + 0.3 * rng.standard_normal((n, 2))
    x1, n_it, conv = G.evolve_closed_contour(x0, fxa, fya, alpha, beta, tau, 1, 0.0)
    row = np.zeros(n)
    row[[0, 1, 2, -1, -2]] = [2 * alpha + 6 * beta, -alpha - 4 * beta, beta,
                              -alpha - 4 * beta, beta]
    A = np.array([np.roll(row, i) for i in range(n)])
    ref = np.linalg.solve(np.eye(n) + tau * A, x0 + tau * G.sample(fxa, fya, x0))
    assert np.allclose(x1, ref, atol=1e-12)
    assert n_it == 1 and not conv


def test_snake_without_force_converges():
    x0 = _circle((20.0, 20.0), 5.0, 40)
    zero = np.zeros((40, 40))
    x, n_it, conv = G.evolve_closed_contour(x0, zero, zero, 0.0, 0.0, 1.0, 10, 1e-9)
    assert conv and n_it == 1 and np.allclose(x, x0)


def test_resample_closed_contour_uniform_spacing():
    sq = np.array([[0, 0], [4, 0], [4, 0], [4, 4], [0, 4]], float)  # duplicate point
    r = G.resample_closed_contour(sq, 16)
    seg = np.hypot(*np.diff(np.vstack([r, r[:1]]), axis=0).T)
    assert r.shape == (16, 2) and np.allclose(seg, 1.0)
    assert np.allclose(r[0], [0, 0])


# ----------------------------------------------------------------------------- sampling
def test_bilinear_sampling_reproduces_linear_field():
    rows, cols = 17, 23
    yy, xx = np.mgrid[0:rows, 0:cols].astype(float)
    fxa = 0.7 * xx - 1.3 * yy + 2.0
    fya = -0.2 * xx + 0.9 * yy - 5.0
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(0, cols - 1, 500), rng.uniform(0, rows - 1, 500)])
    pts = np.vstack([pts, [[0, 0], [cols - 1, rows - 1], [cols - 1, 0], [3, 4]]])
    out = G.sample(fxa, fya, pts)
    assert out.shape == (pts.shape[0], 2)
    assert np.abs(out[:, 0] - (0.7 * pts[:, 0] - 1.3 * pts[:, 1] + 2.0)).max() < 1e-12
    assert np.abs(out[:, 1] - (-0.2 * pts[:, 0] + 0.9 * pts[:, 1] - 5.0)).max() < 1e-12


def test_sampling_clamps_outside_points():
    a = np.arange(12.0).reshape(3, 4)
    out = G.sample(a, a, np.array([[-5.0, -5.0], [10.0, 1.0], [1.0, 99.0]]))
    assert np.allclose(out[:, 0], [a[0, 0], a[1, 3], a[2, 1]])


def test_normalize():
    nx, ny = G.normalize(np.array([3.0, 0.0, 1e-20]), np.array([4.0, 0.0, 0.0]))
    assert np.allclose(nx, [0.6, 0.0, 0.0]) and np.allclose(ny, [0.8, 0.0, 0.0])


# ----------------------------------------------------------------------------- images
def test_add_noise_hits_snr():
    img = I.annulus_image((512, 512), (256, 256), 80, 160, blur_sigma=1.5)
    for snr in (0.0, 10.0, 20.0):
        noisy = I.add_noise(img, snr, np.random.default_rng(42))
        assert abs(I.measured_snr_db(img, noisy) - snr) < 0.1
    a = I.add_noise(img, 5.0, np.random.default_rng(7))
    b = I.add_noise(img, 5.0, np.random.default_rng(7))
    assert np.array_equal(a, b)                       # seeded -> reproducible
    with pytest.raises(ValueError):
        I.add_noise(np.zeros((4, 4)), 10.0, np.random.default_rng(0))


def test_annulus_true_contours_on_half_level():
    """The rotated elliptic ring's true boundaries lie on the 0.5 level of the image."""
    kw = dict(ellipse=(1.3, 0.8), angle=0.5)
    img = I.annulus_image((96, 96), (47.2, 48.6), 14.0, 26.0, blur_sigma=1.0, **kw)
    assert img.max() <= 1.0 + 1e-12 and img.min() >= 0.0
    inner, outer = I.true_contours((47.2, 48.6), 14.0, 26.0, n_points=360, **kw)
    assert inner.shape == outer.shape == (360, 2)
    for c in (inner, outer):
        vals = G.sample(img, img, c)[:, 0]
        assert np.abs(vals - 0.5).max() < 0.06
    assert img[49, 47] < 0.01                          # hole at the centre


def test_non_convex_ring_from_radius_function():
    r_in = lambda t: 12.0 + 3.0 * np.cos(3 * t)        # noqa: E731
    r_out = lambda t: 22.0 + 5.0 * np.cos(3 * t)       # noqa: E731  (trefoil, non-convex)
    c = (40.0, 40.0)
    img = I.ring_image_from_radius_function((80, 80), c, r_in, r_out, blur_sigma=1.0)
    for r in (r_in, r_out):
        cont = I.radial_contour(c, r, 400)
        vals = G.sample(img, img, cont)[:, 0]
        assert np.abs(vals - 0.5).max() < 0.1
    # the outer boundary is non-convex: its area is clearly below its convex hull's
    from scipy.spatial import ConvexHull
    cont = I.radial_contour(c, r_out, 400)
    x, y = cont.T
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert area < 0.97 * ConvexHull(cont).volume
