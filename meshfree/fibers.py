"""Fibre-orientation fitting (paper Section II.A.2.c, Fig. 2), backend-agnostic.

Fibre orientation is axial: theta and theta + 180 deg are the same fibre. Angles are therefore fitted
through the doubled-angle vector v = (cos 2 theta, sin 2 theta) (in 2D; it is the deviatoric part of
the structure tensor a a^T), interpolated or approximated with any backend's interpolation matrix
Phi (n_points, n_nodes), and mapped back by theta = atan2(v_y, v_x) / 2. Angles are in degrees.
"""

import numpy as np

from .efgm.mls import adaptive_radii, local_spacing, shape_functions


def doubled_angle(theta_deg):
    """(n,) angles in degrees -> (n, 2) doubled-angle unit vectors."""
    t = np.deg2rad(2.0 * np.asarray(theta_deg, dtype=float))
    return np.stack([np.cos(t), np.sin(t)], axis=1)


def angle_from_doubled(v):
    """(n, 2) doubled-angle vectors -> angles in degrees in (-90, 90]; NaN where |v| vanishes."""
    v = np.asarray(v, dtype=float)
    ang = 0.5 * np.rad2deg(np.arctan2(v[:, 1], v[:, 0]))
    ang = np.where(ang <= -90.0, ang + 180.0, ang)
    return np.where(np.hypot(v[:, 0], v[:, 1]) > 1e-12, ang, np.nan)


def axial_difference(a_deg, b_deg):
    """Smallest angle between two axial orientations, degrees in [0, 90]."""
    d = np.mod(np.asarray(a_deg, dtype=float) - np.asarray(b_deg, dtype=float), 180.0)
    return np.minimum(d, 180.0 - d)


def fit_orientations(Phi, nodal_angles_deg):
    """Fitted angles (n_points,) in degrees from nodal angles through the interpolation matrix Phi."""
    return angle_from_doubled(Phi @ doubled_angle(nodal_angles_deg))


def efgm_fibre_interpolation(nodes, points, *, node_labels=None, point_labels=None, dilation=1.5,
                             basis="linear", weight="cubic", condition_limit=1e10, growth_factor=1.2,
                             max_growth_steps=40):
    """EFGM (MLS) interpolation matrix (n_points, n_nodes) for fibre fitting.

    Circular supports start at ``dilation`` x the local node spacing and grow until the moment matrix
    is invertible (the paper: "as long as they get enough nodes so that the A matrix is invertible").
    With node_labels (n_nodes,) and point_labels (n_points,) integer materials, a point uses only the
    nodes of its own material (visibility).
    """
    nodes = np.asarray(nodes, dtype=float)
    points = np.asarray(points, dtype=float)
    bits = None
    if node_labels is not None:
        bits = np.left_shift(1, np.asarray(node_labels, dtype=np.int64))
        point_labels = np.asarray(point_labels, dtype=np.int64)
    radius = adaptive_radii(nodes, points, dilation * local_spacing(nodes), basis, weight, "circle",
                                condition_limit=condition_limit, growth_factor=growth_factor,
                                max_growth_steps=max_growth_steps, point_labels=point_labels, node_bits=bits)
    Phi, _ = shape_functions(nodes, points, radius, basis, weight, "circle", derivatives=False,
                                 condition_limit=max(condition_limit, 1e12), point_labels=point_labels,
                                 node_bits=bits)
    return Phi


def active_stress_load(model, points, weights, directions, tension=1.0):
    """Load vector (dofs,) of an active fibre stress sigma_a = T f (x) f, for any backend's model.

    The stress adds to the elastic one (sigma = C : eps + sigma_a), so equilibrium gives
    K U = f_ext - int B^T sigma_a dx; this returns the second term, -sum_q w_q B(x_q)^T sigma_a(x_q), from the
    model's gradient matrices at the quadrature points (m, dim) with weights (m,), unit fibre directions
    (m, dim) and the tension T (scalar or (m,)). A positive tension shortens the fibres. The dofs are
    node-major (node * dim + component), as both backends number them.
    """
    points = np.asarray(points, dtype=float)
    d = np.asarray(directions, dtype=float)
    dim = d.shape[1]
    w = np.asarray(weights, dtype=float) * np.broadcast_to(np.asarray(tension, dtype=float), len(points))
    G = model.gradient(points)
    out = np.zeros((G[0].shape[1], dim))
    for k in range(dim):
        Gt = G[k].T.tocsr()
        for j in range(dim):
            out[:, j] -= Gt @ (w * d[:, j] * d[:, k])
    return out.ravel()
