"""The synthetic image sequence: the true myocardium of each frame rendered on the paper's voxel grid.

Intensity model: myocardium ``image.myocardium`` (bright), blood pool ``image.blood`` and background
``image.background`` (dark). A voxel's value is the mean over ``image.supersample`` sample points spread
evenly over the voxel (partial volume). A sample point x belongs to the myocardium of frame k when its
reference point X = x - u_k(X) (the truth's inverse map) lies in the reference shell: transmural coordinate
in [0, 1] and z <= base plane; it is blood when it lies below the base in the cavity (t < 0). Voxels whose
centre is farther than two half-diagonals from the reference shell's boundary (measured by its transmural
distance) are uniform and take the centre's class without supersampling.

Noise: Gaussian, sd sigma = (myocardium - blood) / 10^(SNR/20), i.e. SNR = 20 log10(contrast / sigma),
the tissue-contrast definition of MR imaging. It does not depend on the field of view. (The 2D snake study
defines SNR from the mean image power instead; over this mostly dark field of view that definition would
give a much smaller noise at the same dB: images.csv lists both.)
"""

import numpy as np

from meshfree.errors import NumericalError

from meshfree.imaging import volume


def image_grid(cfg, truth):
    """The paper's voxel grid (shape, spacing), centred on the shell's bounding box."""
    im = cfg["image"]
    shape, spacing = tuple(im["shape"]), tuple(float(s) for s in im["spacing"])
    lo, hi = truth.geometry.bbox
    centre = 0.5 * (lo + hi)
    origin = centre - 0.5 * (np.array(shape) - 1) * np.array(spacing)
    return volume.Grid(shape, spacing, tuple(origin.tolist()))


INVERSE_TOL = 1e-5          # mm: the inverse map's last step where a point's class is decided


def _classes(truth, k, x):
    """Intensity class of points x at frame k: 0 background, 1 blood, 2 myocardium; a signed transmural
    distance (mm, > 0 in the myocardium) of their reference points and their distance to the base plane.
    NumericalError when the inverse map has not converged at a point within 1 mm of the shell's boundary."""
    g = truth.geometry
    X, step = truth.inverse(x, k, tol=INVERSE_TOL)
    t = g.transmural_coordinate(X)
    wall = g.epi_axes[0] - g.endo_axes[0]
    below = X[:, 2] <= g.base_z
    myo = below & (t >= 0) & (t <= 1)
    blood = below & (t < 0)
    cls = np.where(myo, 2, np.where(blood, 1, 0))
    depth = np.minimum(np.minimum(t, 1 - t) * wall, g.base_z - X[:, 2])
    base = np.abs(g.base_z - X[:, 2])
    open_ = step >= INVERSE_TOL
    near = open_ & ((np.abs(depth) < 1.0 + step) | ((base < 1.0 + step) & (t < 1)))
    if near.any():
        raise NumericalError(f"the inverse map of frame {k + 1} did not converge at {int(near.sum())} points near "
                           f"the wall (largest last step {step[near].max():.2e} mm)")
    return cls, depth, base


def render(cfg, truth, grid, k):
    """The clean image (nx, ny, nz) of frame k (0-based)."""
    im = cfg["image"]
    level = np.array([im["background"], im["blood"], im["myocardium"]], dtype=float)
    centres = grid.points()
    cls, depth, base = _classes(truth, k, centres)
    value = level[cls]
    half_diagonal = 0.5 * float(np.linalg.norm(grid.spacing))
    # uniform far from the wall; near it (or near the cavity's and the base's edges) supersample
    edge = np.abs(depth) < 2.0 * half_diagonal
    edge |= base < 2.0 * half_diagonal
    idx = np.flatnonzero(edge)
    n = [int(s) for s in im["supersample"]]
    offsets = np.stack(np.meshgrid(*[(np.arange(m) + 0.5) / m - 0.5 for m in n], indexing="ij"), -1).reshape(-1, 3)
    offsets = offsets * np.array(grid.spacing)
    for s in range(0, len(idx), 20000):
        chunk = idx[s:s + 20000]
        pts = (centres[chunk, None, :] + offsets[None]).reshape(-1, 3)
        sub = _classes(truth, k, pts)[0]
        value[chunk] = level[sub].reshape(len(chunk), -1).mean(1)
    return value.reshape(grid.shape)


def noisy(cfg, clean, snr_db, rng):
    """The clean image plus Gaussian noise at ``snr_db`` (module docstring); returns (image, sigma)."""
    im = cfg["image"]
    sigma = volume.noise_sigma(im["myocardium"] - im["blood"], snr_db)
    return volume.add_noise(clean, sigma, rng), sigma
