"""Tests of meshfree.tracking.kalman against independent references (closed-form Riccati, a textbook
plain-form filter written here, and the joint-Gaussian batch solution)."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from meshfree.tracking.kalman import KalmanError, filter_and_smooth, kalman_filter, rts_smoother


def random_spd(rng, n, shift=0.1):
    X = rng.standard_normal((n, n))
    return X @ X.T / n + shift * np.eye(n)


def cv_model(rng, dt=0.1):
    """2-D constant-velocity tracking: state [px, py, vx, vy], positions observed."""
    A = np.eye(4)
    A[0, 2] = A[1, 3] = dt
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    Q = random_spd(rng, 4, 0.05) * 0.1
    R = random_spd(rng, 2, 0.2) * 0.5
    x0 = rng.standard_normal(4)
    P0 = random_spd(rng, 4, 0.5)
    return A, H, Q, R, x0, P0


def simulate_model(rng, A, H, Q, R, x0, P0, T, u=None):
    n, m = A.shape[0], H.shape[0]
    x = rng.multivariate_normal(x0, P0)
    ys = []
    for t in range(T):
        ys.append(H @ x + rng.multivariate_normal(np.zeros(m), R))
        if t < T - 1:
            x = A @ x + (0 if u is None else u[t]) + rng.multivariate_normal(np.zeros(n), Q)
    return np.array(ys)


def textbook_filter(y, A, H, Q, R, x0, P0, u):
    """Plain-form covariance update with an explicit inverse (deliberately different code)."""
    x, P = x0, P0
    means, covs = [], []
    for t in range(len(y)):
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        x = x + K @ (y[t] - H @ x)
        P = (np.eye(len(x)) - K @ H) @ P
        means.append(x)
        covs.append(P)
        x = A @ x + u[t] if t < len(y) - 1 else x
        P = A @ P @ A.T + Q
    return np.array(means), np.array(covs)


def test_local_level_converges_to_closed_form_riccati():
    q, r = 0.3, 2.0
    # predicted variance p solves p = (p r)/(p + r) + q  <=>  p^2 - q p - q r = 0
    p_pred = 0.5 * (q + np.sqrt(q * q + 4.0 * q * r))
    p_post = p_pred * r / (p_pred + r)
    gain = p_pred / (p_pred + r)
    rng = np.random.default_rng(0)
    T = 200
    y = np.cumsum(rng.standard_normal(T))[:, None]
    m, P = kalman_filter(y, [[1.0]], [[1.0]], [[q]], [[r]], [0.0], [[10.0]])
    assert m.shape == (T, 1) and P.shape == (T, 1, 1)
    np.testing.assert_allclose(P[-50:, 0, 0], p_post, rtol=0, atol=1e-10)
    # steady-state gain recovered from the mean recursion m_t = m_{t-1} + k (y_t - m_{t-1})
    k_est = (m[-50:, 0] - m[-51:-1, 0]) / (y[-50:, 0] - m[-51:-1, 0])
    np.testing.assert_allclose(k_est, gain, rtol=0, atol=1e-10)


def test_filter_matches_textbook_implementation():
    rng = np.random.default_rng(1)
    A, H, Q, R, x0, P0 = cv_model(rng)
    T = 40
    u = 0.01 * rng.standard_normal((T - 1, 4))
    y = simulate_model(rng, A, H, Q, R, x0, P0, T, u)
    m, P = kalman_filter(y, A, H, Q, R, x0, P0, u=u)
    m_ref, P_ref = textbook_filter(y, A, H, Q, R, x0, P0, u)
    np.testing.assert_allclose(m, m_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(P, P_ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))


def joint_gaussian_posterior(y, A, H, Q, R, x0, P0, u):
    """Posterior of the stacked states X = (x_0..x_{T-1}) from the full information matrix."""
    T, n = y.shape[0], A.shape[0]
    L = np.zeros((T * n, T * n))
    eta = np.zeros(T * n)
    P0i, Qi, Ri = np.linalg.inv(P0), np.linalg.inv(Q), np.linalg.inv(R)
    s = [slice(t * n, (t + 1) * n) for t in range(T)]
    L[s[0], s[0]] += P0i
    eta[s[0]] += P0i @ x0
    for t in range(T - 1):  # (x_{t+1} - A x_t - u_t)^T Qi (...)
        L[s[t], s[t]] += A.T @ Qi @ A
        L[s[t], s[t + 1]] -= A.T @ Qi
        L[s[t + 1], s[t]] -= Qi @ A
        L[s[t + 1], s[t + 1]] += Qi
        eta[s[t]] -= A.T @ Qi @ u[t]
        eta[s[t + 1]] += Qi @ u[t]
    for t in range(T):
        if np.isnan(y[t]).all():  # missing frame: no likelihood term
            continue
        L[s[t], s[t]] += H.T @ Ri @ H
        eta[s[t]] += H.T @ Ri @ y[t]
    cov = np.linalg.inv(L)
    mean = cov @ eta
    return mean.reshape(T, n), np.array([cov[s[t], s[t]] for t in range(T)])


def marginal_loglik(y, A, H, Q, R, x0, P0, u):
    """log N(vec y; mean, cov) of all observations, from the prior moments of the stacked states."""
    T, n = y.shape[0], A.shape[0]
    means = [x0]
    for t in range(T - 1):
        means.append(A @ means[-1] + u[t])
    # prior covariance blocks Cov(x_s, x_t) = A^{t-s} Var(x_s), s <= t
    var = [P0]
    for t in range(T - 1):
        var.append(A @ var[-1] @ A.T + Q)
    Sx = np.zeros((T * n, T * n))
    for s_ in range(T):
        C = var[s_]
        for t in range(s_, T):
            Sx[t * n:(t + 1) * n, s_ * n:(s_ + 1) * n] = C
            Sx[s_ * n:(s_ + 1) * n, t * n:(t + 1) * n] = C.T
            C = A @ C
    Hb = np.kron(np.eye(T), H)
    Sy = Hb @ Sx @ Hb.T + np.kron(np.eye(T), R)
    return multivariate_normal(Hb @ np.concatenate(means), Sy).logpdf(y.reshape(-1))


def test_rts_smoother_equals_batch_joint_gaussian_solution():
    rng = np.random.default_rng(2)
    A, H, Q, R, x0, P0 = cv_model(rng)
    T = 25
    u = 0.05 * rng.standard_normal((T - 1, 4))
    y = simulate_model(rng, A, H, Q, R, x0, P0, T, u)
    ms, Ps, ll = rts_smoother(y, A, H, Q, R, x0, P0, u=u, return_loglik=True)
    m_ref, P_ref = joint_gaussian_posterior(y, A, H, Q, R, x0, P0, u)
    np.testing.assert_allclose(ms, m_ref, rtol=0, atol=1e-8)
    np.testing.assert_allclose(Ps, P_ref, rtol=0, atol=1e-8)
    mf, Pf, llf = kalman_filter(y, A, H, Q, R, x0, P0, u=u, return_loglik=True)
    np.testing.assert_array_equal(ms[-1], mf[-1])
    np.testing.assert_array_equal(Ps[-1], Pf[-1])
    assert ll == llf
    assert ll == pytest.approx(marginal_loglik(y, A, H, Q, R, x0, P0, u), rel=1e-10)


def test_filter_and_smooth_is_the_filter_and_the_smoother_bit_for_bit():
    """One forward pass for both (the Kalman study's run): the same numbers as kalman_filter and
    rts_smoother, here with a missing frame, a partly observed one and an input."""
    rng = np.random.default_rng(5)
    A, H, Q, R, x0, P0 = cv_model(rng)
    T = 12
    u = 0.05 * rng.standard_normal((T - 1, 4))
    y = simulate_model(rng, A, H, Q, R, x0, P0, T, u)
    y[3] = np.nan
    y[7, 0] = np.nan
    mf, Pf, ms, Ps, ll = filter_and_smooth(y, A, H, Q, R, x0, P0, u=u)
    for got, want in zip((mf, Pf, ll), kalman_filter(y, A, H, Q, R, x0, P0, u=u, return_loglik=True)):
        np.testing.assert_array_equal(got, want)
    for got, want in zip((ms, Ps, ll), rts_smoother(y, A, H, Q, R, x0, P0, u=u, return_loglik=True)):
        np.testing.assert_array_equal(got, want)
    assert np.isfinite(ll) and not np.array_equal(ms, mf)


def test_missing_frame_skips_update():
    rng = np.random.default_rng(3)
    A, H, Q, R, x0, P0 = cv_model(rng)
    y = simulate_model(rng, A, H, Q, R, x0, P0, 10)
    y[4] = np.nan
    y[9] = np.nan  # missing last frame too
    m, P = kalman_filter(y, A, H, Q, R, x0, P0)
    for t in (4, 9):
        np.testing.assert_allclose(P[t], A @ P[t - 1] @ A.T + Q, rtol=0, atol=1e-14)
        np.testing.assert_allclose(m[t], A @ m[t - 1], rtol=0, atol=1e-14)
    # the smoother handles the gaps too: still the batch solution over the observed frames
    ms, Ps = rts_smoother(y, A, H, Q, R, x0, P0)
    m_ref, P_ref = joint_gaussian_posterior(y, A, H, Q, R, x0, P0, np.zeros((9, 4)))
    np.testing.assert_allclose(ms, m_ref, rtol=0, atol=1e-8)
    np.testing.assert_allclose(Ps, P_ref, rtol=0, atol=1e-8)
    np.testing.assert_array_equal(Ps[-1], P[-1])


def one_update(x, P, H, R, y):
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    return x + K @ (y - H @ x), (np.eye(len(x)) - K @ H) @ P


def test_partly_missing_row_uses_observed_components_only():
    rng = np.random.default_rng(4)
    A, H, Q, R, x0, P0 = cv_model(rng)
    y = simulate_model(rng, A, H, Q, R, x0, P0, 3)
    y[1, 0] = np.nan
    m, P = kalman_filter(y, A, H, Q, R, x0, P0)
    xp, Pp = A @ m[0], A @ P[0] @ A.T + Q
    xr, Pr = one_update(xp, Pp, H[1:], R[1:, 1:], y[1, 1:])
    np.testing.assert_allclose(m[1], xr, rtol=0, atol=1e-12)
    np.testing.assert_allclose(P[1], Pr, rtol=0, atol=1e-12)


def test_single_frame_is_one_update_without_prediction():
    rng = np.random.default_rng(5)
    A, H, Q, R, x0, P0 = cv_model(rng)
    y = rng.standard_normal((1, 2))
    xr, Pr = one_update(x0, P0, H, R, y[0])
    for fn in (kalman_filter, rts_smoother):
        m, P = fn(y, A, H, Q, R, x0, P0)
        assert m.shape == (1, 4) and P.shape == (1, 4, 4)
        np.testing.assert_allclose(m[0], xr, rtol=0, atol=1e-13)
        np.testing.assert_allclose(P[0], Pr, rtol=0, atol=1e-13)


def test_per_frame_stacks_equal_constant_matrices():
    rng = np.random.default_rng(6)
    A, H, Q, R, x0, P0 = cv_model(rng)
    T = 8
    y = simulate_model(rng, A, H, Q, R, x0, P0, T)
    ref = rts_smoother(y, A, H, Q, R, x0, P0)
    rep = lambda X, k: np.repeat(X[None], k, axis=0)  # noqa: E731
    got = rts_smoother(y, rep(A, T - 1), rep(H, T), rep(Q, T - 1), rep(R, T), x0, P0)
    for a, b in zip(ref, got):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)


def test_errors_name_argument_and_frame():
    rng = np.random.default_rng(7)
    A, H, Q, R, x0, P0 = cv_model(rng)
    T = 6
    y = simulate_model(rng, A, H, Q, R, x0, P0, T)
    assert issubclass(KalmanError, ValueError)
    bad_A = A.copy()
    bad_A[0, 1] = np.nan
    with pytest.raises(KalmanError, match=r"^A contains NaN"):
        kalman_filter(y, bad_A, H, Q, R, x0, P0)
    stack = np.repeat(A[None], T - 1, axis=0)
    stack[2, 0, 0] = np.inf
    with pytest.raises(KalmanError, match=r"A contains NaN or inf at frame 2"):
        rts_smoother(y, stack, H, Q, R, x0, P0)
    bad_P0 = P0 - 2.0 * np.linalg.eigvalsh(P0)[-1] * np.outer([1, 0, 0, 0], [1, 0, 0, 0])
    with pytest.raises(KalmanError, match=r"P0 is not positive semi-definite"):
        kalman_filter(y, A, H, Q, R, x0, bad_P0)
    with pytest.raises(KalmanError, match=r"R is not symmetric"):
        kalman_filter(y, A, H, Q, R + np.array([[0, 1.0], [0, 0]]), x0, P0)
    with pytest.raises(KalmanError, match=r"x0 contains NaN"):
        kalman_filter(y, A, H, Q, R, np.full(4, np.nan), P0)
    # degenerate innovation covariance (exact prior, noiseless observation) at frame 0
    with pytest.raises(KalmanError, match=r"frame 0: innovation covariance"):
        kalman_filter(y, A, H, Q, np.zeros((2, 2)), x0, np.zeros((4, 4)))
    # a state that overflows during the recursion is reported with its frame
    with pytest.raises(KalmanError, match=r"frame \d+: predicted state or covariance is not finite"):
        kalman_filter(np.full((T, 2), np.nan), 1e200 * np.eye(4), H, Q, R, x0, P0)
    y_inf = y.copy()
    y_inf[3, 1] = np.inf
    with pytest.raises(KalmanError, match=r"y contains inf at frame 3"):
        kalman_filter(y_inf, A, H, Q, R, x0, P0)


def test_shape_validation_messages():
    rng = np.random.default_rng(8)
    A, H, Q, R, x0, P0 = cv_model(rng)
    y = simulate_model(rng, A, H, Q, R, x0, P0, 5)
    with pytest.raises(KalmanError, match=r"y must have shape \(T, m\)"):
        kalman_filter(y[:, 0], A, H, Q, R, x0, P0)
    with pytest.raises(KalmanError, match=r"H must have shape \(2, 4\)"):
        kalman_filter(y, A, H[:, :3], Q, R, x0, P0)
    with pytest.raises(KalmanError, match=r"u must have shape \(T-1=4, 4\)"):
        kalman_filter(y, A, H, Q, R, x0, P0, u=np.zeros((5, 4)))
    with pytest.raises(KalmanError, match=r"P0 must have shape"):
        kalman_filter(y, A, H, Q, R, x0, P0[:3, :3])


def test_smoother_with_singular_prediction_covariance():
    # Q = 0 and a singular A make P_{t+1|t} singular: the smoother falls back to a pseudo-inverse
    A = np.array([[1.0, 0.1], [0.0, 0.0]])
    H = np.array([[1.0, 0.0]])
    R = np.array([[0.5]])
    x0, P0 = np.array([0.3, -0.2]), np.diag([1.0, 2.0])
    y = np.array([[0.1], [0.4], [0.2], [0.5]])
    ms, Ps = rts_smoother(y, A, H, np.zeros((2, 2)), R, x0, P0)
    assert np.all(np.isfinite(ms)) and np.all(np.isfinite(Ps))
    np.testing.assert_allclose(ms[1:, 1], 0.0, atol=1e-14)  # x2 = 0 exactly after one step
    # limit of the regular case Q = eps I
    ms_e, Ps_e = rts_smoother(y, A, H, 1e-10 * np.eye(2), R, x0, P0)
    np.testing.assert_allclose(ms, ms_e, rtol=0, atol=1e-6)
    np.testing.assert_allclose(Ps, Ps_e, rtol=0, atol=1e-6)


def test_filter_on_stiff_discretised_mechanics():
    """End-to-end with meshfree.tracking.statespace at alpha/E = 1e8: Q_d passes the PSD checks and the
    smoother never increases the filtered variances."""
    from meshfree.tracking.statespace import discretize

    rng = np.random.default_rng(9)
    n = 5
    X = rng.standard_normal((n, n))
    M = X @ X.T / n + np.eye(n)
    Y = rng.standard_normal((n, n))
    b = rng.standard_normal((1, n))
    K = Y @ Y.T / n + 0.1 * np.eye(n) + 1e8 * b.T @ b
    C = 0.05 * M + 1e-3 * K
    A, B, Q = discretize(M, C, K, 0.05, process_noise=0.1)
    H = np.hstack([np.eye(n), np.zeros((n, n))])
    R = 1e-4 * np.eye(n)
    T = 12
    f = rng.standard_normal((T - 1, n))
    x0 = np.zeros(2 * n)
    P0 = np.diag(np.r_[np.full(n, 1e-2), np.full(n, 1e-1)])
    y = simulate_model(rng, A, H, Q + 1e-30 * np.eye(2 * n), R, x0, P0, T, u=f @ B.T)
    mf, Pf = kalman_filter(y, A, H, Q, R, x0, P0, u=f @ B.T)
    ms, Ps = rts_smoother(y, A, H, Q, R, x0, P0, u=f @ B.T)
    dvar = np.diagonal(Pf, axis1=1, axis2=2) - np.diagonal(Ps, axis1=1, axis2=2)
    assert np.all(dvar >= -1e-12 * np.diagonal(Pf, axis1=1, axis2=2))
    assert np.all(np.isfinite(ms))
