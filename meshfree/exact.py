"""Exact solutions used for verification (displacement and stress as functions of points).

Each returns callables ``u(points) -> (n, dim)`` and ``stress(points) -> (n, n_voigt)`` (Voigt order
of :mod:`meshfree.materials`).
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

    strain_exact_voigt(points) -> (q, nv) engineering strains; c the (nv, nv) material matrix.
    Returns dict(l2, energy, l2_abs, energy_abs).
    """
    uh = result.displacement(points)
    ue = u_exact(points)
    eps_h = voigt_strain(result.strain(points))
    eps_e = strain_exact_voigt(points)
    de = eps_h - eps_e
    e_abs = np.sqrt(np.sum(weights * np.einsum("qa,ab,qb->q", de, c, de)))
    e_ref = np.sqrt(np.sum(weights * np.einsum("qa,ab,qb->q", eps_e, c, eps_e)))
    l2_abs = np.sqrt(np.sum(weights * np.sum((uh - ue) ** 2, 1)))
    l2_ref = np.sqrt(np.sum(weights * np.sum(ue ** 2, 1)))
    return {"l2": l2_abs / l2_ref, "energy": e_abs / e_ref, "l2_abs": l2_abs, "energy_abs": e_abs}


def voigt_strain(eps):
    """Tensor strain (q, dim, dim) -> Voigt engineering strain (q, nv)."""
    if eps.shape[1] == 2:
        return np.stack([eps[:, 0, 0], eps[:, 1, 1], 2 * eps[:, 0, 1]], 1)
    return np.stack([eps[:, 0, 0], eps[:, 1, 1], eps[:, 2, 2], 2 * eps[:, 0, 1], 2 * eps[:, 1, 2],
                     2 * eps[:, 2, 0]], 1)
