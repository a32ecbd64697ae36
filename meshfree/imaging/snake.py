"""Elastic-body snake (paper Section III.A, Eq. 18-20), backend-agnostic.

The snake is an elastic solid (an annulus: two boundaries and nodes in between) whose stiffness K
comes from either backend. The image force t (e.g. normalised GVF) is sampled at the *current*
positions of the boundary quadrature points and mapped to the unknowns, F = int_Gamma Phi^T t dGamma
(Eq. 18), and the unknowns evolve by the semi-implicit step (Eq. 19-20)

    (I + tau K) V^t = V^(t-1) + tau F^(t-1),

stopped when the largest boundary movement of a step falls below ``tol`` pixels. Divergence (NaN, or
a boundary leaving the image) is detected and reported, never returned as a result.

Optionally a pressure p acts on part of the boundary (a balloon force, Cohen 1991): the traction on
the current boundary is -p n da, which per reference length is -p cof(I + grad u) N dA (Nanson's
formula, cof F = det(F) F^-T, linear in u in 2D), N the outward normal of the reference body. A positive
pressure on the inner boundary of an annulus inflates its hole. With linear kinematics a rigid rotation
stretches the boundary, so the follower load feeds the rotation slightly (a torque 2 pi a^2 p per unit angle
on a hole of radius a, against no stiffness): negligible over hundreds of steps at tau ~ 0.2, visible over
thousands of large steps.
"""

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .gvf import sample


@dataclass
class SnakeRun:
    """Outcome of an evolution: unknowns U (n_dofs,), iterations, converged flag, failure reason or None, and
    history: [(iteration, U)] when ``evolve`` was asked to keep it."""
    U: np.ndarray
    iterations: int
    converged: bool
    failure: str = None
    history: list = field(default_factory=list)


class ElasticSnake:
    """Evolve an elastic body in an image force field.

    model: a backend Model (K, interpolation(points), gradient(points), nodes);
    boundary: (points (q, 2), weights (q,)) reference boundary quadrature in pixel coordinates (x, y);
    tau: time step; force_scale: multiplies the sampled force;
    pressure: None, or (outward normals (q, 2) of the reference body, pressure (q,)) at the boundary
    quadrature points, in the units of the image force (module docstring), 2D only;
    stiffness: the matrix of the step (default model.K; e.g. K + K^b to hold part of the body).
    """

    def __init__(self, model, boundary, tau, force_scale=1.0, pressure=None, stiffness=None):
        self.model = model
        self.points, self.weights = boundary
        self.Phi = model.interpolation(self.points)
        self._PhiT = self.Phi.T.tocsr()
        self.tau = tau
        self.force_scale = force_scale
        self.pressure = None
        if pressure is not None:
            if self.points.shape[1] != 2:
                raise ValueError("a pressure on the snake is implemented in 2D only")
            normals, p = (np.asarray(a, dtype=float) for a in pressure)
            on = np.flatnonzero(p != 0)                 # gradients only where a pressure acts
            g = model.gradient(self.points[on])
            self.pressure = (on, normals[on], p[on], g[0], g[1])
        K = model.K if stiffness is None else stiffness
        n = K.shape[0]
        self._lu = spla.splu((sp.identity(n, format="csc") + tau * K).tocsc())

    @property
    def dim(self):
        return self.points.shape[1]

    def positions(self, U, points=None, Phi=None):
        """Current positions of reference points (m, dim)."""
        if Phi is None:
            Phi = self.Phi if points is None else self.model.interpolation(points)
            points = self.points if points is None else points
        return points + Phi @ U.reshape(-1, self.dim)

    def pressure_force(self, U):
        """(q, 2) pressure traction per reference length at the boundary quadrature points, -p cof(F) N."""
        out = np.zeros((len(self.points), 2))
        if self.pressure is None:
            return out
        on, N, p, gx, gy = self.pressure
        u = U.reshape(-1, 2)
        dux, duy = gx @ u, gy @ u            # (m, 2): d u / dx, d u / dy
        f11, f12, f21, f22 = 1 + dux[:, 0], duy[:, 0], dux[:, 1], 1 + duy[:, 1]
        out[on] = -p[:, None] * np.column_stack([f22 * N[:, 0] - f21 * N[:, 1], -f12 * N[:, 0] + f11 * N[:, 1]])
        return out

    def evolve(self, fx, fy, max_iterations=500, tol=0.01, U0=None, history_every=0):
        """Evolve from U0 (default 0) in the 2D force field (fx, fy) (rows, cols). ``history_every = k > 0``
        keeps (iteration, U) every k steps in ``SnakeRun.history``."""
        limit = 2.0 * max(fx.shape)
        return self.evolve_in(lambda x: sample(fx, fy, x), max_iterations, tol, U0, history_every,
                              lambda x: np.abs(x - self.points).max() <= limit)

    def evolve_in(self, force, max_iterations=500, tol=0.01, U0=None, history_every=0, within=None):
        """Evolve from U0 (default 0) in a force field given as ``force(x)`` -> (q, dim), the (unscaled)
        image force at the current boundary points x (q, dim); ``within(x)`` -> False stops the run as
        divergent (the boundary left the image). Any dimension; see :meth:`evolve` for the rest."""
        U = np.zeros(self.model.K.shape[0]) if U0 is None else U0.copy()
        x = self.positions(U)
        history = [(0, U.copy())] if history_every else []
        for it in range(1, max_iterations + 1):
            f = self.force_scale * force(x)
            if self.pressure is not None:
                f = f + self.pressure_force(U)
            F = (self._PhiT @ (self.weights[:, None] * f)).reshape(-1)
            U = self._lu.solve(U + self.tau * F)
            x_new = self.positions(U)
            if history_every and it % history_every == 0:
                history.append((it, U.copy()))
            if not np.all(np.isfinite(x_new)):
                return SnakeRun(U, it, False, "diverged: NaN in the unknowns", history)
            if within is not None and not within(x_new):
                return SnakeRun(U, it, False, "diverged: boundary left the image", history)
            step = float(np.abs(x_new - x).max())
            x = x_new
            if step < tol:
                if history_every and history[-1][0] != it:
                    history.append((it, U.copy()))
                return SnakeRun(U, it, True, None, history)
        return SnakeRun(U, max_iterations, False, None, history)

    def jacobian_determinants(self, U, points):
        """det(I + grad u) at points (m,): <= 0 means the map folds (an inverted region)."""
        g = self.model.gradient(points)
        u = U.reshape(-1, self.dim)
        F = np.eye(self.dim) + np.stack([gk @ u for gk in g], axis=2)     # (m, component, derivative)
        return np.linalg.det(F)


def _orient(p1, p2, p3):
    """Sign of the turn p1 -> p2 -> p3 (broadcasting over leading axes)."""
    return np.sign((p2[..., 0] - p1[..., 0]) * (p3[..., 1] - p1[..., 1])
                   - (p2[..., 1] - p1[..., 1]) * (p3[..., 0] - p1[..., 0]))


def _segments_cross(a, b, c, d):
    """(len(a), len(c)) bool: segment a_i b_i properly crosses segment c_j d_j."""
    A, B, C, D = a[:, None], b[:, None], c[None, :], d[None, :]
    return (_orient(A, B, C) * _orient(A, B, D) < 0) & (_orient(C, D, A) * _orient(C, D, B) < 0)


def polygon_self_intersects(points):
    """True if the closed polygon (n, 2) has two non-adjacent edges that cross."""
    p = np.asarray(points, dtype=float)
    a, b = p, np.roll(p, -1, axis=0)
    n = len(p)

    cross = _segments_cross(a, b, a, b)
    i, j = np.triu_indices(n, k=2)
    keep = ~((i == 0) & (j == n - 1))
    return bool(np.any(cross[i[keep], j[keep]]))


def polygons_cross(p, q):
    """True if any edge of closed polygon p crosses any edge of closed polygon q."""
    a, b = p, np.roll(p, -1, axis=0)
    c, d = q, np.roll(q, -1, axis=0)

    return bool(np.any(_segments_cross(a, b, c, d)))


def triangle_quality(points, triangles):
    """Signed quality of triangles (n_tri,): 4 sqrt(3) A / sum of squared edge lengths, 1 for an
    equilateral triangle, 0 for a degenerate one, negative when the triangle is inverted (A < 0)."""
    p = np.asarray(points, dtype=float)[np.asarray(triangles)]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    edges = (np.sum(e1 ** 2, 1) + np.sum(e2 ** 2, 1) + np.sum((p[:, 2] - p[:, 1]) ** 2, 1))
    return 4 * np.sqrt(3) * area / edges
