"""Loads and essential conditions of an EFGM model: the load vector (body forces, tractions,
pressures), and the penalty (Eq. 13-14), symmetric Nitsche and Lagrange-multiplier terms, with the check
that a penalty is not so large that K is lost to round-off.
"""

import numpy as np
import scipy.sparse as sp

from ..errors import NumericalError, SceneError
from ..scene.materials import stiffness_at
from .operators import component_selector, material_operator, strain_operator, traction_operator, vector_operator
from .quadrature import boundary_order


def assemble_loads(scene, model, t=0.0):
    """External load vector R (dofs,): body forces over the quadrature, tractions and pressures on boundaries."""
    f = np.zeros(model.dofs)
    h = scene.discretization["spacing"]
    for load in scene.loads:
        if load["kind"] == "body_force":
            pts, w = model.quadrature
            if load["region"] is not None:
                keep = scene.region_index(pts) == scene.region_names.index(load["region"])
                pts, w = pts[keep], w[keep]
            Phi = model.interpolation(pts)
            val = load["field"](pts, t)
        else:
            pts, w, normals, _ = scene.domain.boundary_quadrature(load["boundary"], h, boundary_order(scene))
            Phi = model.interpolation(pts)
            val = load["field"](pts, t)
            if load["kind"] == "pressure":
                val = -val[:, :1] * normals          # t = -p n, n the outward unit normal
        f += (Phi.T @ (w[:, None] * val)).reshape(-1)
    return f


# A penalty whose diagonal in the rows it touches exceeds K's by more than 1 / eps (4.5e15) leaves K's share of
# those rows below round-off: the penalty block alone is singular on the boundary nodes' supports (fewer
# independent boundary conditions than DOFs there), so K must fix the rest, and without it the solve returns
# wrong displacements with a residual at round-off. Measured on the Timoshenko cantilever (h = 2, where the
# ratio is 1.17 alpha_factor): tip deflection 0.0095168 for alpha_factor 1e12 to 1e16, 0.00950 at 1e17,
# 0.00955 at 1e18, 0.0080 at 1e20, -0.17 at 1e25, -1.8e4 at 1e30, every residual ~2e-16 (2026-12-22). The
# bound is the round-off one, not fitted to this: it refuses 1e16 there, which still gave 6 digits.
PENALTY_ROUNDOFF_RATIO = 1.0 / np.finfo(float).eps


def check_penalty_scale(P, K, key):
    """NumericalError (naming ``key``, the constraint's alpha or alpha_factor) when the penalty matrix P's
    diagonal exceeds K's by more than PENALTY_ROUNDOFF_RATIO in a row P touches (or is not finite)."""
    d_p = P.diagonal()
    rows = d_p != 0
    if not rows.any():
        return
    d_k = np.abs(K.diagonal()[rows])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = float(np.max(np.where(d_k > 0, np.abs(d_p[rows]) / d_k, np.inf)))
    if not ratio <= PENALTY_ROUNDOFF_RATIO:
        raise NumericalError(f"[{key}] ill-conditioned penalty system: the penalty is {ratio:.2e} times K's diagonal "
                             f"in the constrained rows, beyond 1/eps = {PENALTY_ROUNDOFF_RATIO:.1e}, so K's share of "
                             "them is lost to round-off (wrong displacements at a small residual); lower it "
                             "(default alpha_factor 1e3)")


def assemble_constraints(scene, model):
    """Penalty and Nitsche terms (Kb, Rb) and Lagrange constraints (G, g). A penalty too large for K in
    double precision raises NumericalError (:func:`check_penalty_scale`)."""
    dim, ndof = scene.dim, model.dofs
    h = scene.discretization["spacing"]
    Kb = sp.csr_matrix((ndof, ndof))
    Rb = np.zeros(ndof)
    G_rows, g_vals = [], []
    for i, c in enumerate(scene.constraints):
        method = c["method"] or "penalty"
        if method == "dirichlet":
            raise SceneError("strong Dirichlet conditions need interpolating shape functions; EFGM shape "
                             "functions are not (no Kronecker delta): use penalty, nitsche or lagrange",
                             key=f"constraints[{i}].method", source=scene.source)
        pts, w, normals, seg = scene.domain.boundary_quadrature(c["boundary"], h, boundary_order(scene))
        Phi, grads = model.shape(pts, derivatives=(method == "nitsche"))
        ubar = c["field"](pts, 0.0)                                     # (q, dim)
        mask = np.zeros(dim)
        mask[c["components"]] = 1.0
        Nphi = vector_operator(Phi, dim)                                # (dim q, ndof) component-major
        wP = np.concatenate([w * mask[k] for k in range(dim)])          # weights x component projection
        ubar_cm = ubar.T.reshape(-1)
        if method == "penalty":
            alpha = c["alpha"] if c["alpha"] is not None else c["alpha_factor"] * scene.E_max / h
            P = alpha * (Nphi.T @ sp.diags(wP) @ Nphi)
            check_penalty_scale(P, model.K, f"constraints[{i}].{'alpha' if c['alpha'] is not None else 'alpha_factor'}")
            Kb = Kb + P
            Rb = Rb + alpha * (Nphi.T @ (wP * ubar_cm))
        elif method == "nitsche":
            cmat = stiffness_at(scene, pts)
            B = strain_operator(grads)
            Tr = traction_operator(normals, dim) @ material_operator(cmat, np.ones(len(pts))) @ B
            beta = c["beta"] * scene.E_max / h
            WP = sp.diags(wP)
            cross = Nphi.T @ WP @ Tr
            Kb = Kb - cross - cross.T + beta * (Nphi.T @ WP @ Nphi)
            Rb = Rb - Tr.T @ (wP * ubar_cm) + beta * (Nphi.T @ (wP * ubar_cm))
        else:  # lagrange: piecewise-constant multipliers on boundary pieces of size ~h
            n_seg = int(seg.max()) + 1
            S = sp.csr_matrix((w, (seg, np.arange(len(pts)))), shape=(n_seg, len(pts)))
            for k in c["components"]:
                G_rows.append(S @ Phi @ component_selector(model.n_nodes, dim, k))
                g_vals.append(S @ ubar[:, k])
    G = sp.vstack(G_rows, format="csr") if G_rows else None
    g = np.concatenate(g_vals) if g_vals else None
    return Kb.tocsr(), Rb, G, g
