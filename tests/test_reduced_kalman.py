"""Tests of meshfree.tracking.reduced (modal basis, static correction, reduced discretisation and the
reduced Kalman filter, its update on the QR-compressed measurements) on a spring-mass chain fixed at one end."""

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from meshfree.tracking import statespace
from meshfree.tracking.kalman import KalmanError, kalman_filter
from meshfree.tracking.reduced import (ReducedKalman, lowest_modes, modal_basis, project_state, reduced_filter,
                                       reduced_force_system, reduced_system, to_full)


def chain(n, seed=0, a=0.05, b=0.002):
    """Sparse M (lumped, varying masses), K (varying springs, node 0 tied to ground), Rayleigh C."""
    rng = np.random.default_rng(seed)
    k = np.linspace(1.0, 2.0, n) * n ** 2      # spring i joins node i-1 and i (spring 0: to ground)
    main = k.copy()
    main[:-1] += k[1:]
    K = sp.diags([main, -k[1:], -k[1:]], [0, -1, 1], format="csr")
    M = sp.diags((1.0 + 0.3 * rng.random(n)) / n, format="csr")
    C = a * M + b * K
    return M, C, K


def test_modal_basis_matches_dense_eigh():
    M, C, K = chain(300)
    basis = modal_basis(M, K, 12)                                   # n > 200: shift-invert Lanczos
    ref = sla.eigh(K.toarray(), M.toarray(), eigvals_only=True)[:12]
    assert basis.Phi.shape == (300, 12)
    assert np.max(np.abs(basis.omega2 - ref) / ref) < 1e-8
    Phi = basis.Phi
    assert np.max(np.abs(Phi.T @ (M @ Phi) - np.eye(12))) < 1e-10
    Kr = Phi.T @ (K @ Phi)
    assert np.max(np.abs(Kr - np.diag(np.diag(Kr)))) < 1e-10 * np.max(np.abs(Kr))
    assert np.allclose(np.diag(Kr), basis.omega2, rtol=1e-10)


def test_static_correction_exact():
    M, C, K = chain(300)
    n = 300
    f = np.zeros(n)
    f[-1] = 1.0                                                      # tip load
    f2 = np.sin(np.linspace(0, 7, n))                                # distributed load
    x_ref = sla.solve(K.toarray(), np.column_stack([f, f2]))
    plain = modal_basis(M, K, 4, loads=[f, f2])
    modes = modal_basis(M, K, 4)
    assert plain.n_corrections == 2 and plain.Phi.shape == (n, 6)
    assert np.all(plain.static_capture < 1.0) and np.all(plain.static_capture > 0.5)
    Phi = plain.Phi
    Kr = Phi.T @ (K @ Phi)
    assert np.max(np.abs(Kr - np.diag(np.diag(Kr)))) < 1e-10 * np.max(np.abs(Kr))
    assert np.max(np.abs(Phi.T @ (M @ Phi) - np.eye(6))) < 1e-10
    for j, load in enumerate((f, f2)):
        xr = Phi @ ((Phi.T @ load) / plain.omega2)
        assert np.linalg.norm(xr - x_ref[:, j]) < 1e-8 * np.linalg.norm(x_ref[:, j])
        xm = modes.Phi @ ((modes.Phi.T @ load) / modes.omega2)
        assert np.linalg.norm(xm - x_ref[:, j]) > 1e-4 * np.linalg.norm(x_ref[:, j])
    # a load whose response is already in the span is dropped as dependent
    g = M @ modes.Phi[:, 0]
    dep = modal_basis(M, K, 4, loads=g)
    assert dep.n_corrections == 0 and dep.static_capture[0] == pytest.approx(1.0, abs=1e-8)
    print("static capture (tip, distributed) with 4 modes:", plain.static_capture)


def test_free_chain_rigid_mode():
    """Singular K (no spring to ground): the shift below zero finds the rigid mode, and the static
    correction uses the shifted factorisation."""
    M, C, K = chain(300)
    K = K.tolil()
    K[0, 0] -= 300 ** 2 * 1.0                                        # remove the ground spring
    K = K.tocsr()
    basis = modal_basis(M, K, 6, loads=np.linspace(-1.0, 1.0, 300))
    ref = sla.eigh(K.toarray(), M.toarray(), eigvals_only=True)[:6]
    assert abs(basis.omega2[0]) < 1e-8 * ref[1]
    assert np.max(np.abs(basis.omega2[1:6] - ref[1:]) / ref[1:]) < 1e-8
    assert basis.n_corrections == 1
    Phi = basis.Phi
    assert np.max(np.abs(Phi.T @ (M @ Phi) - np.eye(7))) < 1e-10
    rigid = Phi[:, 0] / Phi[0, 0]
    assert np.max(np.abs(rigid - 1.0)) < 1e-8


def test_reduced_discretisation_matches_statespace():
    M, C, K = chain(300)
    basis = modal_basis(M, K, 6, loads=np.ones(300))
    sysr = reduced_system(basis, C, 0.01, process_noise=0.3)
    Phi = basis.Phi
    ref = statespace.discretize(Phi.T @ (M @ Phi), Phi.T @ (C @ Phi), Phi.T @ (K @ Phi), 0.01,
                                process_noise=0.3 * Phi.T @ Phi)
    for got, want in zip(sysr, ref):
        assert np.max(np.abs(got - want)) < 1e-10 * np.max(np.abs(want))
    # one mode against a 1-DOF system
    one = statespace.discretize(np.eye(1), np.array([[0.05 + 0.002 * basis.omega2[0]]]),  # Rayleigh
                                np.array([[basis.omega2[0]]]), 0.01, process_noise=0.3 * Phi[:, 0] @ Phi[:, 0])
    r = Phi.shape[1]
    idx = [0, r]
    assert np.max(np.abs(sysr.A[np.ix_(idx, idx)] - one.A)) < 1e-10
    assert np.max(np.abs(sysr.B[idx, 0] - one.B[:, 0])) < 1e-10 * np.max(np.abs(one.B))
    assert np.max(np.abs(sysr.Q[np.ix_(idx, idx)] - one.Q)) < 1e-10 * np.max(np.abs(one.Q))


def _problem(n, m, T, dt, rng, q=1e-4, sigma_v=None):
    M, C, K = chain(n)
    pos = np.linspace(0, n - 1, m)
    lo = np.minimum(pos.astype(int), n - 2)
    w = pos - lo
    H = sp.csr_matrix((np.r_[1 - w, w], (np.r_[np.arange(m), np.arange(m)], np.r_[lo, lo + 1])),
                      shape=(m, n))
    full = statespace.discretize(M, C, K, dt, process_noise=q)
    f = np.zeros(n)
    f[-1] = 1.0
    t = np.arange(T - 1) * dt
    forces = np.outer(np.sin(2 * np.pi * 1.5 * t), f)
    x_true = statespace.simulate(full.A, full.B, np.zeros(2 * n), forces)
    amp = np.max(np.abs(x_true[:, :n]))
    sv = 0.02 * amp if sigma_v is None else sigma_v
    y = x_true[:, :n] @ H.T + sv * rng.standard_normal((T, m))
    return M, C, K, H, full, f, forces, x_true, y, sv ** 2, amp


def test_all_modes_equals_full_filter():
    rng = np.random.default_rng(1)
    n, m, T, dt, q = 20, 30, 25, 0.02, 1e-3
    M, C, K, H, full, f, forces, x_true, y, rv, amp = _problem(n, m, T, dt, rng, q=q)
    basis = modal_basis(M, K, n)                                      # complete basis
    sysr = reduced_system(basis, C, dt, process_noise=q)
    x0 = np.zeros(2 * n)
    P0 = sla.block_diag(1e-2 * amp ** 2 * np.eye(n), 1.0 * amp ** 2 * np.eye(n))
    Hf = np.hstack([H.toarray(), np.zeros((m, n))])
    R = rv * np.eye(m)
    mf, Pf = kalman_filter(y, full.A, Hf, full.Q, R, x0, P0, u=forces @ full.B.T)
    z0, P0r = project_state(basis, M, x0, P0)
    ur = (forces @ basis.Phi) @ sysr.B.T
    Tm = sla.block_diag(basis.Phi, basis.Phi)
    for Rarg in (R, rv * np.ones(m), sp.csr_matrix(R)):
        mr, Pr = reduced_filter(y, basis, sysr, H, Rarg, z0, P0r, u=ur)
        xm = mr @ Tm.T
        assert np.max(np.abs(xm - mf)) < 1e-8 * np.max(np.abs(mf))
        Pm = Tm @ Pr @ Tm.T
        assert np.max(np.abs(Pm - Pf)) < 1e-8 * np.max(np.abs(Pf))
    V, Vd = to_full(basis, mr)
    assert np.allclose(V, mf[:, :n], rtol=0, atol=1e-8 * amp)
    assert np.allclose(Vd, mf[:, n:], rtol=0, atol=1e-8 * np.max(np.abs(mf[:, n:])))
    # a general SPD (non-diagonal, sparse) R
    Rs = sp.diags([rv * 2.0 * np.ones(m), -0.5 * rv * np.ones(m - 1), -0.5 * rv * np.ones(m - 1)],
                  [0, 1, -1], format="csc")
    mf2, Pf2 = kalman_filter(y, full.A, Hf, full.Q, Rs.toarray(), x0, P0, u=forces @ full.B.T)
    for Rarg in (Rs, Rs.toarray()):
        mr2, Pr2 = reduced_filter(y, basis, sysr, H, Rarg, z0, P0r, u=ur)
        assert np.max(np.abs(mr2 @ Tm.T - mf2)) < 1e-8 * np.max(np.abs(mf2))
        assert np.max(np.abs(Tm @ Pr2 @ Tm.T - Pf2)) < 1e-8 * np.max(np.abs(Pf2))


def test_agreement_grows_with_modes():
    rng = np.random.default_rng(2)
    n, m, T, dt, q = 300, 300, 40, 0.01, 1e-4
    M, C, K, H, full, f, forces, x_true, y, rv, amp = _problem(n, m, T, dt, rng, q=q)
    x0 = np.zeros(2 * n)
    P0 = sla.block_diag(1e-2 * amp ** 2 * np.eye(n), 1e-2 * amp ** 2 * np.eye(n))
    Hf = sp.hstack([H, sp.csr_matrix((m, n))]).toarray()
    mf, _ = kalman_filter(y, full.A, Hf, full.Q, rv * np.eye(m), x0, P0, u=forces @ full.B.T)
    # frame 0 is left out: there the full filter's posterior is its broad prior updated with one noisy
    # frame, whose high-mode part is fitted noise that no truncated basis can represent
    rs = [2, 5, 10, 20, 40]
    errs, errs_corr = [], []
    for r in rs:
        for loads, out in (((), errs), (f, errs_corr)):
            basis = modal_basis(M, K, r, loads=loads)
            sysr = reduced_system(basis, C, dt, process_noise=q)
            z0, P0r = project_state(basis, M, x0, P0)
            mr, _ = reduced_filter(y, basis, sysr, H, rv, z0, P0r, u=(forces @ basis.Phi) @ sysr.B.T)
            V, _ = to_full(basis, mr)
            out.append(np.max(np.abs(V - mf[:, :n])[1:]) / amp)
    errs, errs_corr = np.array(errs), np.array(errs_corr)
    print("max positional error / amplitude vs r (modes):", dict(zip(rs, errs.round(6))))
    print("same with the tip-load static correction:", dict(zip(rs, errs_corr.round(6))))
    assert np.all(np.diff(errs) < 0)
    slope = np.polyfit(np.log(rs), np.log(errs), 1)[0]
    print("log-log slope", slope)
    assert slope < -0.8
    assert errs[-1] < 0.005 and errs[0] > 0.03
    assert np.all(errs_corr < errs) and errs_corr[-1] < 0.001


def test_force_state_and_likelihood_equal_the_full_filter():
    """With all modes, the held-force system (state [q; q'; g]) is the full one with its force as a state
    (statespace.with_force_state) in other coordinates, f = M Phi g: the means, covariances and the
    innovation log-likelihood agree with kalman_filter's."""
    rng = np.random.default_rng(5)
    n, m, T, dt, q, s = 12, 18, 20, 0.02, 1e-4, 1e-2
    M, C, K, H, full, f, forces, x_true, y, rv, amp = _problem(n, m, T, dt, rng, q=q)
    basis = modal_basis(M, K, n)
    sysr = reduced_force_system(basis, C, dt, s, process_noise=q)
    sysf = statespace.with_force_state(full, s)
    assert sysr.A.shape == (3 * n, 3 * n) and sysf.A.shape == (3 * n, 3 * n)
    Phi = basis.Phi
    Tm = sla.block_diag(Phi, Phi, M.toarray() @ Phi if sp.issparse(M) else M @ Phi)
    P0 = 1e-3 * amp ** 2 * np.eye(3 * n)
    Hf = np.hstack([H.toarray(), np.zeros((m, 2 * n))])
    mf, Pf, llf = kalman_filter(y, sysf.A, Hf, sysf.Q, rv * np.eye(m), np.zeros(3 * n), P0, return_loglik=True)
    Ti = np.linalg.inv(Tm)
    for Rarg in (rv, rv * np.eye(m), sp.identity(m, format="csc") * rv):
        mr, Pr, llr = reduced_filter(y, basis, sysr, H, Rarg, np.zeros(3 * n), Ti @ P0 @ Ti.T, return_loglik=True)
        assert np.max(np.abs(mr @ Tm.T - mf)) < 1e-8 * np.max(np.abs(mf))
        assert np.max(np.abs(Tm @ Pr[-1] @ Tm.T - Pf[-1])) < 1e-8 * np.max(np.abs(Pf[-1]))
        assert abs(llr - llf) < 1e-8 * abs(llf)
    V, _ = to_full(basis, mr)
    assert np.allclose(V, mf[:, :n], rtol=0, atol=1e-8 * amp)


def test_bases_from_one_eigensolution_equal_their_own():
    """modal_basis with the modes of one larger eigensolution (lowest_modes) spans what it spans alone, with
    and without static corrections (M-orthogonal projectors equal to 1e-8)."""
    M, C, K = chain(120)
    f = np.zeros(120)
    f[-1] = 1.0
    modes = lowest_modes(M, K, 30)
    for k in (3, 10, 30):
        for loads in ((), f):
            a = modal_basis(M, K, k, loads=loads)
            b = modal_basis(M, K, k, loads=loads, modes=modes)
            Pa = a.Phi @ a.Phi.T @ M
            Pb = b.Phi @ b.Phi.T @ M
            assert a.Phi.shape == b.Phi.shape and np.max(np.abs(Pa - Pb)) < 1e-8
            assert np.allclose(a.omega2, b.omega2, rtol=1e-8)
    with pytest.raises(KalmanError, match="modes must be"):
        modal_basis(M, K, 31, modes=modes)


def test_information_update_equals_covariance_update():
    """One information-form step at r = 40, m = 2000 (far more measurements than states) against the
    covariance form P H^T (H P H^T + R)^-1 on the same numbers."""
    rng = np.random.default_rng(3)
    n, m, r = 1000, 2000, 40
    M, C, K = chain(n)
    basis = modal_basis(M, K, r)
    sysr = reduced_system(basis, C, 0.01, process_noise=1e-4)
    H = sp.random(m, n, density=0.003, random_state=4, format="csr") + sp.eye(m, n)
    Rv = 1e-4 * (1.0 + rng.random(m))
    kf = ReducedKalman(basis, sysr, H, Rv)
    y = rng.standard_normal(m) * 1e-2
    z0, P0 = 1e-3 * rng.standard_normal(2 * r), np.eye(2 * r)
    z, P, ll = kf.update(z0, P0, y, loglik=True)
    Hr = kf.Hr
    S = Hr @ P0 @ Hr.T + np.diag(Rv)
    Kg = P0 @ Hr.T @ np.linalg.inv(S)
    e = y - Hr @ z0
    assert np.max(np.abs(z - (z0 + Kg @ e))) < 1e-8 * np.max(np.abs(z))
    assert np.max(np.abs(P - (P0 - Kg @ Hr @ P0))) < 1e-8
    sign, logdet = np.linalg.slogdet(S)
    ll_direct = -0.5 * (e @ np.linalg.solve(S, e) + logdet + m * np.log(2 * np.pi))
    assert sign > 0 and abs(ll - ll_direct) < 1e-8 * abs(ll_direct)

def test_bad_input():
    rng = np.random.default_rng(5)
    n, m, T, dt = 20, 30, 5, 0.02
    M, C, K, H, full, f, forces, x_true, y, rv, amp = _problem(n, m, T, dt, rng)
    basis = modal_basis(M, K, 5)
    sysr = reduced_system(basis, C, dt, process_noise=1e-3)
    z0, P0 = np.zeros(10), np.eye(10)
    yb = y.copy()
    yb[2, 3] = np.nan
    with pytest.raises(KalmanError, match="y contains NaN or inf at frame 2"):
        reduced_filter(yb, basis, sysr, H, rv, z0, P0)
    Rbad = rv * np.eye(m)
    Rbad[0, 0] = -rv
    for Rarg in (Rbad, sp.csr_matrix(Rbad), np.diag(Rbad)):
        with pytest.raises(KalmanError, match="R is not positive definite"):
            reduced_filter(y, basis, sysr, H, Rarg, z0, P0)
    Rasym = rv * np.eye(m)
    Rasym[0, 1] = rv
    with pytest.raises(KalmanError, match="R must be symmetric"):
        reduced_filter(y, basis, sysr, H, Rasym, z0, P0)
    with pytest.raises(KalmanError, match="n_modes must be between 1 and the number of dofs 20") as exc:
        modal_basis(M, K, 21)
    assert "\n" not in str(exc.value)
    with pytest.raises(ValueError):
        modal_basis(M, K, 0)
    with pytest.raises(KalmanError, match=r"prior covariance\) is not positive semi-definite"):
        reduced_filter(y, basis, sysr, H, rv, z0, -np.eye(10))
    with pytest.raises(KalmanError, match="y must have shape"):
        reduced_filter(y[:, :-1], basis, sysr, H, rv, z0, P0)
    # a singular prior (two unobserved velocity states correlated to 1) is accepted, as the full filter
    # accepts it, and badly scaled ones too
    Pbad = np.eye(10)
    Pbad[8, 9] = Pbad[9, 8] = 1.0
    Pbad[8, 8] = Pbad[9, 9] = 1.0
    means, _ = reduced_filter(y, basis, sysr, H, rv, z0, Pbad)
    assert np.all(np.isfinite(means))
    scaled = np.diag(np.r_[np.full(5, 1e-8), np.full(5, 1e8)])         # unscaled condition 1e16
    means, _ = reduced_filter(y, basis, sysr, H, rv, z0, scaled)
    assert np.all(np.isfinite(means))

