"""Reduced-order (modal) Kalman filter for large elastic models.

The full filter of :mod:`.kalman` is dense in the 2n states ``x = [V; V']``; for a 3D model with
thousands of dofs that is unaffordable.  Here the displacement is approximated in a small basis,
``V ~= Phi q`` with ``Phi`` (n, r), and the filter runs on the reduced state ``z = [q; q']`` (2r).
Everything is backend-agnostic: the inputs are the (sparse) matrices M, C, K and a measurement matrix.

Basis (``modal_basis``)
-----------------------
* The ``n_modes`` lowest generalised eigenpairs ``K phi = omega^2 M phi`` by shift-invert Lanczos
  (``scipy.sparse.linalg.eigsh(K, k, M, sigma=sigma)``).  The default shift is a little *below* zero,
  ``sigma = -1e-3 * min_i K_ii / M_ii`` (over ``K_ii > 0``), so ``K - sigma M`` is positive definite
  even when K is singular and rigid / near-zero modes are the ones nearest to the shift.  Small
  problems (``n_modes >= n - 1`` or ``n <= 200``) use the dense ``scipy.linalg.eigh`` instead.
  The stiff (penalty) modes are simply not in the basis: only the lowest part of the spectrum is kept.
* The eigenvectors are M-orthonormalised (Cholesky of ``Phi^T M Phi``).
* Static correction vectors, one per load pattern ``f_j``: the static response ``K^-1 f_j`` (one
  sparse LU of K; if K is singular, of the shifted ``K - sigma M``, i.e. the response with a small
  mass-proportional spring to ground), with its component in the span of the basis removed
  (M-orthogonal projection, applied twice), M-normalised and appended; a vector whose relative M-norm
  after projection is below 1e-8 is numerically dependent and dropped.
* Rayleigh-Ritz: the small dense ``Kr = Phi^T K Phi`` is diagonalised again and the basis rotated, so
  the final basis is M- and K-orthogonal: ``Mr = I``, ``Kr = diag(omega2)``.  ``omega2`` are the
  Rayleigh quotients ``phi^T K phi`` of the final basis vectors (for the pure modes, the eigenvalues).
* ``static_capture[j]`` = ``1 - ||x_j - P x_j||_M / ||x_j||_M`` with ``x_j`` the static response to
  ``f_j`` and ``P`` the M-orthogonal projector onto the *eigenmodes only* (before the correction
  vectors are added): the share of the static response the modes capture on their own.

Reduced dynamics (``reduced_system``)
-------------------------------------
``Mr q'' + Cr q' + Kr q = Phi^T f`` with ``Mr = I``, ``Kr = diag(omega2)`` and ``Cr = Phi^T C Phi``
(diagonal for Rayleigh damping, a dense r x r matrix otherwise).  It is discretised exactly by
``statespace.discretize`` on these small dense matrices (zero-order hold, stable for large omega).
Process noise: white force noise of spectral density W (n, n) in the full model enters the modal
equations as ``Phi^T W Phi``; a scalar q means ``W = q I`` (so the reduced density is ``q Phi^T Phi``).

Filter (``ReducedKalman``, ``reduced_filter``)
----------------------------------------------
Model as in :mod:`.kalman` on z: ``z_{t+1} = A z_t + u_t + w_t``, ``y_t = Hr z_t + v_t`` with
``Hr = [H Phi, 0]`` (H (m, n) observes displacements; an (m, 2n) H observing ``[V; V']`` gives
``Hr = H blockdiag(Phi, Phi)``) and ``u_t = B Phi^T f_t`` for a known force.  As m >> 2r the
measurements are compressed once: with R = L L^T (a scaling for a diagonal R, a dense Cholesky factor
otherwise) the whitened ``L^-1 Hr = Qw Rw`` (thin QR; ``Rw^T Rw = Hr^T R^-1 Hr``, the information
form's matrix), and each update works in those k = min(m, N) coordinates,

    C = I + Rw P Rw^T,   z_post = z + P Rw^T C^-1 Qw^T L^-1 (y - Hr z),   P_post = P - P Rw^T C^-1 Rw P,

the Kalman update by the push-through identity.  No m x m matrix is formed, each frame costs one (k, m)
product plus O(N^3), and unlike the information form P^-1 + Hr^T R^-1 Hr no inverse of the prior is
needed: a singular prior is fine (heavily damped stiff modes make a velocity a deterministic function
of the frame's force).  Mapping a full prior
``x0 ~ N(x0, P0)`` into the basis (``project_state``): ``z0 = T^+ x0``, ``P0_r = T^+ P0 T^+^T`` with
``T^+ = blockdiag(Phi^T M, Phi^T M)`` (the M-orthogonal projection, the exact inverse of
``T = blockdiag(Phi, Phi)`` when the basis is complete).  With all modes the reduced filter is the
full filter in other coordinates: ``A = T A_r T^-1``, ``Q = T Q_r T^T`` and ``x = T z``.

A held force (``reduced_force_system``): the state ``z = [q; q'; g]`` (3r) adds the modal force
``g = Phi^T f``, held over each frame and drifting as a random walk (``statespace.with_force_state``); it
is not observed (``Hr`` has zero columns for it).  This is the model of a load that is unknown but slow,
which holds a quasi-static displacement between frames.

Likelihood (``filter(..., return_loglik=True)``): the innovation log-likelihood of the measurements,
computed in the same compressed coordinates (``update``), for calibrating the noise levels as the full
filter's is used.

Errors: ``KalmanError`` with a one-line message for bad shapes, NaN/inf anywhere in the input
(NaN in y is *not* a missing value here), M or R not symmetric positive definite, too many modes,
a prior covariance or posterior information matrix that is not positive definite or is numerically
singular (condition estimate above 1e14), or a non-finite state.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .kalman import KalmanError
from . import statespace
from .statespace import DiscreteSystem, StateSpaceError, discretize, with_force_state

__all__ = ["ModalBasis", "ReducedKalman", "lowest_modes", "modal_basis", "project_state", "reduced_filter",
           "reduced_force_system", "reduced_system", "to_full"]

_DEPENDENT_TOL = 1e-8   # relative M-norm below which a correction vector is dropped
_DENSE_N = 200          # problems up to this size use dense eigh
_COND_MAX = 1e14        # largest accepted condition estimate of an information matrix


class ModalBasis(NamedTuple):
    """Reduced basis: ``Phi`` (n, r) M-orthonormal and K-orthogonal, ``omega2`` (r,) ascending
    Rayleigh quotients (``Phi^T K Phi = diag(omega2)``), ``static_capture`` (n_loads,) share of each
    load's static response captured by the eigenmodes alone, ``n_modes`` eigenmodes and
    ``n_corrections`` static-correction vectors kept (``r = n_modes + n_corrections``)."""

    Phi: np.ndarray
    omega2: np.ndarray
    static_capture: np.ndarray
    n_modes: int
    n_corrections: int


def _square(X, name: str, n: int | None = None):
    """Validated real square matrix, kept sparse (CSR) if sparse, else a float ndarray (KalmanError)."""
    return statespace._square(X, name, n, KalmanError, sparse=True)


def _check_symmetric(X, name: str) -> None:
    statespace._check_symmetric(X, name, KalmanError)


def _lowest_eigenpairs(M, K, k: int, sigma: float):
    n = M.shape[0]
    if n <= _DENSE_N or k >= n - 1:
        Md = M.toarray() if sp.issparse(M) else M
        Kd = K.toarray() if sp.issparse(K) else K
        return sla.eigh(0.5 * (Kd + Kd.T), 0.5 * (Md + Md.T), subset_by_index=[0, k - 1])
    Ms, Ks = sp.csc_matrix(M), sp.csc_matrix(K)
    # a fixed start vector: ARPACK's own is random, which would make the basis (and results) vary run to run
    v0 = np.random.default_rng(0).standard_normal(n)
    vals, vecs = spla.eigsh(Ks, k, Ms, sigma=sigma, which="LM", v0=v0)
    order = np.argsort(vals)
    return vals[order], vecs[:, order]


def _m_orthonormalise(Phi: np.ndarray, M) -> np.ndarray:
    G = Phi.T @ (M @ Phi)
    L = sla.cholesky(0.5 * (G + G.T), lower=True)
    return sla.solve_triangular(L, Phi.T, lower=True).T          # Phi L^-T


def _static_responses(K, M, F: np.ndarray, sigma: float) -> np.ndarray:
    """K^-1 F (one sparse LU); the shifted K - sigma M if K is singular."""
    scale = max(float(np.linalg.norm(F)), np.finfo(float).tiny)
    for shift in (0.0, sigma):
        A = sp.csc_matrix(K - shift * M)
        try:
            with np.errstate(all="ignore"):
                X = spla.splu(A).solve(F)
        except RuntimeError:                                    # exactly singular
            continue
        if np.all(np.isfinite(X)) and np.linalg.norm(A @ X - F) <= 1e-8 * scale:
            return X
    raise KalmanError("static correction: K (and the shifted K - sigma M) could not be factorised")


def modal_basis(M, K, n_modes: int, loads=(), sigma: float | None = None, modes=None) -> ModalBasis:
    """Lowest ``n_modes`` eigenmodes of (K, M) plus static-correction vectors for ``loads``.

    M : (n, n) SPD mass matrix, K : (n, n) symmetric PSD stiffness (sparse or dense).
    n_modes : 1 <= n_modes <= n.
    loads : load patterns, a sequence of (n,) vectors or an (n, n_loads) array (may be empty).
    sigma : shift of the shift-invert Lanczos, default ``-1e-3 * min(K_ii / M_ii)`` (module docstring);
        must be below the lowest eigenvalue (negative for a singular K).
    modes : optional (n, k >= n_modes) lowest eigenvectors in ascending order, computed before (e.g. by
        :func:`lowest_modes` for the largest of several counts): their first ``n_modes`` columns are used
        instead of a new eigensolution.

    Returns ModalBasis (module docstring).  Raises KalmanError on invalid input.
    """
    M = _square(M, "M")
    n = M.shape[0]
    K = _square(K, "K", n)
    _check_symmetric(M, "M")
    _check_symmetric(K, "K")
    if isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)):
        raise KalmanError(f"n_modes must be an integer, got {n_modes!r}")
    n_modes = int(n_modes)
    if not 1 <= n_modes <= n:
        raise KalmanError(f"n_modes must be between 1 and the number of dofs {n}, got {n_modes}")
    F = np.asarray(loads, dtype=float)
    if F.size == 0:
        F = np.zeros((n, 0))
    elif F.ndim == 1:
        F = F[:, None]
    elif F.ndim == 2 and F.shape[0] != n and F.shape[1] == n:
        F = F.T                                                 # a sequence of (n,) vectors
    if F.ndim != 2 or F.shape[0] != n:
        raise KalmanError(f"loads must be (n,) vectors or an ({n}, n_loads) array, got {np.shape(loads)}")
    if not np.all(np.isfinite(F)):
        raise KalmanError("loads contain NaN or inf")
    dM = M.diagonal() if sp.issparse(M) else np.diag(M)
    dK = K.diagonal() if sp.issparse(K) else np.diag(K)
    if np.any(dM <= 0.0):
        raise KalmanError("M is not positive definite (non-positive diagonal entry)")
    if sigma is None:
        ratio = dK[dK > 0.0] / dM[dK > 0.0]
        sigma = -1e-3 * (float(ratio.min()) if ratio.size else 1.0)
    sigma = float(sigma)
    if not np.isfinite(sigma):
        raise KalmanError(f"sigma must be finite, got {sigma}")

    try:
        if modes is None:
            _, Phi = _lowest_eigenpairs(M, K, n_modes, sigma)
        else:
            Phi = np.asarray(modes, dtype=float)
            if Phi.ndim != 2 or Phi.shape[0] != n or Phi.shape[1] < n_modes or not np.all(np.isfinite(Phi)):
                raise KalmanError(f"modes must be a finite (n={n}, k >= {n_modes}) array, got shape {Phi.shape}")
            Phi = Phi[:, :n_modes]
        Phi = _m_orthonormalise(Phi, M)
    except (np.linalg.LinAlgError, ValueError, RuntimeError, spla.ArpackError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise KalmanError(f"modal_basis: eigensolution failed ({msg}); is M positive definite?") from None

    capture = np.zeros(F.shape[1])
    n_corr = 0
    if F.shape[1]:
        X = _static_responses(K, M, F, sigma)
        MX = M @ X
        norms = np.sqrt(np.maximum(np.einsum("ij,ij->j", X, MX), 0.0))
        rest = X - Phi @ (Phi.T @ MX)
        rest_norm = np.sqrt(np.maximum(np.einsum("ij,ij->j", rest, M @ rest), 0.0))
        capture = np.where(norms > 0.0, 1.0 - rest_norm / np.where(norms > 0.0, norms, 1.0), 1.0)
        for j in range(X.shape[1]):
            if norms[j] == 0.0:
                continue
            v = X[:, j].copy()
            for _ in range(2):                                 # projection twice (re-orthogonalisation)
                v -= Phi @ (Phi.T @ (M @ v))
            nv = float(np.sqrt(max(v @ (M @ v), 0.0)))
            if nv < _DEPENDENT_TOL * norms[j]:
                continue
            Phi = np.column_stack([Phi, v / nv])
            n_corr += 1

    Kr = Phi.T @ (K @ Phi)
    omega2, U = sla.eigh(0.5 * (Kr + Kr.T))                   # Rayleigh-Ritz: M- and K-orthogonal
    Phi = Phi @ U
    if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(omega2))):
        raise KalmanError("modal_basis produced a non-finite basis")
    return ModalBasis(Phi, omega2, capture, n_modes, n_corr)


def lowest_modes(M, K, n_modes: int, sigma: float | None = None):
    """The lowest ``n_modes`` eigenvectors (n, n_modes) of (K, M), M-orthonormal, ascending: the eigenmodes
    of :func:`modal_basis` without its corrections (pass them as its ``modes`` to build several bases from
    one eigensolution)."""
    return modal_basis(M, K, n_modes, sigma=sigma).Phi


def _full_noise(basis: ModalBasis, process_noise):
    if process_noise is None:
        return None
    Phi = basis.Phi
    n = Phi.shape[0]
    if np.ndim(process_noise) == 0 and not sp.issparse(process_noise):
        q = float(process_noise)
        if not (np.isfinite(q) and q >= 0.0):
            raise KalmanError(f"scalar process_noise must be finite and >= 0, got {q}")
        W = q * (Phi.T @ Phi)
    else:
        Wf = _square(process_noise, "process_noise", n)
        _check_symmetric(Wf, "process_noise")
        W = Phi.T @ (Wf @ Phi)
    return 0.5 * (W + W.T)


def reduced_system(basis: ModalBasis, C, dt: float, process_noise=None) -> DiscreteSystem:
    """Exact discretisation of the reduced system ``q'' + Cr q' + diag(omega2) q = Phi^T f``.

    basis : ModalBasis.  C : (n, n) full damping matrix (``Cr = Phi^T C Phi``).  dt : frame interval.
    process_noise : None, a scalar q (full ``W = q I``) or a full (n, n) spectral density W; the
        reduced density is ``Phi^T W Phi``.

    Returns DiscreteSystem(A (2r, 2r), B (2r, r), Q (2r, 2r) or None) for ``z = [q; q']`` with
    ``z_{t+1} = A z_t + B (Phi^T f_t) + w_t``.
    """
    Phi = np.asarray(basis.Phi, dtype=float)
    n, r = Phi.shape
    C = _square(C, "C", n)
    Cr = Phi.T @ (C @ Phi)
    W = _full_noise(basis, process_noise)
    try:
        return discretize(np.eye(r), Cr, np.diag(np.asarray(basis.omega2, dtype=float)), dt,
                          process_noise=W)
    except StateSpaceError as exc:
        raise KalmanError(f"reduced_system: {exc}") from None


def reduced_force_system(basis: ModalBasis, C, dt: float, force_noise, process_noise=None) -> DiscreteSystem:
    """The reduced system with its modal force as a drifting state (``statespace.with_force_state``):
    ``z = [q; q'; g]`` (3r) with ``g = Phi^T f`` held over each frame and ``g_{k+1} = g_k + e_k``.
    ``force_noise``: a scalar s (the full force's increments ``s I``, so ``Cov e = s Phi^T Phi``) or a full
    (n, n) covariance W_f of the increments (``Phi^T W_f Phi``); ``process_noise`` as in
    :func:`reduced_system`."""
    system = reduced_system(basis, C, dt, process_noise=process_noise)
    Wf = _full_noise(basis, force_noise)
    try:
        return with_force_state(system, Wf)
    except StateSpaceError as exc:
        raise KalmanError(f"reduced_force_system: {exc}") from None


def to_full(basis: ModalBasis, z):
    """Full displacements and velocities ``(Phi q, Phi q')`` of reduced states z (2r,) or (T, 2r); the
    states of :func:`reduced_force_system` (3r: their force part is dropped) are accepted too."""
    Phi = basis.Phi
    r = Phi.shape[1]
    z = np.asarray(z, dtype=float)
    if z.shape[-1] not in (2 * r, 3 * r) or z.ndim not in (1, 2):
        raise KalmanError(f"z must have shape (2r={2 * r},) or (T, {2 * r}) (or 3r with force states), got {z.shape}")
    return z[..., :r] @ Phi.T, z[..., r:2 * r] @ Phi.T


def project_state(basis: ModalBasis, M, x, P=None):
    """M-orthogonal projection of a full state x = [V; V'] (2n,) and covariance P (2n, 2n) onto the
    basis: ``z = T^+ x``, ``P_r = T^+ P T^+^T``, ``T^+ = blockdiag(Phi^T M, Phi^T M)``.  Returns z, or
    (z, P_r) if P is given."""
    Phi = basis.Phi
    n, r = Phi.shape
    M = _square(M, "M", n)
    PtM = np.asarray((M @ Phi).T)
    Tp = sla.block_diag(PtM, PtM)
    x = np.asarray(x, dtype=float)
    if x.shape != (2 * n,):
        raise KalmanError(f"x must have shape (2n={2 * n},), got {x.shape}")
    z = Tp @ x
    if P is None:
        return z
    P = np.asarray(P, dtype=float)
    if P.shape != (2 * n, 2 * n):
        raise KalmanError(f"P must have shape ({2 * n}, {2 * n}), got {P.shape}")
    Pr = Tp @ P @ Tp.T
    return z, 0.5 * (Pr + Pr.T)


def _cholesky(X: np.ndarray, what: str):
    """Lower Cholesky factor of an SPD (k, k) matrix; KalmanError if not PD or numerically singular.

    The condition is judged after Jacobi scaling (X / sqrt(d d^T), d = diag X): the states of a filter
    carry different units (displacement, velocity, force), and a covariance that is merely badly scaled
    is factorised as accurately as its scaled form (the factor is diag(sqrt d) times the scaled one's)."""
    X = 0.5 * (X + X.T)
    d = np.diag(X)
    if not (np.all(np.isfinite(d)) and np.all(d > 0.0)):
        raise KalmanError(f"{what} is not positive definite (non-positive diagonal entry)")
    sd = np.sqrt(d)
    try:
        Ls = sla.cholesky(X / np.outer(sd, sd), lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        raise KalmanError(f"{what} is not positive definite (Cholesky failed)") from None
    g = np.diag(Ls)
    if not np.all(np.isfinite(g)) or (g.size and (g.min() / g.max()) ** 2 < 1.0 / _COND_MAX):
        raise KalmanError(f"{what} is numerically singular (condition estimate above {_COND_MAX:.0e} after scaling)")
    return sd[:, None] * Ls


class ReducedKalman:
    """Kalman filter on the reduced state z = [q; q'] (or [q; q'; g]) with the measurements compressed once
(module docstring).

    basis : ModalBasis.  system : DiscreteSystem of ``reduced_system`` (Q may be None: no noise).
    H : (m, n) displacement observation (or (m, 2n) on [V; V']), dense or sparse.
    R : measurement noise, a scalar variance, an (m,) vector of variances, or an (m, m) SPD matrix
        (dense or sparse).
    """

    def __init__(self, basis: ModalBasis, system: DiscreteSystem, H, R):
        Phi = np.asarray(basis.Phi, dtype=float)
        n, r = Phi.shape
        self.basis, self.r = basis, r
        A = np.asarray(system.A, dtype=float)
        N = A.shape[0] if A.ndim == 2 else -1
        if A.ndim != 2 or A.shape != (N, N) or N < 2 * r:
            raise KalmanError(f"system.A must be square with at least 2r = {2 * r} states ([q; q'] first, then "
                              f"any unobserved ones such as a held force), got shape {A.shape}")
        self.N = N
        Q = np.zeros((N, N)) if system.Q is None else np.asarray(system.Q, dtype=float)
        if Q.shape != (N, N):
            raise KalmanError(f"system.Q must have shape ({N}, {N}), got {Q.shape}")
        for name, arr in (("system.A", A), ("system.Q", Q)):
            if not np.all(np.isfinite(arr)):
                raise KalmanError(f"{name} contains NaN or inf")
        ev = np.linalg.eigvalsh(0.5 * (Q + Q.T))
        if ev[0] < -1e-10 * max(abs(ev).max(), np.finfo(float).tiny):
            raise KalmanError("system.Q is not positive semi-definite")
        self.A, self.Q = A, 0.5 * (Q + Q.T)

        if not sp.issparse(H):
            H = np.asarray(H, dtype=float)
        if H.ndim != 2 or H.shape[1] not in (n, 2 * n):
            raise KalmanError(f"H must have shape (m, {n}) or (m, {2 * n}), got {H.shape}")
        if not np.all(np.isfinite(H.data if sp.issparse(H) else H)):
            raise KalmanError("H contains NaN or inf")
        m = H.shape[0]
        if H.shape[1] == n:
            Hr = np.hstack([np.asarray(H @ Phi), np.zeros((m, N - r))])
        else:
            Hr = np.hstack([np.asarray(H[:, :n] @ Phi), np.asarray(H[:, n:] @ Phi), np.zeros((m, N - 2 * r))])
        self.m, self.Hr = m, Hr
        self._whiten, self._logdet_R = self._r_whitener(R, m)
        # the measurements compressed once: the whitened Hr = Qw Rw (thin QR), so that every update works on
        # min(m, N) numbers; Rw^T Rw = Hr^T R^-1 Hr
        self._Qw, self._Rw = np.linalg.qr(self._whiten(Hr), mode="reduced")
        self.G = self._Rw.T @ self._Rw

    @staticmethod
    def _r_whitener(R, m: int):
        """(function X -> L^-1 X with R = L L^T, log det R) after validating R. A diagonal R (a scalar, (m,)
        variances, or a sparse or dense diagonal matrix) scales; any other is factorised densely."""
        if sp.issparse(R):
            R = sp.csr_matrix(R, dtype=float)
            if R.shape != (m, m):
                raise KalmanError(f"R must have shape ({m}, {m}), got {R.shape}")
            if not np.all(np.isfinite(R.data)):
                raise KalmanError("R contains NaN or inf")
            _check_symmetric(R, "R")
            R = R.diagonal() if (R - sp.diags(R.diagonal())).count_nonzero() == 0 else R.toarray()
        R = np.asarray(R, dtype=float)
        if not np.all(np.isfinite(R)):
            raise KalmanError("R contains NaN or inf")
        if R.ndim == 0:
            R = np.full(m, float(R))
        if R.ndim == 1:
            if R.shape != (m,):
                raise KalmanError(f"R as variances must have shape ({m},), got {R.shape}")
            if not np.all(R > 0.0):
                raise KalmanError("R is not positive definite (non-positive variance)")
            sd = np.sqrt(R)
            return (lambda X: X / (sd[:, None] if np.ndim(X) == 2 else sd)), float(np.sum(np.log(R)))
        if R.shape != (m, m):
            raise KalmanError(f"R must be a scalar, ({m},) or ({m}, {m}), got {R.shape}")
        _check_symmetric(R, "R")
        try:
            L = sla.cholesky(0.5 * (R + R.T), lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            raise KalmanError("R is not positive definite (Cholesky failed)") from None
        if not np.all(np.diag(L) > 0.0):
            raise KalmanError("R is not positive definite")
        return (lambda X: sla.solve_triangular(L, X, lower=True, check_finite=False)), \
            2.0 * float(np.sum(np.log(np.diag(L))))

    def update(self, z, P, y, t: int = 0, loglik: bool = False):
        """Measurement update of prior (z, P) with y (m,); returns the posterior (z, P) [, the log-likelihood
        of y under the prior, log N(y; Hr z, Hr P Hr^T + R), if ``loglik``].

        In the compressed coordinates (whitened innovation e~ = L^-1 (y - Hr z), u = Qw^T e~, the k x k matrix
        C = I + Rw P Rw^T, which is positive definite for any PSD P): z+ = z + P Rw^T C^-1 u and
        P+ = P - P Rw^T C^-1 Rw P (the Kalman update, by the push-through identity), so a singular prior is
        fine (a velocity that the frame's force determines: overdamped stiff modes). The likelihood without
        the m x m S = Hr P Hr^T + R: e^T S^-1 e = |e~|^2 - |u|^2 + u^T C^-1 u and log det S = log det R +
        log det C."""
        e = self._whiten(y - self.Hr @ z)
        u = self._Qw.T @ e
        PR = P @ self._Rw.T                                          # (N, k)
        C = np.eye(len(u)) + self._Rw @ PR
        Lc = _cholesky(C, f"frame {t}: innovation covariance (compressed)")
        zp = z + PR @ sla.cho_solve((Lc, True), u, check_finite=False)
        Pp = P - PR @ sla.cho_solve((Lc, True), PR.T, check_finite=False)
        Pp = 0.5 * (Pp + Pp.T)
        self._check(t, zp, Pp, "filtered")
        if not loglik:
            return zp, Pp
        quad = float(e @ e) - float(u @ u) + float(u @ sla.cho_solve((Lc, True), u, check_finite=False))
        logdet = self._logdet_R + 2.0 * float(np.sum(np.log(np.diag(Lc))))
        ll = -0.5 * (quad + logdet + self.m * np.log(2.0 * np.pi))
        if not np.isfinite(ll):
            raise KalmanError(f"frame {t}: the log-likelihood is not finite")
        return zp, Pp, ll

    def predict(self, z, P, u=None, t: int = 0):
        """Prediction to the next frame: ``A z + u``, ``A P A^T + Q``."""
        with np.errstate(over="ignore", invalid="ignore"):
            zn = self.A @ z + (0.0 if u is None else u)
            Pn = self.A @ P @ self.A.T + self.Q
        Pn = 0.5 * (Pn + Pn.T)
        self._check(t + 1, zn, Pn, "predicted")
        return zn, Pn

    @staticmethod
    def _check(t, z, P, what):
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(P))):
            raise KalmanError(f"frame {t}: {what} state or covariance is not finite")

    def filter(self, y, x0_r, P0_r, u=None, return_loglik: bool = False):
        """Filtered means (T, N) and covariances (T, N, N) [, the total log-likelihood of y if
        ``return_loglik``]; y (T, m), x0_r (N,), P0_r (N, N) prior of frame 0, u (T-1, N) known input or None
        (N = 2r, or the size of a system with more states, such as :func:`reduced_force_system`'s 3r)."""
        N = self.N
        y = np.asarray(y, dtype=float)
        if y.ndim != 2 or y.shape[0] < 1 or y.shape[1] != self.m:
            raise KalmanError(f"y must have shape (T, m={self.m}) with T >= 1, got {y.shape}")
        bad = ~np.isfinite(y)
        if bad.any():
            raise KalmanError(f"y contains NaN or inf at frame {int(np.argwhere(bad)[0][0])}")
        T = y.shape[0]
        z = np.asarray(x0_r, dtype=float)
        P = np.asarray(P0_r, dtype=float)
        if z.shape != (N,):
            raise KalmanError(f"x0_r must have shape ({N},), got {z.shape}")
        if P.shape != (N, N):
            raise KalmanError(f"P0_r must have shape ({N}, {N}), got {P.shape}")
        for name, arr in (("x0_r", z), ("P0_r", P)):
            if not np.all(np.isfinite(arr)):
                raise KalmanError(f"{name} contains NaN or inf")
        _check_symmetric(P, "P0_r")
        ev = np.linalg.eigvalsh(0.5 * (P + P.T))
        if ev[0] < -1e-10 * max(abs(ev).max(), np.finfo(float).tiny):
            raise KalmanError("P0_r (the prior covariance) is not positive semi-definite")
        if u is not None:
            u = np.asarray(u, dtype=float)
            if u.shape != (T - 1, N):
                raise KalmanError(f"u must have shape (T-1={T - 1}, {N}), got {u.shape}")
            if not np.all(np.isfinite(u)):
                raise KalmanError("u contains NaN or inf")
        means, covs = np.empty((T, N)), np.empty((T, N, N))
        P = 0.5 * (P + P.T)
        total = 0.0
        for t in range(T):
            if return_loglik:
                z, P, ll = self.update(z, P, y[t], t, loglik=True)
                total += ll
            else:
                z, P = self.update(z, P, y[t], t)
            means[t], covs[t] = z, P
            if t < T - 1:
                z, P = self.predict(z, P, None if u is None else u[t], t)
        return (means, covs, total) if return_loglik else (means, covs)


def reduced_filter(y, basis: ModalBasis, system: DiscreteSystem, H, R, x0_r, P0_r, u=None, return_loglik=False):
    """``ReducedKalman(basis, system, H, R).filter(y, x0_r, P0_r, u, return_loglik)``: filtered means (T, N)
    and covariances (T, N, N) of z = [q; q'] (and a held force for :func:`reduced_force_system`;
    ``to_full`` maps means to displacements / velocities) [, the log-likelihood]."""
    return ReducedKalman(basis, system, H, R).filter(y, x0_r, P0_r, u, return_loglik)
