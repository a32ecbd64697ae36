"""Tests of meshfree.tracking.statespace (paper Eq. 21-25), with independent references.

References used
---------------
* A, B: a 60-digit ``mpmath.expm`` of the augmented matrix [[A_c, B_c], [0, 0]] dT built from the
  *same* float64 M, C, Kt, i.e. the exact discretisation of the float64 problem, for every
  alpha/E in 1e2..1e8.  A fine-step ODE integration (``solve_ivp``, DOP853, rtol 1e-12) cross-checks
  the zero-order-hold convention where it is affordable (alpha/E <= 1e4: at 1e8 the fastest mode
  makes ~1e3 radians per frame and an explicit/implicit integrator would need ~1e5 steps).
* Q_d: composite Gauss-Legendre quadrature of e^{A_c s} X e^{A_c^T s} with ``scipy.linalg.expm``
  (undamped and modest alpha), and, for damped systems at any alpha, the exact identity
  A_c Q + Q A_c^T = A X A^T - X solved in 50-digit mpmath arithmetic.

Tolerance: relative error per (n, n) block <= 1e-13 + 1e-14 * alpha/E (~1e-6 at alpha/E = 1e8).
The alpha-proportional part is the conditioning of the float64 problem: Kt itself carries an
absolute rounding of ~eps * alpha * E, which the velocity-from-displacement block A21 (~ -M^-1 Kt dT
for the soft modes) inherits.  Measured worst case (Rayleigh, block A21): 1.0e-8 at 1e7 and
5.5e-8 at 1e8, i.e. ~1e-15 * alpha/E; plain ``expm`` of the augmented matrix gives the same floor.
"""

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.integrate import solve_ivp

from meshfree.tracking import statespace
from meshfree.tracking.statespace import DiscreteSystem, StateSpaceError, discretize, simulate

E_SCALE = 1.0  # stiffness scale "E" of the physical part of Kt
DT = 0.05
N = 6
ALPHAS = [1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8]


def tol(alpha):
    return 1e-13 + 1e-14 * alpha


def make_problem(alpha, damping, n=N, seed=0):
    """Random SPD M, physical K0 and a rank-2 PSD "boundary" penalty: Kt = E K0 + alpha E P."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, n))
    M = X @ X.T / n + np.eye(n)
    Y = rng.standard_normal((n, n))
    K0 = E_SCALE * (Y @ Y.T / n + 0.1 * np.eye(n))
    b = rng.standard_normal((2, n))
    Kt = K0 + alpha * E_SCALE * (b.T @ b)
    if damping == "none":
        C = np.zeros((n, n))
    elif damping == "rayleigh":  # proportional: C = a M + b Kt
        C = 0.05 * M + 1e-3 * Kt
    elif damping == "nonprop":  # Rayleigh on the physical stiffness only: not proportional to Kt
        C = 0.05 * M + 1e-3 * K0
    else:
        raise AssertionError(damping)
    return M, C, Kt


def continuous(M, C, K):
    n = M.shape[0]
    Mi = np.linalg.inv(M)
    Ac = np.block([[np.zeros((n, n)), np.eye(n)], [-Mi @ K, -Mi @ C]])
    Bc = np.vstack([np.zeros((n, n)), Mi])
    return Ac, Bc


def mp_discrete(M, C, K, dt, dps=60):
    import mpmath  # Debian python3-mpmath, installed by make; a missing reference must fail, not skip
    mpmath.mp.dps = dps
    n = M.shape[0]
    Minv = mpmath.inverse(mpmath.matrix(M.tolist()))
    MK = Minv * mpmath.matrix(K.tolist())
    MC = Minv * mpmath.matrix(C.tolist())
    F = mpmath.zeros(3 * n, 3 * n)
    for i in range(n):
        F[i, n + i] = 1
        for j in range(n):
            F[n + i, j] = -MK[i, j]
            F[n + i, n + j] = -MC[i, j]
            F[n + i, 2 * n + j] = Minv[i, j]
    Ex = mpmath.expm(F * dt)
    out = np.array([[float(Ex[i, j]) for j in range(3 * n)] for i in range(2 * n)])
    return out[:, : 2 * n], out[:, 2 * n:]


def mp_lyapunov_gramian(M, C, K, W, dt, dps=50):
    """Q with A_c Q + Q A_c^T = e^{A_c dt} X e^{A_c^T dt} - X, X = B_c W B_c^T (unique when A_c is
    stable), with A_c and X formed from the float64 M, C, K, W in mpmath arithmetic."""
    import mpmath  # Debian python3-mpmath, installed by make; a missing reference must fail, not skip
    mpmath.mp.dps = dps
    n = M.shape[0]
    N2 = 2 * n
    Minv = mpmath.inverse(mpmath.matrix(M.tolist()))
    MK = Minv * mpmath.matrix(K.tolist())
    MC = Minv * mpmath.matrix(C.tolist())
    MWM = Minv * mpmath.matrix(W.tolist()) * Minv
    A = mpmath.zeros(N2, N2)
    Xm = mpmath.zeros(N2, N2)
    for i in range(n):
        A[i, n + i] = 1
        for j in range(n):
            A[n + i, j] = -MK[i, j]
            A[n + i, n + j] = -MC[i, j]
            Xm[n + i, n + j] = MWM[i, j]
    Ex = mpmath.expm(A * dt)
    R = Ex * Xm * Ex.T - Xm
    idx = [(i, j) for i in range(N2) for j in range(i, N2)]
    pos = {p: k for k, p in enumerate(idx)}
    L = mpmath.zeros(len(idx), len(idx))
    rhs = mpmath.matrix(len(idx), 1)
    for r, (i, j) in enumerate(idx):
        rhs[r] = R[i, j]
        for k in range(N2):
            L[r, pos[(min(k, j), max(k, j))]] += A[i, k]  # (A Q)_ij
            L[r, pos[(min(i, k), max(i, k))]] += A[j, k]  # (Q A^T)_ij
    sol = mpmath.lu_solve(L, rhs)
    Q = np.zeros((N2, N2))
    for r, (i, j) in enumerate(idx):
        Q[i, j] = Q[j, i] = float(sol[r])
    return Q


def quadrature_gramian(Ac, X, dt, order=12):
    """Composite Gauss-Legendre of int_0^dt e^{Ac s} X e^{Ac^T s} ds, panels finer than 1/|lambda|."""
    panels = int(np.ceil(dt * np.max(np.abs(np.linalg.eigvals(Ac))))) + 10
    x, w = np.polynomial.legendre.leggauss(order)
    h = dt / panels
    tau, w = (x + 1.0) * h / 2.0, w * h / 2.0
    Eoff = np.array([sla.expm(Ac * t) for t in tau])
    Eh = sla.expm(Ac * h)
    Es = np.eye(Ac.shape[0])
    Q = np.zeros_like(X)
    for _ in range(panels):
        En = Es @ Eoff
        Q += np.einsum("k,kij,jl,kml->im", w, En, X, En)
        Es = Es @ Eh
    return 0.5 * (Q + Q.T)


def block_errors(X, Xr, n):
    """Relative Frobenius error of each (n x n) block (rows and columns split at n when 2n)."""
    rows = [slice(0, n), slice(n, 2 * n)]
    cols = [slice(0, n), slice(n, 2 * n)] if X.shape[1] == 2 * n else [slice(0, n)]
    return max(np.linalg.norm(X[r, c] - Xr[r, c]) / np.linalg.norm(Xr[r, c]) for r in rows for c in cols)


def trajectory_error(xs, xr, n):
    """Max over time of the error of positions/velocities relative to their own max magnitude."""
    ep = np.abs(xs[:, :n] - xr[:, :n]).max() / np.abs(xr[:, :n]).max()
    ev = np.abs(xs[:, n:] - xr[:, n:]).max() / np.abs(xr[:, n:]).max()
    return max(ep, ev)


@pytest.mark.parametrize("damping", ["none", "rayleigh", "nonprop"])
@pytest.mark.parametrize("alpha", ALPHAS)
def test_step_matches_extended_precision_exponential(alpha, damping):
    M, C, K = make_problem(alpha, damping)
    A, B, Q = discretize(M, C, K, DT)
    assert Q is None
    assert A.shape == (2 * N, 2 * N) and B.shape == (2 * N, N)
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(B))
    Ar, Br = mp_discrete(M, C, K, DT)
    assert block_errors(A, Ar, N) < tol(alpha)
    assert block_errors(B, Br, N) < tol(alpha)
    # several steps with a force held constant over each step
    rng = np.random.default_rng(1)
    x0 = np.concatenate([rng.standard_normal(N), np.zeros(N)])
    forces = rng.standard_normal((5, N))
    xs = simulate(A, B, x0, forces)
    xr = simulate(Ar, Br, x0, forces)
    assert np.all(np.isfinite(xs))
    assert trajectory_error(xs, xr, N) < tol(alpha)


@pytest.mark.parametrize("damping", ["none", "rayleigh"])
@pytest.mark.parametrize("alpha", [1e2, 1e3, 1e4])
def test_step_matches_fine_ode_integration(alpha, damping):
    M, C, K = make_problem(alpha, damping)
    A, B, _ = discretize(M, C, K, DT)
    Ac, Bc = continuous(M, C, K)
    rng = np.random.default_rng(2)
    x0 = rng.standard_normal(2 * N)
    forces = rng.standard_normal((4, N))
    ref = [x0]
    for f in forces:
        sol = solve_ivp(lambda t, x: Ac @ x + Bc @ f, (0.0, DT), ref[-1], method="DOP853",
                        rtol=1e-12, atol=1e-14)
        ref.append(sol.y[:, -1])
    assert trajectory_error(simulate(A, B, x0, forces), np.array(ref), N) < 1e-9


@pytest.mark.parametrize("damping,alpha", [
    ("none", 1e2), ("none", 1e4), ("none", 1e6), ("none", 1e8),
    ("rayleigh", 1e2), ("rayleigh", 1e4), ("rayleigh", 1e6), ("rayleigh", 1e8),
    ("nonprop", 1e2), ("nonprop", 1e4),
])
def test_process_noise_covariance_matches_reference(damping, alpha):
    M, C, K = make_problem(alpha, damping)
    rng = np.random.default_rng(3)
    G = rng.standard_normal((N, N))
    W = G @ G.T / N + 0.1 * np.eye(N)
    A, B, Q = discretize(M, C, K, DT, process_noise=W)
    assert Q.shape == (2 * N, 2 * N)
    np.testing.assert_array_equal(Q, Q.T)
    ev = np.linalg.eigvalsh(Q)
    assert ev[0] >= -1e-12 * ev[-1]
    Ac, Bc = continuous(M, C, K)
    X = Bc @ W @ Bc.T
    if damping == "none" or alpha <= 1e4:
        assert block_errors(Q, quadrature_gramian(Ac, X, DT), N) < tol(alpha)
    if damping == "rayleigh":
        assert block_errors(Q, mp_lyapunov_gramian(M, C, K, W, DT), N) < tol(alpha)


def van_loan_naive(M, C, K, dt, W):
    """Van Loan (1978): expm([[-A_c, B_c W B_c^T], [0, A_c^T]] dt) -> Q = Phi^T M12."""
    n = M.shape[0]
    Ac, Bc = continuous(M, C, K)
    F = np.block([[-Ac, Bc @ W @ Bc.T], [np.zeros((2 * n, 2 * n)), Ac.T]]) * dt
    with np.errstate(all="ignore"):
        Ex = sla.expm(F)
        return Ex[2 * n:, 2 * n:].T @ Ex[: 2 * n, 2 * n:]


def test_naive_van_loan_fails_at_high_penalty_but_discretize_does_not():
    W = np.eye(N)
    # modest alpha: the naive route is fine and agrees with ours (same quantity, same convention)
    M, C, K = make_problem(1e2, "rayleigh")
    Q = discretize(M, C, K, DT, process_noise=W).Q
    assert block_errors(van_loan_naive(M, C, K, DT, W), Q, N) < 1e-12
    # alpha/E = 1e8 with Rayleigh damping: e^{-A_c dT} overflows (decay rate * dT >> 709)
    M, C, K = make_problem(1e8, "rayleigh")
    Ac, Bc = continuous(M, C, K)
    assert np.max(-np.linalg.eigvals(Ac).real) * DT > 1e3
    with np.errstate(all="ignore"):
        Qn = van_loan_naive(M, C, K, DT, W)
    Qref = mp_lyapunov_gramian(M, C, K, W, DT)
    assert not np.all(np.isfinite(Qn)) or block_errors(Qn, Qref, N) > 1.0
    Q = discretize(M, C, K, DT, process_noise=W).Q
    assert block_errors(Q, Qref, N) < tol(1e8)


def test_process_noise_small_dt_limit():
    M, C, K = make_problem(1e4, "rayleigh")
    dt = 1e-9
    q = 2.5
    A, B, Q = discretize(M, C, K, dt, process_noise=q)
    _, Bc = continuous(M, C, K)
    lead = Bc @ (q * np.eye(N)) @ Bc.T * dt
    assert np.linalg.norm(Q - lead) < 1e-5 * np.linalg.norm(lead)
    Mi = np.linalg.inv(M)
    S = q * Mi @ Mi  # M^-1 W M^-1
    # leading terms of every block: dt^3/3, dt^2/2, dt times M^-1 W M^-1
    np.testing.assert_allclose(Q[:N, :N], dt**3 / 3 * S, rtol=1e-4, atol=0)
    np.testing.assert_allclose(Q[:N, N:], dt**2 / 2 * S, rtol=1e-4, atol=0)
    np.testing.assert_allclose(Q[N:, N:], dt * S, rtol=1e-4, atol=0)


def test_free_mass_kinematic_limit():
    rng = np.random.default_rng(4)
    X = rng.standard_normal((N, N))
    M = X @ X.T / N + np.eye(N)
    Z = np.zeros((N, N))
    G = rng.standard_normal((N, N))
    W = G @ G.T
    dt = 0.3
    A, B, Q = discretize(M, Z, Z, dt, process_noise=W)
    I = np.eye(N)
    Mi = np.linalg.inv(M)
    np.testing.assert_allclose(A, np.block([[I, dt * I], [Z, I]]), rtol=0, atol=1e-14)
    Bex = np.vstack([dt**2 / 2 * Mi, dt * Mi])
    np.testing.assert_allclose(B, Bex, rtol=0, atol=1e-13 * np.abs(Bex).max())
    Qex = np.kron(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), Mi @ W @ Mi)
    np.testing.assert_allclose(Q, Qex, rtol=0, atol=1e-13 * np.abs(Qex).max())


@pytest.mark.parametrize("damping", ["rayleigh", "none"])
def test_decoupled_modal_path_equals_dense_path(monkeypatch, damping):
    M, C, K = make_problem(1e6, damping)
    fast = discretize(M, C, K, DT, process_noise=1.0)
    monkeypatch.setattr(statespace, "_DECOUPLED_TOL", -1.0)  # force the dense (2n, 2n) path
    dense = discretize(M, C, K, DT, process_noise=1.0)
    for a, b in zip(fast, dense):
        assert block_errors(a, b, N) < tol(1e6)


def test_sparse_inputs_and_result_type():
    M, C, K = make_problem(1e3, "rayleigh")
    dense = discretize(M, C, K, DT, process_noise=0.5)
    sparse = discretize(sp.csr_matrix(M), sp.csc_matrix(C), sp.coo_matrix(K), DT, process_noise=0.5)
    assert isinstance(sparse, DiscreteSystem)
    for a, b in zip(dense, sparse):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14 * np.abs(a).max())
    A, B, Q = dense  # unpacks as a tuple
    assert A is dense.A and B is dense.B and Q is dense.Q


def test_semigroup_property_at_high_penalty():
    M, C, K = make_problem(1e8, "rayleigh")
    A1, B1, Q1 = discretize(M, C, K, DT, process_noise=1.0)
    A2, B2, Q2 = discretize(M, C, K, 2 * DT, process_noise=1.0)
    assert block_errors(A1 @ A1, A2, N) < tol(1e8)
    assert block_errors(B1 + A1 @ B1, B2, N) < tol(1e8)
    assert block_errors(Q1 + A1 @ Q1 @ A1.T, Q2, N) < tol(1e8)


def test_simulate():
    M, C, K = make_problem(1e2, "rayleigh")
    A, B, _ = discretize(M, C, K, DT)
    rng = np.random.default_rng(5)
    x0 = rng.standard_normal(2 * N)
    forces = rng.standard_normal((3, N))
    xs = simulate(A, B, x0, forces)
    assert xs.shape == (4, 2 * N)
    np.testing.assert_array_equal(xs[0], x0)
    x = x0
    for t in range(3):
        x = A @ x + B @ forces[t]
        np.testing.assert_allclose(xs[t + 1], x, rtol=1e-14, atol=0)
    assert simulate(A, B, x0, np.zeros((0, N))).shape == (1, 2 * N)
    with pytest.raises(StateSpaceError, match="forces"):
        simulate(A, B, x0, np.zeros((3, N + 1)))


def test_invalid_inputs_raise_named_error():
    M, C, K = make_problem(1e2, "rayleigh")
    assert issubclass(StateSpaceError, ValueError)
    indefinite = M.copy()
    indefinite[0, 0] = -1.0
    with pytest.raises(StateSpaceError, match="positive definite"):
        discretize(indefinite, C, K, DT)
    bad = K.copy()
    bad[1, 2] = np.nan
    with pytest.raises(StateSpaceError, match="K contains NaN"):
        discretize(M, C, bad, DT)
    asym = K.copy()
    asym[0, 1] += 1.0
    with pytest.raises(StateSpaceError, match="K must be symmetric"):
        discretize(M, C, asym, DT)
    with pytest.raises(StateSpaceError, match="dt"):
        discretize(M, C, K, 0.0)
    with pytest.raises(StateSpaceError, match="shape"):
        discretize(M, C[:-1, :-1], K, DT)
    with pytest.raises(StateSpaceError, match="semi-definite"):
        discretize(M, C, K, DT, process_noise=-np.eye(N))
    with pytest.raises(StateSpaceError, match="process_noise"):
        discretize(M, C, K, DT, process_noise=-1.0)
