"""Sparse direct solves: MUMPS through petsc4py (LDL^T with its count of negative pivots when the matrix
is symmetric, else LU), and the inertia of a symmetric matrix from a SuperLU factorisation.
"""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .petsc import petsc_solve


def superlu_inertia(S):
    """The number of negative eigenvalues of the symmetric sparse matrix S, from a SuperLU factorisation
    in symmetric mode without pivoting: P S P^T = L U with U = D L^T, so diag(U) has the signs of S's
    eigenvalues (Sylvester's law of inertia). None when SuperLU pivoted anyway (a zero pivot; the count
    would not be the inertia) or the factorisation failed. Matches numpy.linalg.eigvalsh on the
    cantilever with unstable Nitsche terms (7, 10, 9 and 13 negative at 350 and 594 DOFs)."""
    try:
        lu = spla.splu(sp.csc_matrix(S), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
    except RuntimeError:
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return None
    return int(np.count_nonzero(lu.U.diagonal() < 0))


def _is_symmetric(S, rtol=1e-13):
    D = (S - S.T).tocsr()
    return D.nnz == 0 or abs(D).max() <= rtol * abs(S).max()


def mumps_solve(S, rhs, report=None, iterate=None):
    """Direct solve with MUMPS via petsc4py: LDL^T (with pivoting) if S is symmetric to rounding, else
    LU. Returns None when petsc4py or MUMPS is unavailable or the factorisation fails (the caller then
    uses SuperLU). A dict ``report`` gets ``negative_pivots``, the LDL^T's count of negative pivots
    (MUMPS INFOG(12): the matrix's negative eigenvalues), or None after an LU. ``iterate(solve)``, if
    given, runs after the solve with ``solve(r)`` = S^-1 r by the same factorisation."""
    symmetric = _is_symmetric(S)

    def configure(ksp, M, PETSc):
        ksp.setOperators(M)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("cholesky" if symmetric else "lu")
        pc.setFactorSolverType("mumps")

    def inspect(ksp):
        if report is not None:
            report["negative_pivots"] = int(ksp.getPC().getFactorMatrix().getMumpsInfog(12)) if symmetric else None
        if iterate is not None:
            y, r = ksp.getOperators()[0].createVecs()

            def solve(v):
                r.setArray(np.ascontiguousarray(v, dtype=float))
                ksp.solve(r, y)
                return y.getArray().copy()
            iterate(solve)

    return petsc_solve(S, rhs, configure, inspect=inspect)
