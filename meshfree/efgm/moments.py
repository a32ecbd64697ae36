"""The small dense algebra of MLS shape functions: weight functions, polynomial bases, and the
moment matrices A(x) = sum_I w_I(x) p(x_I) p(x_I)^T stored entry-wise over points, with an unrolled
Cholesky factorisation, triangular solves and a cheap condition bound (exact SVD where the bound is high).
"""

import numpy as np

from ..errors import SceneError

WEIGHTS = ("cubic", "quartic")


# points whose bound tr(A) tr(A^-1) exceeds SAFETY x condition_limit get the exact SVD check (the
# bound itself carries a rounding error ~ cond x eps)
SAFETY = 1e-2
TINY = np.finfo(float).tiny


def n_basis(dim, basis):
    return dim + 1 if basis == "linear" else (dim + 1) * (dim + 2) // 2


def weight_function(r, kind="cubic"):
    """Weight w(r) and dw/dr for normalised distance r >= 0 (zero for r >= 1)."""
    r = np.asarray(r, dtype=float)
    if kind not in WEIGHTS:
        raise SceneError(f"unknown weight {kind!r}", key="discretization.efgm.weight")
    w, dw = _weight(r, kind)
    nan = np.isnan(r)
    if np.any(nan):
        w, dw = np.where(nan, 0.0, w), np.where(nan, 0.0, dw)
    return w, dw


def _weight(r, kind):
    """Piecewise polynomials without branches: the cubic spline is 4/3 [(1-r)_+^3 - 4 (1/2-r)_+^3]
    (= 2/3 - 4r^2 + 4r^3 for r <= 1/2), the quartic (1-r)_+^3 (1+3r)."""
    q = np.maximum(1.0 - r, 0.0)
    q2 = q * q
    if kind == "cubic":
        h = np.maximum(0.5 - r, 0.0)
        h2 = h * h
        dw = 4.0 * h2
        dw -= q2
        dw *= 4.0                                     # -4 [(1-r)_+^2 - 4 (1/2-r)_+^2]
        h2 *= h
        h2 *= 4.0
        w = q2 * q
        w -= h2
        w *= 4.0 / 3.0
    else:
        rc = np.fmin(r, 1.0)
        w = q2 * q
        w *= 1.0 + 3.0 * rc
        dw = q2 * rc
        dw *= -12.0
    return w, dw


def _basis_list(diff, scale, basis):
    """Shifted, scaled basis at the neighbours as a list of (m, k) arrays; None stands for the constant 1."""
    xi = [(-d) / scale[:, None] for d in diff]                           # (x_I - x) / s
    P = [None] + xi
    if basis == "quadratic":
        P += [xi[j] * xi[k] for j in range(len(xi)) for k in range(j, len(xi))]
    return P


def _dot(u, p):
    """sum_k u[m, k] p[m, k] (p None: the constant 1)."""
    return u.sum(axis=1) if p is None else np.einsum("mk,mk->m", u, p)


def _combine(P, c):
    """sum_a P_a c_a[:, None] (m, k) for coefficients c (list of (m,))."""
    out = P[1] * c[1][:, None]
    for a in range(2, len(P)):
        out += P[a] * c[a][:, None]
    out += c[0][:, None]
    return out


def _times(u, p):
    return u if p is None else u * p


def _moment_matrix(w, P):
    """Entry-wise symmetric moment matrix A[a][b] (m,) = sum_k w P_a P_b."""
    nb = len(P)
    wP = [_times(w, p) for p in P]
    A = [[None] * nb for _ in range(nb)]
    for a in range(nb):
        for b in range(a, nb):
            A[a][b] = A[b][a] = _dot(wP[a], P[b])
    return A


def _cholesky(A):
    """Unrolled Cholesky A = L L^T over the small basis axis. Returns L (lower, entry-wise), the
    reciprocal diagonal and ok (m,) (False where a pivot is not positive; those rows use pivot 1)."""
    nb = len(A)
    L = [[None] * nb for _ in range(nb)]
    inv = [None] * nb
    ok = np.ones(A[0][0].shape, dtype=bool)
    for j in range(nb):
        d = A[j][j]
        for p in range(j):
            d = d - L[j][p] * L[j][p]
        good = d > 0
        ok &= good
        L[j][j] = np.sqrt(np.where(good, d, 1.0))
        inv[j] = 1.0 / L[j][j]
        for i in range(j + 1, nb):
            s = A[i][j]
            for p in range(j):
                s = s - L[i][p] * L[j][p]
            L[i][j] = s * inv[j]
    return L, inv, ok


def _forward(L, inv, b):
    """Solve L y = b (b a list of (m,) arrays or None for zero)."""
    y = []
    for i in range(len(L)):
        s = b[i] if b[i] is not None else 0.0
        for p in range(i):
            s = s - L[i][p] * y[p]
        y.append(s * inv[i])
    return y


def _backward(L, inv, y):
    """Solve L^T x = y."""
    nb = len(L)
    x = [None] * nb
    for i in reversed(range(nb)):
        s = y[i]
        for p in range(i + 1, nb):
            s = s - L[p][i] * x[p]
        x[i] = s * inv[i]
    return x


def _cond_bound(A, L, inv):
    """Upper bound tr(A) tr(A^-1) >= cond_2(A) (tr(A^-1) = |L^-1|_F^2), at most n_basis^2 cond_2."""
    nb = len(A)
    trace = A[0][0]
    for a in range(1, nb):
        trace = trace + A[a][a]
    frob = 0.0
    for j in range(nb):                       # column j of L^-1: forward solve with e_j, zero above j
        y = {j: inv[j]}
        frob = frob + inv[j] * inv[j]
        for i in range(j + 1, nb):
            s = L[i][j] * y[j]
            for p in range(j + 1, i):
                s = s + L[i][p] * y[p]
            y[i] = -s * inv[i]
            frob = frob + y[i] * y[i]
    return trace * frob


def _stack(A, rows):
    nb = len(A)
    return np.stack([np.stack([A[a][b][rows] for b in range(nb)], -1) for a in range(nb)], -2)


def _svd_condition(A, rows):
    """Exact 2-norm condition numbers of the moment matrices at ``rows`` (inf if singular)."""
    if not len(rows):
        return np.zeros(0)
    with np.errstate(all="ignore"):
        s = np.linalg.svd(_stack(A, rows), compute_uv=False)
        return np.where(s[:, -1] > 0, s[:, 0] / np.where(s[:, -1] > 0, s[:, -1], 1), np.inf)
