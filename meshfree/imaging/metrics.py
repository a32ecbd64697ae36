"""How far a segmented boundary lies from the true one: 2D closed contours and 3D triangle surfaces.

Both directions count. A one-directional score (for each point of the result, the distance to the
nearest true point) rewards a contour that shrinks onto a small piece of the true boundary as much as
a perfect one; the symmetric scores below do not.

For boundaries A and B, with d(x, B) the exact Euclidean distance of the point x to the polyline or
triangle mesh B (not to its nearest vertex):

* mean symmetric boundary distance (average symmetric surface distance)

      MSD = ( int_A d(x, B) dA + int_B d(y, A) dB ) / ( |A| + |B| ),

  the integrals taken over arc length (2D) or area (3D), so the point density of either boundary does
  not weight the mean;
* Hausdorff distance  H = max( max_A d(x, B), max_B d(y, A) ).

The integrals use the midpoint rule on pieces no longer than ``spacing`` (edges cut into equal pieces;
triangles cut into k x k similar sub-triangles, sampled at their centroids, weighted by their area).
Since d(., B) is 1-Lipschitz, the sampled maximum is below the true one by at most ``spacing`` (the
vertices are sampled too); the mean is exact for boundaries at constant distance.

Conventions: contours are closed polygons ``(n_points, 2)`` in (x, y), the last point joined to the
first; surfaces are ``vertices (n_vertices, 3)`` and ``triangles (n_triangles, 3)`` of vertex indices.
Only numpy and scipy are used.
"""

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "BoundaryDistances",
    "polygon_area",
    "polygon_perimeter",
    "polygon_centroid",
    "points_in_polygon",
    "polygon_mask",
    "dice",
    "contour_samples",
    "point_contour_distance",
    "contour_distances",
    "surface_samples",
    "surface_area",
    "point_surface_distance",
    "surface_distances",
    "combine",
]


@dataclass(frozen=True)
class BoundaryDistances:
    """Symmetric scores of a result boundary A against a true boundary B (units of the coordinates).

    mean: MSD (module docstring); hausdorff: H; mean_to_truth: int_A d(x, B) / |A| (the one-directional
    score); mean_from_truth: int_B d(y, A) / |B|; measure: |A|, truth_measure: |B| (length or area);
    max_to_truth, max_from_truth: the two directed maxima.
    """
    mean: float
    hausdorff: float
    mean_to_truth: float
    mean_from_truth: float
    max_to_truth: float
    max_from_truth: float
    measure: float
    truth_measure: float


def _directed(d_ab, w_a, d_ba, w_b):
    sa, sb = float(np.dot(w_a, d_ab)), float(np.dot(w_b, d_ba))
    la, lb = float(w_a.sum()), float(w_b.sum())
    return BoundaryDistances(mean=(sa + sb) / (la + lb), hausdorff=float(max(d_ab.max(), d_ba.max())),
                             mean_to_truth=sa / la, mean_from_truth=sb / lb, max_to_truth=float(d_ab.max()),
                             max_from_truth=float(d_ba.max()), measure=la, truth_measure=lb)


def combine(parts):
    """The scores of a boundary made of several pieces (e.g. the inner and the outer contour of a ring,
    each matched to its own true contour): MSD over all pieces together, H the largest."""
    parts = list(parts)
    la = sum(p.measure for p in parts)
    lb = sum(p.truth_measure for p in parts)
    sa = sum(p.mean_to_truth * p.measure for p in parts)
    sb = sum(p.mean_from_truth * p.truth_measure for p in parts)
    return BoundaryDistances(mean=(sa + sb) / (la + lb), hausdorff=max(p.hausdorff for p in parts),
                             mean_to_truth=sa / la, mean_from_truth=sb / lb,
                             max_to_truth=max(p.max_to_truth for p in parts),
                             max_from_truth=max(p.max_from_truth for p in parts), measure=la, truth_measure=lb)


# ============================================================================ 2D: closed polygons
def _polygon(points):
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise ValueError(f"a closed contour needs shape (n_points >= 3, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("contour contains NaN or inf")
    return p


def polygon_area(points):
    """Signed enclosed area (shoelace); positive when the points turn counter-clockwise in (x, y)."""
    p = _polygon(points)
    q = np.roll(p, -1, axis=0)
    return float(0.5 * np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def polygon_perimeter(points):
    """Length of the closed polygon."""
    p = _polygon(points)
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def polygon_centroid(points):
    """Centroid (2,) of the region the polygon encloses (needs a nonzero area)."""
    p = _polygon(points)
    q = np.roll(p, -1, axis=0)
    cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    a = 0.5 * cross.sum()
    if a == 0:
        raise ValueError("polygon encloses no area")
    return np.array([np.sum((p[:, 0] + q[:, 0]) * cross), np.sum((p[:, 1] + q[:, 1]) * cross)]) / (6 * a)


def points_in_polygon(points, polygon):
    """(m,) bool: points (m, 2) inside the closed polygon by the even-odd (crossing number) rule."""
    x = np.asarray(points, dtype=float).reshape(-1, 2)
    p = _polygon(polygon)
    q = np.roll(p, -1, axis=0)
    inside = np.zeros(len(x), bool)
    for start in range(0, len(x), 4096):            # bounds the (points, edges) work arrays
        xs = x[start:start + 4096, None, :]
        straddle = (p[None, :, 1] > xs[..., 1]) != (q[None, :, 1] > xs[..., 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            xcross = p[None, :, 0] + (xs[..., 1] - p[None, :, 1]) * (q[None, :, 0] - p[None, :, 0]) \
                / (q[None, :, 1] - p[None, :, 1])
        inside[start:start + 4096] = np.sum(straddle & (xs[..., 0] < xcross), axis=1) % 2 == 1
    return inside


def polygon_mask(shape, polygon):
    """(rows, cols) bool: pixel centres (x = column, y = row) inside the polygon, by the rule of
    :func:`points_in_polygon`, row by row (the edges crossing a row, sorted)."""
    rows, cols = (int(s) for s in shape)
    p = _polygon(polygon)
    q = np.roll(p, -1, axis=0)
    y = np.arange(rows, dtype=float)
    straddle = (p[:, None, 1] > y) != (q[:, None, 1] > y)                     # (edges, rows)
    with np.errstate(divide="ignore", invalid="ignore"):
        xcross = p[:, None, 0] + (y - p[:, None, 1]) * ((q[:, 0] - p[:, 0]) / (q[:, 1] - p[:, 1]))[:, None]
    x = np.arange(cols, dtype=float)
    mask = np.zeros((rows, cols), bool)
    for r in np.flatnonzero(straddle.any(axis=0)):
        xs = np.sort(xcross[straddle[:, r], r])
        mask[r] = (len(xs) - np.searchsorted(xs, x, side="right")) % 2 == 1   # crossings right of x
    return mask


def dice(a, b):
    """Dice overlap 2 |a & b| / (|a| + |b|) of two boolean masks of one shape (1 = identical; 1 when both
    are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    total = int(a.sum()) + int(b.sum())
    return 1.0 if total == 0 else float(2 * np.sum(a & b) / total)


def contour_samples(points, spacing):
    """Arc-length samples of a closed polygon: (samples (m, 2), weights (m,)). Each edge is cut into
    ceil(length / spacing) equal pieces, sampled at their midpoints and weighted by their length, so
    sum(weights) is the perimeter and sum(w f) the midpoint rule for int f ds. The vertices are not
    included (see :func:`contour_distances`)."""
    p = _polygon(points)
    q = np.roll(p, -1, axis=0)
    length = np.linalg.norm(q - p, axis=1)
    k = np.maximum(np.ceil(length / spacing).astype(int), 1)
    edge = np.repeat(np.arange(len(p)), k)
    first = np.repeat(np.cumsum(k) - k, k)
    t = (np.arange(k.sum()) - first + 0.5) / k[edge]
    return p[edge] + t[:, None] * (q - p)[edge], (length / k)[edge]


def _nearest_distance(points, centres, radii, distance, k=16):
    """(m,) smallest distance(point index, simplex index) of each point over all simplices, exactly,
    testing few pairs: the k simplices with the nearest centres first; a simplex whose centre is farther
    than d + its radius (d: the best distance found) cannot be nearer, and points for which one of the
    k tested centres is not that far are finished with a ball query of that radius."""
    tree = cKDTree(centres)
    k = min(k, len(centres))
    dc, jc = tree.query(points, k)
    dc, jc = dc.reshape(len(points), k), jc.reshape(len(points), k)
    i = np.repeat(np.arange(len(points)), k)
    best = distance(i, jc.ravel()).reshape(len(points), k).min(axis=1)
    r_max = float(radii.max())
    open_ = np.flatnonzero(dc[:, -1] <= best + r_max) if k < len(centres) else np.zeros(0, int)
    if len(open_):
        lists = tree.query_ball_point(points[open_], best[open_] + r_max * (1 + 1e-9) + 1e-12)
        counts = np.array([len(c) for c in lists])
        j = np.fromiter(itertools.chain.from_iterable(lists), int, counts.sum())
        d = distance(np.repeat(open_, counts), j)
        best[open_] = np.minimum(best[open_], np.minimum.reduceat(d, np.cumsum(counts) - counts))
    return best


def point_contour_distance(points, polygon):
    """(m,) exact distance of points (m, 2) to the closed polygon's edges."""
    x = np.asarray(points, dtype=float).reshape(-1, 2)
    p = _polygon(polygon)
    q = np.roll(p, -1, axis=0)
    centres = 0.5 * (p + q)
    ab = q - p

    def distance(i, j):
        t = np.clip(np.einsum("ij,ij->i", x[i] - p[j], ab[j]) / np.maximum(np.einsum("ij,ij->i", ab[j], ab[j]), 1e-300),
                    0.0, 1.0)
        return np.linalg.norm(x[i] - p[j] - t[:, None] * ab[j], axis=1)

    return _nearest_distance(x, centres, 0.5 * np.linalg.norm(ab, axis=1), distance)


def contour_distances(contour, truth, spacing=0.25):
    """:class:`BoundaryDistances` of a closed contour (n, 2) against the true closed contour (n', 2),
    each sampled by arc length with pieces of at most ``spacing`` (coordinate units)."""
    xa, wa = contour_samples(contour, spacing)
    xb, wb = contour_samples(truth, spacing)
    d_ab = point_contour_distance(xa, truth)
    d_ba = point_contour_distance(xb, contour)
    # vertices: the maxima of the directed distances may sit at a corner
    va, vb = point_contour_distance(_polygon(contour), truth), point_contour_distance(_polygon(truth), contour)
    s = _directed(d_ab, wa, d_ba, wb)
    return BoundaryDistances(**{**s.__dict__, "hausdorff": float(max(s.hausdorff, va.max(), vb.max())),
                                "max_to_truth": float(max(s.max_to_truth, va.max())),
                                "max_from_truth": float(max(s.max_from_truth, vb.max()))})


# ============================================================================ 3D: triangle surfaces
def _surface(vertices, triangles):
    v = np.asarray(vertices, dtype=float)
    t = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        raise ValueError(f"a surface needs vertices (n, 3) and triangles (m >= 1, 3), got {v.shape}, {t.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("surface vertices contain NaN or inf")
    if t.min() < 0 or t.max() >= len(v):
        raise ValueError("triangle indices out of range")
    return v, t.astype(int)


def surface_area(vertices, triangles):
    """Total area of the triangles."""
    v, t = _surface(vertices, triangles)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def surface_samples(vertices, triangles, spacing):
    """Area samples of a triangle surface: (samples (m, 3), weights (m,)). Each triangle is cut into
    k x k similar sub-triangles, k = ceil(longest edge / spacing), sampled at their centroids and weighted
    by their area (area / k^2), so sum(weights) is the area and sum(w f) the midpoint rule for int f dA."""
    v, t = _surface(vertices, triangles)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    longest = np.max([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                      np.linalg.norm(a - c, axis=1)], axis=0)
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    k = np.maximum(np.ceil(longest / spacing).astype(int), 1)
    pts, wts = [], []
    for kk in np.unique(k):                          # one barycentric pattern per subdivision level
        sel = np.flatnonzero(k == kk)
        i, j = np.meshgrid(np.arange(kk), np.arange(kk), indexing="ij")
        up = i + j <= kk - 1                             # upward sub-triangles (i, j), (i+1, j), (i, j+1)
        down = i + j <= kk - 2                           # downward ones (i+1, j), (i, j+1), (i+1, j+1)
        lam = np.concatenate([np.column_stack([i[up] + 1 / 3, j[up] + 1 / 3]),
                              np.column_stack([i[down] + 2 / 3, j[down] + 2 / 3])]) / kk   # (s, 2): along ab, ac
        p = a[sel, None] + lam[None, :, :1] * (b - a)[sel, None] + lam[None, :, 1:] * (c - a)[sel, None]
        pts.append(p.reshape(-1, 3))
        wts.append(np.repeat(area[sel] / kk ** 2, len(lam)))
    return np.concatenate(pts), np.concatenate(wts)


def _closest_on_triangles(x, a, b, c):
    """(m, 3) closest points of the triangles (a, b, c) (each (m, 3)) to the points x (m, 3)
    (Ericson, Real-Time Collision Detection, 5.1.5: Voronoi regions of vertices, edges and face)."""
    ab, ac, ap, bp, cp = b - a, c - a, x - a, x - b, x - c
    dot = lambda u, w: np.einsum("ij,ij->i", u, w)
    d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        q = a + ab * (vb / denom)[:, None] + ac * (vc / denom)[:, None]                 # face
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        q = np.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[:, None], b + w[:, None] * (c - b), q)  # edge bc
        q = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[:, None], a + (d2 / (d2 - d6))[:, None] * ac, q)  # edge ac
        q = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, q)                                               # vertex c
        q = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[:, None], a + (d1 / (d1 - d3))[:, None] * ab, q)  # edge ab
        q = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, q)                                               # vertex b
        q = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, q)                                                # vertex a
    return q


def point_surface_distance(points, vertices, triangles):
    """(m,) exact distance of points (m, 3) to the triangle surface."""
    x = np.asarray(points, dtype=float).reshape(-1, 3)
    v, t = _surface(vertices, triangles)
    corners = v[t]                                               # (n_triangles, 3 corners, 3)
    centres = corners.mean(axis=1)
    radii = np.linalg.norm(corners - centres[:, None], axis=2).max(axis=1)

    def distance(i, j):
        d = np.empty(len(i))
        for s in range(0, len(i), 200000):                       # bounds the work arrays
            ii, jj = i[s:s + 200000], j[s:s + 200000]
            q = _closest_on_triangles(x[ii], corners[jj, 0], corners[jj, 1], corners[jj, 2])
            d[s:s + 200000] = np.linalg.norm(x[ii] - q, axis=1)
        return d

    return _nearest_distance(x, centres, radii, distance)


def surface_distances(vertices, triangles, truth_vertices, truth_triangles, spacing):
    """:class:`BoundaryDistances` of a triangle surface against the true one, each sampled by area with
    sub-triangles of edge at most ``spacing`` (coordinate units)."""
    v, t = _surface(vertices, triangles)
    vt, tt = _surface(truth_vertices, truth_triangles)
    xa, wa = surface_samples(v, t, spacing)
    xb, wb = surface_samples(vt, tt, spacing)
    d_ab = point_surface_distance(np.vstack([xa, v]), vt, tt)
    d_ba = point_surface_distance(np.vstack([xb, vt]), v, t)
    s = _directed(d_ab[:len(xa)], wa, d_ba[:len(xb)], wb)
    return BoundaryDistances(**{**s.__dict__, "hausdorff": float(max(d_ab.max(), d_ba.max())),
                                "max_to_truth": float(d_ab.max()), "max_from_truth": float(d_ba.max())})
