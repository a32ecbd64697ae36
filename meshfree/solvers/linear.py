"""The one entry point of the solver layer, :func:`solve_linear`: a direct or CG solve of A x = b or of a
saddle-point system with constraints, chosen by size ("auto"), with the fallback of a failed CG to the
direct solve, the checks of the answer (finite, residual, definiteness) and the record of what ran
(:func:`solver_info`).
"""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import NumericalError
from .checks import softest_mode
from .direct import mumps_solve, superlu_inertia
from .iterative import AMG_MIN_NNZ, AMG_MIN_NNZ_3D, AMG_TRY_NNZ_3D, CG_GIVE_UP_ITERATIONS, amg_cg_solve, wide_3d


# systems with at least this many unknowns use PETSc/MUMPS for direct solves when available (below it,
# SuperLU is as fast and avoids initialising PETSc/MPI, ~0.5 s once per process). Measured on the EFGM
# cantilever, median of 7: 594 unknowns 3.1 ms MUMPS vs 3.2 ms SuperLU, 1274: 6.3 vs 11.2 ms,
# 4850: 41 vs 102 ms
PETSC_MIN_SIZE = 1000


def solve_linear(A, b, G=None, g=None, method="auto", tol=1e-10, nodes=None, info=None, definite=False,
                 definite_small=False, soft_mode=None):
    """Solve A x = b, or the saddle point [[A, G^T], [G, 0]] [x; lam] = [b; g]. Returns (x, lam).
    With a dict ``info``, fills it with the record of what ran (:func:`solver_info`): the solver that
    produced x, its iterations, whether a CG fell back to the direct solve, the relative residual.

    ``method="direct"``: a sparse direct solve - MUMPS through petsc4py (LDL^T if the matrix is
    symmetric to rounding, else LU) for systems of PETSC_MIN_SIZE unknowns or more when petsc4py with
    MUMPS is installed, otherwise SuperLU (scipy splu). ``method="cg"``: conjugate gradients
    preconditioned by PETSc's smoothed-aggregation AMG (GAMG) with the rigid-body modes of ``nodes``
    (n_nodes, dim) as near-null space; this keeps the iteration count flat under refinement (16 on the
    cantilever from 5e3 to 1.2e6 DOFs) where the direct solve's cost per DOF grows. ``method="auto"``
    (default): "cg" for systems with AMG_MIN_NNZ (3D: AMG_MIN_NNZ_3D) nonzeros or more and no
    multipliers, else "direct"; 3D EFGM systems from AMG_TRY_NNZ_3D nonzeros try "cg" first and give up
    for "direct" when CG projects more than CG_GIVE_UP_ITERATIONS iterations
    (measured: the direct solve's fill grows with the nonzeros per row, so AMG wins first for EFGM -
    11.5 s vs 13.8 s at 3e5 DOFs, 2.5e7 nonzeros - while MUMPS stays faster for P1 at the same DOFs,
    2.0 s vs 3.0 s, 5e6 nonzeros); a CG that does not converge, or stalls (CG_STALL_WINDOW), falls back
    to the direct solve.
    Raises NumericalError if the solution is not finite or the relative residual exceeds 1e-6
    (an ill-conditioned system, e.g. a penalty far too large), and with ``definite=True`` (A should be
    positive definite) if MUMPS's LDL^T finds more negative pivots than there are multipliers: an
    unstable symmetric Nitsche term, which LDL^T with pivoting would otherwise solve without complaint
    (the check needs the MUMPS path, PETSC_MIN_SIZE unknowns or more; CG fails on such a matrix and falls
    back to it). With ``definite_small=True`` too, systems without multipliers that SuperLU solves (below
    PETSC_MIN_SIZE) are checked as well, at the cost of a second factorisation (:func:`superlu_inertia`); the
    EFGM backend (:func:`meshfree.efgm.backend.solve`) asks for it when the scene has Nitsche terms, the one
    known source of indefiniteness.
    With a dict ``soft_mode``, a direct solve also runs SOFT_MODE_STEPS steps of inverse iteration with
    its factorisation (a seeded random start; on the saddle point, the constrained inverse) and stores
    the unit vector it converges to, A's softest mode, as ``soft_mode["vector"]`` (the first n entries);
    CG solves leave it empty (see :func:`meshfree.solvers.checks.zero_energy_ratio`)."""
    n = A.shape[0]
    # kept in CSR: PETSc takes CSR, and only the SuperLU fallback needs a CSC copy
    if G is not None:
        S = sp.bmat([[A, G.T], [G, None]], format="csr")
        rhs = np.concatenate([b, g])
    else:
        S, rhs = A.tocsr(), b
    give_up = None
    if method == "auto":
        dim = 2 if nodes is None else np.asarray(nodes).shape[1]
        method = "cg" if (G is None and A.nnz >= (AMG_MIN_NNZ if dim < 3 else AMG_MIN_NNZ_3D)) else "direct"
        if method == "direct" and G is None and nodes is not None and A.nnz >= AMG_TRY_NNZ_3D and wide_3d(A, dim):
            method, give_up = "cg", CG_GIVE_UP_ITERATIONS
    if not (np.all(np.isfinite(S.data)) and np.all(np.isfinite(rhs))):
        raise NumericalError("the system has non-finite entries (overflow: a penalty alpha or modulus near the "
                             "float limit?)")
    x = None
    ran = {"requested": method, "solver": None, "iterations": 0, "fallback": False, "fallback_iterations": 0}
    if method == "cg" and G is None:
        petsc = {}
        x = amg_cg_solve(A, b, nodes, tol, report=petsc, give_up=give_up)
        ran.update(solver=f"cg_{petsc.get('preconditioner', 'gamg')}", iterations=petsc.get("iterations", 0))
        if x is None and nodes is None:
            count = [0]
            callback = lambda xk: count.__setitem__(0, count[0] + 1)
            x, flag = (spla.cg(S, rhs, tol=tol, maxiter=10 * n, callback=callback) if _cg_has_tol()
                       else spla.cg(S, rhs, rtol=tol, maxiter=10 * n, callback=callback))
            ran.update(solver="cg_scipy", iterations=count[0])
            if flag != 0:
                x = None
        ran["fallback"] = x is None
        if x is None:
            ran["fallback_iterations"] = ran["iterations"]
    if x is None:
        factor = {}
        iterate = None
        if soft_mode is not None:
            def iterate(solve):
                soft_mode["vector"] = softest_mode(solve, n, S.shape[0])
        x = mumps_solve(S, rhs, factor, iterate=iterate) if S.shape[0] >= PETSC_MIN_SIZE else None
        ran.update(solver="mumps", iterations=0)
        # the saddle point of a positive definite A has one negative eigenvalue per multiplier
        expected = 0 if G is None else G.shape[0]
        by = "MUMPS's LDL^T"
        if definite and x is None and definite_small and G is None:
            factor["negative_pivots"], by = superlu_inertia(S), "a symmetric SuperLU factorisation"
        if definite and (factor.get("negative_pivots") or 0) > expected:
            raise NumericalError(f"the system matrix is indefinite ({factor['negative_pivots'] - expected} negative "
                                 f"eigenvalues in {by}): a symmetric Nitsche term with too small a beta "
                                 "(constraints[].beta, discretization.efgm.interface_beta) or a non-positive material")
        if x is None:
            ran["solver"] = "superlu"
            try:
                lu = spla.splu(S.tocsc())
            except RuntimeError as exc:
                raise NumericalError(f"system matrix is singular ({exc}); check constraints and quadrature") from None
            x = lu.solve(rhs)
            if iterate is not None:
                iterate(lu.solve)
    if not np.all(np.isfinite(x)):
        raise NumericalError("solution contains NaN or inf: the system is singular or ill-conditioned")
    with np.errstate(over="ignore", invalid="ignore"):
        res = np.linalg.norm(S @ x - rhs) / max(np.linalg.norm(rhs), 1e-300)
    if not np.isfinite(res):
        raise NumericalError("the residual overflows: the system's entries are near the float limit (a penalty "
                             "alpha or modulus far too large?)")
    if not res <= 1e-6:
        raise NumericalError(f"relative residual {res:.2e} > 1e-6: the system is ill-conditioned")
    if info is not None:
        info.update(solver_info(**ran, relative_residual=res))
    return (x[:n], x[n:]) if G is not None else (x, None)


def solver_info(requested, solver, iterations, fallback, relative_residual, fallback_iterations=0):
    """The ``stats["solver"]`` record of a solve, the same for both backends: the method requested
    ("auto" resolved to "cg" or "direct"), the solver that produced the solution ("mumps", "superlu",
    "cg_gamg", "cg_aggregation" or "cg_scipy"), its iterations (0 for direct solves), whether a CG that
    failed (did not converge, stalled or gave up) fell back to the direct solve and the iterations that CG
    ran first (0 without a fallback), and the relative residual |S x - rhs| / |rhs|."""
    return {"requested": requested, "solver": solver, "iterations": int(iterations), "fallback": bool(fallback),
            "fallback_iterations": int(fallback_iterations), "relative_residual": float(relative_residual)}


def _cg_has_tol():
    import inspect
    return "tol" in inspect.signature(spla.cg).parameters
