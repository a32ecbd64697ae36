"""Linear-Gaussian Kalman filter and Rauch-Tung-Striebel smoother.

Model (frames t = 0..T-1), used with the discrete mechanics of ``meshfree.tracking.statespace``
(paper Eq. 24-25: ``x_{t+1} = A x_t + B f_t + w_t``, so ``u_t = B f_t``):

    x_0 ~ N(x0, P0)                       prior of the *first* frame (no prediction before it)
    x_{t+1} = A_t x_t + u_t + w_t,        w_t ~ N(0, Q_t),   t = 0..T-2
    y_t     = H_t x_t + v_t,              v_t ~ N(0, R_t),   t = 0..T-1
    E[w_t v_t^T] = S_t (n, m), default 0  (the noise of a transition and of the frame it starts from)

Correlated noise arises when measurements also drive the model (a measured boundary displacement used as
a known input carries its measurement noise into the transition). With S, the prediction from frame t
conditions w_t on the frame's innovation; equivalently (used here, as it keeps the smoother's form) the
transition is rewritten with noise independent of v_t, on the components observed in the frame:

    A~ = A - S R^-1 H,   u~ = u + S R^-1 y_t,   Q~ = Q - S R^-1 S^T      (R of the observed components)

and the filter and smoother below run on (A~, u~, Q~). S = None or 0 gives the uncorrelated recursion
exactly. [[Q, S], [S^T, R]] must be positive semi-definite and R positive definite where S is nonzero.

Filter per frame t: update with y_t, then predict frame t+1

    S = H P H^T + R,   K = P H^T S^-1  (``cho_solve`` with the Cholesky factor of S, no inverse)
    x <- x + K (y - H x),   P <- (I - K H) P (I - K H)^T + K R K^T   (Joseph form, symmetrised)
    x <- A x + u,           P <- A P A^T + Q                          (symmetrised)

Smoother (RTS), backwards from the last filtered frame, ``G_t = P_t|t A_t^T P_{t+1|t}^-1`` and

    m_t|T = m_t|t + G_t (m_{t+1|T} - m_{t+1|t})
    P_t|T = (I - G_t A_t) P_t|t (I - G_t A_t)^T + G_t (Q_t + P_{t+1|T}) G_t^T

(equal to ``P_t|t + G (P_{t+1|T} - P_{t+1|t}) G^T`` but a sum of PSD terms; a singular
``P_{t+1|t}``, e.g. Q = 0 with a singular A, falls back to its pseudo-inverse).

Conventions
-----------
* Shapes: y (T, m), x0 (n,), P0 (n, n), u (T-1, n) or None.  A and Q are constant (n, n) or
  per-transition stacks (T-1, n, n), S constant (n, m) or (T-1, n, m); H and R are constant (m, n), (m, m) or per-frame stacks
  (T, m, n), (T, m, m).  Outputs are means (T, n) and covariances (T, n, n), time first.
* Missing data: a row of y that is entirely NaN is a missing frame (no update; the posterior equals
  the prediction).  A row that is *partly* NaN updates with its observed components only, i.e.
  with the rows of H and the sub-block of R that belong to them.  inf is never accepted.
* Errors: every problem raises ``KalmanError`` (a ``ValueError``) whose message names the argument
  and, where relevant, the frame: bad shapes; NaN/inf in A, H, Q, R, x0, P0, u; P0, Q or R not
  symmetric or not PSD (min eigenvalue < -1e-10 * max |eigenvalue|); the innovation covariance
  S not positive definite (its Cholesky factorisation fails); a state or covariance that becomes
  non-finite or gets a negative variance during the recursion.
* ``return_loglik=True`` additionally returns log p(y_0..y_{T-1}) (sum of Gaussian innovation
  log-densities over the observed components).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

__all__ = ["KalmanError", "filter_and_smooth", "kalman_filter", "rts_smoother"]

_PSD_TOL = 1e-10
_SYM_TOL = 1e-8


class KalmanError(ValueError):
    """Invalid input or numerical breakdown in the Kalman filter / RTS smoother."""


def _finite(arr: np.ndarray, name: str, stacked: bool) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        if stacked:
            frame = int(np.argwhere(bad)[0][0])
            raise KalmanError(f"{name} contains NaN or inf at frame {frame}")
        raise KalmanError(f"{name} contains NaN or inf")


def _matrix(X, name: str, shape: tuple, count: int, count_label: str):
    """Validate a constant matrix of `shape` or a stack (count, *shape); return (stack, stacked)."""
    arr = np.asarray(X, dtype=float)
    if arr.shape == shape:
        _finite(arr, name, False)
        return np.broadcast_to(arr, (count,) + shape), False
    if arr.shape == (count,) + shape:
        _finite(arr, name, True)
        return arr, True
    raise KalmanError(f"{name} must have shape {shape} or ({count_label}={count}, {shape[0]}, "
                      f"{shape[1]}), got {arr.shape}")


def _check_psd(stack: np.ndarray, name: str, stacked: bool) -> None:
    if stack.shape[0] == 0 or stack.shape[-1] == 0:
        return
    mats = stack if stacked else stack[:1]
    scale = np.max(np.abs(mats), axis=(-2, -1))
    asym = np.max(np.abs(mats - np.swapaxes(mats, -1, -2)), axis=(-2, -1))
    ev = np.linalg.eigvalsh(0.5 * (mats + np.swapaxes(mats, -1, -2)))
    for k in range(mats.shape[0]):
        where = f" at frame {k}" if stacked else ""
        if asym[k] > _SYM_TOL * scale[k]:
            raise KalmanError(f"{name} is not symmetric{where}")
        big = max(np.max(np.abs(ev[k])), np.finfo(float).tiny)
        if ev[k][0] < -_PSD_TOL * big:
            raise KalmanError(f"{name} is not positive semi-definite{where} "
                              f"(min eigenvalue {ev[k][0]:.3e}, max |eigenvalue| {big:.3e})")


def _validate(y, A, H, Q, R, x0, P0, u, S=None):
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or y.shape[0] < 1:
        raise KalmanError(f"y must have shape (T, m) with T >= 1, got {y.shape}")
    T, m = y.shape
    if np.isinf(y).any():
        raise KalmanError(f"y contains inf at frame {int(np.argwhere(np.isinf(y))[0][0])}")
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 1:
        raise KalmanError(f"x0 must have shape (n,), got {x0.shape}")
    n = x0.shape[0]
    _finite(x0, "x0", False)
    P0 = np.asarray(P0, dtype=float)
    if P0.shape != (n, n):
        raise KalmanError(f"P0 must have shape ({n}, {n}), got {P0.shape}")
    _finite(P0, "P0", False)
    _check_psd(P0[None], "P0", False)
    nT = T - 1
    A, _ = _matrix(A, "A", (n, n), nT, "T-1")
    Q, q_st = _matrix(Q, "Q", (n, n), nT, "T-1")
    H, _ = _matrix(H, "H", (m, n), T, "T")
    R, r_st = _matrix(R, "R", (m, m), T, "T")
    _check_psd(Q, "Q", q_st)
    _check_psd(R, "R", r_st)
    if u is None:
        u = np.zeros((nT, n))
    else:
        u = np.asarray(u, dtype=float)
        if u.shape != (nT, n):
            raise KalmanError(f"u must have shape (T-1={nT}, {n}), got {u.shape}")
        _finite(u, "u", True)
    if S is not None:
        S, s_st = _matrix(S, "S", (n, m), nT, "T-1")
        if not np.any(S):
            S = None
        else:
            _check_joint(Q, R, S, q_st or r_st or s_st)
    return y, A, H, Q, R, x0, 0.5 * (P0 + P0.T), u, S


def _check_joint(Q, R, S, stacked):
    """KalmanError unless every [[Q_t, S_t], [S_t^T, R_t]] is a covariance (PSD) with R_t positive
    definite (the decorrelation divides by R)."""
    for t in range(Q.shape[0] if stacked else min(1, Q.shape[0])):
        where = f" at frame {t}" if stacked else ""
        if not np.any(S[t]):
            continue
        J = np.block([[Q[t], S[t]], [S[t].T, R[t]]])
        ev = np.linalg.eigvalsh(0.5 * (J + J.T))
        big = max(np.max(np.abs(ev)), np.finfo(float).tiny)
        if ev[0] < -_PSD_TOL * big:
            raise KalmanError(f"the joint noise covariance [[Q, S], [S^T, R]] is not positive semi-definite{where} "
                              f"(min eigenvalue {ev[0]:.3e}): S is larger than Q and R allow")
        er = np.linalg.eigvalsh(R[t])
        if er[0] <= _PSD_TOL * max(er[-1], np.finfo(float).tiny):
            raise KalmanError(f"R is singular{where}, where S is nonzero: correlated noise needs R positive definite")


def _decorrelated(t, A, H, u, Q, R, S, y, obs):
    """(A~, u~, Q~) of transition t with the noise of frame t's observed components taken out (module
    docstring); the transition itself when S is None or nothing is observed."""
    if S is None or not obs.any():
        return A[t], u[t], Q[t]
    St = S[t][:, obs]
    Rt = R[t][np.ix_(obs, obs)]
    try:
        cf = sla.cho_factor(0.5 * (Rt + Rt.T), lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        raise KalmanError(f"frame {t}: R of the observed components is not positive definite, where S is "
                          "nonzero") from None
    W = sla.cho_solve(cf, St.T, check_finite=False).T          # S R^-1
    Qt = Q[t] - W @ St.T
    return A[t] - W @ H[t][obs], u[t] + W @ y[t, obs], 0.5 * (Qt + Qt.T)


def _check_state(t: int, x: np.ndarray, P: np.ndarray, what: str) -> None:
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
        raise KalmanError(f"frame {t}: {what} state or covariance is not finite")
    d = np.diag(P)
    if d.size and d.min() < -_PSD_TOL * max(d.max(), np.finfo(float).tiny):
        raise KalmanError(f"frame {t}: {what} covariance is not positive semi-definite "
                          f"(negative variance {d.min():.3e})")


def _forward(y, A, H, Q, R, x0, P0, u, cross=None):
    """Run the filter; return filtered and predicted (prior) means/covariances, the log-likelihood and
    the transitions used (A~, Q~ per transition: A, Q themselves without S)."""
    T, n = y.shape[0], x0.shape[0]
    At, Qt = (A, Q) if cross is None else (np.empty(A.shape), np.empty(Q.shape))   # C order (A may be a broadcast view)
    mf, Pf = np.empty((T, n)), np.empty((T, n, n))
    mp, Pp = np.empty((T, n)), np.empty((T, n, n))
    I = np.eye(n)
    x, P = x0.copy(), P0.copy()
    loglik = 0.0
    for t in range(T):
        mp[t], Pp[t] = x, P
        obs = ~np.isnan(y[t])
        if obs.any():
            Ht = H[t][obs]
            Rt = R[t][np.ix_(obs, obs)]
            v = y[t, obs] - Ht @ x
            HP = Ht @ P
            S = HP @ Ht.T + Rt
            S = 0.5 * (S + S.T)
            try:
                cf = sla.cho_factor(S, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                raise KalmanError(f"frame {t}: innovation covariance S = H P H^T + R is not "
                                  f"positive definite (Cholesky failed)") from None
            K = sla.cho_solve(cf, HP, check_finite=False).T  # P H^T S^-1
            x = x + K @ v
            IKH = I - K @ Ht
            P = IKH @ P @ IKH.T + K @ Rt @ K.T
            P = 0.5 * (P + P.T)
            logdet = 2.0 * np.sum(np.log(np.diag(cf[0])))
            maha = v @ sla.cho_solve(cf, v, check_finite=False)
            loglik += -0.5 * (v.size * np.log(2.0 * np.pi) + logdet + maha)
        _check_state(t, x, P, "filtered")
        mf[t], Pf[t] = x, P
        if t < T - 1:
            a, ut, q = _decorrelated(t, A, H, u, Q, R, cross, y, obs)
            if cross is not None:
                At[t], Qt[t] = a, q
            with np.errstate(over="ignore", invalid="ignore"):  # reported by _check_state
                x = a @ x + ut
                P = a @ P @ a.T + q
                P = 0.5 * (P + P.T)
            _check_state(t + 1, x, P, "predicted")
    return mf, Pf, mp, Pp, loglik, At, Qt


def kalman_filter(y, A, H, Q, R, x0, P0, u=None, *, S=None, return_loglik: bool = False):
    """Filtered (posterior) estimates p(x_t | y_0..y_t) of the linear-Gaussian model above.

    y : (T, m) observations (all-NaN row = missing frame, partly-NaN = observed components only).
    A : (n, n) or (T-1, n, n) transition.   H : (m, n) or (T, m, n) observation matrix.
    Q : (n, n) or (T-1, n, n) process noise.   R : (m, m) or (T, m, m) observation noise.
    x0 : (n,), P0 : (n, n) prior of frame 0 (updated by y[0]; no prediction before it).
    u : (T-1, n) known input added in the prediction x_{t+1} = A x_t + u_t, or None.
    S : (n, m) or (T-1, n, m) cross-covariance E[w_t v_t^T] of the transition from frame t and the
        measurement noise of frame t, or None (uncorrelated; 0 gives the same numbers).

    Returns (means (T, n), covariances (T, n, n)) [, log-likelihood] if ``return_loglik``.
    Raises KalmanError (see the module docstring).
    """
    mf, Pf, _, _, loglik, _, _ = _forward(*_validate(y, A, H, Q, R, x0, P0, u, S))
    return (mf, Pf, loglik) if return_loglik else (mf, Pf)


def rts_smoother(y, A, H, Q, R, x0, P0, u=None, *, S=None, return_loglik: bool = False):
    """Rauch-Tung-Striebel smoothed estimates p(x_t | y_0..y_{T-1}); arguments as ``kalman_filter``.

    Returns (means (T, n), covariances (T, n, n)) [, log-likelihood] if ``return_loglik``; the last
    frame equals the filtered estimate.
    """
    _, _, ms, Ps, loglik = filter_and_smooth(y, A, H, Q, R, x0, P0, u, S=S)
    return (ms, Ps, loglik) if return_loglik else (ms, Ps)


def filter_and_smooth(y, A, H, Q, R, x0, P0, u=None, *, S=None):
    """Filtered and RTS-smoothed estimates from one forward pass (``kalman_filter`` then ``rts_smoother``
    would run the filter twice); arguments as ``kalman_filter``. Returns (filtered means (T, n),
    filtered covariances (T, n, n), smoothed means, smoothed covariances, log-likelihood), the same
    numbers as the two functions."""
    y, A, H, Q, R, x0, P0, u, S = _validate(y, A, H, Q, R, x0, P0, u, S)
    mf, Pf, mp, Pp, loglik, A, Q = _forward(y, A, H, Q, R, x0, P0, u, S)   # the decorrelated transitions
    T, n = mf.shape
    ms, Ps = mf.copy(), Pf.copy()
    I = np.eye(n)
    for t in range(T - 2, -1, -1):
        APf = A[t] @ Pf[t]
        try:
            cf = sla.cho_factor(Pp[t + 1], lower=True, check_finite=False)
            G = sla.cho_solve(cf, APf, check_finite=False).T  # P_t|t A^T P_{t+1|t}^-1
        except np.linalg.LinAlgError:
            G = APf.T @ sla.pinvh(Pp[t + 1])
        with np.errstate(over="ignore", invalid="ignore"):  # reported by _check_state
            ms[t] = mf[t] + G @ (ms[t + 1] - mp[t + 1])
            IGA = I - G @ A[t]
            P = IGA @ Pf[t] @ IGA.T + G @ (Q[t] + Ps[t + 1]) @ G.T
        Ps[t] = 0.5 * (P + P.T)
        _check_state(t, ms[t], Ps[t], "smoothed")
    return mf, Pf, ms, Ps, loglik
