"""Kalman filter and RTS smoother with correlated process and measurement noise, S = E[w_t v_t^T].

Checked against the exact conditioning of the joint Gaussian of all states and measurements (to round-off,
with a missing and a partly observed frame), and by a NEES consistency test on data drawn from the model
(mean NEES per frame inside the two-sided 99 % chi-square band; the filter that ignores S falls outside).
"""

import numpy as np
import pytest
from scipy import stats

from meshfree.tracking.kalman import KalmanError, filter_and_smooth, kalman_filter, rts_smoother


def random_model(rng, n=3, m=2, T=5, rho=0.8):
    A = 0.9 * np.linalg.qr(rng.normal(size=(n, n)))[0] + 0.05 * rng.normal(size=(n, n))
    H = rng.normal(size=(m, n))
    # a joint covariance [[Q, S], [S^T, R]] with strong correlation between w and v
    F = rng.normal(size=(n + m, n + m))
    J = F @ F.T + 0.1 * np.eye(n + m)
    d = np.sqrt(np.diag(J))
    J = J / np.outer(d, d)
    J[:n, n:] *= rho / max(np.max(np.abs(J[:n, n:])), 1e-12)
    J[n:, :n] = J[:n, n:].T
    J += (max(0.0, -np.linalg.eigvalsh(J)[0]) + 0.05) * np.eye(n + m)
    Q, S, R = J[:n, :n], J[:n, n:], J[n:, n:]
    x0, P0 = rng.normal(size=n), np.eye(n) * 0.5
    u = rng.normal(size=(T - 1, n)) * 0.3
    return A, H, Q, R, S, x0, P0, u


def joint_gaussian(A, H, Q, R, S, x0, P0, u, T):
    """Means and linear maps of all states X (T n) and measurements Y (T m) in the independent blocks
    z = (e0, (w_0, v_0), ..., (w_{T-2}, v_{T-2}), v_{T-1}), and the block-diagonal covariance of z."""
    n, m = A.shape[0], H.shape[0]
    J = np.block([[Q, S], [S.T, R]])
    size = n + (T - 1) * (n + m) + m
    covz = np.zeros((size, size))
    covz[:n, :n] = P0
    for t in range(T - 1):
        k = n + t * (n + m)
        covz[k:k + n + m, k:k + n + m] = J
    covz[-m:, -m:] = R
    cx, Lx, cy, Ly = [], [], [], []
    c, L = x0.copy(), np.zeros((n, size))
    L[:, :n] = np.eye(n)
    for t in range(T):
        cx.append(c)
        Lx.append(L)
        vcol = (n + t * (n + m) + n) if t < T - 1 else size - m
        Lv = np.zeros((m, size))
        Lv[:, vcol:vcol + m] = np.eye(m)
        cy.append(H @ c)
        Ly.append(H @ L + Lv)
        if t < T - 1:
            k = n + t * (n + m)
            Lw = np.zeros((n, size))
            Lw[:, k:k + n] = np.eye(n)
            c, L = A @ c + u[t], A @ L + Lw
    return np.array(cx), np.array(Lx), np.array(cy), np.array(Ly), covz


def condition(cx, Lx, cy, Ly, covz, y, t_state, frames):
    """Mean and covariance of x_t given the observed components of y in ``frames``."""
    rows_c, rows_L, vals = [], [], []
    for s in frames:
        obs = ~np.isnan(y[s])
        rows_c.append(cy[s][obs])
        rows_L.append(Ly[s][obs])
        vals.append(y[s][obs])
    c_y, L_y, v = np.concatenate(rows_c), np.vstack(rows_L), np.concatenate(vals)
    Sxy = Lx[t_state] @ covz @ L_y.T
    Syy = L_y @ covz @ L_y.T
    gain = np.linalg.solve(Syy, Sxy.T).T
    mean = cx[t_state] + gain @ (v - c_y)
    cov = Lx[t_state] @ covz @ Lx[t_state].T - gain @ Sxy.T
    return mean, cov


def test_filter_and_smoother_equal_the_exact_joint_gaussian_conditioning():
    rng = np.random.default_rng(3)
    T = 6
    A, H, Q, R, S, x0, P0, u = random_model(rng, T=T)
    y = rng.normal(size=(T, H.shape[0]))
    y[2] = np.nan                       # a missing frame
    y[4, 1] = np.nan                    # a partly observed one
    gauss = joint_gaussian(A, H, Q, R, S, x0, P0, u, T)
    mf, Pf, ms, Ps, _ = filter_and_smooth(y, A, H, Q, R, x0, P0, u, S=S)
    for t in range(T):
        mean, cov = condition(*gauss, y, t, range(t + 1))
        np.testing.assert_allclose(mf[t], mean, rtol=0, atol=1e-10)
        np.testing.assert_allclose(Pf[t], cov, rtol=0, atol=1e-10)
        mean, cov = condition(*gauss, y, t, range(T))
        np.testing.assert_allclose(ms[t], mean, rtol=0, atol=1e-10)
        np.testing.assert_allclose(Ps[t], cov, rtol=0, atol=1e-10)
    # the separate functions give the same numbers
    np.testing.assert_array_equal(kalman_filter(y, A, H, Q, R, x0, P0, u, S=S)[0], mf)
    np.testing.assert_array_equal(rts_smoother(y, A, H, Q, R, x0, P0, u, S=S)[0], ms)


def test_zero_cross_covariance_gives_the_uncorrelated_filter_exactly():
    rng = np.random.default_rng(4)
    A, H, Q, R, S, x0, P0, u = random_model(rng)
    y = rng.normal(size=(5, H.shape[0]))
    plain = filter_and_smooth(y, A, H, Q, R, x0, P0, u)
    zero = filter_and_smooth(y, A, H, Q, R, x0, P0, u, S=np.zeros_like(S))
    for a, b in zip(plain, zero):
        np.testing.assert_array_equal(a, b)


def _simulate(rng, A, H, Q, R, S, x0, P0, u, T, runs):
    n, m = A.shape[0], H.shape[0]
    J = np.block([[Q, S], [S.T, R]])
    X, Y = np.empty((runs, T, n)), np.empty((runs, T, m))
    for r in range(runs):
        x = rng.multivariate_normal(x0, P0)
        for t in range(T):
            wv = rng.multivariate_normal(np.zeros(n + m), J)
            X[r, t] = x
            Y[r, t] = H @ x + wv[n:]
            if t < T - 1:
                x = A @ x + u[t] + wv[:n]
    return X, Y


def _mean_nees(X, Y, model, S):
    A, H, Q, R, _, x0, P0, u = model
    runs, T, n = X.shape
    filt, smooth = np.zeros(T), np.zeros(T)
    for r in range(runs):
        mf, Pf, ms, Ps, _ = filter_and_smooth(Y[r], A, H, Q, R, x0, P0, u, S=S)
        for t in range(T):
            e, es = X[r, t] - mf[t], X[r, t] - ms[t]
            filt[t] += e @ np.linalg.solve(Pf[t], e) / runs
            smooth[t] += es @ np.linalg.solve(Ps[t], es) / runs
    return filt, smooth


def test_nees_is_consistent_with_the_cross_covariance_and_not_without_it():
    rng = np.random.default_rng(7)
    T, runs = 6, 600
    model = random_model(rng, T=T, rho=0.9)
    A, H, Q, R, S, x0, P0, u = model
    X, Y = _simulate(rng, A, H, Q, R, S, x0, P0, u, T, runs)
    n = A.shape[0]
    lo, hi = stats.chi2.ppf([0.005, 0.995], runs * n) / runs
    filt, smooth = _mean_nees(X, Y, model, S)
    assert np.all((filt > lo) & (filt < hi)), (filt, lo, hi)
    assert np.all((smooth > lo) & (smooth < hi)), (smooth, lo, hi)
    ignored, _ = _mean_nees(X, Y, model, None)
    assert np.any((ignored < lo) | (ignored > hi)), (ignored, lo, hi)


def test_bad_cross_covariances_are_named():
    rng = np.random.default_rng(5)
    A, H, Q, R, S, x0, P0, u = random_model(rng)
    y = rng.normal(size=(5, H.shape[0]))
    with pytest.raises(KalmanError, match=r"\[\[Q, S\], \[S\^T, R\]\] is not positive semi-definite"):
        kalman_filter(y, A, H, Q, R, x0, P0, u, S=10 * S)
    with pytest.raises(KalmanError, match="S must have shape"):
        kalman_filter(y, A, H, Q, R, x0, P0, u, S=S.T)
    with pytest.raises(KalmanError, match="S contains NaN"):
        kalman_filter(y, A, H, Q, R, x0, P0, u, S=np.full_like(S, np.nan))
    Rs = np.zeros_like(R)
    with pytest.raises(KalmanError, match="R is singular"):
        kalman_filter(y, A, H, Q + np.eye(len(Q)), Rs, x0, P0, u, S=np.zeros_like(S) + 0.0 * S + 1e-30)
