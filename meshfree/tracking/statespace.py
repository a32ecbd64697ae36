"""Exact zero-order-hold discretisation of the second-order mechanical system.

Paper Eq. (21)-(25).  The semi-discrete equations of motion

    M V'' + C V' + Kt V = f(t),          Kt = K + K^b              (21)

are written in first-order form with the state x = [V; V'] (Eq. 22-23),

    x' = A_c x + B_c f,   A_c = [[0, I], [-M^-1 Kt, -M^-1 C]],   B_c = [[0], [M^-1]],

and discretised with the force held constant over each frame interval dT (Eq. 24-25):

    x_{k+1} = A x_k + B f_k,   A = e^{A_c dT},   B = A_c^-1 (e^{A_c dT} - I) B_c
                                                   = int_0^dT e^{A_c s} ds B_c.

``B`` is evaluated from the integral on the right, so ``A_c`` is never inverted (it is singular
for a free body, ``Kt = 0``).  Optionally the discrete covariance of white force noise with
spectral density ``W`` entering like ``f`` is returned (Van Loan's integral):

    Q_d = int_0^dT e^{A_c s} B_c W B_c^T e^{A_c^T s} ds.

Method (and why)
----------------
``Kt`` contains the penalty stiffness ``K^b = alpha * (...)`` with ``alpha / E`` up to 1e8, so the
system is stiff and highly oscillatory: the largest natural frequencies are up to ~1e4 times the
physical ones and, with Rayleigh damping ``C = a M + b Kt``, the stiffest modes decay at rates
``b * omega^2`` that are ~1e8 times the physical ones.

1. *Modal, energy-scaled coordinates.*  The symmetric-definite eigenproblem
   ``Kt phi = omega^2 M phi`` (``scipy.linalg.eigh``, ``Phi^T M Phi = I``) is solved once; in the
   coordinates ``z = [D q; q']`` with ``V = Phi q`` and ``D = diag(max(omega_i, 1/dT))`` the system
   matrix is ``[[0, D], [-Lambda D^-1, -Phi^T C Phi]]``.  Its norm is ~``max(omega, c)`` instead of
   ~``omega^2`` and no ``M^-1`` is ever formed.  If ``Phi^T C Phi`` is diagonal (Rayleigh or zero
   damping, detected numerically) the modes decouple exactly and everything below is done on
   independent 2x2 blocks (and 2x2 mode-pair blocks for ``Q_d``), O(n^2) work after the
   eigensolve.  Otherwise (non-proportional ``C``) the same algorithm runs on the dense
   (2n, 2n) modal matrix.
2. *Forward-only scaling and doubling, in "minus identity" form.*  With ``h = dT / 2^s`` chosen so
   that ``||A h|| <= 1/4``, short Taylor series give ``F(h) = e^{Ah} - I``,
   ``G(h) = int_0^h e^{As} ds B`` and ``Q(h)``; then ``s`` exact doublings

       F(2h) = 2F + F F,   G(2h) = 2G + F G,   Q(2h) = 2Q + F Q + Q F^T + F Q F^T

   reach ``dT``.  Only forward exponentials appear (no ``e^{-A dT}``), so nothing overflows for
   heavily damped stiff modes, and carrying ``F = e^{Ah} - I`` instead of ``e^{Ah}`` avoids the
   loss of the slow modes' information that ordinary squaring of a near-identity matrix suffers.
   ``Q_d`` is a sum of PSD terms and stays PSD up to rounding.

Measured accuracy (tests/test_statespace.py, random n = 6 system, dT = 0.05, against a 60-digit
mpmath matrix exponential of the same float64 data): the worst relative error of any (n, n) block
of ``A``/``B`` is <= ~1e-15 * alpha/E.  Worst case is Rayleigh damping, velocity-from-displacement
block ``A21``: 7e-16 at 1e2, 4e-11 at 1e5, 1e-8 at 1e7, 5.5e-8 at 1e8; undamped and
non-proportionally damped systems stay below 1e-10 even at 1e8.  That floor is the conditioning of the float64
problem itself (``Kt`` carries an absolute rounding of ~eps * alpha * E which ``A21 ~ -M^-1 Kt dT``
inherits).  Honest note: the plain ``scipy.linalg.expm`` of the augmented matrix
``[[A_c, B_c], [0, 0]] dT`` reaches the same floor (within a factor ~3, often slightly lower), so for
``A`` and ``B`` the naive route was *not* found to fail.  Where it does fail is ``Q_d``: Van Loan's
block exponential contains ``e^{-A_c dT}``, which overflows (inf/NaN, or garbage ~1e35) as soon as
damped penalty modes are present (alpha/E >= 1e6 with Rayleigh damping), while the scheme above
stays finite and matches quadrature / an extended-precision Lyapunov solution to ~1e-10 at 1e8.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

__all__ = ["StateSpaceError", "DiscreteSystem", "discretize", "simulate", "with_force_state"]

_THETA = 0.25  # target norm of A*h before doubling
_N_TAYLOR = 18  # terms; truncation error <= (2*_THETA)^19 / 19! ~ 1e-23 relative
_SYM_TOL = 1e-10  # relative asymmetry tolerated in M, Kt, W (then symmetrised)
_DECOUPLED_TOL = 1e-11  # relative size of off-diagonal modal damping treated as zero


class StateSpaceError(ValueError):
    """Invalid input to, or non-finite result of, the state-space discretisation."""


class DiscreteSystem(NamedTuple):
    """Discrete system ``x_{k+1} = A x_k + B f_k + w_k``, ``w_k ~ N(0, Q)``.

    A : (2n, 2n) state transition ``e^{A_c dT}`` (Eq. 24).
    B : (2n, n) force-to-state map ``int_0^dT e^{A_c s} ds B_c`` (Eq. 25).
    Q : (2n, 2n) process-noise covariance, or None if no process noise was requested.
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray | None


def _square(X, name: str, n: int | None = None, error=StateSpaceError, sparse: bool = False):
    """Validated real square float matrix, raising ``error`` naming ``name``: kept sparse (CSR) when X is
    sparse and ``sparse`` is true, else a dense ndarray (a copy)."""
    if sparse and sp.issparse(X):
        if X.dtype.kind not in "biuf":
            raise error(f"{name} must be a real matrix, got dtype {X.dtype}")
        arr = sp.csr_matrix(X, dtype=float)
        data = arr.data
    else:
        arr = X.toarray() if sp.issparse(X) else np.asarray(X)
        if arr.dtype.kind not in "biuf":
            raise error(f"{name} must be a real matrix, got dtype {arr.dtype}")
        arr = data = np.array(arr, dtype=float)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise error(f"{name} must be a square (n, n) matrix, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise error(f"{name} must have shape ({n}, {n}), got {arr.shape}")
    if not np.all(np.isfinite(data)):
        raise error(f"{name} contains NaN or inf")
    return arr


def _dense(X, name: str, n: int | None = None) -> np.ndarray:
    return _square(X, name, n)


def _max_abs(X) -> float:
    if sp.issparse(X):
        return float(abs(X).max()) if X.nnz else 0.0
    return float(np.max(np.abs(X), initial=0.0))


def _check_symmetric(X, name: str, error=StateSpaceError) -> None:
    """Raise ``error`` unless X (dense or sparse) is symmetric to a relative ``_SYM_TOL``."""
    if _max_abs(X - X.T) > _SYM_TOL * _max_abs(X):
        raise error(f"{name} must be symmetric")


def _symmetrise(X: np.ndarray, name: str) -> np.ndarray:
    _check_symmetric(X, name)
    return 0.5 * (X + X.T)


def _noise_matrix(value, name: str, n: int) -> np.ndarray:
    """A noise covariance or spectral density (n, n): a scalar q >= 0 means q I; a matrix must be symmetric
    positive semi-definite (StateSpaceError naming ``name`` otherwise)."""
    if np.ndim(value) == 0:
        q = float(value)
        if not (np.isfinite(q) and q >= 0.0):
            raise StateSpaceError(f"scalar {name} must be finite and >= 0, got {q}")
        return q * np.eye(n)
    W = _symmetrise(_dense(value, name, n), name)
    ev = np.linalg.eigvalsh(W)
    if ev.size and ev[0] < -_SYM_TOL * max(np.max(np.abs(ev)), np.finfo(float).tiny):
        raise StateSpaceError(f"{name} is not positive semi-definite")
    return W


def _taylor_phi(Ah: np.ndarray):
    """Taylor series at the base step (||A h|| <= _THETA) for a stack Ah (..., k, k) of A*h.

    Returns F = e^{Ah} - I and P1 = sum_j (Ah)^j / (j+1)!, both (..., k, k), so that
    int_0^h e^{As} ds = h P1.
    """
    term = np.broadcast_to(np.eye(Ah.shape[-1]), Ah.shape).copy()  # (Ah)^j / j!
    F = np.zeros(Ah.shape)
    P1 = np.zeros(Ah.shape)
    for j in range(_N_TAYLOR):
        P1 += term / (j + 1)
        term = (term @ Ah) / (j + 1)
        F += term
    return F, P1


def _taylor_gramian(A: np.ndarray, X: np.ndarray, h: float) -> np.ndarray:
    """int_0^h e^{As} X e^{A^T s} ds = sum_j h^{j+1}/(j+1)! L^j(X), L(Y) = A Y + Y A^T; (k, k)."""
    Y = np.array(X, dtype=float)
    Q = np.zeros_like(Y)
    c = h
    for j in range(_N_TAYLOR):
        Q += c * Y
        Y = A @ Y + Y @ A.T
        c = c * h / (j + 2)
    return Q


def _doublings(norm_dt: float) -> int:
    if not norm_dt > _THETA:
        return 0
    return int(np.ceil(np.log2(norm_dt / _THETA)))


def _propagate_dense(As: np.ndarray, G: np.ndarray, X, dt: float):
    """Dense path: F = e^{As dt} - I, Gam = int e^{As s} ds G, Q = int e^{As s} X e^{As^T s} ds."""
    s = _doublings(np.linalg.norm(As, 1) * dt)
    h = dt / 2.0**s
    F, P1 = _taylor_phi(As * h)
    Q = None if X is None else _taylor_gramian(As, X, h)
    Gam = h * (P1 @ G)
    for _ in range(s):
        if Q is not None:
            FQ = F @ Q
            Q = 2.0 * Q + FQ + FQ.T + FQ @ F.T
            Q = 0.5 * (Q + Q.T)
        Gam = 2.0 * Gam + F @ Gam
        F = 2.0 * F + F @ F
    return F, Gam, Q


def _mm2(P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Product of 2x2 matrices whose entries are broadcastable arrays, P (2, 2, ...), R (2, 2, ...)."""
    return np.stack([np.stack([P[a, 0] * R[0, b] + P[a, 1] * R[1, b] for b in range(2)])
                     for a in range(2)])


def _propagate_modal(a: np.ndarray, want_q: bool, dt: float):
    """Decoupled path on per-mode 2x2 blocks a (n, 2, 2), input vector g = [0, 1].

    Returns F (n, 2, 2) = e^{a_i dt} - I, gam (n, 2) = int_0^dt e^{a_i s} ds g and, if want_q, the
    mode-pair Gramians J (2, 2, n, n), J[:, :, i, j] = int_0^dt e^{a_i s} g g^T e^{a_j^T s} ds.
    """
    norm = np.max(np.sum(np.abs(a), axis=-2), initial=0.0)  # max 1-norm over modes
    s = _doublings(norm * dt)
    h = dt / 2.0**s
    F, P1 = _taylor_phi(a * h)
    gam = h * P1[:, :, 1]
    J = None
    if want_q:
        # same series as _taylor_gramian, for all mode pairs at once, in an entries-first layout:
        # (2, 2, n, 1) for the left mode i, (2, 2, 1, n) for the right mode j
        al = np.transpose(a, (1, 2, 0))[..., :, None]
        arT = np.transpose(a, (2, 1, 0))[..., None, :]
        n = a.shape[0]
        Y = np.zeros((2, 2, n, n))
        Y[1, 1] = 1.0
        J = np.zeros((2, 2, n, n))
        c = h
        for j in range(_N_TAYLOR):
            J += c * Y
            Y = _mm2(al, Y) + _mm2(Y, arT)
            c = c * h / (j + 2)
    for _ in range(s):
        if J is not None:
            Fl = np.transpose(F, (1, 2, 0))[..., :, None]
            FrT = np.transpose(F, (2, 1, 0))[..., None, :]
            FJ = _mm2(Fl, J)
            J = 2.0 * J + FJ + _mm2(J, FrT) + _mm2(FJ, FrT)
        gam = 2.0 * gam + np.einsum("nij,nj->ni", F, gam)
        F = 2.0 * F + F @ F
    return F, gam, J


def discretize(M, C, K, dt: float, *, process_noise=None) -> DiscreteSystem:
    """Exact zero-order-hold discretisation of ``M V'' + C V' + Kt V = f`` (paper Eq. 21-25).

    Parameters
    ----------
    M : (n, n) symmetric positive definite mass matrix (dense ndarray or scipy.sparse).
    C : (n, n) damping matrix (any real matrix; Rayleigh ``a M + b Kt`` uses the fast modal path).
    K : (n, n) symmetric total stiffness ``Kt = K + K^b`` (penalty included; may be singular).
    dt : frame interval dT > 0.
    process_noise : None, a scalar q >= 0 (``W = q I``) or an (n, n) symmetric PSD spectral
        density ``W`` of white force noise entering like ``f``.

    Returns
    -------
    DiscreteSystem(A, B, Q) with A (2n, 2n) = e^{A_c dT}, B (2n, n) = int_0^dT e^{A_c s} ds B_c
    (``x_{k+1} = A x_k + B f_k`` for the state ``x = [V; V']``) and Q (2n, 2n) the covariance
    ``int_0^dT e^{A_c s} B_c W B_c^T e^{A_c^T s} ds`` (None without ``process_noise``).

    Raises
    ------
    StateSpaceError : bad shapes, non-finite input, M not SPD, M/K/W not symmetric, W not PSD,
        or a non-finite result.
    """
    M = _symmetrise(_dense(M, "M"), "M")
    n = M.shape[0]
    K = _symmetrise(_dense(K, "K", n), "K")
    C = _dense(C, "C", n)
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0.0):
        raise StateSpaceError(f"dt must be a positive finite number, got {dt}")
    W = None if process_noise is None else _noise_matrix(process_noise, "process_noise", n)

    try:
        sla.cholesky(M, lower=True)
        lam, Phi = sla.eigh(K, M)  # K Phi = M Phi diag(lam), Phi^T M Phi = I
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise StateSpaceError(f"M is not symmetric positive definite ({exc})") from None

    d = np.maximum(np.sqrt(np.abs(lam)), 1.0 / dt)  # energy scaling z1 = D q
    Chat = Phi.T @ C @ Phi
    cdiag = np.diag(Chat).copy()
    off = Chat - np.diag(cdiag)
    decoupled = np.max(np.abs(off), initial=0.0) <= _DECOUPLED_TOL * np.max(np.abs(Chat), initial=0.0)
    What = None if W is None else Phi.T @ W @ Phi

    I, Z = np.eye(n), np.zeros((n, n))
    if decoupled:
        a = np.zeros((n, 2, 2))
        a[:, 0, 1] = d
        a[:, 1, 0] = -lam / d
        a[:, 1, 1] = -cdiag
        f, gam, J = _propagate_modal(a, W is not None, dt)
        Fz = np.block([[np.diag(f[:, 0, 0]), np.diag(f[:, 0, 1])],
                       [np.diag(f[:, 1, 0]), np.diag(f[:, 1, 1])]])
        Gz = np.vstack([np.diag(gam[:, 0]), np.diag(gam[:, 1])])
        Qz = None
        if J is not None:
            Qz = np.block([[What * J[0, 0], What * J[0, 1]],
                           [What * J[1, 0], What * J[1, 1]]])
    else:
        As = np.block([[Z, np.diag(d)], [np.diag(-lam / d), -Chat]])
        Xz = None
        if What is not None:
            Xz = np.block([[Z, Z], [Z, What]])
        Fz, Gz, Qz = _propagate_dense(As, np.vstack([Z, I]), Xz, dt)

    # back to x = [V; V'] = T z with T = blockdiag(Phi D^-1, Phi), T^-1 = blockdiag(D Phi^T M, Phi^T M)
    T = sla.block_diag(Phi / d, Phi)
    PtM = Phi.T @ M
    Tinv = sla.block_diag(d[:, None] * PtM, PtM)
    A = np.eye(2 * n) + T @ Fz @ Tinv
    B = T @ (Gz @ Phi.T)
    Q = None
    if Qz is not None:
        Q = T @ Qz @ T.T
        Q = 0.5 * (Q + Q.T)
    for name, arr in (("A", A), ("B", B), ("Q", Q)):
        if arr is not None and not np.all(np.isfinite(arr)):
            raise StateSpaceError(f"discretisation produced a non-finite {name}")
    return DiscreteSystem(A, B, Q)


def simulate(A, B, x0, forces) -> np.ndarray:
    """Propagate ``x_{t+1} = A x_t + B f_t`` (paper Eq. 24).

    A : (N, N), B : (N, n), x0 : (N,), forces : (T-1, n).  Returns states (T, N), states[0] = x0.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    x = np.asarray(x0, dtype=float)
    forces = np.asarray(forces, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise StateSpaceError(f"A must be square (N, N), got {A.shape}")
    N = A.shape[0]
    if B.ndim != 2 or B.shape[0] != N:
        raise StateSpaceError(f"B must have shape ({N}, n), got {B.shape}")
    if x.shape != (N,):
        raise StateSpaceError(f"x0 must have shape ({N},), got {x.shape}")
    if forces.ndim != 2 or forces.shape[1] != B.shape[1]:
        raise StateSpaceError(f"forces must have shape (T-1, {B.shape[1]}), got {forces.shape}")
    states = np.empty((forces.shape[0] + 1, N))
    states[0] = x
    for t, f in enumerate(forces):
        states[t + 1] = A @ states[t] + B @ f
    return states


def with_force_state(system: DiscreteSystem, force_noise) -> DiscreteSystem:
    """The system with its force as a state: a force held over each frame that drifts as a random walk.

    The state becomes ``[x; f]`` with ``x_{k+1} = A x_k + B f_k + w_k`` and ``f_{k+1} = f_k + e_k``,
    ``e_k ~ N(0, W_f)``: the model of a load that is unknown but changes little from frame to frame (it
    holds a quasi-static displacement, which white force noise alone would let relax). ``force_noise``:
    a scalar s >= 0 (``W_f = s I``) or a (k, k) symmetric PSD matrix, k the number of force components
    (columns of B).

    Returns DiscreteSystem(A (N + k, N + k), B (N + k, k) = [B; 0] for a known force added to the
    drifting one, Q (N + k, N + k) = blockdiag(Q or 0, W_f)).
    """
    A = np.asarray(system.A, dtype=float)
    B = np.asarray(system.B, dtype=float)
    N, k = B.shape
    if A.shape != (N, N):
        raise StateSpaceError(f"system.A must have shape ({N}, {N}) for B of shape {B.shape}, got {A.shape}")
    Wf = _noise_matrix(force_noise, "force_noise", k)
    Aa = np.block([[A, B], [np.zeros((k, N)), np.eye(k)]])
    Ba = np.vstack([B, np.zeros((k, k))])
    Q = np.zeros((N, N)) if system.Q is None else np.asarray(system.Q, dtype=float)
    Qa = np.zeros((N + k, N + k))
    Qa[:N, :N] = Q
    Qa[N:, N:] = Wf
    return DiscreteSystem(Aa, Ba, Qa)
