"""Rigid-body motions of a node set and the check that a static system's constraints fix them all.

Both backends call :func:`check_rigid_body_modes` before a static solve. A scene whose constraints leave a
rigid-body motion free (a plate with only u_x fixed on one edge: the y translation is free) has a singular
stiffness; with a load orthogonal to the free motion, a direct solver returns one of infinitely many
solutions without complaint, and the two backends return different ones.
"""

import numpy as np

from ..errors import NumericalError


# A rigid-body mode r counts as free when its energy in the system matrix, r.A r, is below FREE_MODE_RATIO
# times its diagonal energy sum_i A_ii r_i^2 (and it is not touched by the multipliers' rows G). A free
# mode's energy is round-off: K r vanishes up to cancellation among the ~10-600 entries of a row, and the
# MLS shape functions reproduce linear fields to the moment matrices' conditioning. A fixed mode's ratio
# is of the order of the constrained boundary's share of the nodes, ~h / L (measured in the tests:
# see tests/test_rigid_body.py, which states both ranges).
FREE_MODE_RATIO = 1e-8

def rigid_body_modes(nodes):
    """Rigid-body modes in node-major dof layout: (n_modes, n_nodes * dim), 3 in 2D, 6 in 3D:
    the translations in x, y (, z), then the rotations about the nodes' centroid (about z; in 3D then x, y).

    Valid for EFGM parameters too, because the MLS shape functions reproduce linear fields exactly."""
    nodes = np.asarray(nodes, dtype=float)
    n, dim = nodes.shape
    x = nodes - nodes.mean(axis=0)
    modes = []
    for k in range(dim):
        m = np.zeros((n, dim))
        m[:, k] = 1.0
        modes.append(m)
    for i, j in ((0, 1), (1, 2), (2, 0))[: 1 if dim == 2 else 3]:
        m = np.zeros((n, dim))
        m[:, i], m[:, j] = -x[:, j], x[:, i]
        modes.append(m)
    return np.array([m.reshape(-1) for m in modes])


def _null_space(M, rtol):
    """Orthonormal basis (columns) of the vectors z with |M z| <= rtol (M's columns of unit scale)."""
    if M.shape[0] == 0:
        return np.eye(M.shape[1])
    _, s, vt = np.linalg.svd(M, full_matrices=True)
    s = np.concatenate([s, np.zeros(M.shape[1] - len(s))])
    return vt[s <= rtol].T


def free_rigid_modes(A, nodes, G=None, ratio=FREE_MODE_RATIO):
    """The rigid-body motions the system leaves free: a list of (energy ratio, coefficients), one per free
    direction, ``coefficients`` (n_modes,) the motion in the basis of :func:`rigid_body_modes` (unit modes).

    ``A`` (n_dofs, n_dofs): the system matrix with its constraint terms (penalty, Nitsche, or strong
    Dirichlet rows eliminated); ``G`` (n_multipliers, n_dofs): Lagrange constraint rows, if any."""
    R = rigid_body_modes(nodes)
    R /= np.linalg.norm(R, axis=1, keepdims=True)
    diag = np.abs(A.diagonal())
    scale = np.sqrt(np.maximum(R ** 2 @ diag, np.finfo(float).tiny))
    Rn = R / scale[:, None]                                   # unit diagonal energy per mode
    Q = Rn @ (A @ Rn.T)
    Q = 0.5 * (Q + Q.T)
    Z = np.eye(len(R))
    if G is not None and G.shape[0]:
        GR = np.asarray(G @ Rn.T)
        s = np.maximum(np.linalg.norm(np.abs(G) @ np.abs(Rn.T), axis=0), np.finfo(float).tiny)
        Z = _null_space(GR / s, 1e-10) / s[:, None]           # null vectors of the unscaled G Rn^T
        if Z.shape[1] == 0:
            return []
        Z = np.linalg.qr(Z)[0]
    w, V = np.linalg.eigh(Z.T @ Q @ Z)
    free = []
    for k in np.flatnonzero(w < ratio):
        c = (Z @ V[:, k]) / scale                            # back to the unit modes' basis
        free.append((float(max(w[k], 0.0)), c / np.linalg.norm(c)))
    return free


def _axis_words(v):
    v = np.asarray(v, float) / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    if abs(v[k]) > 1 - 1e-6:
        return "xyz"[k]
    return "(" + ", ".join(f"{c:.3g}" for c in v) + ")"


def _point_words(p, extent):
    p = np.where(np.abs(p) < 1e-9 * extent, 0.0, p)
    return "(" + ", ".join(f"{c:.4g}" for c in p) + ")"


def describe_mode(coefficients, nodes):
    """Words for the rigid-body motion ``coefficients`` (n_modes,) on the unit modes of ``nodes``: a
    translation along an axis, or a rotation about the point (2D) or axis (3D) it leaves fixed."""
    nodes = np.asarray(nodes, float)
    R = rigid_body_modes(nodes)
    R /= np.linalg.norm(R, axis=1, keepdims=True)
    u = (np.asarray(coefficients, float) @ R).reshape(nodes.shape)
    centre = nodes.mean(axis=0)
    x = nodes - centre
    t = u.mean(axis=0)
    extent = float(np.sqrt(np.mean(np.sum(x ** 2, axis=1)))) or 1.0
    if nodes.shape[1] == 2:
        w = float(np.sum(x[:, 0] * u[:, 1] - x[:, 1] * u[:, 0]) / np.sum(x ** 2))
        if abs(w) * extent < 1e-6 * np.linalg.norm(t):
            return f"translation in {_axis_words(t)}"
        p = centre + np.array([-t[1], t[0]]) / w
        return f"rotation about the point {_point_words(p, extent)}"
    J = np.sum(x ** 2) * np.eye(3) - x.T @ x
    w = np.linalg.solve(J, np.sum(np.cross(x, u), axis=0))
    if np.linalg.norm(w) * extent < 1e-6 * np.linalg.norm(t):
        return f"translation in {_axis_words(t)}"
    p = centre + np.cross(w, t) / (w @ w)
    return f"rotation about the axis along {_axis_words(w)} through {_point_words(p, extent)}"


def check_rigid_body_modes(A, nodes, G=None, ratio=FREE_MODE_RATIO):
    """NumericalError naming the rigid-body motions that the constraints leave free (see
    :func:`free_rigid_modes`)."""
    free = free_rigid_modes(A, nodes, G, ratio)
    if free:
        what = "; ".join(describe_mode(c, nodes) for _, c in free)
        raise NumericalError(f"the constraints leave rigid-body motion free: {what} is not constrained "
                             f"(its energy is {free[0][0]:.1e} of its diagonal energy); add a constraint that "
                             "fixes it ([[constraints]])")
