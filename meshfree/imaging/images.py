"""Seeded synthetic test images with known ground-truth contours.

Conventions (shared with :mod:`meshfree.imaging.gvf`)
---------------------------------------------
* An image is a float array of shape ``(rows, cols)``, indexed ``image[row, col]``.
* A point is ``(x, y)`` in pixel units with ``x = column`` and ``y = row``; the
  centre of pixel ``image[r, c]`` is the point ``(c, r)``.  Point arrays have
  shape ``(n_points, 2)``.  Because ``y`` grows downwards, a positive angle
  ``theta = atan2(y - cy, x - cx)`` turns clockwise on screen.
* Objects are bright (1.0) on a dark background (0.0).  Region membership is
  evaluated on a ``supersample x supersample`` sub-pixel grid (partial-volume
  anti-aliasing), so the ideal boundary is the 0.5 level set of the unblurred
  image to sub-pixel accuracy; edges are then blurred with
  :func:`scipy.ndimage.gaussian_filter` (standard deviation ``blur_sigma``
  pixels; ``0`` disables blurring).  Symmetric Gaussian blur keeps straight
  edges at the 0.5 level and shifts a curved edge of radius R only by
  ``O(blur_sigma**2 / R)``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy import ndimage

__all__ = [
    "annulus_image",
    "ring_image_from_radius_function",
    "u_shape_image",
    "u_shape_concavity_bottom",
    "add_noise",
    "measured_snr_db",
    "true_contours",
    "radial_contour",
]

RadiusFunction = Callable[[np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- helpers
def _check_shape(shape) -> tuple[int, int]:
    rows, cols = (int(s) for s in shape)
    if rows < 2 or cols < 2:
        raise ValueError(f"image shape must be at least (2, 2), got {shape!r}")
    return rows, cols


def _render(shape, inside: Callable[[np.ndarray, np.ndarray], np.ndarray],
            blur_sigma: float, supersample: int) -> np.ndarray:
    """Area fraction of each pixel where ``inside(x, y)`` holds, then Gaussian blur.

    ``inside`` receives broadcastable coordinate arrays ``x`` (columns) and
    ``y`` (rows) in pixel units and returns a boolean array.
    """
    rows, cols = _check_shape(shape)
    s = int(supersample)
    if s < 1:
        raise ValueError("supersample must be >= 1")
    if not blur_sigma >= 0 or not np.isfinite(blur_sigma):            # NaN too
        raise ValueError(f"blur_sigma must be finite and >= 0, got {blur_sigma!r}")
    # sub-pixel sample offsets, centred in each pixel [i - 1/2, i + 1/2]
    off = (np.arange(s) + 0.5) / s - 0.5
    y = (np.arange(rows)[:, None] + off[None, :]).reshape(-1, 1)   # (rows*s, 1)
    x = (np.arange(cols)[:, None] + off[None, :]).reshape(1, -1)   # (1, cols*s)
    mask = np.asarray(inside(x, y), dtype=float)
    mask = np.broadcast_to(mask, (rows * s, cols * s))
    img = mask.reshape(rows, s, cols, s).mean(axis=(1, 3))
    if blur_sigma > 0:
        img = ndimage.gaussian_filter(img, float(blur_sigma), mode="nearest")
    return img


def _elliptic_radius(x, y, center, ellipse, angle):
    """Scaled radius rho = sqrt((x'/a)^2 + (y'/b)^2) in the frame rotated by ``angle``."""
    cx, cy = (float(c) for c in center)
    a, b = (float(e) for e in ellipse)
    if a <= 0 or b <= 0:
        raise ValueError("ellipse scale factors must be positive")
    dx, dy = x - cx, y - cy
    c, s = np.cos(angle), np.sin(angle)
    xr = c * dx + s * dy
    yr = -s * dx + c * dy
    return np.sqrt((xr / a) ** 2 + (yr / b) ** 2)


# --------------------------------------------------------------------------- rings
def annulus_image(shape, center, inner_radius, outer_radius, blur_sigma=1.5, *,
                  ellipse=(1.0, 1.0), angle=0.0, supersample=4) -> np.ndarray:
    """Bright (elliptic) ring on a dark background, shape ``(rows, cols)``.

    A point ``(x, y)`` is inside the ring when
    ``inner_radius <= rho <= outer_radius`` with
    ``rho = sqrt((x'/a)**2 + (y'/b)**2)``, where ``(x', y')`` is ``(x, y) - center``
    rotated by ``-angle`` (radians, measured from the +x/column axis towards +y)
    and ``(a, b) = ellipse`` are axis scale factors.  So the outer boundary is
    an ellipse with semi-axes ``outer_radius * a`` (along the rotated x axis)
    and ``outer_radius * b``.  ``inner_radius = 0`` gives a filled disk/ellipse.

    Parameters
    ----------
    shape : (rows, cols)
    center : (x, y) in pixel units (x = column, y = row).
    inner_radius, outer_radius : float, ``0 <= inner < outer``.
    blur_sigma : Gaussian blur standard deviation in pixels (0 = none).
    ellipse, angle : see above.
    supersample : sub-pixel samples per axis for partial-volume anti-aliasing.
    """
    if not 0.0 <= inner_radius < outer_radius:
        raise ValueError("need 0 <= inner_radius < outer_radius")

    def inside(x, y):
        rho = _elliptic_radius(x, y, center, ellipse, angle)
        return (rho >= inner_radius) & (rho <= outer_radius)

    return _render(shape, inside, blur_sigma, supersample)


def ring_image_from_radius_function(shape, center, r_in: RadiusFunction,
                                    r_out: RadiusFunction, blur_sigma=1.5, *,
                                    supersample=4) -> np.ndarray:
    """Bright star-shaped (possibly non-convex) ring, shape ``(rows, cols)``.

    With polar coordinates about ``center = (x, y)``,
    ``r = |p - center|`` and ``theta = atan2(y - cy, x - cx)`` in ``(-pi, pi]``,
    a point is inside when ``r_in(theta) <= r <= r_out(theta)``.  ``r_in`` and
    ``r_out`` are vectorised callables of ``theta`` (radians) returning radii in
    pixels, e.g. ``lambda t: 20 + 4 * np.cos(3 * t)`` for a non-convex
    trefoil; they should be 2*pi periodic.  ``r_in`` returning 0 gives a filled
    star-shaped region.
    """
    cx, cy = (float(c) for c in center)

    def inside(x, y):
        dx, dy = x - cx, y - cy
        r = np.hypot(dx, dy)
        theta = np.arctan2(dy, dx)
        lo = np.asarray(r_in(theta), dtype=float)
        hi = np.asarray(r_out(theta), dtype=float)
        return (r >= lo) & (r <= hi)

    return _render(shape, inside, blur_sigma, supersample)


def radial_contour(center, radius: RadiusFunction, n_points=720) -> np.ndarray:
    """Dense closed contour ``(n_points, 2)`` of ``r = radius(theta)`` about ``center``.

    Points are ``(cx + r cos t, cy + r sin t)`` for ``t = 2*pi*k/n_points``
    (no repeated end point), in the same angle convention as
    :func:`ring_image_from_radius_function`.  ``theta`` passed to ``radius`` is
    wrapped to ``(-pi, pi]`` like in the image generator.
    """
    cx, cy = (float(c) for c in center)
    t = 2.0 * np.pi * np.arange(int(n_points)) / int(n_points)
    tw = np.arctan2(np.sin(t), np.cos(t))
    r = np.broadcast_to(np.asarray(radius(tw), dtype=float), t.shape)
    return np.column_stack([cx + r * np.cos(t), cy + r * np.sin(t)])


def true_contours(center, inner_radius, outer_radius, *, ellipse=(1.0, 1.0),
                  angle=0.0, n_points=720) -> tuple[np.ndarray, np.ndarray]:
    """True inner and outer boundaries of :func:`annulus_image` (same arguments).

    Returns ``(inner, outer)``, each a closed contour of shape ``(n_points, 2)``
    (x, y), no repeated end point: ``R * (a cos t, b sin t)`` rotated by
    ``angle`` and shifted by ``center``.  For ``inner_radius = 0`` the inner
    contour degenerates to ``n_points`` copies of the centre.
    """
    cx, cy = (float(c) for c in center)
    a, b = (float(e) for e in ellipse)
    t = 2.0 * np.pi * np.arange(int(n_points)) / int(n_points)
    c, s = np.cos(angle), np.sin(angle)

    def contour(radius):
        xr = radius * a * np.cos(t)
        yr = radius * b * np.sin(t)
        return np.column_stack([cx + c * xr - s * yr, cy + s * xr + c * yr])

    return contour(float(inner_radius)), contour(float(outer_radius))


# --------------------------------------------------------------------------- U shape
def _u_geometry(shape):
    """Outer box and slot of the U, as (x0, x1, y0, y1) in pixel units."""
    rows, cols = _check_shape(shape)
    sx, sy = cols / 64.0, rows / 64.0
    outer = (14.0 * sx, 50.0 * sx, 14.0 * sy, 50.0 * sy)
    slot = (27.0 * sx, 37.0 * sx, 14.0 * sy - 1.0, 42.0 * sy)  # open at the top
    return outer, slot


def u_shape_image(shape=(64, 64), blur_sigma=1.0, *, supersample=4) -> np.ndarray:
    """U-shaped bright object with a deep narrow concavity (Xu & Prince 1998 test).

    For the default ``(64, 64)`` image the object is the square
    ``14 <= x, y <= 50`` minus the slot ``27 <= x <= 37, y <= 42`` that opens
    towards the top (small y): walls 13 px thick, slot 10 px wide and 28 px
    deep.  Other shapes scale these numbers by ``cols/64`` (x) and ``rows/64``
    (y).  The bottom of the concavity is given by
    :func:`u_shape_concavity_bottom`.  Returns ``(rows, cols)`` in [0, 1].
    """
    (ox0, ox1, oy0, oy1), (sx0, sx1, sy0, sy1) = _u_geometry(shape)

    def inside(x, y):
        box = (x >= ox0) & (x <= ox1) & (y >= oy0) & (y <= oy1)
        slot = (x >= sx0) & (x <= sx1) & (y >= sy0) & (y <= sy1)
        return box & ~slot

    return _render(shape, inside, blur_sigma, supersample)


def u_shape_concavity_bottom(shape=(64, 64)) -> np.ndarray:
    """Point ``(x, y)`` at the middle of the concavity floor of :func:`u_shape_image`.

    ``(32.0, 42.0)`` for the default ``(64, 64)`` image.
    """
    _, (sx0, sx1, _, sy1) = _u_geometry(shape)
    return np.array([0.5 * (sx0 + sx1), sy1])


# --------------------------------------------------------------------------- noise
def add_noise(image, snr_db, rng) -> np.ndarray:
    """Return ``image + n`` with i.i.d. Gaussian noise ``n ~ N(0, sigma**2)``.

    The signal-to-noise ratio is defined on the *clean* input image:
    ``SNR_dB = 10 log10(mean(image**2) / sigma**2)``, hence
    ``sigma = sqrt(mean(image**2) / 10**(snr_db / 10))``.  ``rng`` is a
    :class:`numpy.random.Generator` (an integer seed is also accepted and
    passed to :func:`numpy.random.default_rng`).  The input is not modified;
    the result has the input's shape and is float64.
    """
    img = np.asarray(image, dtype=float)
    if not np.all(np.isfinite(img)):
        raise ValueError("image contains NaN or inf")
    power = float(np.mean(img ** 2))
    if power == 0.0:
        raise ValueError("SNR is undefined for an all-zero image")
    sigma = np.sqrt(power / 10.0 ** (float(snr_db) / 10.0))
    gen = np.random.default_rng(rng)
    return img + gen.normal(0.0, sigma, size=img.shape)


def measured_snr_db(clean, noisy) -> float:
    """Empirical SNR ``10 log10(mean(clean**2) / mean((noisy - clean)**2))`` in dB."""
    clean = np.asarray(clean, dtype=float)
    noise = np.asarray(noisy, dtype=float) - clean
    return float(10.0 * np.log10(np.mean(clean ** 2) / np.mean(noise ** 2)))
