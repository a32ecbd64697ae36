"""Gradient Vector Flow (Xu & Prince 1998) and a closed parametric snake.

Conventions
-----------
* Images and fields are float arrays of shape ``(rows, cols)`` indexed
  ``a[row, col]``; the grid spacing is 1 pixel in both directions.
* Points are ``(x, y)`` in pixel units with ``x = column`` and ``y = row``; the
  centre of pixel ``a[r, c]`` is the point ``(c, r)``.  Point arrays have shape
  ``(n_points, 2)``.  Vector fields are returned as a pair ``(gx, gy)`` of
  ``(rows, cols)`` arrays: ``gx`` is the x (column, ``axis=1``) component and
  ``gy`` the y (row, ``axis=0``) component.
* Derivatives of images are central differences (one-sided at the border,
  :func:`numpy.gradient`).

Gradient vector flow
--------------------
Given an edge map ``f``, the GVF field ``w = (u, v)`` minimises

    E(w) = ∫∫ mu (|∇u|² + |∇v|²) + |∇f|² |w − ∇f|²  dx dy,

whose Euler–Lagrange equations are

    mu ∇²u − (u − f_x) b = 0,   mu ∇²v − (v − f_y) b = 0,   b = f_x² + f_y²,

with homogeneous Neumann conditions on the image border.  ``∇²`` is the
5-point Laplacian whose ghost nodes replicate the border values, so the
explicit and the steady solver below discretise the same equations.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import ndimage

__all__ = [
    "GVFError",
    "edge_map",
    "gvf",
    "neumann_laplacian",
    "sample",
    "normalize",
    "snake_eigenvalues",
    "resample_closed_contour",
    "evolve_closed_contour",
]


class GVFError(ValueError):
    """Invalid GVF / snake input (NaN data, unstable time step, bad parameters)."""


# --------------------------------------------------------------------------- helpers
def _as_finite_image(a, name="image") -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] < 2 or a.shape[1] < 2:
        raise GVFError(f"{name} must be a 2-D array of shape (rows>=2, cols>=2), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GVFError(f"{name} contains NaN or inf")
    return a


def _grad_xy(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d/dx, d/dy) = (d/dcol, d/drow) by central differences."""
    gy, gx = np.gradient(a)
    return gx, gy


def _laplacian_replicate(a: np.ndarray) -> np.ndarray:
    """5-point Laplacian with replicate (zero-flux Neumann) ghost values."""
    p = np.pad(a, 1, mode="edge")
    return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4.0 * a


# --------------------------------------------------------------------------- edge map
def edge_map(image, sigma=1.0) -> np.ndarray:
    """Edge map ``f = |∇(G_sigma * I)|² / max |∇(G_sigma * I)|²`` in [0, 1].

    ``image`` has shape ``(rows, cols)``; ``sigma`` is the Gaussian standard
    deviation in pixels (``0`` = no smoothing; border mode ``nearest``).  A
    constant image gives ``f = 0``.  Raises :class:`GVFError` on NaN/inf.
    """
    img = _as_finite_image(image)
    if sigma < 0:
        raise GVFError("sigma must be >= 0")
    if sigma > 0:
        img = ndimage.gaussian_filter(img, float(sigma), mode="nearest")
    gx, gy = _grad_xy(img)
    f = gx * gx + gy * gy
    fmax = float(f.max())
    if fmax <= 0.0:
        return np.zeros_like(f)
    return f / fmax


# --------------------------------------------------------------------------- GVF
def neumann_laplacian(shape) -> sp.csr_matrix:
    """Sparse 5-point Laplacian ``L`` (unit spacing) with Neumann border, C order.

    ``(L @ a.ravel()).reshape(shape)`` equals the Laplacian computed with
    replicated ghost values, i.e. ``L = I_rows ⊗ D_cols + D_rows ⊗ I_cols`` with
    ``D_n = tridiag(1, -2, 1)`` whose corner entries are ``-1``.  ``L`` is
    symmetric negative semi-definite with the constants as null space.
    """
    rows, cols = (int(s) for s in shape)

    def d1(n):
        main = -2.0 * np.ones(n)
        main[0] = main[-1] = -1.0
        off = np.ones(n - 1)
        return sp.diags([off, main, off], [-1, 0, 1], format="csr")

    return (sp.kron(sp.identity(rows, format="csr"), d1(cols))
            + sp.kron(d1(rows), sp.identity(cols, format="csr"))).tocsr()


def gvf(f, mu=0.2, *, method="steady", iterations=None, dt=1.0, tol=0.0):
    """Gradient vector flow of an edge map ``f`` (rows, cols) → ``(gx, gy)``.

    Solves ``mu ∇²u − b (u − f_x) = 0`` (and likewise ``v`` with ``f_y``),
    ``b = f_x² + f_y²``, with Neumann border (see module docstring).

    method="steady"
        Direct sparse solve of ``(mu L − diag(b)) u = −b f_x`` (and ``f_y``);
        the SPD matrix ``b + (−mu L)`` is LU-factorised once and reused for
        both components.  ``iterations``, ``dt`` and ``tol`` are ignored.
    method="explicit"
        Xu & Prince's explicit scheme, starting from ``u⁰ = f_x``:
        ``uⁿ⁺¹ = uⁿ + dt (mu ∇²uⁿ − b (uⁿ − f_x))``.  Requires the CFL
        condition ``r = mu dt ≤ 1/4`` (Xu & Prince 1998, eq. 16, unit spacing),
        otherwise :class:`GVFError` is raised.  Eq. 16 neglects the reaction
        term; the von Neumann / Gershgorin bound of the full iteration matrix
        ``I + dt (mu L − diag b)`` is ``dt (8 mu + max b) ≤ 2``, which is also
        enforced (so ``r = 1/4`` exactly is only accepted where ``b ≡ 0``; with
        ``f`` in [0, 1], ``dt = 1, mu = 0.2`` is safe).  Runs ``iterations`` steps
        (default 80, as in the paper's U-shape example) or stops earlier once
        ``max |uⁿ⁺¹ − uⁿ|, |vⁿ⁺¹ − vⁿ| ≤ tol`` (``tol = 0`` disables).

    Raises :class:`GVFError` for NaN/inf input, ``mu <= 0``, an unknown method,
    an unstable time step, or a non-finite iterate.  A constant ``f`` gives a
    zero field.
    """
    f = _as_finite_image(f, "edge map")
    if not mu > 0:
        raise GVFError(f"mu must be positive, got {mu!r}")
    fx, fy = _grad_xy(f)
    b = fx * fx + fy * fy

    if method == "steady":
        if float(b.max()) == 0.0:
            return np.zeros_like(f), np.zeros_like(f)
        # −(mu L − diag b) = diag b − mu L is symmetric positive definite:
        # irreducibly diagonally dominant on the connected grid with b ≥ 0, b ≢ 0.
        a = (sp.diags(b.ravel()) - mu * neumann_laplacian(f.shape)).tocsc()
        rhs = np.column_stack([(b * fx).ravel(), (b * fy).ravel()])
        lu = spla.splu(a)
        sol = lu.solve(rhs)
        if not np.all(np.isfinite(sol)):
            raise GVFError("steady GVF solve produced non-finite values")
        return sol[:, 0].reshape(f.shape), sol[:, 1].reshape(f.shape)

    if method != "explicit":
        raise GVFError(f"unknown method {method!r}; use 'steady' or 'explicit'")
    if not dt > 0:
        raise GVFError(f"dt must be positive, got {dt!r}")
    r = mu * dt
    if r > 0.25:
        raise GVFError(f"explicit GVF unstable: mu*dt = {r:g} > 1/4 (Xu & Prince eq. 16)")
    bmax = float(b.max())
    if dt * (8.0 * mu + bmax) > 2.0:
        raise GVFError(f"explicit GVF unstable: dt*(8*mu + max b) = {dt * (8 * mu + bmax):g} > 2 "
                       "(reaction term b = |grad f|^2 included)")
    n_iter = 80 if iterations is None else int(iterations)
    if n_iter < 0:
        raise GVFError("iterations must be >= 0")
    u, v = fx.copy(), fy.copy()
    bfx, bfy = b * fx, b * fy
    for _ in range(n_iter):
        du = dt * (mu * _laplacian_replicate(u) - b * u + bfx)
        dv = dt * (mu * _laplacian_replicate(v) - b * v + bfy)
        u += du
        v += dv
        change = max(float(np.abs(du).max()), float(np.abs(dv).max()))
        if not np.isfinite(change):
            raise GVFError("explicit GVF iteration diverged (non-finite values)")
        if change <= tol:
            break
    return u, v


# --------------------------------------------------------------------------- sampling
def sample(field_x, field_y, points) -> np.ndarray:
    """Bilinear interpolation of the vector field ``(field_x, field_y)`` at ``points``.

    ``field_x``, ``field_y``: ``(rows, cols)``; ``points``: ``(n_points, 2)``
    as ``(x, y)`` with the pixel centre of ``a[r, c]`` at ``(c, r)``.  Points
    outside the image are first clamped to the border rectangle
    ``[0, cols-1] × [0, rows-1]`` (so the nearest border value is used).
    Returns ``(n_points, 2)``: column 0 from ``field_x``, column 1 from
    ``field_y``.  A field linear in x and y is reproduced exactly (to rounding).
    """
    fxa = np.asarray(field_x, dtype=float)
    fya = np.asarray(field_y, dtype=float)
    if fxa.shape != fya.shape or fxa.ndim != 2 or min(fxa.shape) < 2:
        raise GVFError("field_x and field_y must be equal 2-D arrays of at least (2, 2)")
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise GVFError(f"points must have shape (n_points, 2), got {pts.shape}")
    rows, cols = fxa.shape
    x = np.clip(pts[:, 0], 0.0, cols - 1.0)
    y = np.clip(pts[:, 1], 0.0, rows - 1.0)
    c0 = np.minimum(np.floor(x).astype(np.intp), cols - 2)
    r0 = np.minimum(np.floor(y).astype(np.intp), rows - 2)
    wx = x - c0
    wy = y - r0
    out = np.empty((pts.shape[0], 2))
    for k, a in enumerate((fxa, fya)):
        out[:, k] = ((1 - wy) * ((1 - wx) * a[r0, c0] + wx * a[r0, c0 + 1])
                     + wy * ((1 - wx) * a[r0 + 1, c0] + wx * a[r0 + 1, c0 + 1]))
    return out


def normalize(gx, gy, eps=1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors ``(gx, gy) / |(gx, gy)|`` where the magnitude exceeds ``eps``, else 0."""
    gx = np.asarray(gx, dtype=float)
    gy = np.asarray(gy, dtype=float)
    mag = np.hypot(gx, gy)
    ok = mag > eps
    safe = np.where(ok, mag, 1.0)
    return np.where(ok, gx / safe, 0.0), np.where(ok, gy / safe, 0.0)


# --------------------------------------------------------------------------- snake
def snake_eigenvalues(n_points, alpha, beta, tau) -> np.ndarray:
    """Eigenvalues of the circulant matrix ``I + tau A`` of a closed snake.

    ``A`` is the pentadiagonal circulant discretisation (unit parameter step)
    of ``−alpha X'' + beta X''''``, row ``i``:
    ``beta, −alpha − 4 beta, 2 alpha + 6 beta, −alpha − 4 beta, beta`` at
    ``i−2 … i+2`` (indices mod n).  Its DFT eigenvalues are
    ``1 + tau (alpha s_k + beta s_k²)``, ``s_k = 2 − 2 cos(2 pi k / n)``.
    """
    k = np.arange(int(n_points))
    s = 2.0 - 2.0 * np.cos(2.0 * np.pi * k / int(n_points))
    return 1.0 + tau * (alpha * s + beta * s * s)


def resample_closed_contour(points, n_points=None) -> np.ndarray:
    """Resample a closed polygon ``(n, 2)`` to ``n_points`` points equally spaced in arc length.

    The polygon is linearly interpolated (last point joined to the first); the
    first output point coincides with the first input point.  Consecutive
    duplicate points are tolerated.  ``n_points`` defaults to ``n``.
    """
    p = np.asarray(points, dtype=float)
    m = p.shape[0] if n_points is None else int(n_points)
    closed = np.vstack([p, p[:1]])
    seg = np.sqrt((np.diff(closed, axis=0) ** 2).sum(axis=1))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0.0:
        return np.repeat(p[:1], m, axis=0)
    keep = np.concatenate([[True], seg > 0.0])  # strictly increasing abscissae
    t = s[-1] * np.arange(m) / m
    return np.column_stack([np.interp(t, s[keep], closed[keep, 0]),
                            np.interp(t, s[keep], closed[keep, 1])])


def evolve_closed_contour(points, force_x, force_y, alpha, beta, tau, iterations, tol, *,
                          resample_every=0):
    """Evolve a closed parametric snake (Kass et al. 1988) in an external force field.

    Semi-implicit update (Xu & Prince 1998, eqs. 19–20 style):

        (I + tau A) Xᵗ = Xᵗ⁻¹ + tau F(Xᵗ⁻¹),

    with ``A`` the circulant elasticity (``alpha``) / rigidity (``beta``) matrix
    of :func:`snake_eigenvalues` (solved exactly by FFT, O(n log n)) and
    ``F`` the external force ``(force_x, force_y)`` (each ``(rows, cols)``)
    sampled bilinearly at the points (:func:`sample`).  Scale the force arrays
    to set the external-force weight.  After every step the points are clamped
    to the image rectangle ``[0, cols-1] × [0, rows-1]``.  If
    ``resample_every = k > 0`` the contour is re-spaced uniformly in arc length
    (:func:`resample_closed_contour`, same number of points) every ``k`` steps
    — the dynamic reparametrisation Xu & Prince use to keep points from
    clumping where the force is tangential; ``0`` (default) never resamples.

    Parameters
    ----------
    points : (n_points, 2) initial contour ``(x, y)``, consecutive points
        connected and the last joined to the first (n_points >= 5).
    alpha, beta : >= 0; tau : > 0 time step; iterations : maximum steps.
    tol : stop when ``max_i |Xᵗ_i − Xᵗ⁻¹_i| < tol`` (pixels); ``0`` disables.

    Returns
    -------
    (points, n_iterations, converged) : final ``(n_points, 2)`` array, number
    of steps taken, and whether the tolerance was met.
    """
    x = np.array(points, dtype=float)
    if x.ndim != 2 or x.shape[1] != 2 or x.shape[0] < 5:
        raise GVFError(f"points must have shape (n_points>=5, 2), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise GVFError("points contain NaN or inf")
    if alpha < 0 or beta < 0 or not tau > 0:
        raise GVFError("need alpha >= 0, beta >= 0, tau > 0")
    fxa = _as_finite_image(force_x, "force_x")
    fya = _as_finite_image(force_y, "force_y")
    if fxa.shape != fya.shape:
        raise GVFError("force_x and force_y must have the same shape")
    rows, cols = fxa.shape
    lam = snake_eigenvalues(x.shape[0], alpha, beta, tau)[:, None]
    lo = np.array([0.0, 0.0])
    hi = np.array([cols - 1.0, rows - 1.0])
    n_done = 0
    converged = False
    for _ in range(int(iterations)):
        rhs = x + tau * sample(fxa, fya, x)
        new = np.fft.ifft(np.fft.fft(rhs, axis=0) / lam, axis=0).real
        np.clip(new, lo, hi, out=new)
        if resample_every and (n_done + 1) % int(resample_every) == 0:
            new = resample_closed_contour(new)
        step = float(np.sqrt(((new - x) ** 2).sum(axis=1)).max())
        x = new
        n_done += 1
        if step < tol:
            converged = True
            break
    return x, n_done, converged
