"""The hand-over to PETSc: a scipy.sparse matrix as a PETSc AIJ matrix without a copy, one KSP solve
(:func:`petsc_solve`), and the BSR block sort PETSc needs. petsc4py is imported only when used.
"""

import numpy as np
import scipy.sparse as sp


def petsc_solve(S, rhs, configure, accept=lambda reason: reason >= 0, report=None, inspect=None):
    """Solve S x = rhs with a PETSc KSP set up by ``configure(ksp, M, PETSc)``; petsc4py is imported
    here, only when needed. Returns None when petsc4py is unavailable, PETSc fails, or ``accept`` rejects
    the converged reason (the caller then falls back). A dict ``report`` gets the KSP's iterations and
    converged reason; ``inspect(ksp)`` runs after the solve, before the KSP is destroyed."""
    try:
        from petsc4py import PETSc
    except ImportError:
        return None
    M = ksp = None
    try:
        M = petsc_aij(S)
        ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
        configure(ksp, M, PETSc)
        x, b = M.createVecs()
        b.setArray(np.ascontiguousarray(rhs, dtype=float))
        ksp.solve(b, x)
        if report is not None:
            report.update(iterations=int(ksp.getIterationNumber()), reason=int(ksp.getConvergedReason()))
        if inspect is not None:
            inspect(ksp)
        if not accept(ksp.getConvergedReason()):
            return None
        return x.getArray().copy()
    except PETSc.Error:
        return None
    finally:
        for obj in (ksp, M):
            if obj is not None:
                obj.destroy()


def petsc_aij(S):
    """scipy.sparse matrix -> assembled sequential PETSc AIJ matrix (petsc4py imported by the caller).
    A CSR matrix with PETSc's index type is shared, not copied (at 2e6 DOFs a copy is 2 GB and ~2 s);
    its column indices are sorted in place first if they are not (PETSc needs sorted rows), and PETSc
    keeps a reference to the arrays for the matrix's lifetime. The solvers here do not change the
    operator's values."""
    from petsc4py import PETSc
    A = S if sp.isspmatrix_csr(S) else sp.csr_matrix(S)
    A.sort_indices()
    it = PETSc.IntType
    csr = (A.indptr.astype(it, copy=False), A.indices.astype(it, copy=False),
           np.ascontiguousarray(A.data, dtype=PETSc.ScalarType))
    M = PETSc.Mat().createAIJWithArrays(size=A.shape, csr=csr, comm=PETSc.COMM_SELF)
    M.assemble()
    return M


def sorted_blocks(P):
    """The BSR product P with its blocks sorted by column in each block row (in place). scipy's sparse
    product leaves them unsorted, and PETSc and the canonical sum of the row windows need sorted rows:
    sorting the 3 x 3 blocks here took 0.49 s where sorting K's CSR rows took 0.89 s (3D block, 5.6e4
    DOFs, 2026-12-18), and sorted parts add by merging."""
    P.sort_indices()
    return P
