"""Zero-energy modes: the softest mode of a system by inverse iteration with its direct factorisation,
and the ratio of its strain energy to its difference energy, at rounding level for a mode an
under-integrating quadrature leaves without stiffness (ZERO_ENERGY_RATIO is the threshold).
"""

import numpy as np
import scipy.sparse as sp


# Zero-energy modes (an under-integrating quadrature). The softest mode v of the system, found by
# SOFT_MODE_STEPS inverse iterations with the direct solve's factorisation, is judged by the ratio of its
# strain energy v.K v (K the stiffness alone, without constraint terms) to the difference energy
# 1/2 sum_rc |K_rc| (v_r - v_c')^2 (c' the dof of column c's node with row r's component) - a graph
# Laplacian with K's weights, zero on translations, of the order of v.K v for a smooth field, far larger
# for a field that oscillates from node to node with no strain at the quadrature points. Measured
# (2026-12-21, 2 steps from a seeded random start): properly integrated, 6.2e-3 to 6.7e-3 on the 2D
# Timoshenko cantilever at h = 1 to 0.125 (it does not fall with h), 4.2e-3 / 4.4e-3 on the clamped 3D
# block of examples/cantilever_3d.toml at h = 0.25 / 0.16; it falls as ~0.1 (D/L)^2 with a beam's
# slenderness (D = 3: 3.9e-4, D = 1.2: 6.0e-5 at L = 48) and with 1 - 2 nu in plane strain (nu = 0.4999:
# 6.4e-6, 0.499999: 2.5e-7; the 3D block at 0.4999: 3.3e-6). One Gauss point per cell on the 3D block:
# 8.9e-11 at h = 0.25 and 5.1e-12 at h = 0.125, which MUMPS solves with a relative residual ~1e-11 and
# nothing else notices. ZERO_ENERGY_RATIO sits between: a beam of aspect ratio ~1e4 passes. Two steps:
# after one, the block at h = 0.2 with one point per cell still reads 1.6e-9 (4.4e-11 after two, 4.1e-11
# after three); a properly integrated system's ratio only falls towards its converged value with steps.
ZERO_ENERGY_RATIO = 1e-9
SOFT_MODE_STEPS = 2
SOFT_MODE_SEED = 20261221


def softest_mode(solve, n, size, steps=SOFT_MODE_STEPS):
    """Inverse iteration with ``solve(r)`` = S^-1 r, S of order ``size`` (the first n rows the primal
    unknowns, the rest multipliers, whose right-hand side stays zero): the unit primal vector after
    ``steps`` steps from a seeded random start."""
    v = np.random.default_rng(SOFT_MODE_SEED).standard_normal(n)
    r = np.zeros(size)
    for _ in range(steps):
        r[:n] = v / np.linalg.norm(v)
        v = solve(r)[:n]
        if not np.all(np.isfinite(v)) or not np.any(v):
            return None
    return v / np.linalg.norm(v)


def zero_energy_ratio(energy, K, v, dim):
    """The ratio of a vector's strain energy ``energy`` (v.K v) to its difference energy
    1/2 sum_rc |K_rc| (v_r - v_c')^2 over K's entries (c' the dof of column c's node with row r's
    component): of order 1e-3 for the smooth softest mode of a properly integrated cantilever, at
    rounding level for a zero-energy mode of an under-integrated K (see ZERO_ENERGY_RATIO)."""
    # expanded per component j: sum_rc |K_rc| (v_r^2 - 2 v_r V_cj + V_cj^2) over the rows r of component
    # j (V the nodal values, (n_nodes, dim); V_cj the value of column c's node), all terms from one
    # product of |K| with 1 + 2 dim columns (2.5x faster than differences entry by entry; the same to 1e-13)
    K = K.tocsr()
    W = sp.csr_matrix((np.abs(K.data), K.indices, K.indptr), shape=K.shape)
    V = np.asarray(v, dtype=float).reshape(-1, dim)
    X = np.empty((K.shape[0], 1 + 2 * dim))
    X[:, 0] = 1.0
    for j in range(dim):
        X[:, 1 + j] = np.repeat(V[:, j], dim)
        X[:, 1 + dim + j] = np.repeat(V[:, j] ** 2, dim)
    Y = (W @ X).reshape(-1, dim, 1 + 2 * dim)
    spread = 0.5 * sum(float(np.sum(V[:, j] ** 2 * Y[:, j, 0] - 2.0 * V[:, j] * Y[:, j, 1 + j]
                                    + Y[:, j, 1 + dim + j])) for j in range(dim))
    return float(energy) / spread if spread > 0 else np.inf
