"""Essential boundary conditions: penalty vs Nitsche vs Lagrange multipliers on the cantilever (h = 1)."""

import numpy as np
import pytest

from scenes import cantilever, with_constraint_method

import meshfree
from meshfree.solvers import direct
from meshfree.solvers import linear


@pytest.fixture(scope="module")
def setup():
    base = cantilever(spacing=1.0)
    X = base.domain.sample_points(400)
    ul = meshfree.solve(with_constraint_method(base, "lagrange")).displacement(X)
    un = meshfree.solve(with_constraint_method(base, "nitsche")).displacement(X)
    return base, X, ul, un


def penalty_gap(setup, factor):
    base, X, ul, _ = setup
    up = meshfree.solve(with_constraint_method(base, "penalty", alpha_factor=factor)).displacement(X)
    return np.linalg.norm(up - ul) / np.linalg.norm(ul)


def test_nitsche_and_lagrange_agree(setup):
    _, _, ul, un = setup
    assert np.linalg.norm(ul - un) / np.linalg.norm(ul) < 5e-5     # measured 8.7e-6


def test_penalty_converges_like_one_over_alpha_in_its_window(setup):
    factors = np.array([1e-1, 1e0, 1e1, 1e2])                      # alpha = factor * E / h
    gaps = np.array([penalty_gap(setup, f) for f in factors])
    slope = np.polyfit(np.log(factors), np.log(gaps), 1)[0]
    assert abs(slope + 1.0) < 0.1, slope
    assert gaps[-1] < 1e-3                                          # measured 7.3e-4


def test_penalty_overconstrains_beyond_its_window(setup):
    """Past alpha ~ 1e3 E/h the penalty pins every boundary quadrature point and the error grows
    again (NOTES.md pitfall): the good window is bounded on both sides."""
    best = penalty_gap(setup, 1e3)
    assert best < 3e-4                                              # measured 1.4e-4
    assert penalty_gap(setup, 1e8) > 10 * best


def test_penalty_beyond_round_off_is_detected_not_solved(setup):
    """A penalty more than 1/eps times K's diagonal drowns K's share of the constrained rows: on the
    coarse cantilever (h = 2) alpha_factor 1e30 gave a tip deflection of -1.8e4 (exact 0.0089) at a
    residual of 2e-16 with exit 0 before. Now a NumericalError naming the key; 1e15 still solves and keeps
    the overconstrained plateau's deflection (0.0095168 from 1e12 to 1e16, measured)."""
    base = cantilever(spacing=2.0)
    tip = lambda r: r.displacement([[48.0, 0.0]])[0, 1]
    plateau = tip(meshfree.solve(with_constraint_method(base, "penalty", alpha_factor=1e12)))
    assert abs(tip(meshfree.solve(with_constraint_method(base, "penalty", alpha_factor=1e15))) / plateau - 1) < 1e-5
    for key, value in (("alpha_factor", 1e30), ("alpha_factor", 1e300), ("alpha", 1e300)):
        with pytest.raises(meshfree.NumericalError, match=rf"\[constraints\[0\]\.{key}\] ill-conditioned penalty"):
            meshfree.solve(with_constraint_method(base, "penalty", **{key: value}))


@pytest.mark.parametrize("beta", [1.0, 0.1])
def test_unstable_nitsche_is_detected_not_solved(setup, beta):
    """Symmetric Nitsche needs beta above a trace-inverse constant of the shape functions. On the
    cantilever (h = 1, 1274 DOFs) beta = 1 and 0.1 (x E/h) make K + K^b indefinite (13 and 19 negative
    pivots in MUMPS's LDL^T, measured), which the pivoted LDL^T solved without complaint before: now a
    NumericalError that names it. The default beta = 100 (the fixture's Nitsche solve) passes the check."""
    base = setup[0]
    with pytest.raises(meshfree.NumericalError, match="indefinite"):
        meshfree.solve(with_constraint_method(base, "nitsche", beta=beta))


@pytest.mark.parametrize("spacing,beta,negative", [(2.0, 1.0, 7), (2.0, 0.1, 10), (1.5, 1.0, 9), (2.0, 100.0, 0)])
def test_unstable_nitsche_is_detected_below_the_mumps_size(spacing, beta, negative):
    """Below PETSC_MIN_SIZE SuperLU solves; for scenes with Nitsche terms a second, symmetric SuperLU
    factorisation (no pivoting) counts the negative eigenvalues: the count equals numpy's dense
    eigvalsh (350 and 594 DOFs; 7, 10 and 9 measured), and meshfree.solve raises on it. Stable beta
    (100, the default) solves, and its count is 0."""
    from meshfree import efgm
    scene = with_constraint_method(cantilever(spacing=spacing), "nitsche", beta=beta)
    A, _ = efgm.discretize(scene).system()
    assert A.shape[0] < linear.PETSC_MIN_SIZE
    dense = int(np.count_nonzero(np.linalg.eigvalsh(A.toarray()) < 0))
    assert direct.superlu_inertia(A) == dense == negative
    if negative:
        with pytest.raises(meshfree.NumericalError, match="indefinite .* symmetric SuperLU"):
            meshfree.solve(scene)
    else:
        assert meshfree.solve(scene).stats["solver"]["solver"] == "superlu"
