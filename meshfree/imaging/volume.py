"""3-D images with anisotropic voxels: edge map, gradient vector flow, trilinear sampling, VTK output.

Conventions
-----------
* A volume is a float array ``a[ix, iy, iz]``: axis 0 is x, axis 1 is y,
  axis 2 is z.  It lives on a :class:`Grid` with voxel spacing
  ``spacing = (dx, dy, dz)`` in mm (anisotropic, e.g. ``(1.27, 1.27, 4.86)``)
  and ``origin = (x0, y0, z0)``, the physical position (mm) of the centre of
  voxel ``(0, 0, 0)``.  The centre of voxel ``(ix, iy, iz)`` is
  ``origin + (ix, iy, iz) * spacing``; a physical point ``p`` has the
  continuous index ``(p - origin) / spacing``.
* Points are arrays ``(m, 3)`` of physical coordinates in mm.  Vector fields
  are arrays ``(3, nx, ny, nz)`` whose components are along the physical x, y
  and z directions; derivatives are taken in physical units (per mm) by
  central differences, one-sided at the border (:func:`numpy.gradient` with
  the spacings).
* Flattened volumes use C order of ``a[ix, iy, iz]`` (the z index is the
  fastest), except in the VTK file, where x is the fastest.
* Bad input (wrong number of dimensions, fewer than 2 voxels along an axis,
  NaN or inf, a non-positive spacing, a negative ``sigma`` or ``mu``) raises
  :class:`meshfree.imaging.gvf.GVFError`.

Gradient vector flow
--------------------
For an edge map ``f`` the GVF field ``w`` (Xu & Prince 1998) solves, in
physical units and with homogeneous Neumann conditions on the border,

    mu ∇²w − b (w − ∇f) = 0,   b = |∇f|²,

one scalar equation per component.  ``∇²`` is the 7-point Laplacian with
the spacings whose ghost voxels replicate the border values, as in the 2-D
module :mod:`meshfree.imaging.gvf`.  Both terms carry the unit 1/mm² (``f`` is
dimensionless), so ``mu`` is dimensionless and ``mu = 0.2`` on a 1 mm grid
means what it means on the 2-D pixel grid.
"""

from __future__ import annotations

import base64
import inspect
import math
import os
import re
import secrets
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import ndimage

from .gvf import GVFError

__all__ = [
    "Grid",
    "edge_map",
    "neumann_laplacian",
    "gvf",
    "normalize",
    "sample",
    "add_noise",
    "noise_sigma",
    "write_vti",
    "read_vti",
]

# SciPy renamed the relative tolerance of ``cg`` from ``tol`` to ``rtol`` (1.12) and removed
# ``tol`` (1.14); Debian 12 ships 1.10 (``tol`` only), Debian 13 ships 1.14 (``rtol`` only).
_CG_RTOL = "rtol" if "rtol" in inspect.signature(spla.cg).parameters else "tol"

_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*\Z")


# --------------------------------------------------------------------------- helpers
def _as_volume(a, name="image") -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 3 or min(a.shape) < 2:
        raise GVFError(f"{name} must be a 3-D array with at least 2 voxels per axis, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GVFError(f"{name} contains NaN or inf")
    return a


def _as_spacing(spacing) -> tuple[float, float, float]:
    h = np.asarray(spacing, dtype=float)
    if h.shape != (3,):
        raise GVFError(f"spacing must be (dx, dy, dz), got {spacing!r}")
    if not np.all(np.isfinite(h)) or not np.all(h > 0):
        raise GVFError(f"spacing must be finite and positive, got {spacing!r}")
    return float(h[0]), float(h[1]), float(h[2])


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GVFError(f"points must have shape (m, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise GVFError("points contain NaN or inf")
    return p


def _as_sigma(sigma, name) -> float:
    s = float(sigma)
    if not np.isfinite(s) or s < 0:
        raise GVFError(f"{name} must be finite and >= 0, got {sigma!r}")
    return s


def _gradient(a: np.ndarray, spacing) -> np.ndarray:
    """Physical gradient ``(3, nx, ny, nz)`` by central differences (one-sided at the border)."""
    return np.stack(np.gradient(a, *spacing))


# --------------------------------------------------------------------------- grid
@dataclass(frozen=True)
class Grid:
    """Voxel grid: ``shape = (nx, ny, nz)``, ``spacing`` and ``origin`` in mm.

    ``origin`` is the centre of voxel ``(0, 0, 0)``.  The fields are stored
    as tuples (ints for ``shape``, floats otherwise), so grids compare and
    hash by value.
    """

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        try:
            shape = tuple(int(n) for n in self.shape)
        except (TypeError, ValueError):
            raise GVFError(f"shape must be three integers, got {self.shape!r}") from None
        if len(shape) != 3 or min(shape) < 1:
            raise GVFError(f"shape must be three positive integers, got {self.shape!r}")
        origin = np.asarray(self.origin, dtype=float)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise GVFError(f"origin must be three finite numbers, got {self.origin!r}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "spacing", _as_spacing(self.spacing))
        object.__setattr__(self, "origin", tuple(float(v) for v in origin))

    def index(self, points) -> np.ndarray:
        """Continuous voxel indices ``(points - origin) / spacing`` of points ``(m, 3)``."""
        p = _as_points(points)
        return (p - np.asarray(self.origin)) / np.asarray(self.spacing)

    def points(self) -> np.ndarray:
        """Voxel centres ``(nx*ny*nz, 3)`` in C order of ``a[ix, iy, iz]``."""
        axes = [o + h * np.arange(n) for o, h, n in zip(self.origin, self.spacing, self.shape)]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.column_stack([m.ravel() for m in mesh])

    @classmethod
    def covering(cls, lo, hi, spacing, margin=0.0) -> "Grid":
        """Grid whose voxel centres cover the box ``[lo - margin, hi + margin]``.

        Per axis ``n = ceil(extent / h) + 1`` voxels with
        ``extent = hi - lo + 2 margin``, centred on the box, so the first and
        last voxel centres lie on or outside the box faces.
        """
        lo = np.asarray(lo, dtype=float)
        hi = np.asarray(hi, dtype=float)
        h = np.asarray(_as_spacing(spacing))
        m = float(margin)
        if lo.shape != (3,) or hi.shape != (3,):
            raise GVFError("lo and hi must be three numbers each")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.isfinite(m)):
            raise GVFError("lo, hi and margin must be finite")
        if m < 0 or np.any(hi < lo):
            raise GVFError("need hi >= lo and margin >= 0")
        extent = hi - lo + 2.0 * m
        n = np.array([math.ceil(e / s) + 1 for e, s in zip(extent, h)])
        origin = 0.5 * (lo + hi) - 0.5 * (n - 1) * h
        return cls(tuple(int(v) for v in n), tuple(h), tuple(origin))


# --------------------------------------------------------------------------- edge map
def edge_map(image, spacing, sigma_mm=1.0) -> np.ndarray:
    """Edge map ``f = |∇(G * I)|² / max |∇(G * I)|²`` in [0, 1] of a volume.

    ``G`` is a Gaussian with standard deviation ``sigma_mm`` mm, i.e.
    ``sigma_mm / spacing`` voxels per axis (border mode ``nearest``;
    ``sigma_mm = 0`` = no smoothing); ``∇`` is in physical units.  A constant
    image gives ``f = 0``.
    """
    img = _as_volume(image)
    h = _as_spacing(spacing)
    s = _as_sigma(sigma_mm, "sigma_mm")
    if s > 0:
        img = ndimage.gaussian_filter(img, [s / hk for hk in h], mode="nearest")
    g = _gradient(img, h)
    f = np.einsum("k...,k...->...", g, g)
    fmax = float(f.max())
    if fmax <= 0.0:
        return np.zeros_like(f)
    return f / fmax


# --------------------------------------------------------------------------- GVF
def neumann_laplacian(shape, spacing) -> sp.csr_matrix:
    """Sparse 7-point Laplacian ``L`` with spacings and Neumann border, C order of ``a[ix, iy, iz]``.

    ``L = D_x ⊗ I ⊗ I + I ⊗ D_y ⊗ I + I ⊗ I ⊗ D_z`` with
    ``D_a = tridiag(1, -2, 1) / h_a²`` whose corner entries are ``-1 / h_a²``
    (ghost voxels replicate the border).  ``L`` is symmetric negative
    semi-definite with the constants as null space.
    """
    try:
        n = tuple(int(v) for v in shape)
    except (TypeError, ValueError):
        raise GVFError(f"shape must be three integers, got {shape!r}") from None
    if len(n) != 3 or min(n) < 2:
        raise GVFError(f"shape must be three integers >= 2, got {shape!r}")
    h = _as_spacing(spacing)

    def d1(m, hk):
        main = -2.0 * np.ones(m)
        main[0] = main[-1] = -1.0
        off = np.ones(m - 1)
        return sp.diags([off, main, off], [-1, 0, 1], format="csr") / (hk * hk)

    eye = [sp.identity(m, format="csr") for m in n]
    dx, dy, dz = (d1(m, hk) for m, hk in zip(n, h))
    lap = (sp.kron(sp.kron(dx, eye[1]), eye[2])
           + sp.kron(sp.kron(eye[0], dy), eye[2])
           + sp.kron(sp.kron(eye[0], eye[1]), dz))
    return lap.tocsr()


def gvf(f, spacing, mu=0.2, tol=1e-8, maxiter=2000, x0=None) -> np.ndarray:
    """Steady gradient vector flow ``(3, nx, ny, nz)`` of an edge map ``f`` (nx, ny, nz).

    Solves ``mu ∇²w − b (w − ∇f) = 0``, ``b = |∇f|²``, with Neumann border
    (module docstring), i.e. ``(diag(b) − mu L) w_k = b ∂_k f`` for
    ``k = x, y, z`` with ``L`` from :func:`neumann_laplacian`.  The matrix
    is symmetric positive definite as soon as ``b > 0`` somewhere, because
    ``L`` is negative semi-definite with the constants as its null space and
    ``diag(b)`` is positive on a constant; each component is solved by
    conjugate gradients (relative residual ``tol``, preconditioned by the constant-coefficient operator
    ``mean(b) − mu L`` inverted exactly by cosine transforms, which diagonalise the Neumann Laplacian:
    tens of iterations where the Jacobi preconditioner needs hundreds;
    at most ``maxiter`` iterations) started from ``∂_k f``, or from ``x0`` (3, nx, ny, nz) when given (e.g. the
    field of the previous frame of a sequence: fewer iterations, the same tolerance).  ``b ≡ 0``
    (constant ``f``) gives the zero field.

    Raises :class:`GVFError` for bad input, ``mu <= 0``, a CG solve that does
    not converge (naming the component and its relative residual), or a
    non-finite result.
    """
    # Measured on 75 x 75 x 16 voxels at (1.27, 1.27, 4.86) mm (edge map of a blurred sphere of
    # radius 20 mm, mu = 0.2, tol = 1e-8): with the Jacobi preconditioner 360-410 CG iterations per
    # component, 1.0-1.3 s; with the cosine-transform one (a noisy sphere, tol = 1e-6) 0.28 s on 2 cores
    # (SciPy 1.10, NumPy 1.24).
    f = _as_volume(f, "edge map")
    h = _as_spacing(spacing)
    mu = float(mu)
    if not (np.isfinite(mu) and mu > 0):
        raise GVFError(f"mu must be finite and positive, got {mu!r}")
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0):
        raise GVFError(f"tol must be positive, got {tol!r}")
    maxiter = int(maxiter)
    if maxiter < 1:
        raise GVFError(f"maxiter must be >= 1, got {maxiter!r}")

    if x0 is not None:
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (3,) + f.shape or not np.all(np.isfinite(x0)):
            raise GVFError(f"x0 must be a finite field of shape {(3,) + f.shape}, got {x0.shape}")
    grad = _gradient(f, h)
    b = np.einsum("k...,k...->...", grad, grad)
    if float(b.max()) == 0.0:
        return np.zeros_like(grad)
    bflat = b.ravel()
    # DIA storage: the seven diagonals of the stencil, a faster matrix-vector product than CSR here.
    a = (sp.diags(bflat) - mu * neumann_laplacian(f.shape, h)).todia()
    precond = _dct_preconditioner(f.shape, h, float(bflat.mean()), mu)
    out = np.empty_like(grad)
    for k in range(3):
        gk = grad[k].ravel()
        rhs = bflat * gk
        if not np.any(rhs):                          # SPD matrix, zero right-hand side
            out[k] = 0.0
            continue
        start = gk.copy() if x0 is None else np.array(x0[k], dtype=float).ravel()
        sol, info = spla.cg(a, rhs, x0=start, maxiter=maxiter, M=precond,
                            atol=0.0, **{_CG_RTOL: tol})
        if not np.all(np.isfinite(sol)):
            raise GVFError(f"GVF component {'xyz'[k]}: CG produced non-finite values")
        if info != 0:
            res = float(np.linalg.norm(a @ sol - rhs) / np.linalg.norm(rhs))
            reason = f"did not converge in {maxiter} iterations" if info > 0 else "broke down"
            raise GVFError(f"GVF component {'xyz'[k]}: CG {reason} (relative residual {res:.3g})")
        out[k] = sol.reshape(f.shape)
    return out


def _dct_preconditioner(shape, spacing, c, mu):
    """LinearOperator applying (c I - mu L)^-1 for the Neumann 7-point Laplacian L: the DCT-II diagonalises each
    axis's operator, eigenvalues -4 sin^2(pi k / (2 n)) / h^2 (k = 0 .. n - 1); c > 0 keeps it definite."""
    from scipy import fft
    lam = np.zeros(shape)
    for axis, (n, hk) in enumerate(zip(shape, spacing)):
        e = -4.0 * np.sin(np.pi * np.arange(n) / (2.0 * n)) ** 2 / hk ** 2
        lam = lam + e.reshape([-1 if a == axis else 1 for a in range(3)])
    inv = 1.0 / (c - mu * lam)

    def apply(r):
        r = np.asarray(r).reshape(shape)
        return fft.idctn(fft.dctn(r, type=2, norm="ortho") * inv, type=2, norm="ortho").ravel()
    n = int(np.prod(shape))
    return spla.LinearOperator((n, n), matvec=apply, dtype=float)


def normalize(w) -> np.ndarray:
    """Vector field ``(3, nx, ny, nz)`` divided by its largest vector magnitude (zero stays zero)."""
    w = np.asarray(w, dtype=float)
    if w.ndim != 4 or w.shape[0] != 3:
        raise GVFError(f"vector field must have shape (3, nx, ny, nz), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise GVFError("vector field contains NaN or inf")
    mag = float(np.sqrt(np.einsum("k...,k...->...", w, w)).max(initial=0.0))
    if mag == 0.0:
        return np.zeros_like(w)
    return w / mag


# --------------------------------------------------------------------------- sampling
def sample(field, points, grid) -> np.ndarray:
    """Trilinear interpolation of a volume or vector field at physical points.

    ``field`` is a scalar volume ``(nx, ny, nz)`` (returns ``(m,)``) or a
    vector field ``(3, nx, ny, nz)`` (returns ``(m, 3)``) on ``grid``;
    ``points`` is ``(m, 3)`` in mm.  Outside the grid the border values are
    extended (``mode="nearest"``).  A field linear in ``x, y, z`` is
    reproduced exactly (to rounding) inside the grid.
    """
    if not isinstance(grid, Grid):
        raise GVFError("grid must be a Grid")
    a = np.asarray(field, dtype=float)
    if a.shape == grid.shape:
        comps = [a]
    elif a.ndim == 4 and a.shape[0] == 3 and a.shape[1:] == grid.shape:
        comps = list(a)
    else:
        raise GVFError(f"field shape {a.shape} does not match grid {grid.shape} "
                       "(expected (nx, ny, nz) or (3, nx, ny, nz))")
    if not np.all(np.isfinite(a)):
        raise GVFError("field contains NaN or inf")
    coords = grid.index(points).T
    vals = [ndimage.map_coordinates(c, coords, order=1, mode="nearest") for c in comps]
    if a.ndim == 3:
        return vals[0]
    return np.column_stack(vals)


# --------------------------------------------------------------------------- noise
def add_noise(image, sigma, rng) -> np.ndarray:
    """``image + sigma * rng.standard_normal(image.shape)`` (additive white Gaussian noise).

    ``rng`` is a :class:`numpy.random.Generator` (or a seed for
    :func:`numpy.random.default_rng`); ``sigma >= 0`` is in image intensity units.
    """
    img = _as_volume(image)
    s = _as_sigma(sigma, "sigma")
    rng = np.random.default_rng(rng)
    return img + s * rng.standard_normal(img.shape)


def noise_sigma(signal, snr_db) -> float:
    """Noise standard deviation ``signal / 10**(snr_db / 20)`` for a given SNR in dB.

    ``SNR_dB = 20 log10(S / sigma)`` with ``S`` the tissue intensity
    (an amplitude ratio, not the mean-power ratio of
    :func:`meshfree.imaging.images.add_noise`).
    """
    s = float(signal)
    snr = float(snr_db)
    if not (np.isfinite(s) and s > 0):
        raise GVFError(f"signal must be finite and positive, got {signal!r}")
    if not np.isfinite(snr):
        raise GVFError(f"snr_db must be finite, got {snr_db!r}")
    return s / 10.0 ** (snr / 20.0)


# --------------------------------------------------------------------------- VTK ImageData
def _vtk_numbers(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def write_vti(path, image, grid, name="intensity") -> Path:
    """Write a volume as a VTK XML ImageData file (``.vti``) and return its path.

    One ``PointData`` array ``name`` of type Float32 in ``binary`` format:
    base64 of a UInt32 byte count followed by the little-endian float32 values
    with x fastest (Fortran order of ``a[ix, iy, iz]``).  ``Origin`` and
    ``Spacing`` come from ``grid``.  The file is written to a temporary file
    in the same folder and then moved into place (:func:`os.replace`).
    """
    if not isinstance(grid, Grid):
        raise GVFError("grid must be a Grid")
    img = _as_volume(image)
    if img.shape != grid.shape:
        raise GVFError(f"image shape {img.shape} does not match grid {grid.shape}")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise GVFError(f"array name must be a plain identifier, got {name!r}")
    data = img.astype("<f4").ravel(order="F")
    if not np.all(np.isfinite(data)):
        raise GVFError("image values overflow float32")
    raw = data.tobytes()
    if len(raw) >= 2 ** 32:
        raise GVFError("image too large for a UInt32 header")
    payload = base64.b64encode(np.array([len(raw)], dtype="<u4").tobytes() + raw).decode("ascii")
    nx, ny, nz = grid.shape
    extent = f"0 {nx - 1} 0 {ny - 1} 0 {nz - 1}"
    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="ImageData" version="0.1" byte_order="LittleEndian">\n'
        f'  <ImageData WholeExtent="{extent}" Origin="{_vtk_numbers(grid.origin)}" '
        f'Spacing="{_vtk_numbers(grid.spacing)}">\n'
        f'    <Piece Extent="{extent}">\n'
        f'      <PointData Scalars="{name}">\n'
        f'        <DataArray type="Float32" Name="{name}" NumberOfComponents="1" format="binary">\n'
        f"          {payload}\n"
        "        </DataArray>\n"
        "      </PointData>\n"
        "      <CellData>\n"
        "      </CellData>\n"
        "    </Piece>\n"
        "  </ImageData>\n"
        "</VTKFile>\n"
    )
    path = Path(path)
    # A unique name opened with "x" (not mkstemp) so that the file gets the usual umask permissions.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "x", encoding="ascii", newline="\n") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def read_vti(path) -> tuple[np.ndarray, Grid]:
    """Read a ``.vti`` file as written by :func:`write_vti` → ``(image, grid)``.

    Only that layout is accepted (one uncompressed Float32 point array in
    ``binary`` format with a UInt32 header, little-endian, a single piece);
    anything else raises :class:`GVFError`.  ``image`` is float64.
    """
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise GVFError(f"{path}: not a well-formed XML file ({exc})") from None
    if (root.tag != "VTKFile" or root.get("type") != "ImageData"
            or root.get("byte_order") != "LittleEndian" or root.get("compressor")
            or root.get("header_type", "UInt32") != "UInt32"):
        raise GVFError(f"{path}: not an uncompressed little-endian VTK ImageData file")
    node = root.find("ImageData")
    arr = root.find("ImageData/Piece/PointData/DataArray")
    if node is None or arr is None:
        raise GVFError(f"{path}: no ImageData/Piece/PointData/DataArray element")
    if arr.get("type") != "Float32" or arr.get("format") != "binary" \
            or arr.get("NumberOfComponents", "1") != "1":
        raise GVFError(f"{path}: expected a scalar Float32 array in binary format")
    try:
        ext = [int(v) for v in node.get("WholeExtent", "").split()]
        origin = [float(v) for v in node.get("Origin", "0 0 0").split()]
        spacing = [float(v) for v in node.get("Spacing", "1 1 1").split()]
    except ValueError:
        raise GVFError(f"{path}: malformed WholeExtent, Origin or Spacing") from None
    if len(ext) != 6 or ext[0] != 0 or ext[2] != 0 or ext[4] != 0:
        raise GVFError(f"{path}: WholeExtent must be '0 nx-1 0 ny-1 0 nz-1'")
    grid = Grid((ext[1] + 1, ext[3] + 1, ext[5] + 1), spacing, origin)
    try:
        raw = base64.b64decode("".join((arr.text or "").split()), validate=True)
    except ValueError:
        raise GVFError(f"{path}: DataArray is not valid base64") from None
    count = int(np.prod(grid.shape))
    if len(raw) != 4 + 4 * count or int(np.frombuffer(raw[:4], dtype="<u4")[0]) != 4 * count:
        raise GVFError(f"{path}: DataArray size does not match WholeExtent {grid.shape}")
    data = np.frombuffer(raw[4:], dtype="<f4").astype(float)
    return data.reshape(grid.shape, order="F"), grid
