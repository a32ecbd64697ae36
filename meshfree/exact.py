"""Exact solutions used for verification (displacement and stress as functions of points).

Each returns callables ``u(points) -> (n, dim)`` and ``stress(points) -> (n, n_voigt)`` (Voigt order
of :mod:`meshfree.scene.materials`).
"""

import numpy as np


def timoshenko_cantilever(P=1000.0, E=3.0e7, nu=0.3, L=48.0, D=12.0, plane="stress"):
    """Cantilever of length L and depth D on [0, L] x [-D/2, D/2], end shear P at x = L (Timoshenko & Goodier)."""
    if plane == "strain":
        E, nu = E / (1 - nu ** 2), nu / (1 - nu)
    I = D ** 3 / 12.0

    def u(p):
        x, y = p[:, 0], p[:, 1]
        ux = -P * y / (6 * E * I) * ((6 * L - 3 * x) * x + (2 + nu) * (y * y - D * D / 4))
        uy = P / (6 * E * I) * (3 * nu * y * y * (L - x) + (4 + 5 * nu) * D * D * x / 4 + (3 * L - x) * x * x)
        return np.stack([ux, uy], 1)

    def stress(p):
        x, y = p[:, 0], p[:, 1]
        return np.stack([-P * (L - x) * y / I, np.zeros_like(x), P / (2 * I) * (D * D / 4 - y * y)], 1)

    return u, stress


def error_norms(result, u_exact, strain_exact_voigt, c, points, weights):
    """Relative L2 displacement error and relative energy-norm error over a quadrature (points, weights).

    strain_exact_voigt(points) -> (q, nv) engineering strains; c the material matrix: one (nv, nv)
    matrix, a (q, nv, nv) array (one per quadrature point), or a callable c(points) returning either
    (piecewise materials, e.g. :func:`bimaterial_disc`).
    Returns dict(l2, energy, l2_abs, energy_abs).
    """
    uh = result.displacement(points)
    ue = u_exact(points)
    eps_h = voigt_strain(result.strain(points))
    eps_e = strain_exact_voigt(points)
    de = eps_h - eps_e
    c = np.asarray(c(points) if callable(c) else c, dtype=float)
    form = "qa,ab,qb->q" if c.ndim == 2 else "qa,qab,qb->q"
    e_abs = np.sqrt(np.sum(weights * np.einsum(form, de, c, de)))
    e_ref = np.sqrt(np.sum(weights * np.einsum(form, eps_e, c, eps_e)))
    l2_abs = np.sqrt(np.sum(weights * np.sum((uh - ue) ** 2, 1)))
    l2_ref = np.sqrt(np.sum(weights * np.sum(ue ** 2, 1)))
    return {"l2": l2_abs / l2_ref, "energy": e_abs / e_ref, "l2_abs": l2_abs, "energy_abs": e_abs}


def voigt_strain(eps):
    """Tensor strain (q, dim, dim) -> Voigt engineering strain (q, nv)."""
    if eps.shape[1] == 2:
        return np.stack([eps[:, 0, 0], eps[:, 1, 1], 2 * eps[:, 0, 1]], 1)
    return np.stack([eps[:, 0, 0], eps[:, 1, 1], eps[:, 2, 2], 2 * eps[:, 0, 1], 2 * eps[:, 1, 2],
                     2 * eps[:, 2, 0]], 1)


def _plane_constants(E, nu, plane):
    mu = E / (2 * (1 + nu))
    kappa = 3 - 4 * nu if plane == "strain" else (3 - nu) / (1 + nu)
    return mu, kappa


def kirsch_plate(sigma0=1.0, a=1.0, E=1.0e3, nu=0.3, plane="strain"):
    """Infinite plate with a circular hole of radius a under uniaxial tension sigma0 along x (Kirsch).

    Returns u(points) -> (n, 2) and stress(points) -> (n, 3) Voigt [xx, yy, xy] (Timoshenko & Goodier).
    """
    mu, kappa = _plane_constants(E, nu, plane)

    def polar(p):
        r = np.hypot(p[:, 0], p[:, 1])
        return r, np.arctan2(p[:, 1], p[:, 0])

    def u(p):
        r, t = polar(p)
        c = sigma0 * a / (8 * mu)
        ux = c * (r / a * (kappa + 1) * np.cos(t) + 2 * a / r * ((1 + kappa) * np.cos(t) + np.cos(3 * t))
                  - 2 * a ** 3 / r ** 3 * np.cos(3 * t))
        uy = c * (r / a * (kappa - 3) * np.sin(t) + 2 * a / r * ((1 - kappa) * np.sin(t) + np.sin(3 * t))
                  - 2 * a ** 3 / r ** 3 * np.sin(3 * t))
        return np.stack([ux, uy], 1)

    def stress(p):
        r, t = polar(p)
        q2, q4 = a ** 2 / r ** 2, a ** 4 / r ** 4
        sxx = sigma0 * (1 - q2 * (1.5 * np.cos(2 * t) + np.cos(4 * t)) + 1.5 * q4 * np.cos(4 * t))
        syy = sigma0 * (-q2 * (0.5 * np.cos(2 * t) - np.cos(4 * t)) - 1.5 * q4 * np.cos(4 * t))
        sxy = sigma0 * (-q2 * (0.5 * np.sin(2 * t) + np.sin(4 * t)) + 1.5 * q4 * np.sin(4 * t))
        return np.stack([sxx, syy, sxy], 1)

    return u, stress


def lame_cylinder(p_in, ri, ro, E, nu):
    """Plane-strain thick cylinder under internal pressure p_in (u_r = A r + B / r).

    Returns u(points) -> (n, 2) and strain(points) -> (n, 3) Voigt engineering strain, centred at 0.
    """
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    a = p_in * ri ** 2 / (ro ** 2 - ri ** 2)          # sigma_rr = a - b / r^2
    b = p_in * ri ** 2 * ro ** 2 / (ro ** 2 - ri ** 2)
    A = a / (2 * (lam + mu))
    B = b / (2 * mu)

    def u(pts):
        r2 = np.sum(pts ** 2, axis=1)
        return pts * (A + B / r2)[:, None]

    def strain(pts):
        r2 = np.sum(pts ** 2, axis=1)
        x, y = pts[:, 0], pts[:, 1]
        exx = A + B * (r2 - 2 * x * x) / r2 ** 2
        eyy = A + B * (r2 - 2 * y * y) / r2 ** 2
        gxy = -4 * B * x * y / r2 ** 2
        return np.stack([exx, eyy, gxy], 1)

    return u, strain


def lame_sphere(p_in, ri, ro, E, nu):
    """Thick spherical shell under internal pressure p_in (u_r = A r + B / r^2), centred at 0.

    Returns u(points) -> (n, 3) and strain(points) -> (n, 6) Voigt engineering strain.
    """
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    # sigma_rr = (3 lam + 2 mu) A - 4 mu B / r^3 ; sigma_rr(ri) = -p_in, sigma_rr(ro) = 0
    B = p_in * ri ** 3 * ro ** 3 / (4 * mu * (ro ** 3 - ri ** 3))
    A = 4 * mu * B / ((3 * lam + 2 * mu) * ro ** 3)

    def u(pts):
        r3 = np.sum(pts ** 2, axis=1) ** 1.5
        return pts * (A + B / r3)[:, None]

    def strain(pts):
        r2 = np.sum(pts ** 2, axis=1)
        r5 = r2 ** 2.5
        r3 = r2 ** 1.5
        g = np.empty((len(pts), 3, 3))
        for i in range(3):
            for j in range(3):
                g[:, i, j] = (A + B / r3) * (i == j) - 3 * B * pts[:, i] * pts[:, j] / r5
        return np.stack([g[:, 0, 0], g[:, 1, 1], g[:, 2, 2], 2 * g[:, 0, 1], 2 * g[:, 1, 2], 2 * g[:, 2, 0]], 1)

    return u, strain


def _lame_parameters(E, nu):
    """(lambda, mu) of an isotropic material (3D / plane strain)."""
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def bimaterial_coefficients(a, b, E1, nu1, E2, nu2, delta):
    """Coefficients (A1, A2, B2) of the plane-strain bimaterial disc of :func:`bimaterial_disc`.

    u_r = A1 r (r <= a), u_r = A2 r + B2 / r (a <= r <= b); plane strain sigma_rr = 2 (lam + mu) A
    - 2 mu B / r^2. The three conditions, solved as a 3x3 linear system:
    u_r continuous at r = a:        A1 a - A2 a - B2 / a = 0
    sigma_rr continuous at r = a:   2 (lam1 + mu1) A1 - 2 (lam2 + mu2) A2 + 2 mu2 B2 / a^2 = 0
    outer circle:                   A2 b + B2 / b = delta b
    """
    lam1, mu1 = _lame_parameters(E1, nu1)
    lam2, mu2 = _lame_parameters(E2, nu2)
    m = np.array([[a, -a, -1.0 / a],
                  [2 * (lam1 + mu1), -2 * (lam2 + mu2), 2 * mu2 / a ** 2],
                  [0.0, b, 1.0 / b]])
    A1, A2, B2 = np.linalg.solve(m, np.array([0.0, 0.0, delta * b]))
    return float(A1), float(A2), float(B2)


def bimaterial_disc(a, b, E1, nu1, E2, nu2, delta):
    """Plane-strain disc r < b centred at 0: material 1 (E1, nu1) for r < a (the inclusion), material 2
    (E2, nu2) for a < r < b, outer circle displaced by u = delta (x, y). A weak discontinuity: u is
    continuous at r = a, its gradient jumps.

    u_r = A1 r (r <= a), u_r = A2 r + B2 / r (a <= r <= b), coefficients from
    :func:`bimaterial_coefficients`. Returns three callables of points (n, 2) and an optional
    ``phase``: None (by radius: r < a is the inclusion), 0 (the inclusion formula everywhere), 1 (the
    matrix formula everywhere) or an (n,) array of 0/1 per point (e.g. the region of a mesh whose
    interface only approximates r = a; each formula is smooth beyond r = a):

    * ``u(points) -> (n, 2)``;
    * ``strain(points) -> (n, 3)`` Voigt engineering strain [xx, yy, 2 xy] (as :func:`voigt_strain`);
    * ``stiffness(points) -> (n, 3, 3)`` the plane-strain material matrix of the phase at each point
      (as ``meshfree.scene.materials.reduce_2d(isotropic_3d(E, nu), "strain")``).
    """
    A1, A2, B2 = bimaterial_coefficients(a, b, E1, nu1, E2, nu2, delta)
    cs = []
    for E, nu in ((E1, nu1), (E2, nu2)):
        lam, mu = _lame_parameters(E, nu)
        cs.append(np.array([[lam + 2 * mu, lam, 0.0], [lam, lam + 2 * mu, 0.0], [0.0, 0.0, mu]]))

    def phase_of(pts, phase):
        pts = np.asarray(pts, dtype=float)
        r2 = np.sum(pts ** 2, axis=1)
        if phase is None:
            ph = (r2 >= a * a).astype(np.int64)
        else:
            ph = np.broadcast_to(np.asarray(phase, dtype=np.int64), r2.shape)
            if np.any((ph != 0) & (ph != 1)):
                raise ValueError("phase must be 0 (inclusion) or 1 (matrix)")
        return pts, r2, ph

    def coefficients(r2, ph):
        A = np.where(ph == 0, A1, A2)
        B = np.where(ph == 0, 0.0, B2)
        safe = np.where(r2 > 0, r2, 1.0)                  # r = 0 lies in the inclusion, where B = 0
        return A, B, safe

    def u(pts, phase=None):
        pts, r2, ph = phase_of(pts, phase)
        A, B, safe = coefficients(r2, ph)
        return pts * (A + B / safe)[:, None]

    def strain(pts, phase=None):
        pts, r2, ph = phase_of(pts, phase)
        A, B, safe = coefficients(r2, ph)
        x, y = pts[:, 0], pts[:, 1]
        exx = A + B * (safe - 2 * x * x) / safe ** 2
        eyy = A + B * (safe - 2 * y * y) / safe ** 2
        gxy = -4 * B * x * y / safe ** 2
        return np.stack([exx, eyy, gxy], 1)

    def stiffness(pts, phase=None):
        _, _, ph = phase_of(pts, phase)
        return np.stack(cs)[ph]

    return u, strain, stiffness
