"""meshfree.imaging.metrics on analytic cases: symmetric boundary distance, Hausdorff distance and Dice
of 2D contours, and the same distances between 3D triangle surfaces."""

import numpy as np
import pytest
from scipy.integrate import trapezoid

from meshfree.imaging import metrics as sm


def circle(radius, n, phase=0.0, centre=(0.0, 0.0)):
    t = phase + 2 * np.pi * np.arange(n) / n
    return np.asarray(centre) + radius * np.column_stack([np.cos(t), np.sin(t)])


def sag(radius, n):
    """Largest distance between a regular n-gon inscribed in a circle and the circle."""
    return radius * (1 - np.cos(np.pi / n))


# ============================================================================ 2D
def test_identical_contours_score_zero():
    c = circle(20.0, 360)
    s = sm.contour_distances(c, c)
    assert s.mean < 1e-12 and s.hausdorff < 1e-12
    assert s.measure == pytest.approx(sm.polygon_perimeter(c), rel=1e-12)


def test_concentric_offset_scores_the_offset():
    r, offset, n = 20.0, 3.0, 720
    s = sm.contour_distances(circle(r + offset, n), circle(r, n))
    tol = 2 * sag(r + offset, n)                                  # both polygons deviate from their circles
    assert abs(s.mean - offset) < tol and abs(s.hausdorff - offset) < tol
    assert abs(s.mean_to_truth - offset) < tol and abs(s.mean_from_truth - offset) < tol


def test_contour_collapsed_onto_an_arc_scores_large():
    """A stub lying on the arc [0, alpha] of the true circle (there and back): every stub point is on the truth,
    so the one-directional score is 0, while a true point at angular distance delta from the nearer end of the
    stub lies at the chord 2 R sin(delta / 2) from it. Integrating over the truth:
    MSD = 8 R^2 (1 - cos(beta / 2)) / (2 pi R + 2 alpha R), beta = pi - alpha / 2; H = 2 R sin(beta / 2)."""
    R, alpha, n = 20.0, np.pi / 9, 1440
    arc = R * np.column_stack([np.cos(np.linspace(0, alpha, 41)), np.sin(np.linspace(0, alpha, 41))])
    stub = np.vstack([arc, arc[-2:0:-1]])
    s = sm.contour_distances(stub, circle(R, n))
    beta = np.pi - alpha / 2
    assert s.mean_to_truth < 1e-3                                 # the old, one-directional score: "perfect"
    assert s.mean == pytest.approx(8 * R ** 2 * (1 - np.cos(beta / 2)) / (2 * np.pi * R + 2 * alpha * R), rel=2e-3)
    assert s.hausdorff == pytest.approx(2 * R * np.sin(beta / 2), rel=1e-3)
    assert s.mean > 0.9 * R                                       # measured 20.9 px for R = 20


def test_rotated_resampling_scores_zero_up_to_sampling():
    r = 20.0
    a, b = circle(r, 360), circle(r, 1001, phase=0.123)
    s = sm.contour_distances(b, a)
    assert s.mean < sag(r, 360) and s.hausdorff < sag(r, 360) * (1 + 1e-9)


def test_point_density_does_not_weight_the_mean():
    """A circle of radius R shifted by s against the true one: the distance |sqrt(R^2 + s^2 + 2 R s cos t) - R|
    varies along it, from s (t = 0) to 0 (t = +-pi/2), and so by symmetry in the other direction. With 3000
    vertices crowded near t = 0 and 400 on the rest, the arc-length mean still equals the integral."""
    R, s = 20.0, 2.0
    t = np.concatenate([np.linspace(-np.pi / 8, np.pi / 8, 3000, endpoint=False),
                        np.linspace(np.pi / 8, 15 * np.pi / 8, 400, endpoint=False)])
    crowded = np.column_stack([s + R * np.cos(t), R * np.sin(t)])
    u = np.linspace(0, 2 * np.pi, 200001)
    exact = trapezoid(np.abs(np.sqrt(R ** 2 + s ** 2 + 2 * R * s * np.cos(u)) - R), u) / (2 * np.pi)
    got = sm.contour_distances(crowded, circle(R, 2880))
    assert got.mean == pytest.approx(exact, abs=2e-3)              # exact = 1.27 px for s = 2
    assert got.hausdorff == pytest.approx(s, abs=1e-3)
    vertex_mean = np.mean(sm.point_contour_distance(crowded, circle(R, 2880)))
    assert vertex_mean > exact + 0.4                               # a mean over vertices is pulled to s


def test_a_spike_sets_the_hausdorff_distance_and_weighs_in_the_mean_by_its_length():
    """One vertex of a circle pulled out by 10 px: H = 10; the two spike edges (length l each, distance
    growing about linearly from 0 to 10 along them) add about 2 * 5 l to the integral."""
    c = circle(20.0, 720)
    spiked = c.copy()
    spiked[0] = [30.0, 0.0]
    s = sm.contour_distances(spiked, c)
    edge = np.linalg.norm(spiked[0] - spiked[1])
    assert s.hausdorff == pytest.approx(10.0, abs=1e-9)
    assert s.mean == pytest.approx(10 * edge / (s.measure + s.truth_measure), rel=0.02)


def test_distance_to_polygon_edges_is_exact():
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    pts = np.array([[1, -1], [3, 3], [1, 1], [1, 0.5], [-2, 1]], float)
    assert np.allclose(sm.point_contour_distance(pts, square), [1, np.sqrt(2), 1, 0.5, 2], atol=1e-14)


def test_area_perimeter_centroid_and_inside():
    L = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 3], [0, 3]], float)       # counter-clockwise L
    assert sm.polygon_area(L) == pytest.approx(5.0, abs=1e-14)
    assert sm.polygon_area(L[::-1]) == pytest.approx(-5.0, abs=1e-14)
    assert sm.polygon_perimeter(L) == pytest.approx(12.0, abs=1e-14)
    # centroid: the 3 x 1 bar (1.5, 0.5) and the 1 x 2 bar (0.5, 2), weighted 3 : 2
    assert np.allclose(sm.polygon_centroid(L), [(3 * 1.5 + 2 * 0.5) / 5, (3 * 0.5 + 2 * 2) / 5], atol=1e-14)
    inside = sm.points_in_polygon(np.array([[0.5, 0.5], [2, 2], [0.5, 2.5], [2.5, 0.5], [4, 0.5]]), L)
    assert inside.tolist() == [True, False, True, True, False]


def test_dice_of_masks():
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[:, :6] = True                                                # 60 pixels
    b[:, 4:] = True                                                # 60 pixels, 20 shared
    assert sm.dice(a, b) == pytest.approx(2 * 20 / 120)
    assert sm.dice(a, a) == 1.0 and sm.dice(a, ~a) == 0.0
    disc = sm.polygon_mask((64, 64), circle(20.0, 720, centre=(32.0, 32.0)))
    assert abs(disc.sum() - np.pi * 400) < 2 * np.pi * 20 * 0.5    # pixel count within half a pixel per edge pixel


def test_combine_weights_pieces_by_length():
    inner = sm.contour_distances(circle(21.0, 720), circle(20.0, 720))         # offset 1
    outer = sm.contour_distances(circle(33.0, 720), circle(36.0, 720))         # offset 3
    both = sm.combine([inner, outer])
    # lengths 2 pi (21 + 20) at distance 1 and 2 pi (33 + 36) at distance 3
    assert both.mean == pytest.approx((41 * 1 + 69 * 3) / (41 + 69), rel=1e-3)
    assert both.hausdorff == pytest.approx(3.0, rel=1e-3)


# ============================================================================ 3D
def icosphere(level, radius=1.0):
    """Vertices (n, 3) on the sphere and triangles (m, 3): the icosahedron subdivided ``level`` times."""
    p = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    v /= np.linalg.norm(v, axis=1)[:, None]
    for _ in range(level):
        edges = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.ravel()
        mid = v[uniq].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1)[:, None]
        n, m = len(v), len(f)
        v = np.vstack([v, mid])
        ab, bc, ca = inv[:m] + n, inv[m:2 * m] + n, inv[2 * m:] + n
        f = np.vstack([np.column_stack([f[:, 0], ab, ca]), np.column_stack([f[:, 1], bc, ab]),
                       np.column_stack([f[:, 2], ca, bc]), np.column_stack([ab, bc, ca])])
    return radius * v, f


def test_point_triangle_distance_in_every_voronoi_region():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    t = np.array([[0, 1, 2]])
    pts = np.array([[0.2, 0.2, 0.5],        # above the face
                    [-1, -1, 0],            # beyond vertex a
                    [2, -1, 0],             # beyond vertex b
                    [0.5, -2, 1],           # beyond edge ab
                    [1, 1, 0],              # beyond edge bc
                    [-3, 0.5, 0]])          # beyond edge ac
    expected = [0.5, np.sqrt(2), np.sqrt(2), np.sqrt(5), np.sqrt(2) / 2, 3.0]
    assert np.allclose(sm.point_surface_distance(pts, v, t), expected, atol=1e-14)


def test_surface_samples_integrate_area():
    v, f = icosphere(2)
    x, w = sm.surface_samples(v, f, 0.05)
    assert w.sum() == pytest.approx(sm.surface_area(v, f), rel=1e-12)
    assert np.abs(np.linalg.norm(x, axis=1) - 1).max() < 0.05     # samples lie on the flat triangles


def test_parallel_squares_score_their_gap_whatever_the_triangles():
    """Two unit squares 0.3 apart; one split into 2 triangles, the other into many unequal ones."""
    a = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    ta = np.array([[0, 1, 2], [0, 2, 3]])
    g = np.linspace(0, 1, 9) ** 2                                  # graded: small triangles near x = 0
    xx, yy = np.meshgrid(g, np.linspace(0, 1, 3))
    vb = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, 0.3)])
    k = lambda i, j: i * 9 + j
    tb = np.array([t for i in range(2) for j in range(8)
                   for t in ([k(i, j), k(i, j + 1), k(i + 1, j + 1)], [k(i, j), k(i + 1, j + 1), k(i + 1, j)])])
    s = sm.surface_distances(vb, tb, a, ta, 0.1)
    assert s.mean == pytest.approx(0.3, abs=1e-12) and s.hausdorff == pytest.approx(0.3, abs=1e-12)


def test_concentric_spheres():
    """Spheres of radius 1 and 1.5 (icosphere, 1280 triangles): identical scores 0, concentric score the gap
    0.5 up to the faceting, which brings a flat triangle at most (1 - cos theta) R closer to the centre
    (theta: angular radius of a triangle, below 0.1 here)."""
    v, f = icosphere(3)
    same = sm.surface_distances(v, f, v, f, 0.1)
    assert same.mean < 1e-12 and same.hausdorff < 1e-12
    s = sm.surface_distances(1.5 * v, f, v, f, 0.1)
    facet = 1.5 * (1 - np.cos(0.1))
    assert abs(s.mean - 0.5) < facet and abs(s.hausdorff - 0.5) < facet
    assert s.measure / s.truth_measure == pytest.approx(2.25, rel=1e-12)


def test_bad_input_is_refused():
    with pytest.raises(ValueError):
        sm.contour_distances(np.zeros((2, 2)), circle(1.0, 10))
    with pytest.raises(ValueError):
        sm.contour_distances(np.full((5, 2), np.nan), circle(1.0, 10))
    with pytest.raises(ValueError):
        sm.surface_distances(np.zeros((3, 3)), np.array([[0, 1, 3]]), np.zeros((3, 3)), np.array([[0, 1, 2]]), 0.1)
