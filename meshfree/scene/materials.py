"""Linear elastic material laws shared by both backends (paper Eq. 26-32).

Voigt order and strain convention, used everywhere in the code base:

* 3D: ``[xx, yy, zz, xy, yz, zx]`` (the order of the strain operator in Eq. 17),
* 2D: ``[xx, yy, xy]`` (Eq. 15),

with *engineering* shear strains (gamma_xy = 2 eps_xy), so that sigma = c @ eps and the strain
energy density is eps . c eps / 2. All moduli are in the scene's stress unit.

Transverse isotropy (Eq. 27): the fibre lies along the local x axis. The printed Eq. 27 is garbled; it
is read as the standard compliance matrix with diagonal 1/E_f, 1/E_cf, 1/E_cf, 1/G, 1/G (the two shears
that involve the fibre axis, xy and zx) and 2(1+nu)/E_cf (the transverse shear in the yz plane), and
off-diagonals -nu/E_f (fibre-cross) and -nu/E_cf (cross-cross). G defaults to the paper's
E_f / (2(1+nu)); it can be given explicitly as ``shear_modulus``. c0 is the inverse.

Rotation (Eq. 28-32): the paper writes c = T^-1 c0 R T R^-1 with the stress transformation T and the
tensor/engineering strain conversion R. We rotate the fourth-order tensor directly with the rotation
Q = Rz(theta) Ry(-phi), whose first column is the fibre direction
(cos phi cos theta, cos phi sin theta, sin phi); tests check this against the literal Eq. 28-31 for the
in-plane angle. 2D reductions: plane strain keeps the (xx, yy, xy) block of the rotated 3D stiffness;
plane stress inverts the (xx, yy, xy) block of the rotated 3D compliance.
"""

import numpy as np

from ..errors import SceneError


VOIGT_3D = ((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (2, 0))
PLANE_INDEX = [0, 1, 3]  # xx, yy, xy inside the 3D Voigt order


def n_voigt(dim):
    return 3 if dim == 2 else 6


def isotropic_3d(E, nu):
    """6x6 isotropic stiffness (engineering shear)."""
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    c = np.zeros((6, 6))
    c[:3, :3] = lam
    c[range(3), range(3)] = lam + 2 * mu
    c[range(3, 6), range(3, 6)] = mu
    return c


def transversely_isotropic_compliance(E_fiber, E_cross, nu, shear_modulus=None):
    """6x6 compliance of Eq. 27 with the fibre along local x (see the module docstring)."""
    G = E_fiber / (2 * (1 + nu)) if shear_modulus is None else shear_modulus
    s = np.zeros((6, 6))
    s[0, 0] = 1 / E_fiber
    s[1, 1] = s[2, 2] = 1 / E_cross
    s[0, 1] = s[1, 0] = s[0, 2] = s[2, 0] = -nu / E_fiber
    s[1, 2] = s[2, 1] = -nu / E_cross
    s[3, 3] = s[5, 5] = 1 / G        # xy and zx: shear in planes containing the fibre
    s[4, 4] = 2 * (1 + nu) / E_cross  # yz: transverse shear
    return s


def transversely_isotropic_3d(E_fiber, E_cross, nu, shear_modulus=None):
    """c0 of Eq. 27: the inverse of the transversely isotropic compliance."""
    return np.linalg.inv(transversely_isotropic_compliance(E_fiber, E_cross, nu, shear_modulus))


def fiber_rotation(theta, phi=0.0):
    """Rotation matrices Q (n, 3, 3) whose first column is the fibre direction; angles in radians."""
    theta = np.atleast_1d(np.asarray(theta, dtype=float))
    phi = np.broadcast_to(np.asarray(phi, dtype=float), theta.shape)
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    n = theta.size
    rz = np.zeros((n, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = ct, -st, st, ct, 1.0
    ry = np.zeros((n, 3, 3))  # Ry(-phi)
    ry[:, 0, 0], ry[:, 0, 2], ry[:, 2, 0], ry[:, 2, 2], ry[:, 1, 1] = cp, -sp, sp, cp, 1.0
    return rz @ ry


def direction_angles(directions):
    """(azimuth theta, elevation phi) in degrees (n, 2) of unit directions (n, 3): the angles whose
    :func:`fiber_rotation` has the direction as its first column, (cos phi cos theta, cos phi sin theta,
    sin phi); phi in [-90, 90]. A transversely isotropic stiffness depends only on this column (the
    material is isotropic about the fibre), so a direction field becomes an angle field without loss."""
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=1)[:, None]
    return np.rad2deg(np.stack([np.arctan2(d[:, 1], d[:, 0]), np.arcsin(np.clip(d[:, 2], -1.0, 1.0))], 1))


def _voigt_to_tensor(c):
    t = np.zeros(c.shape[:-2] + (3, 3, 3, 3))
    for a, (i, j) in enumerate(VOIGT_3D):
        for b, (k, l) in enumerate(VOIGT_3D):
            v = c[..., a, b]
            for (p, q) in {(i, j), (j, i)}:
                for (r, s) in {(k, l), (l, k)}:
                    t[..., p, q, r, s] = v
    return t


def _tensor_to_voigt(t):
    c = np.zeros(t.shape[:-4] + (6, 6))
    for a, (i, j) in enumerate(VOIGT_3D):
        for b, (k, l) in enumerate(VOIGT_3D):
            c[..., a, b] = t[..., i, j, k, l]
    return c


def rotate_stiffness(c0, theta, phi=0.0):
    """Rotate a local 6x6 stiffness to global axes, batched over angles: returns (n, 6, 6)."""
    q = fiber_rotation(theta, phi)
    t = _voigt_to_tensor(np.asarray(c0, dtype=float))
    rotated = np.einsum("nia,njb,nkc,nld,abcd->nijkl", q, q, q, q, t, optimize=True)
    return _tensor_to_voigt(rotated)


def paper_rotation_inplane(c0, theta):
    """Literal Eq. 28 and 31 (phi = 0): c = T^-1 c0 R T R^-1, for checking rotate_stiffness."""
    c, s = np.cos(theta), np.sin(theta)
    T = np.array([[c * c, s * s, 0, 2 * s * c, 0, 0],
                  [s * s, c * c, 0, -2 * s * c, 0, 0],
                  [0, 0, 1, 0, 0, 0],
                  [-s * c, s * c, 0, c * c - s * s, 0, 0],
                  [0, 0, 0, 0, c, s],
                  [0, 0, 0, 0, -s, c]])
    R = np.diag([1.0, 1, 1, 2, 2, 2])
    return np.linalg.inv(T) @ c0 @ R @ T @ np.linalg.inv(R)


def reduce_2d(c3, plane):
    """(..., 6, 6) 3D stiffness -> (..., 3, 3) plane-strain or plane-stress stiffness."""
    idx = np.ix_(PLANE_INDEX, PLANE_INDEX)
    if plane == "strain":
        return c3[(...,) + idx]
    if plane == "stress":
        s3 = np.linalg.inv(c3)
        return np.linalg.inv(s3[(...,) + idx])
    raise SceneError(f"plane must be 'strain' or 'stress', got {plane!r}", key="plane")


class Material:
    """One material of a scene; ``stiffness(points)`` gives c at points.

    Isotropic materials return a single matrix (n_voigt, n_voigt); transversely isotropic materials
    return (n_points, n_voigt, n_voigt) rotated by the fibre angles at the points (the angle may vary
    in space when given as an expression). A constant fibre angle also gives a single matrix.
    """

    def __init__(self, spec, dim, plane="strain"):
        self.spec = spec
        self.dim = dim
        self.plane = plane
        self.model = spec["model"]
        self.density = spec.get("density")
        if self.model == "isotropic":
            self.E, self.nu = spec["E"], spec["nu"]
            c3 = isotropic_3d(self.E, self.nu)
            self._const = c3 if dim == 3 else reduce_2d(c3, plane)
            self.E_max = self.E
        else:
            self.E_max = max(spec["E_fiber"], spec["E_cross"])
            self.nu = spec["nu"]
            self._c0 = transversely_isotropic_3d(spec["E_fiber"], spec["E_cross"], spec["nu"],
                                                 spec.get("shear_modulus"))
            # VectorField of (theta,) or (theta, phi) in degrees (the helix fibres of an lv_ellipsoid give it
            # as a callable of the points, through direction_angles)
            self._angles = spec["_fiber_field"]
            self._const = None
            if self._angles.is_constant:
                self._const = self._rotated(np.zeros((1, dim)))[0]

    @property
    def is_anisotropic(self):
        return self.model != "isotropic"

    def _rotated(self, points):
        ang = np.deg2rad(self._angles(points))
        theta = ang[:, 0]
        phi = ang[:, 1] if ang.shape[1] > 1 else 0.0
        c3 = rotate_stiffness(self._c0, theta, phi)
        return c3 if self.dim == 3 else reduce_2d(c3, self.plane)

    def stiffness(self, points):
        """c as (nv, nv) if uniform, else (n_points, nv, nv)."""
        if self._const is not None:
            return self._const
        return self._rotated(np.asarray(points, dtype=float))

    def stiffness_3d(self, points):
        """The 3D stiffness (6, 6), or (n_points, 6, 6) for varying fibres, whose reduction is
        :meth:`stiffness` (for plane strain, the out-of-plane stress sigma_zz = c[2] . eps)."""
        if not self.is_anisotropic:
            return isotropic_3d(self.E, self.nu)
        ang = np.deg2rad(self._angles(np.asarray(points, dtype=float)))
        return rotate_stiffness(self._c0, ang[:, 0], ang[:, 1] if ang.shape[1] > 1 else 0.0)

    def fiber_directions(self, points):
        """Unit fibre directions (n_points, 3), or None if isotropic."""
        if not self.is_anisotropic:
            return None
        ang = np.deg2rad(self._angles(np.asarray(points, dtype=float)))
        return fiber_rotation(ang[:, 0], ang[:, 1] if ang.shape[1] > 1 else 0.0)[:, :, 0]

    def fiber_angles(self, points):
        """Fibre angles in degrees at points, (n_points, 1) in 2D or (n_points, 2) in 3D; None if isotropic."""
        if not self.is_anisotropic:
            return None
        return self._angles(np.asarray(points, dtype=float))


def stiffness_at(scene, points, labels=None):
    """Material matrix at points: (nv, nv) when uniform over the points, else (q, nv, nv). ``labels``
    (the region index of each point, default :meth:`Scene.region_index`) chooses a side at interfaces."""
    labels = scene.region_index(points) if labels is None else np.asarray(labels)
    used = np.unique(labels)
    names = scene.region_names
    if len(used) == 1:
        c = scene.materials[names[used[0]]].stiffness(points)
        return c
    nv = n_voigt(scene.dim)
    out = np.empty((len(points), nv, nv))
    for k in used:
        mask = labels == k
        out[mask] = scene.materials[names[k]].stiffness(points[mask])
    return out
